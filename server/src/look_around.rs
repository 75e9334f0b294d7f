//! Look-around: gathering one image per planner direction (front, left, right, back) with
//! fewer cameras than directions, by turning in place before a decision.
//!
//! Each rig view stands for the direction nearest its heading relative to the heading at
//! the start of the look-around (within 45°). The episode names the directions it wants
//! offered (default all four); those the cameras do not face at rest are gathered by
//! turning in quarter turns along the plan with the least rotation (see [`plan`]): one
//! camera needs three quarters (left, back, right), front+back cameras one. At each
//! quarter heading the observation that arrives is taken as the view of the directions its
//! cameras then face. The turns are ordinary commands of the episode's form and count as
//! low-level steps. Without `look_around_return` the controller then turns the robot
//! straight toward the chosen target (the heading that suits the plan, in the fewest
//! steps); with it the robot first turns back to where it started, as evaluation
//! protocols with a full sweep do.
use crate::episode_config::{CommandFormKind, CommandSettings, EpisodeConfig, ViewSpec};
use crate::observation::{Pose, ViewObservation};
use crate::robot_action::{self, Pose2};
use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
use std::sync::Arc;

/// The planner's directions and their yaw relative to the reference heading.
pub use crate::episode_config::DEFAULT_VIEWS as DIRECTIONS;

pub fn wrap(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a < -PI {
        a += 2.0 * PI;
    }
    a
}

/// An image the planner sees as `direction`, with the camera and pose it was taken with.
#[derive(Debug, Clone)]
pub struct CapturedView {
    pub direction: String,
    pub obs: Arc<ViewObservation>,
    pub spec: ViewSpec,
    pub pose: Pose,
    /// Low-level steps of the episode before the frame was taken (look-around frames come
    /// after their turns).
    pub step: u32,
}

impl CapturedView {
    /// World yaw of the optical axis when the image was taken.
    pub fn heading(&self) -> f64 {
        wrap(self.pose.yaw + self.spec.yaw_offset_rad)
    }
}

/// The direction a view at `relative_yaw` (from the reference heading) stands for.
pub fn direction_of(relative_yaw: f64) -> Option<&'static str> {
    DIRECTIONS
        .iter()
        .map(|(n, y)| (*n, wrap(relative_yaw - y).abs()))
        .filter(|(_, d)| *d <= FRAC_PI_4 + 1e-6)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(n, _)| n)
}

fn wanted(config: &EpisodeConfig, direction: &str) -> bool {
    config.directions.iter().any(|d| d == direction)
}

/// Where a frame came from: its pose, and the episode's step count when it was taken.
#[derive(Debug, Clone, Copy)]
pub struct FrameAt {
    pub pose: Pose,
    pub step: u32,
}

/// Captures, for each wanted direction not yet held, the nearest view of this observation.
pub fn capture(
    held: &mut BTreeMap<String, CapturedView>,
    config: &EpisodeConfig,
    latest: &BTreeMap<String, Arc<ViewObservation>>,
    at: FrameAt,
    reference_yaw: f64,
) {
    let pose = at.pose;
    // Nearest view per direction first, so two views never fight over one direction.
    let mut best: BTreeMap<&'static str, (f64, &ViewSpec)> = BTreeMap::new();
    for spec in &config.views {
        if !latest.contains_key(&spec.name) {
            continue;
        }
        let rel = wrap(pose.yaw + spec.yaw_offset_rad - reference_yaw);
        if let Some(dir) = direction_of(rel).filter(|d| wanted(config, d)) {
            let err = DIRECTIONS
                .iter()
                .find(|(n, _)| *n == dir)
                .map(|(_, y)| wrap(rel - y).abs())
                .unwrap_or(PI);
            if best.get(dir).is_none_or(|(e, _)| err < *e) {
                best.insert(dir, (err, spec));
            }
        }
    }
    for (dir, (_, spec)) in best {
        if held.contains_key(dir) {
            continue;
        }
        if let Some(obs) = latest.get(&spec.name) {
            held.insert(
                dir.to_string(),
                CapturedView {
                    direction: dir.to_string(),
                    obs: obs.clone(),
                    spec: spec.clone(),
                    pose,
                    step: at.step,
                },
            );
        }
    }
}

/// Directions in the planner's order.
pub fn ordered(held: &BTreeMap<String, CapturedView>) -> Vec<CapturedView> {
    DIRECTIONS
        .iter()
        .filter_map(|(n, _)| held.get(*n).cloned())
        .collect()
}

/// The wanted directions the cameras face with the robot turned `quarters` × 90° CCW.
fn covered_at(config: &EpisodeConfig, quarters: i32) -> Vec<&'static str> {
    config
        .views
        .iter()
        .filter_map(|v| direction_of(f64::from(quarters) * FRAC_PI_2 + v.yaw_offset_rad))
        .filter(|d| wanted(config, d))
        .collect()
}

/// Whether the rig alone, without turning, covers every wanted direction.
pub fn rig_covers_all(config: &EpisodeConfig) -> bool {
    let here = covered_at(config, 0);
    config.directions.iter().all(|d| here.contains(&d.as_str()))
}

/// The look-around's turns: the sequence of headings to visit, in quarter turns from the
/// start (CCW positive, each one quarter from the previous), with the least rotation that
/// shows every wanted direction the cameras can face at some quarter heading, and, with
/// `look_around_return`, ending back at the start. Rotation sweeps one way up to `a` quarters
/// and then, if needed, the other way to `−b`; every (a, b, first sense) with a + b ≤ 3 is
/// tried, ties go to the counter-clockwise sweep (the VLN-CE agents' habit).
pub fn plan(config: &EpisodeConfig) -> Vec<i32> {
    let reachable: Vec<&'static str> =
        (0..4)
            .flat_map(|q| covered_at(config, q))
            .fold(Vec::new(), |mut acc, d| {
                if !acc.contains(&d) {
                    acc.push(d);
                }
                acc
            });
    let mut best: Option<Vec<i32>> = None;
    for ccw_first in [true, false] {
        for a in 0..=3i32 {
            for b in 0..=(3 - a) {
                let mut seq = Vec::new();
                let (first, second) = if ccw_first { (a, -b) } else { (-b, a) };
                let mut at = 0i32;
                for target in [first, second] {
                    while at != target {
                        at += (target - at).signum();
                        seq.push(at);
                    }
                }
                let mut seen: Vec<&'static str> = covered_at(config, 0);
                for &q in &seq {
                    seen.extend(covered_at(config, q));
                }
                if !reachable.iter().all(|d| seen.contains(d)) {
                    continue;
                }
                if config.look_around_return {
                    // Back to a heading ≡ 0 (mod 4 quarters) the short way; a half turn
                    // keeps the sense of the last move.
                    let last_step = match seq.as_slice() {
                        [.., p, q] => q - p,
                        [q] => *q,
                        [] => 0,
                    };
                    let r = at.rem_euclid(4);
                    let dir = match r {
                        0 => 0,
                        1 => -1,
                        3 => 1,
                        _ => {
                            if last_step < 0 {
                                -1
                            } else {
                                1
                            }
                        }
                    };
                    while dir != 0 && at.rem_euclid(4) != 0 {
                        at += dir;
                        seq.push(at);
                    }
                }
                let key = |s: &[i32]| (s.len(), s.first().is_some_and(|q| *q < 0));
                if best.as_ref().is_none_or(|b| key(&seq) < key(b)) {
                    best = Some(seq);
                }
            }
        }
    }
    best.unwrap_or_default()
}

/// A look-around in progress.
#[derive(Debug, Clone)]
pub struct LookAround {
    pub reference_yaw: f64,
    /// The quarter headings to visit (from [`plan`]) and how many are reached.
    pub plan: Vec<i32>,
    pub reached: usize,
    pub held: BTreeMap<String, CapturedView>,
    /// Rotation commands issued (for the trace and the step count).
    pub turn_commands: u32,
}

pub enum Next {
    /// Turn with this command.
    Turn(robot_action::Command),
    /// Every direction that can be had is held (and the robot is back, if asked).
    Done,
}

impl LookAround {
    pub fn start(
        config: &EpisodeConfig,
        latest: &BTreeMap<String, Arc<ViewObservation>>,
        at: FrameAt,
    ) -> Self {
        let mut held = BTreeMap::new();
        capture(&mut held, config, latest, at, at.pose.yaw);
        Self {
            reference_yaw: at.pose.yaw,
            plan: plan(config),
            reached: 0,
            held,
            turn_commands: 0,
        }
    }

    /// What the decision's trace records of a finished look-around.
    pub fn trace(&self, config: &EpisodeConfig) -> serde_json::Value {
        serde_json::json!({
            "turns": self.turn_commands,
            "reference_yaw": self.reference_yaw,
            "plan_quarter_turns": self.plan,
            "return_to_start": config.look_around_return,
        })
    }

    /// Advances with the newest observation: capture when the next heading of the plan is
    /// reached, else keep turning toward it.
    pub fn step(
        &mut self,
        config: &EpisodeConfig,
        latest: &BTreeMap<String, Arc<ViewObservation>>,
        at: FrameAt,
    ) -> Next {
        // A robot that does not turn as commanded must not turn forever.
        let per_quarter = (FRAC_PI_2 / config.command.turn_angle_rad.max(1e-3)).ceil() as u32;
        let limit = self.plan.len() as u32 * (per_quarter + 2) + 4;
        loop {
            let all_held = config.directions.iter().all(|d| self.held.contains_key(d));
            if (all_held && !config.look_around_return)
                || self.reached >= self.plan.len()
                || self.turn_commands > limit
            {
                return Next::Done;
            }
            let quarters = self.plan.get(self.reached).copied().unwrap_or(0);
            let target = wrap(self.reference_yaw + f64::from(quarters) * FRAC_PI_2);
            let err = wrap(target - at.pose.yaw);
            if err.abs() <= tolerance(&config.command) {
                self.reached += 1;
                capture(&mut self.held, config, latest, at, self.reference_yaw);
                continue;
            }
            self.turn_commands += 1;
            return Next::Turn(rotation(&config.command, at.pose, err));
        }
    }
}

pub(crate) fn tolerance(c: &CommandSettings) -> f64 {
    match c.form {
        CommandFormKind::Discrete => c.turn_angle_rad / 2.0 + 1e-6,
        _ => 5f64.to_radians(),
    }
}

/// One in-place rotation toward `err` radians (CCW positive) in the episode's form.
pub(crate) fn rotation(c: &CommandSettings, pose: Pose, err: f64) -> robot_action::Command {
    use robot_action::{Command, DiscreteAction};
    match c.form {
        CommandFormKind::Discrete => Command::Discrete {
            action: if err > 0.0 {
                DiscreteAction::TurnLeft
            } else {
                DiscreteAction::TurnRight
            },
        },
        CommandFormKind::Velocity => {
            let w = c.max_angular_radps.copysign(err);
            Command::Velocity {
                linear: 0.0,
                angular: w,
                valid_for: (err.abs() / c.max_angular_radps).min(1.0),
            }
        }
        CommandFormKind::Primitive => Command::Primitive {
            rotate: err,
            advance: 0.0,
        },
        CommandFormKind::Waypoints => Command::Waypoints {
            poses: vec![Pose2::new(pose.x, pose.y, wrap(pose.yaw + err))],
            target: [pose.x, pose.y],
        },
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    use crate::config::EpisodeDefaults;
    use lavira_proto::v1 as pb;

    /// An episode with cameras at these yaw offsets (degrees) and these directions wanted.
    fn config(yaws_deg: &[f64], directions: &[&str], back: bool) -> EpisodeConfig {
        let req = pb::CreateEpisodeRequest {
            instruction: "go".into(),
            rig: Some(pb::CameraRig {
                views: yaws_deg
                    .iter()
                    .enumerate()
                    .map(|(i, y)| pb::CameraView {
                        name: format!("cam{i}"),
                        yaw_offset_rad: Some(y.to_radians()),
                        ..Default::default()
                    })
                    .collect(),
                directions: directions.iter().map(|d| d.to_string()).collect(),
                look_around_return: Some(back),
                ..Default::default()
            }),
            ..Default::default()
        };
        crate::episode_config::resolve(req, &EpisodeDefaults::default())
            .unwrap()
            .1
    }

    #[test]
    fn plans_take_the_fewest_quarter_turns() {
        // One camera: left, back, right in one CCW sweep; with the return, a full circle
        // (the twelve 30° turns of the method's own evaluation).
        assert_eq!(plan(&config(&[0.0], &[], false)), vec![1, 2, 3]);
        assert_eq!(plan(&config(&[0.0], &[], true)), vec![1, 2, 3, 4]);
        // Front and back cameras: one quarter shows left and right.
        assert_eq!(plan(&config(&[0.0, 180.0], &[], false)), vec![1]);
        assert_eq!(plan(&config(&[0.0, 180.0], &[], true)), vec![1, 0]);
        // A 7-view arm sweep without a back view: one quarter turn brings the +90° view
        // to the back.
        let sweep = [0.0, 30.0, 60.0, 90.0, -30.0, -60.0, -90.0];
        assert_eq!(plan(&config(&sweep, &[], false)), vec![1]);
        // Four cameras: nothing to do.
        let four = [0.0, 90.0, -90.0, 180.0];
        assert!(plan(&config(&four, &[], false)).is_empty());
        assert!(rig_covers_all(&config(&four, &[], false)));
        // Fewer directions wanted, fewer turns: front and left from one camera.
        assert_eq!(plan(&config(&[0.0], &["front", "left"], false)), vec![1]);
        assert_eq!(
            plan(&config(&[0.0], &["front", "right"], true)),
            vec![-1, 0]
        );
        assert!(rig_covers_all(&config(&[0.0], &["front"], false)));
    }

    fn view(name: &str) -> Arc<ViewObservation> {
        Arc::new(ViewObservation {
            name: name.into(),
            rgb: crate::observation::RgbImage {
                width: 1,
                height: 1,
                encoding: crate::observation::RgbEncoding::Raw,
                bytes: vec![0, 0, 0],
            },
            depth: crate::observation::Depth {
                width: 1,
                height: 1,
                metres: vec![1.0],
            },
        })
    }

    /// Drives a look-around with a robot that turns exactly as commanded (15° discrete turns).
    fn drive(cfg: &EpisodeConfig, start_yaw: f64) -> (Vec<CapturedView>, u32, f64) {
        let latest: BTreeMap<String, Arc<ViewObservation>> = cfg
            .views
            .iter()
            .map(|v| (v.name.clone(), view(&v.name)))
            .collect();
        let mut pose = Pose {
            x: 1.0,
            y: 2.0,
            yaw: start_yaw,
        };
        let mut step = 0;
        let mut la = LookAround::start(cfg, &latest, FrameAt { pose, step });
        loop {
            match la.step(cfg, &latest, FrameAt { pose, step }) {
                Next::Done => break,
                Next::Turn(robot_action::Command::Discrete { action }) => {
                    step += 1;
                    pose.yaw = wrap(
                        pose.yaw
                            + match action {
                                robot_action::DiscreteAction::TurnLeft => 1.0,
                                robot_action::DiscreteAction::TurnRight => -1.0,
                                _ => panic!("not a turn: {action:?}"),
                            } * cfg.command.turn_angle_rad,
                    );
                }
                Next::Turn(other) => panic!("not a discrete turn: {other:?}"),
            }
            assert!(step < 100, "look-around does not end");
        }
        (ordered(&la.held), la.turn_commands, pose.yaw)
    }

    #[test]
    fn one_camera_views_are_the_frames_after_each_quarter() {
        let cfg = config(&[0.0], &[], false);
        let (views, turns, yaw) = drive(&cfg, 0.3);
        assert_eq!(turns, 18, "three quarters of six 15° turns");
        let got: Vec<(&str, u32)> = views
            .iter()
            .map(|v| (v.direction.as_str(), v.step))
            .collect();
        assert_eq!(
            got,
            vec![("front", 0), ("left", 6), ("right", 18), ("back", 12)]
        );
        for v in &views {
            let want = DIRECTIONS
                .iter()
                .find(|(n, _)| *n == v.direction)
                .unwrap()
                .1;
            assert!(
                wrap(v.heading() - 0.3 - want).abs() < 1e-9,
                "{}",
                v.direction
            );
        }
        assert!(wrap(yaw - 0.3 - 3.0 * FRAC_PI_2).abs() < 1e-9);
        // With the return the robot ends where it started, after a full circle.
        let (views, turns, yaw) = drive(&config(&[0.0], &[], true), 0.3);
        assert_eq!((views.len(), turns), (4, 24));
        assert!(wrap(yaw - 0.3).abs() < 1e-9);
    }

    #[test]
    fn unwanted_directions_are_not_captured() {
        let cfg = config(&[0.0, 180.0], &["front", "left", "right"], false);
        let (views, turns, _) = drive(&cfg, 0.0);
        let dirs: Vec<&str> = views.iter().map(|v| v.direction.as_str()).collect();
        assert_eq!(dirs, vec!["front", "left", "right"]);
        assert_eq!(turns, 6);
        // The back camera took `right` after the quarter turn.
        assert_eq!(views[2].spec.name, "cam1");
    }

    #[test]
    fn nearest_direction_within_45_degrees() {
        assert_eq!(direction_of(0.1), Some("front"));
        assert_eq!(direction_of(1.5), Some("left"));
        assert_eq!(direction_of(-3.0), Some("back"));
        assert_eq!(direction_of(-1.2), Some("right"));
    }
}
