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
//! up to sixteen of them (`scalar::BATCH`) are frozen together and their neighbours'
//! updates computed side by side: with AVX-512 sixteen at a time (gathers for the
//! stencils, compares into masks, one square root for all), otherwise one by one with the
//! very same arithmetic — both paths give bit-identical fields. A [`FmmSolver`] keeps its buffers between calls, so
//! replanning allocates nothing.
//!
//! Modules: `queue` (the bucket queue), `scalar` (the march and the portable lanes),
//! `avx512` (the AVX-512 lanes, the workspace's only `unsafe`, reached through a token that
//! only feature detection makes), [`grids`] (benchmark and test grids), `command` (the
//! `lavira-server fmm` diagnostics command, with the `fmm-cli` feature).

#[cfg(feature = "fmm-cli")]
pub mod command;
pub mod grids;
mod queue;
mod scalar;

#[cfg(target_arch = "x86_64")]
mod avx512;

use thiserror::Error;

pub use grids::rectangle_obstacle_grid;
use queue::BucketQueue;
use scalar::Scalar;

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
    /// The padded grid would have more than `i32::MAX` cells (the AVX-512 lanes address
    /// cells with 32-bit signed indices).
    #[error("grid {rows}×{cols} is too large: at most {MAX_CELLS} cells with the padding")]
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
/// Most cells of a padded grid: lane indices are `i32`.
pub const MAX_CELLS: usize = i32::MAX as usize;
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
            debug_assert!(
                start + self.cols <= self.cells.len(),
                "row {r} of the padded grid"
            );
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
        // First, so that `rows * cols` below cannot overflow.
        let stride = cols.checked_add(2 * PAD);
        let total = rows
            .checked_add(2 * PAD)
            .zip(stride)
            .and_then(|(r, s)| r.checked_mul(s))
            .filter(|&t| t <= MAX_CELLS);
        let (Some(stride), Some(_)) = (stride, total) else {
            return Err(FmmError::TooLarge { rows, cols });
        };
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
            // A fresh buffer: growing the old one would copy it for nothing.
            self.cells = Vec::with_capacity(total);
        }
        self.cells.resize(total, BLOCKED);
        for (r, row) in traversable.chunks_exact(self.cols.max(1)).enumerate() {
            let start = (r + PAD) * self.stride + PAD;
            debug_assert!(start + self.cols <= total, "row {r} of the padded grid");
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
        if !self.scalar_only
            && let Some(avx512) = avx512::Avx512::detect()
        {
            return avx512.march::<SECOND>(self, sources, stop);
        }
        self.march::<SECOND, Scalar>(Scalar, sources, stop)
    }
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
        // the stats and hence the queue order must equal the scalar lanes' exactly. One
        // solver of each kind serves every size (growing and shrinking), and each answer
        // must also equal a fresh solver's, so nothing of one solve leaks into the next.
        #[cfg(target_arch = "x86_64")]
        let wide_lanes = avx512::Avx512::detect().is_some();
        #[cfg(not(target_arch = "x86_64"))]
        let wide_lanes = false;
        if !wide_lanes {
            eprintln!(
                "wide vs scalar lanes: SKIPPED, this processor has no AVX-512F \
                 (only the reused solvers are compared with fresh ones)"
            );
        }
        // (rows, cols, blocked fraction, seed). A single row takes the scalar lanes
        // throughout (no batch lies four rows from the ends); a single column does not.
        let cases = [
            (480usize, 480usize, 0.2, 480u64),
            (37, 91, 0.2, 5),
            (301, 301, 0.35, 7),
            (96, 128, 0.2, 11),
            (1, 200, 0.0, 1),
            (257, 257, 0.1, 3),
            (200, 1, 0.0, 2),
            (64, 64, 0.5, 9),
        ];
        let mut wide = FmmSolver::new();
        let mut scalar = FmmSolver::scalar_only();
        for (rows, cols, fraction, seed) in cases {
            let grid = rectangle_obstacle_grid(rows, cols, fraction, seed);
            let sources = [(rows / 2, cols / 2), (rows / 3, cols / 5)];
            for order in [FmmOrder::First, FmmOrder::Second] {
                for early_stop in [
                    None,
                    Some(EarlyStop {
                        cell: (rows.saturating_sub(3), cols.saturating_sub(7)),
                        margin: 6.0,
                    }),
                ] {
                    let case = format!("{rows}×{cols} {order:?} {early_stop:?}");
                    let options = FmmOptions { order, early_stop };
                    let mut fresh = FmmSolver::new();
                    let a = wide.solve(rows, cols, &grid, &sources, &options).unwrap();
                    let b = scalar.solve(rows, cols, &grid, &sources, &options).unwrap();
                    let c = fresh.solve(rows, cols, &grid, &sources, &options).unwrap();
                    assert_eq!(a, b, "stats, {case}");
                    assert_eq!(a, c, "stats against a fresh solver, {case}");
                    let fa = wide.field();
                    for (other, what) in [(scalar.field(), "scalar"), (fresh.field(), "fresh")] {
                        let differing = fa
                            .iter()
                            .zip(&other)
                            .filter(|(x, y)| x.to_bits() != y.to_bits())
                            .count();
                        assert_eq!(fa.len(), other.len(), "{what}, {case}");
                        assert_eq!(differing, 0, "{what}, {case}");
                    }
                    assert!(
                        a.frozen >= rows.max(cols),
                        "the march ran ({} frozen), {case}",
                        a.frozen
                    );
                }
            }
        }
    }

    #[test]
    fn grids_above_i32_max_padded_cells_are_refused() {
        let mut s = FmmSolver::new();
        let o = FmmOptions::default();
        // Padded 46 340² ≤ i32::MAX < 46 341²: the guard comes before the slice check, so
        // neither side of the bound needs a grid in memory.
        assert!(matches!(
            s.solve(46_336, 46_336, &[], &[(0, 0)], &o),
            Err(FmmError::GridSize { .. })
        ));
        for (rows, cols) in [
            (46_337, 46_337),
            // Below u32::MAX cells, which the old bound let through.
            (65_000, 65_000),
            (1, MAX_CELLS),
            (usize::MAX, 2),
            (2, usize::MAX - 1),
        ] {
            assert_eq!(
                s.solve(rows, cols, &[], &[(0, 0)], &o),
                Err(FmmError::TooLarge { rows, cols }),
                "{rows}×{cols}"
            );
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
