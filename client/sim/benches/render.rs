//! Rendering one 640×480 RGB-D + id frame of a generated scene.

use criterion::{Criterion, criterion_group, criterion_main};
use lavira_sim::render::Renderer;
use lavira_sim::{CameraSpec, EpisodeConfig, Frame, SceneConfig, generate_episodes};
use std::hint::black_box;

fn render(c: &mut Criterion) {
    let (scene, ep) = generate_episodes(42, 1, &SceneConfig::default(), &EpisodeConfig::default())
        .into_iter()
        .next()
        .unwrap_or_else(|| std::process::exit(1));
    let cam = CameraSpec::new("front", 0.0);
    let mut renderer = Renderer::new();
    let mut frame = Frame::new(cam.width, cam.height);
    c.bench_function("sim/render_640x480", |b| {
        b.iter(|| {
            renderer.render_into(black_box(&scene), black_box(ep.start), &cam, &mut frame);
            black_box(frame.depth[0]);
        })
    });
}

criterion_group!(benches, render);
criterion_main!(benches);
