//! `mapping/update_4x640x480`: four 640×480 depth views into a 480×480 map.
use criterion::{Criterion, criterion_group, criterion_main};
use lavira_server::robot_action::geometry::{CameraModel, DepthImage, Pose2};
use lavira_server::robot_action::mapping::{MapConfig, OccupancyMap};

#[path = "support/scene.rs"]
mod scene;

fn bench(c: &mut Criterion) {
    let cams = scene::cameras();
    let pose = Pose2::new(0.0, 0.0, 0.2);
    let images: Vec<DepthImage> = cams.iter().map(|c| scene::render(c, &pose)).collect();
    let views: Vec<(CameraModel, &DepthImage)> = cams.iter().copied().zip(images.iter()).collect();
    let Ok(mut map) = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]) else {
        return;
    };
    let mut group = c.benchmark_group("mapping");
    group.bench_function("update_4x640x480", |b| {
        b.iter(|| std::hint::black_box(map.update(&pose, &views).map(|s| s.points).unwrap_or(0)))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
