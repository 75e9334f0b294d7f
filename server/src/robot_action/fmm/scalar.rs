//! The march and the portable (scalar) lane code.
//!
//! [`FmmSolver::march`] freezes up to [`BATCH`] cells of the current bucket at a time and
//! hands them to a [`LaneKernel`]: [`Scalar`] here computes their neighbours' updates one
//! cell at a time, `super::avx512` sixteen at a time with the very same arithmetic, so
//! both give bit-identical fields and queues.

use std::hint::select_unpredictable;

use super::queue::bucket_of;
use super::{BLOCKED, FAR, FmmSolver, FmmStats, PAD, SIGN, is_frozen, is_narrow, is_open};

/// How the lanes of one batch are computed (see [`FmmSolver::relax_batch`]).
pub(super) trait LaneKernel: Copy {
    /// Fills `lanes` with the updates that freezing `batch` causes, without writing them.
    fn lanes<const SECOND: bool>(self, solver: &FmmSolver, batch: &[usize], lanes: &mut Lanes);
}

/// The portable lane code, one cell at a time; runs on every processor.
#[derive(Debug, Clone, Copy)]
pub(super) struct Scalar;

impl LaneKernel for Scalar {
    #[inline(always)]
    fn lanes<const SECOND: bool>(self, solver: &FmmSolver, batch: &[usize], lanes: &mut Lanes) {
        solver.lanes_scalar::<SECOND>(batch, lanes);
    }
}

impl FmmSolver {
    /// The march itself; `SECOND` selects the second-order stencil, `kernel` the lane
    /// code. Inlined into its callers, so the AVX-512 caller compiles it for AVX-512.
    #[inline(always)]
    pub(super) fn march<const SECOND: bool, K: LaneKernel>(
        &mut self,
        kernel: K,
        sources: &[(usize, usize)],
        stop: Option<(usize, f32)>,
    ) -> FmmStats {
        let stride = self.stride;
        let mut frozen_count = 0usize;
        self.heap.clear();

        // Sources: frozen at 0, then their neighbours enter the band.
        let mut source_idx = Vec::with_capacity(sources.len());
        for &(row, col) in sources {
            let i = (row + PAD) * stride + col + PAD;
            debug_assert!(i < self.cells.len(), "sources are checked by `solve`");
            if let Some(c) = self.cells.get_mut(i)
                && *c != SIGN
            {
                *c = SIGN; // frozen at 0
                frozen_count += 1;
                source_idx.push(i);
            }
        }
        let mut lanes = Lanes::default();
        for chunk in source_idx.chunks(BATCH) {
            self.relax_batch::<SECOND, K>(kernel, chunk, &mut lanes);
        }

        let mut limit = f32::INFINITY;
        let mut stopped_early = false;
        if let Some((idx, margin)) = stop
            && self.cells.get(idx).is_some_and(|&c| is_frozen(c))
        {
            limit = margin;
        }
        let mut batch = [0usize; BATCH];
        let mut entries = Vec::new();
        'march: loop {
            // Drain the current bucket as it is now; entries filed into it meanwhile are
            // taken on the next round (first in, first out either way).
            let taken = self.heap.take_current(&mut entries);
            if taken == 0 {
                if !self.heap.advance() {
                    break;
                }
                continue;
            }
            let mut n = 0usize;
            for &idx in entries.iter().take(taken) {
                let i = idx as usize;
                debug_assert!(i < self.cells.len(), "only cells of the grid are filed");
                let Some(&c) = self.cells.get(i) else {
                    continue;
                };
                if !is_narrow(c) {
                    continue; // stale entry: the cell was frozen through another entry
                }
                let t = f32::from_bits(c);
                let q = bucket_of(t);
                if q > self.heap.current {
                    // The value moved to a later bucket since this entry was filed (or the
                    // entry was filed early because its bucket lay beyond the ring).
                    self.heap.push(q, idx);
                    continue;
                }
                if t > limit {
                    stopped_early = true;
                    break 'march;
                }
                if let Some(c) = self.cells.get_mut(i) {
                    *c |= SIGN;
                }
                frozen_count += 1;
                if let Some((sidx, margin)) = stop
                    && sidx == i
                {
                    limit = t + margin;
                }
                debug_assert!(n < BATCH, "a full batch is relaxed at once");
                if let Some(b) = batch.get_mut(n) {
                    *b = i;
                }
                n += 1;
                if n == BATCH {
                    self.relax_batch::<SECOND, K>(kernel, &batch, &mut lanes);
                    n = 0;
                }
            }
            if let Some(cells) = batch.get(..n)
                && n > 0
            {
                self.relax_batch::<SECOND, K>(kernel, cells, &mut lanes);
            }
        }
        FmmStats {
            frozen: frozen_count,
            stopped_early,
            pushes: self.heap.pushed,
        }
    }

    /// After freezing the cells of `batch` (at most [`BATCH`], all from the current bucket):
    /// update their open neighbours, and (order 2) the narrow-band cells two steps away
    /// whose second-order stencil now includes a batch cell. Every update is computed from
    /// the words as they are before any of them is written (a lane of [`Lanes`] per
    /// direction and batch cell), then the lanes are written and filed in lane order, so
    /// the scalar and the AVX-512 lane code give the same field and the same queue.
    #[inline(always)]
    fn relax_batch<const SECOND: bool, K: LaneKernel>(
        &mut self,
        kernel: K,
        batch: &[usize],
        lanes: &mut Lanes,
    ) {
        lanes.count = 0;
        lanes.write = 0;
        lanes.moved = 0;
        kernel.lanes::<SECOND>(self, batch, lanes);
        self.commit(lanes);
    }

    /// The lanes of one batch, one cell at a time.
    #[inline(always)]
    pub(super) fn lanes_scalar<const SECOND: bool>(&self, batch: &[usize], lanes: &mut Lanes) {
        let s = self.stride;
        let at = |k: usize| self.cells.get(k).copied().unwrap_or(BLOCKED);
        let mut count = 0usize;
        for &p in batch.iter().take(BATCH) {
            let near_idx = [p - 1, p + 1, p.wrapping_sub(s), p + s];
            let far_idx = [p - 2, p + 2, p.wrapping_sub(2 * s), p + 2 * s];
            for j in 0..4 {
                let near = at(near_idx[j]);
                let open = is_open(near);
                let partner = SECOND && is_frozen(near) && is_narrow(at(far_idx[j]));
                if open || partner {
                    debug_assert!(count < LANES, "four lanes per batch cell at most");
                    if let Some(slot) = lanes.idx.get_mut(count) {
                        *slot = if open { near_idx[j] } else { far_idx[j] } as u32;
                    }
                    count += 1;
                }
            }
        }
        lanes.count = count;
        for l in 0..count {
            let i = lanes.idx.get(l).copied().unwrap_or(0) as usize;
            let old = at(i);
            if let Some(d) = self.value::<SECOND>(i, old) {
                lanes.set(l, old, d);
            }
        }
    }

    /// The new value of open cell `i` (whose word is `old`) from its frozen neighbours, or
    /// `None` to leave it as it is.
    #[inline(always)]
    pub(super) fn value<const SECOND: bool>(&self, i: usize, old: u32) -> Option<f32> {
        let s = self.stride;
        let c = &self.cells;
        // Open cells lie inside the padding, so this never fails.
        let inside = i >= 2 * s && i + 2 * s < c.len();
        debug_assert!(inside, "cell {i} is open, hence inside the padding");
        if !inside {
            return None;
        }
        let w = window::<5>(c, i - 2);
        let x = axis::<SECOND>(w[1], w[3], w[0], w[4]);
        let y = axis::<SECOND>(c[i - s], c[i + s], c[i - 2 * s], c[i + 2 * s]);
        let (kx, ky) = (x.1, y.1);
        // An axis of weight 0 takes the other's value so it adds nothing; then shift by
        // the smaller value so the quadratic works on small numbers.
        let tx = select_unpredictable(kx > 0.0, x.0, y.0);
        let ty = select_unpredictable(ky > 0.0, y.0, x.0);
        let m = select_unpredictable(tx < ty, tx, ty);
        let (ux, uy) = (tx - m, ty - m);
        let a = kx + ky;
        let hb = kx * ux + ky * uy;
        let cq = kx * ux * ux + ky * uy * uy - 1.0;
        let disc = hb * hb - a * cq;
        if disc <= 0.0 {
            // Also where no neighbour is frozen (a = 0), which the callers rule out.
            return no_root(old, x, y);
        }
        Some(m + (hb + disc.sqrt()) / a)
    }

    /// Writes the lanes' values and files the cells whose bucket changed, in lane order.
    #[inline(always)]
    fn commit(&mut self, lanes: &Lanes) {
        let mut write = lanes.write;
        while write != 0 {
            let l = write.trailing_zeros() as usize;
            write &= write - 1;
            debug_assert!(l < LANES, "`write` has one bit per lane");
            let (Some(&i), Some(&word), Some(&q)) =
                (lanes.idx.get(l), lanes.word.get(l), lanes.bucket.get(l))
            else {
                continue;
            };
            debug_assert!((i as usize) < self.cells.len(), "lanes hold open cells");
            if let Some(c) = self.cells.get_mut(i as usize) {
                *c = word;
            }
            if lanes.moved & (1 << l) != 0 {
                self.heap.push(q, i);
            }
        }
    }
}

/// Cells frozen and relaxed together, all from the current bucket (an untidy queue accepts
/// a bucket's cells in any order anyway): sixteen, whose four directions fill four AVX-512
/// registers.
pub(super) const BATCH: usize = 16;
/// Most lanes of one batch: one per batch cell and direction.
const LANES: usize = 4 * BATCH;

/// The updates of one batch before they are written, one lane per cell to update, packed
/// in the order of batch cell, then direction (−col, +col, −row, +row).
#[derive(Debug)]
pub(super) struct Lanes {
    /// Cell updated by the lane.
    pub(super) idx: [u32; LANES],
    /// Its new word (the value's bits).
    pub(super) word: [u32; LANES],
    /// The new value's bucket.
    pub(super) bucket: [u32; LANES],
    /// Lanes in use.
    pub(super) count: usize,
    /// Lanes that write.
    pub(super) write: u64,
    /// Lanes whose cell moved to another bucket (to be filed).
    pub(super) moved: u64,
}

impl Default for Lanes {
    fn default() -> Self {
        Self {
            idx: [0; LANES],
            word: [0; LANES],
            bucket: [0; LANES],
            count: 0,
            write: 0,
            moved: 0,
        }
    }
}

impl Lanes {
    /// Lane `l` writes `d` into its cell, whose word was `old`.
    #[inline(always)]
    pub(super) fn set(&mut self, l: usize, old: u32, d: f32) {
        debug_assert!(l < LANES, "lane {l} of {LANES}");
        if let (Some(word), Some(bucket)) = (self.word.get_mut(l), self.bucket.get_mut(l)) {
            *word = d.to_bits();
            *bucket = bucket_of(d);
            self.write |= 1 << l;
            // `bucket_of(+inf)` (a far cell's) is no bucket of a finite value, so a first
            // value is always filed.
            if *bucket != bucket_of(f32::from_bits(old)) {
                self.moved |= 1 << l;
            } else {
                self.moved &= !(1 << l);
            }
        }
    }
}

/// The quadratic has no real root (rare): scikit-fmm leaves the cell as it is; a cell
/// without a value yet takes the best single axis so nothing reachable stays unreached.
#[cold]
fn no_root(old: u32, x: (f32, f32), y: (f32, f32)) -> Option<f32> {
    if old != FAR {
        return None;
    }
    let one = |(t, k): (f32, f32)| {
        if k > 0.0 {
            t + 1.0 / k.sqrt()
        } else {
            f32::INFINITY
        }
    };
    let d = one(x).min(one(y));
    (d < f32::INFINITY).then_some(d)
}

/// `N` consecutive cells starting at `start` (blocked where out of range).
#[inline(always)]
fn window<const N: usize>(cells: &[u32], start: usize) -> [u32; N] {
    cells
        .get(start..start.wrapping_add(N))
        .and_then(|w| w.try_into().ok())
        .unwrap_or([BLOCKED; N])
}

/// One axis of the upwind stencil from its near neighbours `l1`, `r1` and far ones `l2`,
/// `r2` (cells; read as `i32`, frozen ones are negative and order like their values):
/// (value, weight), weight 1 (first order), 9/4 (second order) or 0 (no frozen near
/// neighbour; the value is then meaningless). Follows scikit-fmm's selection: the left
/// side first, the right side only if strictly smaller; second order (value
/// (4·T₁ − T₂)/3) when the cell beyond is frozen and not larger — where a partner found
/// on the left is kept even if the right side wins without one, to match its output.
#[inline(always)]
fn axis<const SECOND: bool>(l1: u32, r1: u32, l2: u32, r2: u32) -> (f32, f32) {
    let pick = select_unpredictable::<i32>;
    let (l1, r1, l2, r2) = (l1 as i32, r1 as i32, l2 as i32, r2 as i32);
    // Any non-negative word stands for "none" (not frozen).
    let left2 = pick((l2 <= l1) & (l1 < 0), l2, 0);
    let take_right = r1 < l1;
    let v1 = pick(take_right, r1, l1);
    let right2 = pick(r2 <= r1, r2, left2);
    let v2 = pick(take_right, right2, left2);
    let use2 = SECOND & (v2 < 0);
    // Values back from the words: clear the sign bit. (4·T₁ − T₂)/3 is written as
    // T₁ + (T₁ − T₂)/3, exactly T₁ when T₂ = T₁.
    let v1f = f32::from_bits(v1 as u32 & !SIGN);
    let v2f = f32::from_bits(pick(use2, v2, v1) as u32 & !SIGN);
    let w = pick(use2, 2.25f32.to_bits() as i32, 1.0f32.to_bits() as i32);
    (
        v1f + (v1f - v2f) * (1.0 / 3.0),
        f32::from_bits(pick(v1 < 0, w, 0) as u32),
    )
}
