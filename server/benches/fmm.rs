//! `fmm/480`, `fmm/960`, `fmm/2000`: full second-order field from the centre of a grid with
//! 20 % random rectangular obstacles (the same grids as `skfmm_side_by_side.py`).
use criterion::{Criterion, criterion_group, criterion_main};
use lavira_server::robot_action::fmm::{FmmOptions, FmmOrder, FmmSolver, rectangle_obstacle_grid};

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("fmm");
    group.sample_size(20);
    for n in [480usize, 960, 2000] {
        let grid = rectangle_obstacle_grid(n, n, 0.2, n as u64);
        let options = FmmOptions {
            order: FmmOrder::Second,
            early_stop: None,
        };
        // The default solver (AVX-512 lanes where the processor has them), then the
        // portable scalar lanes every other processor runs.
        for (name, mut solver) in [
            (n.to_string(), FmmSolver::new()),
            (format!("{n}_scalar"), FmmSolver::scalar_only()),
        ] {
            group.bench_function(name, |b| {
                b.iter(|| {
                    let stats = solver
                        .solve(n, n, &grid, &[(n / 2, n / 2)], &options)
                        .map(|s| s.frozen)
                        .unwrap_or(0);
                    std::hint::black_box(stats)
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
