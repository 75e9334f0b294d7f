//! The oracle's answers drive a simulated robot to the goal: a minimal stand-in for the
//! service's Robot Action (box bottom-centre → depth → unproject → shortest path), run
//! on generated episodes without the server.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::sync::Arc;

use lavira_sim::geodesic::{DistanceField, GeodesicPath};
use lavira_sim::metrics::evaluate_episode;
use lavira_sim::oracle::policy::{self, LanguageAction, OracleEpisode, PolicyConfig};
use lavira_sim::render::Renderer;
use lavira_sim::{
    EpisodeConfig, Frame, Motion, MotionConfig, Point2, Rig, SceneConfig, generate_episodes,
};
use rand::{Rng, SeedableRng, rngs::StdRng};

fn median_depth(frame: &Frame, u: f64, v: f64) -> Option<f64> {
    let (ui, vi) = (u.round() as i64, v.round() as i64);
    for r in [1i64, 2, 3, 4] {
        let mut vals = vec![];
        for dv in -r..=r {
            for du in -r..=r {
                let (x, y) = (ui + du, vi + dv);
                if x >= 0
                    && y >= 0
                    && let Some(d) = frame.depth_at(x as u32, y as u32)
                    && d > 0.0
                {
                    vals.push(d as f64);
                }
            }
        }
        if !vals.is_empty() {
            vals.sort_by(f64::total_cmp);
            return Some(vals[vals.len() / 2]);
        }
    }
    None
}

struct Outcome {
    success: bool,
    spl: f64,
    decisions: usize,
    backtracks: usize,
}

fn run(seed: u64, n: usize, wrong_p: f64) -> Vec<Outcome> {
    let episodes = generate_episodes(seed, n, &SceneConfig::default(), &EpisodeConfig::default());
    assert_eq!(episodes.len(), n);
    let rig = Rig::four_views();
    let cfg = PolicyConfig::default();
    let motion = MotionConfig::default();
    let dirs: Vec<String> = ["front", "left", "right", "back"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut out = vec![];
    for (scene, ep) in episodes {
        let scene = Arc::new(scene);
        let mut oe = OracleEpisode::from_episode(scene.clone(), &ep, rig.clone(), 1).unwrap();
        let mut trajectory = vec![ep.start.position()];
        let mut waypoints: Vec<(u32, Point2)> = vec![];
        let mut stopped = false;
        let mut decisions = 0;
        let mut backtracks = 0;
        let mut renderer = Renderer::new();
        for _ in 0..25 {
            decisions += 1;
            waypoints.push((waypoints.len() as u32, oe.pose.position()));
            let la = policy::language_action(&oe, &cfg, &dirs, &waypoints, &[], true);
            if std::env::var("SIM_DEBUG").is_ok() {
                println!(
                    "  pose ({:.2},{:.2},{:.2}) g {:.2} {:?}",
                    oe.pose.x,
                    oe.pose.y,
                    oe.pose.yaw,
                    oe.geodesic_to_goal(),
                    la.action
                );
            }
            let target = match la.action {
                LanguageAction::Stop => {
                    stopped = true;
                    break;
                }
                LanguageAction::Backtrack(id) => {
                    backtracks += 1;
                    waypoints.iter().find(|w| w.0 == id).unwrap().1
                }
                LanguageAction::Navigate(best) => {
                    let dir = if rng.random::<f64>() < wrong_p {
                        let others: Vec<&String> = dirs.iter().filter(|d| **d != best).collect();
                        others[rng.random_range(0..others.len())].clone()
                    } else {
                        best
                    };
                    let va = policy::vision_action(&oe, &cfg, &dir, None);
                    let cam = {
                        let mut c = rig.view(&dir).unwrap().clone();
                        c.max_depth_m = 5.0;
                        c
                    };
                    let frame = renderer.render(&scene, oe.pose, &cam);
                    let b = va.bbox_norm;
                    let u = (b[0] + b[2]) / 2.0 / 1000.0 * cam.width as f64;
                    let v = b[3] / 1000.0 * cam.height as f64;
                    let d = median_depth(&frame, u, v).unwrap_or(5.0);
                    let (x, y, _) = cam.unproject(oe.pose, u, v, d);
                    let mut t = Point2::new(x, y);
                    // Pull back toward the robot until traversable.
                    let p0 = oe.pose.position();
                    while !scene.grid.is_navigable(t) && t.distance(p0) > 0.1 {
                        let len = t.distance(p0);
                        t = Point2::new(
                            t.x + (p0.x - t.x) * 0.1 / len,
                            t.y + (p0.y - t.y) * 0.1 / len,
                        );
                    }
                    if std::env::var("SIM_DEBUG").is_ok() {
                        println!(
                            "    va {:?} px ({u:.0},{v:.0}) d {d:.2} target {:?} -> {t:?} stop {}",
                            va.target,
                            (x, y),
                            va.stop
                        );
                    }
                    if va.stop {
                        stopped = true;
                    }
                    t
                }
            };
            let field = DistanceField::from_goal(&scene.grid, target).unwrap();
            if let Some(path) =
                GeodesicPath::shortest(&scene.grid, &field, oe.pose.position(), target)
            {
                let poses = path
                    .corners
                    .iter()
                    .skip(1)
                    .map(|p| lavira_sim::Pose::new(p.x, p.y, f64::NAN))
                    .collect();
                let o = scene.apply_motion(oe.pose, &Motion::Waypoints(poses), &motion);
                oe.pose = o.pose;
                trajectory.extend(o.path.iter().copied());
            }
            if stopped {
                break;
            }
        }
        let field = ep.distance_field(&scene).unwrap();
        let m = evaluate_episode(
            &field,
            &trajectory,
            stopped,
            &ep.reference_path,
            ep.geodesic_start_m,
        );
        assert!(m.valid);
        if std::env::var("SIM_DEBUG").is_ok() {
            println!(
                "{} ne {:?} stopped {stopped} decisions {decisions} d_start {:.1} len {:.1} | {}\n corners {:?} goal {:?}",
                ep.id,
                m.ne,
                ep.geodesic_start_m,
                m.path_length_m,
                ep.instruction,
                ep.route_corners
                    .iter()
                    .map(|p| (p.x, p.y))
                    .collect::<Vec<_>>(),
                ep.goal
            );
        }
        out.push(Outcome {
            success: m.success,
            spl: m.spl,
            decisions,
            backtracks,
        });
    }
    out
}

#[test]
fn noise_free_oracle_reaches_the_goal() {
    let out = run(5, 12, 0.0);
    let sr = out.iter().filter(|o| o.success).count() as f64 / out.len() as f64;
    let spl = out.iter().map(|o| o.spl).sum::<f64>() / out.len() as f64;
    let dec = out.iter().map(|o| o.decisions).sum::<usize>() as f64 / out.len() as f64;
    println!("noise-free: SR {sr:.2} SPL {spl:.2} decisions {dec:.1}");
    assert!(sr >= 0.9, "SR {sr}");
    assert!(spl >= 0.8, "SPL {spl}");
}

#[test]
fn wrong_directions_are_recovered() {
    let out = run(9, 12, 0.2);
    let sr = out.iter().filter(|o| o.success).count() as f64 / out.len() as f64;
    let bt: usize = out.iter().map(|o| o.backtracks).sum();
    println!("20% wrong: SR {sr:.2} backtracks {bt}");
    assert!(sr >= 0.7, "SR {sr}");
}
