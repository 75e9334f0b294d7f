//! Episode generation: a start pose, a goal beside a named object in another room, the
//! shortest reference path, its geodesic length, and an instruction written from the route.

use super::geodesic::{DistanceField, GeodesicPath};
use super::scene::{ObjectKind, Scene, SceneConfig};
use super::{Point2, Pose, wrap_angle};
use rand::rngs::StdRng;
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeConfig {
    pub min_geodesic_m: f64,
    pub max_geodesic_m: f64,
    /// Spacing of the reference path points (one forward step, as VLN-CE's dense
    /// ground-truth locations).
    pub reference_spacing_m: f64,
    pub max_tries: usize,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            min_geodesic_m: 4.0,
            max_geodesic_m: 16.0,
            reference_spacing_m: 0.25,
            max_tries: 200,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub id: String,
    pub scene_seed: u64,
    pub start: Pose,
    pub goal: Point2,
    pub goal_object_id: u32,
    /// e.g. "red armchair".
    pub goal_label: String,
    pub start_room: String,
    pub goal_room: String,
    /// The shortest path sampled every `reference_spacing_m`, start and goal included.
    pub reference_path: Vec<Point2>,
    /// The taut shortest path (corners only).
    pub route_corners: Vec<Point2>,
    pub geodesic_start_m: f64,
    pub instruction: String,
}

impl Episode {
    /// The distance field from this episode's goal (for metrics and the oracle).
    pub fn distance_field(&self, scene: &Scene) -> Option<DistanceField> {
        DistanceField::from_goal(&scene.grid, self.goal)
    }
}

/// Generates one episode in `scene`; None if no valid start/goal pair was found.
pub fn generate_episode(scene: &Scene, seed: u64, cfg: &EpisodeConfig) -> Option<Episode> {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed_e915_0de0_0001);
    let candidates: Vec<_> = scene
        .furniture()
        .filter_map(|o| Some((o, goal_point(scene, o.id)?)))
        .collect();
    for _ in 0..cfg.max_tries {
        let &(obj, goal) = candidates.choose(&mut rng)?;
        let goal_room = obj.room?;
        let field = DistanceField::from_goal(&scene.grid, goal)?;
        // Start: a reachable navigable cell in another room.
        let g = &scene.grid;
        let mut start = None;
        for _ in 0..200 {
            let i = rng.random_range(0..g.width);
            let j = rng.random_range(0..g.height);
            let p = g.center(i, j);
            let Some(room) = g.room_at(p) else { continue };
            let d = field.distance(p);
            if room != goal_room
                && g.navigable[g.index(i, j)]
                && d.is_finite()
                && d >= cfg.min_geodesic_m
                && d <= cfg.max_geodesic_m * 1.1
            {
                start = Some((p, room));
                break;
            }
        }
        let Some((start_p, start_room)) = start else {
            continue;
        };
        let Some(path) = GeodesicPath::shortest(g, &field, start_p, goal) else {
            continue;
        };
        if path.length < cfg.min_geodesic_m || path.length > cfg.max_geodesic_m {
            continue;
        }
        let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let start_pose = Pose::new(start_p.x, start_p.y, yaw);
        let reference_path = path.resampled(cfg.reference_spacing_m);
        let instruction = write_instruction(scene, start_pose, &reference_path, obj.id);
        return Some(Episode {
            id: format!("scene{}-ep{}", scene.seed, seed),
            scene_seed: scene.seed,
            start: start_pose,
            goal,
            goal_object_id: obj.id,
            goal_label: obj.label(),
            start_room: scene.room_name(start_room).unwrap_or("room").to_string(),
            goal_room: scene.room_name(goal_room).unwrap_or("room").to_string(),
            reference_path,
            route_corners: path.corners,
            geodesic_start_m: path.length,
            instruction,
        });
    }
    None
}

/// `n` episodes, each in its own scene; scene `k` and its episode derive from `seed` and
/// `k`, so the list is the same for the same arguments.
pub fn generate_episodes(
    seed: u64,
    n: usize,
    scene_cfg: &SceneConfig,
    cfg: &EpisodeConfig,
) -> Vec<(Scene, Episode)> {
    let mut out = Vec::with_capacity(n);
    let mut k: u64 = 0;
    while out.len() < n && k < (n as u64) * 4 + 16 {
        let scene_seed = seed.wrapping_mul(1_000_003).wrapping_add(k);
        let scene = Scene::generate(scene_seed, scene_cfg);
        if let Some(ep) = generate_episode(&scene, scene_seed, cfg) {
            out.push((scene, ep));
        }
        k += 1;
    }
    out
}

/// The navigable cell next to an object where a goal stands: the reachable free cell
/// closest to its footprint, in its room.
pub fn goal_point(scene: &Scene, object_id: u32) -> Option<Point2> {
    let obj = scene.object(object_id)?;
    let g = &scene.grid;
    let (x0, y0, x1, y1) = obj.footprint.bounds();
    let lo = g.cell_of(Point2::new(x0 - 1.0, y0 - 1.0)).unwrap_or((0, 0));
    let hi = g
        .cell_of(Point2::new(x1 + 1.0, y1 + 1.0))
        .unwrap_or((g.width.saturating_sub(1), g.height.saturating_sub(1)));
    let mut best: Option<(Point2, f64)> = None;
    for j in lo.1..=hi.1 {
        for i in lo.0..=hi.0 {
            let Some(&nav) = g.navigable.get(g.index(i, j)) else {
                continue;
            };
            let p = g.center(i, j);
            if !nav || g.room_at(p) != obj.room {
                continue;
            }
            let d = obj.footprint.distance_to(p);
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((p, d));
            }
        }
    }
    best.filter(|(_, d)| *d < 0.6).map(|(p, _)| p)
}

fn relative_phrase(rel: f64) -> &'static str {
    let deg = rel.to_degrees();
    if deg.abs() <= 35.0 {
        "in front of you"
    } else if deg > 35.0 && deg < 145.0 {
        "on your left"
    } else if deg < -35.0 && deg > -145.0 {
        "on your right"
    } else {
        "behind you"
    }
}

fn heading(a: Point2, b: Point2) -> f64 {
    (b.y - a.y).atan2(b.x - a.x)
}

/// Writes the instruction from the route: the start room and the side of its exit door,
/// the rooms passed and the turns into them, up to two landmarks passed, and the goal.
// Long by design: one clause per part of the route, in the order they are spoken.
pub fn write_instruction(scene: &Scene, start: Pose, path: &[Point2], goal_object: u32) -> String {
    let goal_label = scene
        .object(goal_object)
        .map(|o| o.label())
        .unwrap_or_else(|| "goal".to_string());
    // Runs of consecutive points in the same room (door openings belong to none).
    let mut runs: Vec<(usize, usize, usize)> = vec![]; // (room, first, last)
    for (k, &p) in path.iter().enumerate() {
        let Some(room) = scene.grid.room_at(p) else {
            continue;
        };
        match runs.last_mut() {
            Some(last) if last.0 == room => last.2 = k,
            _ => runs.push((room, k, k)),
        }
    }
    // Drop slivers where the route clips a room for a few points.
    let n_runs = runs.len();
    let mut kept: Vec<(usize, usize, usize)> = vec![];
    for (idx, r) in runs.into_iter().enumerate() {
        if r.2 - r.1 < 3 && idx != 0 && idx + 1 != n_runs {
            continue;
        }
        match kept.last_mut() {
            Some(last) if last.0 == r.0 => last.2 = r.2,
            _ => kept.push(r),
        }
    }
    let runs = kept;

    // Landmarks: furniture within 1 m of the route, away from its ends.
    let mut landmarks: Vec<(usize, String)> = scene
        .objects
        .iter()
        .filter(|o| o.kind == ObjectKind::Furniture && o.id != goal_object)
        .filter_map(|o| {
            let (k, d) = path
                .iter()
                .enumerate()
                .map(|(k, &p)| (k, o.footprint.distance_to(p)))
                .min_by(|a, b| a.1.total_cmp(&b.1))?;
            // Only things in the room the route passes there (not behind a wall).
            let same_room = path.get(k).and_then(|&p| scene.grid.room_at(p)) == o.room;
            (d < 1.0 && same_room && k >= 3 && k + 6 < path.len()).then(|| (k, o.label()))
        })
        .collect();
    landmarks.sort_by_key(|l| l.0);
    let mut chosen: Vec<(usize, String)> = vec![];
    for l in landmarks {
        let run_of = |k: usize| runs.iter().position(|r| k >= r.1 && k <= r.2 + 2);
        if chosen.len() < 2 && chosen.iter().all(|c| run_of(c.0) != run_of(l.0)) {
            chosen.push(l);
        }
    }
    let past_in_run = |ri: usize| -> Option<String> {
        let r = runs.get(ri)?;
        let next_first = runs.get(ri + 1).map(|n| n.1).unwrap_or(usize::MAX);
        chosen
            .iter()
            .find(|(k, _)| *k >= r.1 && *k < next_first)
            .map(|(_, label)| label.clone())
    };

    let mut clauses: Vec<String> = vec![];
    let room_name = |ri: usize| -> String {
        runs.get(ri)
            .and_then(|r| scene.room_name(r.0))
            .unwrap_or("room")
            .to_string()
    };
    if runs.len() >= 2 {
        if let Some(l) = past_in_run(0) {
            clauses.push(format!("walk past the {l}"));
        }
        let exit_k = (runs[0].2 + runs[1].1) / 2;
        let exit = path.get(exit_k).copied().unwrap_or(start.position());
        let rel = wrap_angle(heading(start.position(), exit) - start.yaw);
        clauses.push(format!(
            "leave the {} through the door {}",
            room_name(0),
            relative_phrase(rel)
        ));
        for ri in 1..runs.len() {
            let last = ri + 1 == runs.len();
            let mut entered = false;
            if ri >= 2 {
                let k = runs[ri].1;
                let before = path.get(k.saturating_sub(7)).copied();
                let at = path.get(k).copied();
                let after = path.get((k + 4).min(path.len().saturating_sub(1))).copied();
                if let (Some(b), Some(a), Some(f)) = (before, at, after) {
                    let turn = wrap_angle(heading(a, f) - heading(b, a)).to_degrees();
                    let verb = if turn > 35.0 {
                        "turn left into"
                    } else if turn < -35.0 {
                        "turn right into"
                    } else {
                        "go straight into"
                    };
                    clauses.push(format!("{verb} the {}", room_name(ri)));
                    entered = true;
                }
            }
            let past = past_in_run(ri);
            if last {
                if let Some(l) = past {
                    clauses.push(format!("walk past the {l}"));
                }
            } else {
                let name = room_name(ri);
                let verb = if name == "hallway" {
                    format!("walk along the {name}")
                } else {
                    format!("go through the {name}")
                };
                match past {
                    Some(l) if entered && name != "hallway" => {
                        clauses.push(format!("walk past the {l}"))
                    }
                    Some(l) => clauses.push(format!("{verb} past the {l}")),
                    // "go straight into the laundry room, go through the laundry room" says
                    // the same twice.
                    None if entered && name != "hallway" => {}
                    None => clauses.push(verb),
                }
            }
        }
    } else if let Some(l) = past_in_run(0) {
        clauses.push(format!("walk past the {l}"));
    }
    let mut text = if clauses.is_empty() {
        format!("go to the {goal_label} and stop there")
    } else {
        format!("{} and stop at the {goal_label}", clauses.join(", "))
    };
    if let Some(first) = text.get(0..1) {
        text = format!("{}{}", first.to_uppercase(), text.get(1..).unwrap_or(""));
    }
    text.push('.');
    text
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn episodes_are_deterministic_and_consistent() {
        let cfg = EpisodeConfig::default();
        let a = generate_episodes(11, 6, &SceneConfig::default(), &cfg);
        let b = generate_episodes(11, 6, &SceneConfig::default(), &cfg);
        assert_eq!(a.len(), 6);
        assert_eq!(
            a.iter().map(|e| &e.1).collect::<Vec<_>>(),
            b.iter().map(|e| &e.1).collect::<Vec<_>>()
        );
        for (scene, ep) in &a {
            assert!(
                ep.geodesic_start_m >= cfg.min_geodesic_m
                    && ep.geodesic_start_m <= cfg.max_geodesic_m
            );
            assert_ne!(ep.start_room, ep.goal_room);
            // The reference path starts at the start, ends at the goal, 0.25 m apart.
            assert!(ep.reference_path[0].distance(ep.start.position()) < 1e-9);
            assert!(ep.reference_path.last().unwrap().distance(ep.goal) < 1e-9);
            for w in ep.reference_path.windows(2) {
                assert!(w[0].distance(w[1]) <= 0.25 + 1e-9);
            }
            for p in &ep.reference_path[1..ep.reference_path.len() - 1] {
                assert!(
                    scene.grid.is_navigable(*p),
                    "{} reference point {p:?} blocked",
                    ep.id
                );
            }
            // The goal sits beside its object.
            let obj = scene.object(ep.goal_object_id).unwrap();
            assert!(obj.footprint.distance_to(ep.goal) < 0.6);
            // The instruction names the start room and the goal object.
            assert!(
                ep.instruction.contains(&ep.goal_label),
                "{}",
                ep.instruction
            );
            assert!(
                ep.instruction
                    .contains(&format!("stop at the {}", ep.goal_label))
            );
            assert!(
                ep.instruction.contains(&ep.start_room),
                "{}",
                ep.instruction
            );
            // The geodesic is at least the straight line.
            assert!(ep.geodesic_start_m + 1e-9 >= ep.start.position().distance(ep.goal));
        }
    }

    #[test]
    fn exit_door_side_is_relative_to_the_start_heading() {
        let (scene, ep) =
            generate_episodes(3, 1, &SceneConfig::default(), &EpisodeConfig::default())
                .into_iter()
                .next()
                .unwrap();
        // Turning the start pose around flips left/right or front/behind.
        let flipped = Pose::new(ep.start.x, ep.start.y, ep.start.yaw + std::f64::consts::PI);
        let a = write_instruction(&scene, ep.start, &ep.reference_path, ep.goal_object_id);
        let b = write_instruction(&scene, flipped, &ep.reference_path, ep.goal_object_id);
        let side = |s: &str| {
            [
                "in front of you",
                "on your left",
                "on your right",
                "behind you",
            ]
            .into_iter()
            .find(|p| s.contains(p))
            .unwrap()
        };
        let pairs = [
            ("in front of you", "behind you"),
            ("behind you", "in front of you"),
            ("on your left", "on your right"),
            ("on your right", "on your left"),
        ];
        assert!(pairs.contains(&(side(&a), side(&b))), "{a} / {b}");
    }
}
