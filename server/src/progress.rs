//! What counts as progress, and what the service does about decisions that make none.
//!
//! A decision whose target is nearer than the episode's `min_progress_m` would be reached at
//! once; the next observation, at the same pose with the same views, would then buy the same
//! decision again. So such a target is not accepted as is (the Vision Action is asked again,
//! then [`farther_target`] looks for free floor that does progress), a decision after which
//! the robot moved less than the minimum is remembered as a [`NoProgress`] at that spot (the
//! planner is told, and a direction that failed twice there is no longer offered), repeated
//! failures at one spot turn the robot before the next decision, and a decision whose
//! requests would equal the previous one's is not made ([`fingerprint`]).
use crate::look_around::{CapturedView, wrap};
use crate::robot_action::mapping::OccupancyMap;
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_PI_4;
use std::hash::{Hash, Hasher};

/// Decisions within this distance of each other were taken at the same spot.
pub const PLACE_RADIUS_M: f64 = 0.5;
/// Two views within this angle look the same way.
const SAME_WAY_RAD: f64 = FRAC_PI_4 * 0.75;
/// A direction that failed this often at one spot is no longer offered there.
pub const FAILURES_TO_DROP: usize = 2;
/// Farthest target a fallback sets: far enough to count, near enough to be seen well.
const FALLBACK_MAX_M: f64 = 3.0;
/// Clearance kept between a fallback target and the first obstacle on its ray.
const FALLBACK_MARGIN_M: f64 = 0.25;

/// A decision after which the robot did not get anywhere.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NoProgress {
    pub decision: u32,
    pub at: [f64; 2],
    /// The planner's direction, and the world heading of its view (a turn in place renames
    /// the directions, not the headings).
    pub direction: String,
    pub heading: f64,
    /// What stopped it, e.g. "blocked 0.5 m ahead".
    pub reason: String,
}

/// What the next decision needs to judge the last one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LastDecision {
    pub index: u32,
    pub at: [f64; 2],
    /// The episode's path length when it was taken.
    pub path_length_m: f64,
    /// The planner's direction and its view's heading (navigate decisions only).
    pub direction: Option<(String, f64)>,
    /// What limited its target, when something did.
    pub limit: Option<String>,
}

/// Why a target means no progress.
#[derive(Debug, Clone, PartialEq)]
pub struct Shortfall {
    /// Distance from the robot to the target (m).
    pub distance: f64,
    pub reason: String,
}

/// The travel a decision with a target at least `min_progress` away guarantees, when a
/// target counts as reached `reach` short of it (never less than a few centimetres).
pub fn travel_expected(min_progress: f64, reach: f64) -> f64 {
    (min_progress - reach).max(0.1)
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn along(from: [f64; 2], bearing: f64, d: f64) -> [f64; 2] {
    [from[0] + d * bearing.cos(), from[1] + d * bearing.sin()]
}

/// Distance from `from` along `bearing` to the first blocked cell (planning mask: obstacles
/// dilated by the robot, collisions, outside the map), at most `max`.
pub fn free_run(map: &OccupancyMap, from: [f64; 2], bearing: f64, max: f64) -> f64 {
    let step = (map.cell_size() / 2.0).max(0.01);
    let mut d = step;
    while d <= max {
        if !map.traversable_at(along(from, bearing, d)) {
            return d - step;
        }
        d += step;
    }
    max
}

fn explored_free(map: &OccupancyMap, p: [f64; 2]) -> bool {
    map.world_to_cell(p)
        .is_some_and(|(r, c)| map.explored(r, c) && !map.blocked(r, c))
}

/// The farthest seen-free floor point along `bearing`, short of the first obstacle by a
/// margin, if it is at least `min` away.
fn farthest_free(
    map: &OccupancyMap,
    from: [f64; 2],
    bearing: f64,
    min: f64,
) -> Option<(f64, [f64; 2])> {
    let run = free_run(map, from, bearing, FALLBACK_MAX_M + FALLBACK_MARGIN_M);
    let mut d = (run - FALLBACK_MARGIN_M).min(FALLBACK_MAX_M);
    let step = (map.cell_size() / 2.0).max(0.01);
    while d >= min {
        let p = along(from, bearing, d);
        if explored_free(map, p) {
            return Some((d, p));
        }
        d -= step;
    }
    None
}

/// Why the target `world` (projected from `raw`, pulled back or not) is no progress from
/// `robot`, if it is not.
pub fn shortfall(
    map: Option<&OccupancyMap>,
    robot: [f64; 2],
    raw: [f64; 2],
    world: [f64; 2],
    free: bool,
    min: f64,
) -> Option<Shortfall> {
    let distance = dist(robot, world);
    if min <= 0.0 || distance >= min {
        return None;
    }
    let toward = dist(robot, raw);
    let bearing = (raw[1] - robot[1]).atan2(raw[0] - robot[0]);
    let blocked_at = map
        .filter(|_| toward > 0.05)
        .map(|m| free_run(m, robot, bearing, toward))
        .filter(|run| *run < toward - 0.05);
    let reason = match (free, blocked_at) {
        (false, Some(run)) => format!("no free cell on the ray, blocked {run:.1} m ahead"),
        (false, None) => "no free cell on the ray to the target".to_string(),
        (true, Some(run)) => format!("blocked {run:.1} m ahead"),
        (true, None) => format!("target {distance:.1} m away, closer than {min:.1} m"),
    };
    Some(Shortfall { distance, reason })
}

/// A target that does progress when the box did not.
#[derive(Debug, Clone, PartialEq)]
pub struct Fallback {
    pub target: [f64; 2],
    /// The direction whose free space it is in.
    pub direction: String,
    pub distance: f64,
}

fn half_fov(v: &CapturedView) -> f64 {
    (f64::from(v.spec.width) / 2.0 / v.spec.fx.max(1e-6)).atan()
}

/// The best seen-free point within a view's field of view, bearings nearest `aim` first.
fn in_view(
    map: &OccupancyMap,
    robot: [f64; 2],
    view: &CapturedView,
    aim: f64,
    min: f64,
) -> Option<(f64, [f64; 2])> {
    let heading = view.heading();
    let half = (half_fov(view) - 5f64.to_radians()).max(0.0);
    let aim_off = wrap(aim - heading).clamp(-half, half);
    let step = 10f64.to_radians();
    let mut k = 0.0f64;
    while k * step <= 2.0 * half + 1e-9 {
        for sign in [1.0, -1.0] {
            if k == 0.0 && sign < 0.0 {
                continue;
            }
            let off = aim_off + sign * k * step;
            if off.abs() > half + 1e-9 {
                continue;
            }
            if let Some(hit) = farthest_free(map, robot, heading + off, min) {
                return Some(hit);
            }
        }
        k += 1.0;
    }
    None
}

/// A free cell farther along the chosen view's free space (bearings nearest the box's
/// first), else the other view with the most free floor ahead.
pub fn farther_target(
    map: &OccupancyMap,
    robot: [f64; 2],
    views: &[CapturedView],
    chosen: &str,
    aim: f64,
    min: f64,
) -> Option<Fallback> {
    if let Some(v) = views.iter().find(|v| v.direction == chosen)
        && let Some((distance, target)) = in_view(map, robot, v, aim, min)
    {
        return Some(Fallback {
            target,
            direction: chosen.to_string(),
            distance,
        });
    }
    views
        .iter()
        .filter(|v| v.direction != chosen)
        .filter_map(|v| {
            in_view(map, robot, v, v.heading(), min).map(|(distance, target)| Fallback {
                target,
                direction: v.direction.clone(),
                distance,
            })
        })
        .max_by(|a, b| a.distance.total_cmp(&b.distance))
}

fn here(records: &[NoProgress], at: [f64; 2]) -> impl Iterator<Item = &NoProgress> {
    records
        .iter()
        .filter(move |r| dist(r.at, at) <= PLACE_RADIUS_M)
}

/// Failures recorded at this spot.
pub fn count_here(records: &[NoProgress], at: [f64; 2]) -> usize {
    here(records, at).count()
}

/// The directions of `views` tried here without progress, each with its latest reason.
pub fn tried_here(
    records: &[NoProgress],
    at: [f64; 2],
    views: &[CapturedView],
) -> Vec<(String, String)> {
    views
        .iter()
        .filter_map(|v| {
            here(records, at)
                .filter(|r| wrap(r.heading - v.heading()).abs() <= SAME_WAY_RAD)
                .last()
                .map(|r| (v.direction.clone(), r.reason.clone()))
        })
        .collect()
}

/// Whether the view looks where decisions already failed [`FAILURES_TO_DROP`] times here.
pub fn worn_out(records: &[NoProgress], at: [f64; 2], view: &CapturedView) -> bool {
    here(records, at)
        .filter(|r| wrap(r.heading - view.heading()).abs() <= SAME_WAY_RAD)
        .count()
        >= FAILURES_TO_DROP
}

/// A hash of everything a decision's model requests are made of: the images and their
/// directions and headings, and the planner's text inputs. Equal fingerprints mean equal
/// requests (the templates and the episode's options do not change within an episode).
pub fn fingerprint(
    views: &[CapturedView],
    history: &[String],
    tried: &[(String, String)],
    waypoints: &[u32],
) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for v in views {
        v.direction.hash(&mut h);
        v.heading().to_bits().hash(&mut h);
        v.obs.rgb.bytes.hash(&mut h);
    }
    history.hash(&mut h);
    tried.hash(&mut h);
    waypoints.hash(&mut h);
    h.finish()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::robot_action::mapping::MapConfig;

    /// A map around the origin, explored in a disc of 4 m, with a wall across x = `wall`.
    fn map_with_wall(wall: f64) -> OccupancyMap {
        let mut m = OccupancyMap::new(MapConfig::default(), [0.0, 0.0]).unwrap();
        for r in 0..m.rows() {
            for c in 0..m.cols() {
                let p = m.cell_to_world(r, c);
                if dist(p, [0.0, 0.0]) < 4.0 {
                    m.set_explored(r, c);
                }
                if (p[0] - wall).abs() < m.cell_size() && p[1].abs() < 2.0 {
                    m.set_obstacle(r, c);
                }
            }
        }
        m
    }

    #[test]
    fn a_blocked_target_says_how_far_the_way_is_free() {
        let m = map_with_wall(0.9);
        let run = free_run(&m, [0.0, 0.0], 0.0, 3.0);
        assert!(run < 0.9 && run > 0.3, "{run}");
        let s = shortfall(Some(&m), [0.0, 0.0], [1.5, 0.0], [0.3, 0.0], true, 1.0).unwrap();
        assert!(s.reason.starts_with("blocked 0."), "{}", s.reason);
        assert!((s.distance - 0.3).abs() < 1e-9);
        let s = shortfall(Some(&m), [0.0, 0.0], [1.5, 0.0], [0.0, 0.0], false, 1.0).unwrap();
        assert!(s.reason.starts_with("no free cell"), "{}", s.reason);
        let open = map_with_wall(10.0);
        let s = shortfall(Some(&open), [0.0, 0.0], [0.5, 0.0], [0.5, 0.0], true, 1.0).unwrap();
        assert!(s.reason.contains("closer than 1.0 m"), "{}", s.reason);
        assert!(shortfall(Some(&open), [0.0, 0.0], [2.0, 0.0], [2.0, 0.0], true, 1.0).is_none());
        assert!(
            shortfall(Some(&open), [0.0, 0.0], [0.5, 0.0], [0.5, 0.0], true, 0.0).is_none(),
            "0 turns the rule off"
        );
    }
}
