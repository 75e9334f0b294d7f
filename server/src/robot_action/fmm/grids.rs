//! Grids for the benchmarks and tests, generated the same way by
//! `server/tests/fixtures/fmm/grids.py` so scikit-fmm can run on the very same grids.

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
