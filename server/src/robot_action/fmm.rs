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
//! Speed comes from the layout and from avoiding unpredictable branches. The grid is
//! copied into a frame padded by two blocked cells on every side (no edge tests in the
//! stencil). One `u32` word per cell holds state and value together (encoding next to
//! `FAR`), so the stencil and the state tests read the same cache lines and every test
//! is an integer compare. After a cell freezes, the neighbours to update are gathered
//! without branches and each update uses selects, not branches. The queue is a ring of
//! buckets 1/32 cell wide (O(1) push and pop), valid because Fast Marching accepts values
//! in non-decreasing order and every tentative value lies within about one cell of the
//! front; an entry is just a cell index, filed again only when an update moves the cell
//! to another bucket, and stale entries are skipped when popped. A [`FmmSolver`] keeps
//! its buffers between calls, so replanning allocates nothing.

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
}

impl FmmSolver {
    /// An empty solver; buffers grow on the first solve.
    pub fn new() -> Self {
        Self::default()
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
            FmmOrder::First => self.march::<false>(sources, stop),
            FmmOrder::Second => self.march::<true>(sources, stop),
        })
    }

    /// Fills the padded buffer from the grid.
    fn load(&mut self, traversable: &[u8]) {
        let total = (self.rows + 2 * PAD) * self.stride;
        self.cells.clear();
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

    /// The march itself; `SECOND` selects the second-order stencil.
    fn march<const SECOND: bool>(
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
        for &i in &source_idx {
            self.relax_around::<SECOND>(i);
        }

        let mut limit = f32::INFINITY;
        let mut stopped_early = false;
        if let Some((idx, margin)) = stop
            && self.cells.get(idx).is_some_and(|&c| is_frozen(c))
        {
            limit = margin;
        }
        while let Some(idx) = self.heap.pop() {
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
                break;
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
            self.relax_around::<SECOND>(i);
        }
        FmmStats {
            frozen: frozen_count,
            stopped_early,
            pushes: self.heap.pushed,
        }
    }

    /// After freezing `p`: update its open neighbours, and (order 2) the narrow-band
    /// cells two steps away whose second-order stencil now includes `p`. The cells to
    /// update are gathered first without branches (which neighbour is open is random and
    /// would mispredict), then updated in one loop; updates read only frozen values, so
    /// their order does not matter.
    #[inline(always)]
    fn relax_around<const SECOND: bool>(&mut self, p: usize) {
        let s = self.stride;
        let cells = &self.cells;
        let row = window::<5>(cells, p.wrapping_sub(2));
        let at = |k: usize| cells.get(k).copied().unwrap_or(BLOCKED);
        let near = [row[1], row[3], at(p.wrapping_sub(s)), at(p + s)];
        let far = [row[0], row[4], at(p.wrapping_sub(2 * s)), at(p + 2 * s)];
        let near_idx = [p - 1, p + 1, p.wrapping_sub(s), p + s];
        let far_idx = [p - 2, p + 2, p.wrapping_sub(2 * s), p + 2 * s];
        let mut todo = [0usize; 4];
        let mut k = 0usize;
        for j in 0..4 {
            let open = is_open(near[j]);
            let partner = SECOND & is_frozen(near[j]) & is_narrow(far[j]);
            // k ≤ 3 here (one entry per direction), so the mask never changes it.
            todo[k & 3] = select_unpredictable(open, near_idx[j], far_idx[j]);
            k += usize::from(open | partner);
        }
        for j in 0..k {
            self.update::<SECOND>(todo[j & 3]);
        }
    }

    /// Recomputes the tentative value of open cell `i` from its frozen neighbours and
    /// files it in the queue if it moved to another bucket (up or down, as scikit-fmm
    /// does). Written with selects rather than branches: the stencil tests are
    /// data-dependent and mispredict.
    #[inline(always)]
    fn update<const SECOND: bool>(&mut self, i: usize) {
        let s = self.stride;
        let c = &self.cells;
        // Open cells lie inside the padding, so this never fails.
        if i < 2 * s || i + 2 * s >= c.len() {
            return;
        }
        let w = window::<5>(c, i - 2);
        let old = w[2];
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
            self.no_root(i, old, x, y);
            return;
        }
        self.commit(i, old, m + (hb + disc.sqrt()) / a);
    }

    /// Stores `d` as open cell `i`'s value (was `old`) and files it if its bucket changed;
    /// `bucket_of(+inf)` (a far cell's) is no bucket of a finite value, so a first value
    /// is always filed.
    #[inline(always)]
    fn commit(&mut self, i: usize, old: u32, d: f32) {
        if let Some(c) = self.cells.get_mut(i) {
            *c = d.to_bits();
        }
        let q = bucket_of(d);
        self.heap
            .push_if(q != bucket_of(f32::from_bits(old)), q, i as u32);
    }

    /// The quadratic has no real root (rare): scikit-fmm leaves the cell as it is; a cell
    /// without a value yet takes the best single axis so nothing reachable stays unreached.
    #[cold]
    fn no_root(&mut self, i: usize, old: u32, x: (f32, f32), y: (f32, f32)) {
        if !is_open(old) || is_narrow(old) {
            return;
        }
        let one = |(t, k): (f32, f32)| {
            if k > 0.0 {
                t + 1.0 / k.sqrt()
            } else {
                f32::INFINITY
            }
        };
        let d = one(x).min(one(y));
        if d < f32::INFINITY {
            self.commit(i, old, d);
        }
    }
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

/// One bucket: `items[..len]` are live; `items` always has a spare slot past `len`, so a
/// conditional push writes unconditionally and only advances `len` when it counts.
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
    /// Next entry to pop in the current bucket.
    head: usize,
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
            head: 0,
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
        self.head = 0;
        self.current = 0;
        self.pushed = 0;
        self.popped = 0;
    }

    /// Files `value` under absolute bucket `q`.
    #[inline(always)]
    fn push(&mut self, q: u32, value: u32) {
        self.push_if(true, q, value);
    }

    /// Files `value` under absolute bucket `q` if `cond`, without a branch on `cond`;
    /// buckets behind the front go to the current one, buckets beyond the ring to its
    /// last one.
    #[inline(always)]
    fn push_if(&mut self, cond: bool, q: u32, value: u32) {
        let q = q.clamp(
            self.current,
            self.current.saturating_add(BUCKETS as u32 - 1),
        );
        let b = &mut self.buckets[q as usize % BUCKETS];
        if let Some(slot) = b.items.get_mut(b.len) {
            *slot = value;
        }
        b.len += usize::from(cond);
        if b.len >= b.items.len() {
            let grown = b.items.len() * 2;
            b.items.resize(grown, 0);
        }
        self.pushed += usize::from(cond);
    }

    #[inline(always)]
    fn pop(&mut self) -> Option<u32> {
        if self.pushed == self.popped {
            return None;
        }
        loop {
            let b = &mut self.buckets[self.current as usize % BUCKETS];
            if self.head < b.len
                && let Some(&e) = b.items.get(self.head)
            {
                self.head += 1;
                self.popped += 1;
                return Some(e);
            }
            b.len = 0;
            self.head = 0;
            self.current = self.current.wrapping_add(1);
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

    #[test]
    fn bucket_queue_pops_in_bucket_order() {
        let mut h = BucketQueue::default();
        let vals = [3.5f32, 0.25, 7.0, 1.0, 1.0, 2.75, 100.0, 0.5];
        for (i, v) in vals.iter().enumerate() {
            h.push(bucket_of(*v), i as u32);
        }
        let mut out = Vec::new();
        while let Some(i) = h.pop() {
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
