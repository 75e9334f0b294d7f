//! Fast Marching distance field on a 2-D traversability grid.
//!
//! Solves |∇T| = 1 from one or more source cells over the traversable cells, in units of
//! cells (multiply by the cell size for metres). Semantics follow `skfmm.distance` on a
//! masked array whose source cells hold 0 (the SemExp planner's call): sources are frozen
//! at 0, blocked cells are masked, the neighbours of a source start from the upwind update
//! (not from an interpolated interface), and the second-order scheme uses the one-sided
//! stencil `(4·T₁ − T₂)/3` with weight 9/4 when the second upwind cell is frozen and not
//! larger than the first. Unreachable and blocked cells are `+inf`.
//!
//! Speed comes from the layout, from batching and from SIMD. The grid is copied into a
//! frame padded by two blocked cells on every side (no edge tests in the stencil). One
//! `u32` word per cell holds state and value together (encoding next to `FAR`), so the
//! stencil and the state tests read the same cache lines and every test is an integer
//! compare. The queue is a ring of buckets 1/32 cell wide (O(1) push and pop), valid
//! because Fast Marching accepts values in non-decreasing order and every tentative value
//! lies within about one cell of the front; an entry is just a cell index, filed again
//! only when an update moves the cell to another bucket, and stale entries are skipped
//! when popped. Cells of one bucket may be accepted in any order (an "untidy" queue), so
//! up to [`BATCH`] of them are frozen together and their neighbours' updates computed side
//! by side: with AVX-512 sixteen at a time (gathers for the stencils, compares into masks,
//! one square root for all), otherwise one by one with the very same arithmetic — both
//! paths give bit-identical fields. A [`FmmSolver`] keeps its buffers between calls, so
//! replanning allocates nothing.

use std::hint::select_unpredictable;

use thiserror::Error;

/// Accuracy order of the upwind scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum FmmOrder {
    /// First-order upwind differences.
    First,
    /// Second-order where the stencil allows it (scikit-fmm's default).
    #[default]
    Second,
}

/// Stop marching once a cell of interest is settled and the front has moved past it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EarlyStop {
    /// The cell (row, col) that must be settled, usually the robot's.
    pub cell: (usize, usize),
    /// Keep marching until the front is this many cells beyond that cell's value, so the
    /// cells around it (the short-term-goal ring) are settled too.
    pub margin: f32,
}

/// Options of one solve.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FmmOptions {
    /// Scheme order.
    pub order: FmmOrder,
    /// Early termination; `None` computes the full field.
    pub early_stop: Option<EarlyStop>,
}

/// What a solve did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FmmStats {
    /// Cells whose value is final.
    pub frozen: usize,
    /// Whether the march ended early because of [`EarlyStop`].
    pub stopped_early: bool,
    /// Queue entries pushed (including later-superseded ones).
    pub pushes: usize,
}

/// Input errors of a solve.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum FmmError {
    /// The grid slice does not have rows × cols cells.
    #[error("grid has {actual} cells, expected {rows}×{cols}")]
    GridSize {
        /// Rows declared.
        rows: usize,
        /// Columns declared.
        cols: usize,
        /// Cells given.
        actual: usize,
    },
    /// A source cell lies outside the grid.
    #[error("source ({row}, {col}) is outside the {rows}×{cols} grid")]
    SourceOutside {
        /// Source row.
        row: usize,
        /// Source column.
        col: usize,
        /// Grid rows.
        rows: usize,
        /// Grid columns.
        cols: usize,
    },
    /// No source given.
    #[error("no source cell given")]
    NoSource,
    /// The grid is too large for 32-bit cell indices.
    #[error("grid {rows}×{cols} is too large")]
    TooLarge {
        /// Grid rows.
        rows: usize,
        /// Grid columns.
        cols: usize,
    },
}

/// Padding of blocked cells on every side: updates read up to two cells from an open
/// (hence inner) cell.
const PAD: usize = 2;
/// Bits of `+inf`.
const INF_BITS: u32 = 0x7f80_0000;
/// Sign bit: set on frozen cells only.
const SIGN: u32 = 0x8000_0000;
/// An open cell without a value yet (`+inf`).
const FAR: u32 = INF_BITS;
/// A blocked or padding cell, never entered (a NaN above `+inf`).
const BLOCKED: u32 = 0x7fff_ffff;

// Encoding of the cell words (one per cell, state and value together):
//   narrow   0 ≤ c < FAR   bits of its tentative value;
//   far      c = FAR       open, no value yet;
//   blocked  c = BLOCKED;
//   frozen   c < 0 as i32  bits of its final value with the sign bit set (−T).
// Non-negative `f32` bit patterns order like the values, so every test is an integer
// compare, and read as `i32` the frozen cells order like their values and lie below all
// others — the stencil needs no separate "frozen or +inf" view.

/// Open: far or narrow band.
#[inline(always)]
fn is_open(c: u32) -> bool {
    c <= FAR
}

/// Narrow band: open with a tentative value.
#[inline(always)]
fn is_narrow(c: u32) -> bool {
    c < FAR
}

/// Frozen: the value is final.
#[inline(always)]
fn is_frozen(c: u32) -> bool {
    (c as i32) < 0
}

/// A cell's final value, `+inf` if not frozen.
#[inline(always)]
fn frozen_value(c: u32) -> f32 {
    if is_frozen(c) {
        f32::from_bits(c & !SIGN)
    } else {
        f32::INFINITY
    }
}

/// Reusable Fast Marching solver; holds the padded working buffers.
#[derive(Debug, Default, Clone)]
pub struct FmmSolver {
    rows: usize,
    cols: usize,
    stride: usize,
    /// Padded grid, row-major, one state-and-value word per cell (see [`is_open`]).
    cells: Vec<u32>,
    heap: BucketQueue,
    /// Use the scalar lane code even where AVX-512 is available (for comparisons).
    scalar_only: bool,
}

impl FmmSolver {
    /// An empty solver; buffers grow on the first solve.
    pub fn new() -> Self {
        Self::default()
    }

    /// A solver that never uses the AVX-512 lane code. Its fields are bit-identical to
    /// the default solver's; for comparisons and for timing the portable path.
    pub fn scalar_only() -> Self {
        Self {
            scalar_only: true,
            ..Self::default()
        }
    }

    /// Rows of the last solved grid.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns of the last solved grid.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Distance (in cells) of (row, col) from the last solve; `+inf` if unreachable,
    /// blocked, not settled before an early stop, or outside the grid.
    #[inline]
    pub fn distance(&self, row: usize, col: usize) -> f32 {
        if row >= self.rows || col >= self.cols {
            return f32::INFINITY;
        }
        let i = (row + PAD) * self.stride + col + PAD;
        self.cells
            .get(i)
            .map_or(f32::INFINITY, |&c| frozen_value(c))
    }

    /// Distance at signed coordinates; `+inf` outside.
    #[inline]
    pub fn distance_at(&self, row: i64, col: i64) -> f32 {
        if row < 0 || col < 0 {
            return f32::INFINITY;
        }
        self.distance(row as usize, col as usize)
    }

    /// Copies the field (row-major, rows × cols, `+inf` where unreachable) into `out`.
    pub fn field_into(&self, out: &mut Vec<f32>) {
        out.clear();
        out.reserve(self.rows * self.cols);
        for r in 0..self.rows {
            let start = (r + PAD) * self.stride + PAD;
            if let Some(row) = self.cells.get(start..start + self.cols) {
                out.extend(row.iter().map(|&c| frozen_value(c)));
            }
        }
    }

    /// The field as a new vector (row-major).
    pub fn field(&self) -> Vec<f32> {
        let mut out = Vec::new();
        self.field_into(&mut out);
        out
    }

    /// Solves the distance field over `traversable` (row-major, non-zero = traversable)
    /// from `sources` (row, col). Sources count as traversable even if marked blocked.
    pub fn solve(
        &mut self,
        rows: usize,
        cols: usize,
        traversable: &[u8],
        sources: &[(usize, usize)],
        options: &FmmOptions,
    ) -> Result<FmmStats, FmmError> {
        if traversable.len() != rows * cols {
            return Err(FmmError::GridSize {
                rows,
                cols,
                actual: traversable.len(),
            });
        }
        if sources.is_empty() {
            return Err(FmmError::NoSource);
        }
        for &(row, col) in sources {
            if row >= rows || col >= cols {
                return Err(FmmError::SourceOutside {
                    row,
                    col,
                    rows,
                    cols,
                });
            }
        }
        let stride = cols + 2 * PAD;
        let total = (rows + 2 * PAD) * stride;
        if total >= u32::MAX as usize {
            return Err(FmmError::TooLarge { rows, cols });
        }
        self.rows = rows;
        self.cols = cols;
        self.stride = stride;
        self.load(traversable);
        let stop = options
            .early_stop
            .filter(|s| s.cell.0 < rows && s.cell.1 < cols)
            .map(|s| {
                (
                    (s.cell.0 + PAD) * stride + s.cell.1 + PAD,
                    s.margin.max(0.0),
                )
            });
        Ok(match options.order {
            FmmOrder::First => self.march_best::<false>(sources, stop),
            FmmOrder::Second => self.march_best::<true>(sources, stop),
        })
    }

    /// Fills the padded buffer from the grid.
    fn load(&mut self, traversable: &[u8]) {
        let total = (self.rows + 2 * PAD) * self.stride;
        self.cells.clear();
        if self.cells.capacity() < total {
            self.cells = Vec::with_capacity(total);
            advise_huge_pages(&mut self.cells);
        }
        self.cells.resize(total, BLOCKED);
        for (r, row) in traversable.chunks_exact(self.cols.max(1)).enumerate() {
            let start = (r + PAD) * self.stride + PAD;
            if let Some(dst) = self.cells.get_mut(start..start + self.cols) {
                for (d, &s) in dst.iter_mut().zip(row) {
                    *d = if s != 0 { FAR } else { BLOCKED };
                }
            }
        }
    }

    /// The march with the widest lane code this processor runs: AVX-512 where present,
    /// else the scalar lanes (same values, same order).
    fn march_best<const SECOND: bool>(
        &mut self,
        sources: &[(usize, usize)],
        stop: Option<(usize, f32)>,
    ) -> FmmStats {
        #[cfg(target_arch = "x86_64")]
        if !self.scalar_only && std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the processor has AVX-512F (checked just above).
            return unsafe { self.march_avx512::<SECOND>(sources, stop) };
        }
        self.march::<SECOND, false>(sources, stop)
    }

    /// [`Self::march`] compiled for AVX-512, so its lane code inlines.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn march_avx512<const SECOND: bool>(
        &mut self,
        sources: &[(usize, usize)],
        stop: Option<(usize, f32)>,
    ) -> FmmStats {
        self.march::<SECOND, true>(sources, stop)
    }

    /// The march itself; `SECOND` selects the second-order stencil, `WIDE` the AVX-512
    /// lanes (only set by [`Self::march_avx512`]).
    #[inline(always)]
    fn march<const SECOND: bool, const WIDE: bool>(
        &mut self,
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
            self.relax_batch::<SECOND, WIDE>(chunk, &mut lanes);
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
                if let Some(b) = batch.get_mut(n) {
                    *b = i;
                }
                n += 1;
                if n == BATCH {
                    self.relax_batch::<SECOND, WIDE>(&batch, &mut lanes);
                    n = 0;
                }
            }
            if let Some(cells) = batch.get(..n)
                && n > 0
            {
                self.relax_batch::<SECOND, WIDE>(cells, &mut lanes);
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
    fn relax_batch<const SECOND: bool, const WIDE: bool>(
        &mut self,
        batch: &[usize],
        lanes: &mut Lanes,
    ) {
        lanes.count = 0;
        lanes.write = 0;
        lanes.moved = 0;
        #[cfg(target_arch = "x86_64")]
        if WIDE {
            // SAFETY: WIDE is only set by `march_avx512`, which runs with AVX-512F.
            unsafe { self.lanes_avx512::<SECOND>(batch, lanes) };
            self.commit(lanes);
            return;
        }
        self.lanes_scalar::<SECOND>(batch, lanes);
        self.commit(lanes);
    }

    /// The lanes of one batch, one cell at a time.
    #[inline(always)]
    fn lanes_scalar<const SECOND: bool>(&self, batch: &[usize], lanes: &mut Lanes) {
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

    /// The lanes of one batch in AVX-512 registers: the cells to update are found four
    /// batch cells (sixteen directions) at a time and packed, then updated sixteen at a
    /// time. Bit-identical to [`Self::lanes_scalar`] (same operations in the same order);
    /// a lane whose quadratic has no root takes the scalar [`Self::value`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn lanes_avx512<const SECOND: bool>(&self, batch: &[usize], lanes: &mut Lanes) {
        use std::arch::x86_64::*;
        let s = self.stride as i32;
        // Every cell addressed below is a batch cell (frozen, interior), one of its
        // neighbours up to two steps away, or a cell up to two steps from an open one —
        // all inside `cells` because open cells lie inside the two-cell padding.
        let len = self.cells.len();
        if batch
            .iter()
            .any(|&p| p < 4 * self.stride || p + 4 * self.stride >= len)
        {
            self.lanes_scalar::<SECOND>(batch, lanes);
            return;
        }
        let base = self.cells.as_ptr() as *const i32;
        let zero = _mm512_setzero_si512();
        let far_word = _mm512_set1_epi32(FAR as i32);
        let dn = _mm512_setr_epi32(-1, 1, -s, s, -1, 1, -s, s, -1, 1, -s, s, -1, 1, -s, s);
        let spread = _mm512_setr_epi32(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
        let mut count = 0usize;
        for chunk in batch.chunks(4).take(BATCH / 4) {
            let n = chunk.len();
            let pk = |k: usize| chunk.get(k).map_or(0, |&p| p as i32);
            let p4 = _mm_setr_epi32(pk(0), pk(1), pk(2), pk(3));
            let pv = _mm512_permutexvar_epi32(spread, _mm512_castsi128_si512(p4));
            let valid: __mmask16 = ((1u32 << (4 * n)) - 1) as u16;
            let near_idx = _mm512_add_epi32(pv, dn);
            let far_idx = _mm512_add_epi32(near_idx, dn);
            // The neighbours' words come from scalar loads: they forward from the stores
            // that froze the batch a moment ago, where a gather would wait for them.
            let cells = &self.cells;
            let s1 = self.stride as isize;
            let s2 = 2 * s1;
            let w = |k: usize, d: isize| -> i32 {
                chunk.get(k).map_or(0, |&p| {
                    cells
                        .get(p.wrapping_add_signed(d))
                        .copied()
                        .unwrap_or(BLOCKED) as i32
                })
            };
            // Lanes 4k..4k+4: cell k's −col, +col, −row, +row neighbours `h` or `v` away
            // (a macro, so the column offsets stay constants in the addressing).
            macro_rules! around {
                ($h:expr, $v:expr) => {
                    _mm512_setr_epi32(
                        w(0, -$h),
                        w(0, $h),
                        w(0, -$v),
                        w(0, $v),
                        w(1, -$h),
                        w(1, $h),
                        w(1, -$v),
                        w(1, $v),
                        w(2, -$h),
                        w(2, $h),
                        w(2, -$v),
                        w(2, $v),
                        w(3, -$h),
                        w(3, $h),
                        w(3, -$v),
                        w(3, $v),
                    )
                };
            }
            let (near, far) = (around!(1, s1), around!(2, s2));
            let open = _mm512_mask_cmple_epu32_mask(valid, near, far_word);
            let partner = if SECOND {
                _mm512_mask_cmplt_epi32_mask(valid, near, zero)
                    & _mm512_cmplt_epu32_mask(far, far_word)
            } else {
                0
            };
            let idx = _mm512_mask_blend_epi32(open, far_idx, near_idx);
            let Some(dst) = lanes.idx.get_mut(count..count + 16) else {
                return;
            };
            // SAFETY: writes at most 16 u32 into a 16-element slice.
            unsafe {
                _mm512_mask_compressstoreu_epi32(dst.as_mut_ptr() as *mut i32, open | partner, idx)
            };
            count += (open | partner).count_ones() as usize;
        }
        lanes.count = count;
        let mut start = 0usize;
        while start < count {
            let take = (count - start).min(16);
            let valid: __mmask16 = ((1u32 << take) - 1) as u16;
            let Some(src) = lanes.idx.get(start..start + 16) else {
                return;
            };
            // SAFETY: a 64-byte load from a 16-element slice.
            let idx = unsafe { _mm512_loadu_si512(src.as_ptr() as *const __m512i) };
            let g = |off: i32| unsafe {
                // SAFETY: `idx` holds open cells (valid lanes only), see above.
                _mm512_mask_i32gather_epi32::<4>(
                    zero,
                    valid,
                    idx,
                    base.wrapping_offset(off as isize),
                )
            };
            let (w0, w1, w2, w3, w4) = (g(-2), g(-1), g(0), g(1), g(2));
            let (u2, u1, d1, d2) = (g(-2 * s), g(-s), g(s), g(2 * s));
            let (xv, xk) = axis_x16::<SECOND>(w1, w3, w0, w4);
            let (yv, yk) = axis_x16::<SECOND>(u1, d1, u2, d2);
            let zf = _mm512_setzero_ps();
            let tx = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(xk, zf), yv, xv);
            let ty = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(yk, zf), xv, yv);
            let m = _mm512_mask_blend_ps(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(tx, ty), ty, tx);
            let ux = _mm512_sub_ps(tx, m);
            let uy = _mm512_sub_ps(ty, m);
            let a = _mm512_add_ps(xk, yk);
            let hb = _mm512_add_ps(_mm512_mul_ps(xk, ux), _mm512_mul_ps(yk, uy));
            let cq = _mm512_sub_ps(
                _mm512_add_ps(
                    _mm512_mul_ps(_mm512_mul_ps(xk, ux), ux),
                    _mm512_mul_ps(_mm512_mul_ps(yk, uy), uy),
                ),
                _mm512_set1_ps(1.0),
            );
            let disc = _mm512_sub_ps(_mm512_mul_ps(hb, hb), _mm512_mul_ps(a, cq));
            let no_root = _mm512_mask_cmp_ps_mask::<_CMP_LE_OQ>(valid, disc, zf);
            let d = _mm512_add_ps(m, _mm512_div_ps(_mm512_add_ps(hb, _mm512_sqrt_ps(disc)), a));
            let q = bucket_x16(d);
            let q_old = bucket_x16(_mm512_castsi512_ps(w2));
            let write = valid & !no_root;
            lanes.write |= u64::from(write) << start;
            lanes.moved |= u64::from(_mm512_mask_cmpneq_epi32_mask(write, q, q_old)) << start;
            let (Some(lw), Some(lb)) = (
                lanes.word.get_mut(start..start + 16),
                lanes.bucket.get_mut(start..start + 16),
            ) else {
                return;
            };
            // SAFETY: 64-byte stores into 16-element slices.
            unsafe {
                _mm512_storeu_si512(lw.as_mut_ptr() as *mut __m512i, _mm512_castps_si512(d));
                _mm512_storeu_si512(lb.as_mut_ptr() as *mut __m512i, q);
            }
            let mut rare = no_root;
            while rare != 0 {
                let l = start + rare.trailing_zeros() as usize;
                rare &= rare - 1;
                let i = lanes.idx.get(l).copied().unwrap_or(0) as usize;
                let old = self.cells.get(i).copied().unwrap_or(BLOCKED);
                if let Some(d) = self.value::<SECOND>(i, old) {
                    lanes.set(l, old, d);
                }
            }
            start += 16;
        }
    }

    /// The new value of open cell `i` (whose word is `old`) from its frozen neighbours, or
    /// `None` to leave it as it is.
    #[inline(always)]
    fn value<const SECOND: bool>(&self, i: usize, old: u32) -> Option<f32> {
        let s = self.stride;
        let c = &self.cells;
        // Open cells lie inside the padding, so this never fails.
        if i < 2 * s || i + 2 * s >= c.len() {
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
            let (Some(&i), Some(&word), Some(&q)) =
                (lanes.idx.get(l), lanes.word.get(l), lanes.bucket.get(l))
            else {
                continue;
            };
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
const BATCH: usize = 16;
/// Most lanes of one batch: one per batch cell and direction.
const LANES: usize = 4 * BATCH;

/// The updates of one batch before they are written, one lane per cell to update, packed
/// in the order of batch cell, then direction (−col, +col, −row, +row).
#[derive(Debug)]
struct Lanes {
    /// Cell updated by the lane.
    idx: [u32; LANES],
    /// Its new word (the value's bits).
    word: [u32; LANES],
    /// The new value's bucket.
    bucket: [u32; LANES],
    /// Lanes in use.
    count: usize,
    /// Lanes that write.
    write: u64,
    /// Lanes whose cell moved to another bucket (to be filed).
    moved: u64,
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
    fn set(&mut self, l: usize, old: u32, d: f32) {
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

/// [`bucket_of`] in sixteen lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn bucket_x16(t: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    _mm512_sub_epi32(
        _mm512_castps_si512(_mm512_add_ps(
            _mm512_mul_ps(t, _mm512_set1_ps(1.0 / BUCKET_WIDTH)),
            _mm512_set1_ps(8_388_608.0),
        )),
        _mm512_set1_epi32(0x4b00_0000),
    )
}

/// [`axis`] in sixteen lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn axis_x16<const SECOND: bool>(
    l1: std::arch::x86_64::__m512i,
    r1: std::arch::x86_64::__m512i,
    l2: std::arch::x86_64::__m512i,
    r2: std::arch::x86_64::__m512i,
) -> (std::arch::x86_64::__m512, std::arch::x86_64::__m512) {
    use std::arch::x86_64::*;
    let zero = _mm512_setzero_si512();
    // pick(c, a, b): a where c, else b.
    let pick = |c: __mmask16, a: __m512i, b: __m512i| _mm512_mask_blend_epi32(c, b, a);
    let left2 = pick(
        _mm512_cmple_epi32_mask(l2, l1) & _mm512_cmplt_epi32_mask(l1, zero),
        l2,
        zero,
    );
    let take_right = _mm512_cmplt_epi32_mask(r1, l1);
    let v1 = pick(take_right, r1, l1);
    let right2 = pick(_mm512_cmple_epi32_mask(r2, r1), r2, left2);
    let v2 = pick(take_right, right2, left2);
    let use2 = if SECOND {
        _mm512_cmplt_epi32_mask(v2, zero)
    } else {
        0
    };
    let mag = _mm512_set1_epi32(!SIGN as i32);
    let v1f = _mm512_castsi512_ps(_mm512_and_si512(v1, mag));
    let v2f = _mm512_castsi512_ps(_mm512_and_si512(pick(use2, v2, v1), mag));
    let w = pick(
        use2,
        _mm512_set1_epi32(2.25f32.to_bits() as i32),
        _mm512_set1_epi32(1.0f32.to_bits() as i32),
    );
    (
        _mm512_add_ps(
            v1f,
            _mm512_mul_ps(_mm512_sub_ps(v1f, v2f), _mm512_set1_ps(1.0 / 3.0)),
        ),
        _mm512_castsi512_ps(pick(_mm512_cmplt_epi32_mask(v1, zero), w, zero)),
    )
}

/// Asks Linux to back a fresh (untouched) buffer with 2 MiB pages where it spans whole
/// ones: a 2000 × 2000 field is 16 MB, which 4 KiB pages spread over more entries than the
/// TLB holds (the march then runs ~7 % faster). Advice only: failure changes nothing.
#[cfg(target_os = "linux")]
fn advise_huge_pages(buf: &mut Vec<u32>) {
    const HUGE: usize = 2 << 20;
    let start = buf.as_mut_ptr() as usize;
    let end = start + buf.capacity() * std::mem::size_of::<u32>();
    let (lo, hi) = ((start + HUGE - 1) & !(HUGE - 1), end & !(HUGE - 1));
    if hi > lo {
        // SAFETY: the range lies inside `buf`'s own allocation; madvise only changes how
        // the kernel backs those pages, not their contents or the mapping's validity.
        unsafe {
            libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_buf: &mut Vec<u32>) {}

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

/// Width of one queue bucket, in cells. Cells whose values differ by less than this may
/// be accepted out of order (an "untidy" queue, Yatziv et al. 2006); the error this adds is
/// far below the scheme's own (fixtures match scikit-fmm's exact heap within 0.25 %).
const BUCKET_WIDTH: f32 = 1.0 / 32.0;
/// Buckets in the ring. Live keys lie within about 1.2 cells of the front (an update adds
/// at most one cell to a frozen value), so 8 cells of ring never wrap in practice; a key
/// beyond the ring is filed in its last bucket and re-filed when that bucket comes up.
const BUCKETS: usize = 256;

/// Absolute bucket number of a non-negative value: `t / BUCKET_WIDTH` rounded to the
/// nearest integer by adding 2²³ (the float's mantissa then holds the integer), cheaper
/// than a saturating cast. Exact up to 2²³ buckets (262 144 cells); larger values and
/// `+inf` give numbers beyond the ring, filed in its last bucket.
#[inline(always)]
fn bucket_of(t: f32) -> u32 {
    (t * (1.0 / BUCKET_WIDTH) + 8_388_608.0)
        .to_bits()
        .wrapping_sub(0x4b00_0000)
}

/// One bucket: `items[..len]` are live (`items` is reused storage, grown on demand).
#[derive(Debug, Clone, Default)]
struct Bucket {
    items: Vec<u32>,
    len: usize,
}

/// O(1) monotone bucket queue of cell indices: a ring of buckets of width
/// [`BUCKET_WIDTH`] starting at the current minimum's bucket. Entries carry no key; the
/// solver re-reads the cell's value when it pops one, so an update that keeps a cell in
/// its bucket files nothing. A bucket is drained first in, first out: the entry popped
/// next was filed long ago, so the processor can start on the next cell while the
/// current one's updates are still being computed (last in, first out would make every
/// step wait for the previous step's push).
#[derive(Debug, Clone)]
struct BucketQueue {
    buckets: Box<[Bucket; BUCKETS]>,
    /// Absolute bucket number of the ring's first slot (the current minimum's).
    current: u32,
    pushed: usize,
    popped: usize,
}

impl Default for BucketQueue {
    fn default() -> Self {
        Self {
            buckets: Box::new(std::array::from_fn(|_| Bucket {
                items: vec![0; 16],
                len: 0,
            })),
            current: 0,
            pushed: 0,
            popped: 0,
        }
    }
}

impl BucketQueue {
    fn clear(&mut self) {
        for b in self.buckets.iter_mut() {
            b.len = 0;
        }
        self.current = 0;
        self.pushed = 0;
        self.popped = 0;
    }

    /// Files `value` under absolute bucket `q`; buckets behind the front go to the current
    /// one, buckets beyond the ring to its last one.
    #[inline(always)]
    fn push(&mut self, q: u32, value: u32) {
        let q = q.clamp(
            self.current,
            self.current.saturating_add(BUCKETS as u32 - 1),
        );
        let b = &mut self.buckets[q as usize % BUCKETS];
        if b.len >= b.items.len() {
            let grown = (b.items.len() * 2).max(16);
            b.items.resize(grown, 0);
        }
        if let Some(slot) = b.items.get_mut(b.len) {
            *slot = value;
            b.len += 1;
            self.pushed += 1;
        }
    }

    /// Moves the current bucket's entries into `out` (its first `n` items; `n` returned)
    /// and leaves the bucket empty, its storage swapped with `out`'s.
    #[inline(always)]
    fn take_current(&mut self, out: &mut Vec<u32>) -> usize {
        let b = &mut self.buckets[self.current as usize % BUCKETS];
        let n = b.len;
        if n == 0 {
            return 0;
        }
        std::mem::swap(&mut b.items, out);
        b.len = 0;
        self.popped += n;
        n
    }

    /// Moves past the drained current bucket to the next one holding entries; `false` if
    /// the queue is empty.
    fn advance(&mut self) -> bool {
        if self.pushed == self.popped {
            return false;
        }
        loop {
            self.buckets[self.current as usize % BUCKETS].len = 0;
            self.current = self.current.wrapping_add(1);
            if self.buckets[self.current as usize % BUCKETS].len > 0 {
                return true;
            }
        }
    }
}

/// Benchmark and test grid: random axis-aligned rectangles (sides 2 to 2 + min/24 cells)
/// until `fraction` of the cells is blocked; 1 = traversable, the centre cell is kept free.
/// Mirrors `server/tests/fixtures/fmm/grids.py` bit for bit (same SplitMix64 stream), so
/// scikit-fmm can run on the very same grids.
pub fn rectangle_obstacle_grid(rows: usize, cols: usize, fraction: f64, seed: u64) -> Vec<u8> {
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let mut grid = vec![1u8; rows * cols];
    if rows == 0 || cols == 0 {
        return grid;
    }
    let target = (fraction.clamp(0.0, 1.0) * (rows * cols) as f64) as usize;
    let max_side = (rows.min(cols) / 24).max(2) as u64;
    let mut blocked = 0usize;
    while blocked < target {
        let h = (2 + next() % max_side) as usize;
        let w = (2 + next() % max_side) as usize;
        let r = (next() % rows as u64) as usize;
        let c = (next() % cols as u64) as usize;
        for rr in r..(r + h).min(rows) {
            for cc in c..(c + w).min(cols) {
                if let Some(g) = grid.get_mut(rr * cols + cc) {
                    blocked += usize::from(*g);
                    *g = 0;
                }
            }
        }
    }
    if let Some(g) = grid.get_mut(rows / 2 * cols + cols / 2) {
        *g = 1;
    }
    grid
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn solve(
        rows: usize,
        cols: usize,
        grid: &[u8],
        src: (usize, usize),
        order: FmmOrder,
    ) -> Vec<f32> {
        let mut s = FmmSolver::new();
        s.solve(
            rows,
            cols,
            grid,
            &[src],
            &FmmOptions {
                order,
                early_stop: None,
            },
        )
        .unwrap();
        s.field()
    }

    /// The next entry in bucket order, draining buckets the way the march does.
    fn pop(h: &mut BucketQueue, taken: &mut std::collections::VecDeque<u32>) -> Option<u32> {
        while taken.is_empty() {
            let mut entries = Vec::new();
            let n = h.take_current(&mut entries);
            taken.extend(entries.iter().take(n));
            if n == 0 && !h.advance() {
                return None;
            }
        }
        taken.pop_front()
    }

    #[test]
    fn bucket_queue_pops_in_bucket_order() {
        let mut h = BucketQueue::default();
        let mut taken = std::collections::VecDeque::new();
        let vals = [3.5f32, 0.25, 7.0, 1.0, 1.0, 2.75, 100.0, 0.5];
        for (i, v) in vals.iter().enumerate() {
            h.push(bucket_of(*v), i as u32);
        }
        let mut out = Vec::new();
        while let Some(i) = pop(&mut h, &mut taken) {
            out.push(vals.get(i as usize).copied().unwrap_or(0.75));
            // monotone pushes in between still come out in order
            if out.len() == 2 {
                h.push(bucket_of(0.75), 99);
            }
        }
        // 100 lies beyond the ring: filed in its last bucket, so it comes out last.
        assert_eq!(out, [0.25, 0.5, 0.75, 1.0, 1.0, 2.75, 3.5, 7.0, 100.0]);
        assert_eq!(
            h.current,
            BUCKETS as u32 - 1,
            "ring ends at its last bucket"
        );
    }

    #[test]
    fn empty_grid_is_euclidean_within_two_percent_order_two() {
        let n = 201;
        let grid = vec![1u8; n * n];
        let f = solve(n, n, &grid, (100, 100), FmmOrder::Second);
        let mut worst = 0.0f64;
        for r in 0..n {
            for c in 0..n {
                let e = (((r as f64) - 100.0).powi(2) + ((c as f64) - 100.0).powi(2)).sqrt();
                // "Away from the source": a point source's start-up error decays with
                // distance (scikit-fmm order 2: 2.6 % at 10 cells, 1.2 % at 20).
                if e >= 20.0 {
                    let rel = (f64::from(f[r * n + c]) - e).abs() / e;
                    worst = worst.max(rel);
                }
            }
        }
        assert!(worst < 0.02, "worst relative error {worst}");
    }

    #[test]
    fn first_order_is_less_accurate_but_close() {
        let n = 101;
        let grid = vec![1u8; n * n];
        let f1 = solve(n, n, &grid, (50, 50), FmmOrder::First);
        let f2 = solve(n, n, &grid, (50, 50), FmmOrder::Second);
        let diag = (2.0f64 * 40.0 * 40.0).sqrt();
        let i = 90 * n + 90;
        let e1 = (f64::from(f1[i]) - diag).abs();
        let e2 = (f64::from(f2[i]) - diag).abs();
        assert!(e2 < e1, "order 2 error {e2} not below order 1 error {e1}");
        assert!(e1 / diag < 0.08);
        // axis-aligned cells are exact in both orders
        assert!((f1[50 * n + 90] - 40.0).abs() < 1e-4);
        assert!((f2[50 * n + 90] - 40.0).abs() < 1e-3);
    }

    #[test]
    fn wall_makes_the_distance_geodesic() {
        // Vertical wall at col 50 from row 0 to row 79; gap below. Source left, probe right.
        let (rows, cols) = (101, 101);
        let mut grid = vec![1u8; rows * cols];
        for r in 0..80 {
            grid[r * cols + 50] = 0;
        }
        let src = (20, 30);
        let f = solve(rows, cols, &grid, src, FmmOrder::Second);
        let probe = (20usize, 70usize);
        // Geodesic: around the wall's end (80, 50) — corner cell centre offset.
        let corner = (80.0f64, 50.0f64);
        let d1 = ((corner.0 - src.0 as f64).powi(2) + (corner.1 - src.1 as f64).powi(2)).sqrt();
        let d2 = ((corner.0 - probe.0 as f64).powi(2) + (corner.1 - probe.1 as f64).powi(2)).sqrt();
        let geodesic = d1 + d2;
        let got = f64::from(f[probe.0 * cols + probe.1]);
        assert!(
            (got - geodesic).abs() / geodesic < 0.03,
            "got {got}, geodesic {geodesic}"
        );
        let straight = 40.0;
        assert!(got > straight * 2.0);
        // The wall itself is unreachable.
        assert!(f[10 * cols + 50].is_infinite());
    }

    #[test]
    fn enclosed_region_is_infinite() {
        let n = 30;
        let mut grid = vec![1u8; n * n];
        for i in 10..20 {
            grid[10 * n + i] = 0;
            grid[19 * n + i] = 0;
            grid[i * n + 10] = 0;
            grid[i * n + 19] = 0;
        }
        let f = solve(n, n, &grid, (2, 2), FmmOrder::Second);
        assert!(f[15 * n + 15].is_infinite());
        assert!(f[25 * n + 25].is_finite());
    }

    #[test]
    fn early_stop_settles_the_robot_cell_with_the_full_value() {
        let n = 200;
        let grid = vec![1u8; n * n];
        let full = solve(n, n, &grid, (10, 10), FmmOrder::Second);
        let mut s = FmmSolver::new();
        let stats = s
            .solve(
                n,
                n,
                &grid,
                &[(10, 10)],
                &FmmOptions {
                    order: FmmOrder::Second,
                    early_stop: Some(EarlyStop {
                        cell: (40, 40),
                        margin: 6.0,
                    }),
                },
            )
            .unwrap();
        assert!(stats.stopped_early);
        assert!(stats.frozen < n * n / 4);
        for (r, c) in [(40, 40), (45, 40), (40, 35), (36, 44)] {
            assert_eq!(s.distance(r, c), full[r * n + c], "cell {r},{c}");
        }
        assert!(s.distance(190, 190).is_infinite());
    }

    #[test]
    fn wide_and_scalar_lanes_give_bit_identical_fields() {
        // On a processor with AVX-512 the default solver runs the wide lanes; the field,
        // the stats and hence the queue order must equal the scalar lanes' exactly.
        let cases = [
            (480usize, 0.2, 480u64),
            (301, 0.35, 7),
            (257, 0.1, 3),
            (64, 0.5, 9),
        ];
        for (n, fraction, seed) in cases {
            let grid = rectangle_obstacle_grid(n, n, fraction, seed);
            let sources = [(n / 2, n / 2), (n / 3, n / 5)];
            for order in [FmmOrder::First, FmmOrder::Second] {
                for early_stop in [
                    None,
                    Some(EarlyStop {
                        cell: (n - 3, n - 7),
                        margin: 6.0,
                    }),
                ] {
                    let options = FmmOptions { order, early_stop };
                    let mut wide = FmmSolver::new();
                    let mut scalar = FmmSolver::scalar_only();
                    let a = wide.solve(n, n, &grid, &sources, &options).unwrap();
                    let b = scalar.solve(n, n, &grid, &sources, &options).unwrap();
                    assert_eq!(a, b, "stats, {n} {order:?} {early_stop:?}");
                    let (fa, fb) = (wide.field(), scalar.field());
                    let differing = fa
                        .iter()
                        .zip(&fb)
                        .filter(|(x, y)| x.to_bits() != y.to_bits())
                        .count();
                    assert_eq!(differing, 0, "{n} {order:?} {early_stop:?}");
                    assert!(a.frozen > n, "the march ran ({} frozen)", a.frozen);
                }
            }
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mut s = FmmSolver::new();
        let o = FmmOptions::default();
        assert!(matches!(
            s.solve(3, 3, &[1; 8], &[(0, 0)], &o),
            Err(FmmError::GridSize { .. })
        ));
        assert!(matches!(
            s.solve(3, 3, &[1; 9], &[(3, 0)], &o),
            Err(FmmError::SourceOutside { .. })
        ));
        assert_eq!(s.solve(3, 3, &[1; 9], &[], &o), Err(FmmError::NoSource));
        // zero-size grid with an (impossible) source is also an error, not a panic
        assert!(s.solve(0, 0, &[], &[(0, 0)], &o).is_err());
    }
}
