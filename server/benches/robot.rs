//! `robot/step`: one observation of four 640×480 views → map update, replan, command.
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use lavira_server::robot_action::geometry::{CameraModel, DepthImage, Pose2};
use lavira_server::robot_action::{CommandForm, RobotAction, RobotActionConfig, TargetSource};

#[path = "support/scene.rs"]
mod scene;

fn bench(c: &mut Criterion) {
    let cams = scene::cameras();
    let pose = Pose2::new(0.0, 0.0, 0.2);
    let images: Vec<DepthImage> = cams.iter().map(|c| scene::render(c, &pose)).collect();
    let views: Vec<(CameraModel, &DepthImage)> = cams.iter().copied().zip(images.iter()).collect();
    let mut ra = RobotAction::new(RobotActionConfig::with_form(CommandForm::Velocity));
    // Target behind the box: the plan must go around it.
    if ra.set_target([3.5, 0.0], TargetSource::Vision).is_err()
        || ra.observe(&pose, &views).is_err()
    {
        return;
    }
    let mut group = c.benchmark_group("robot");
    group.bench_function("step", |b| {
        b.iter_batched(
            || {
                let mut r = ra.clone();
                let _ = r.set_target([3.5, 0.0], TargetSource::Vision);
                r
            },
            |mut r| std::hint::black_box(r.observe(&pose, &views).is_ok()),
            BatchSize::SmallInput,
        )
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
