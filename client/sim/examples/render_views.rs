//! Writes the four views at an episode's start as PNGs: `cargo run -p lavira-sim
//! --example render_views -- SEED OUT_DIR`.

use lavira_sim::render::render_rig;
use lavira_sim::{EpisodeConfig, Rig, SceneConfig, generate_episodes};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let out = args.next().unwrap_or_else(|| ".".to_string());
    let (scene, ep) =
        generate_episodes(seed, 1, &SceneConfig::default(), &EpisodeConfig::default())
            .into_iter()
            .next()
            .ok_or_else(|| anyhow::anyhow!("no episode for seed {seed}"))?;
    println!("{}: {}", ep.id, ep.instruction);
    for (name, frame) in render_rig(&scene, ep.start, &Rig::four_views()) {
        let img = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb)
            .ok_or_else(|| anyhow::anyhow!("frame size"))?;
        let path = format!("{out}/{}_{name}.png", ep.id);
        img.save(&path)?;
        println!("wrote {path}");
    }
    Ok(())
}
