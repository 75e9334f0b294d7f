//! Renders N 640×480 RGB-D frames of a generated scene and prints the mean wall time per
//! frame (run under `perf stat` to see CPU time on a loaded machine):
//! `cargo run --release -p lavira-sim --example render_timing -- 200`.

use lavira_sim::render::Renderer;
use lavira_sim::{CameraSpec, EpisodeConfig, Frame, SceneConfig, generate_episodes};

fn main() -> anyhow::Result<()> {
    let n: u32 = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(100);
    let (scene, ep) = generate_episodes(42, 1, &SceneConfig::default(), &EpisodeConfig::default())
        .into_iter()
        .next()
        .ok_or_else(|| anyhow::anyhow!("no episode"))?;
    let cam = CameraSpec::new("front", 0.0);
    let mut renderer = Renderer::new();
    let mut frame = Frame::new(cam.width, cam.height);
    let t = std::time::Instant::now();
    for _ in 0..n {
        renderer.render_into(&scene, ep.start, &cam, &mut frame);
    }
    println!(
        "{} prisms, {n} frames, {:?} per frame",
        scene.prisms.len(),
        t.elapsed() / n.max(1)
    );
    Ok(())
}
