//! Look-around: gathering one image per planner direction (front, left, right, back) with
//! fewer cameras than directions, by turning in place before a decision.
//!
//! Each rig view is mapped to the direction nearest its heading relative to the heading at
//! the start of the look-around (within 45°). When the views do not cover every direction,
//! the robot turns CCW in quarter turns; after each quarter the observation that arrives is
//! taken as the view for the directions its cameras now face. A one-camera rig needs three
//! quarter turns (left, back, right), a front+back rig one. The turns are ordinary commands
//! of the episode's form and count as low-level steps. The controller then turns the robot
//! toward the path of the chosen target, which is the heading that suits the plan.
use crate::episode_config::{CommandFormKind, CommandSettings, EpisodeConfig, ViewSpec};
use crate::observation::{Pose, ViewObservation};
use crate::robot_action::{self, Pose2};
use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
use std::sync::Arc;

/// The planner's directions and their yaw relative to the reference heading.
pub const DIRECTIONS: [(&str, f64); 4] = [
    ("front", 0.0),
    ("left", FRAC_PI_2),
    ("right", -FRAC_PI_2),
    ("back", PI),
];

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

/// Captures, for each direction not yet held, the nearest view of this observation.
pub fn capture(
    held: &mut BTreeMap<String, CapturedView>,
    config: &EpisodeConfig,
    latest: &BTreeMap<String, Arc<ViewObservation>>,
    pose: Pose,
    reference_yaw: f64,
) {
    // Nearest view per direction first, so two views never fight over one direction.
    let mut best: BTreeMap<&'static str, (f64, &ViewSpec)> = BTreeMap::new();
    for spec in &config.views {
        if !latest.contains_key(&spec.name) {
            continue;
        }
        let rel = wrap(pose.yaw + spec.yaw_offset_rad - reference_yaw);
        if let Some(dir) = direction_of(rel) {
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

/// Whether the rig alone covers every direction.
pub fn rig_covers_all(config: &EpisodeConfig) -> bool {
    DIRECTIONS.iter().all(|(_, y)| {
        config
            .views
            .iter()
            .any(|v| wrap(v.yaw_offset_rad - y).abs() <= FRAC_PI_4 + 1e-6)
    })
}

/// A look-around in progress.
#[derive(Debug, Clone)]
pub struct LookAround {
    pub reference_yaw: f64,
    /// Quarter turns completed.
    pub quarters: u32,
    pub held: BTreeMap<String, CapturedView>,
    /// Rotation commands issued, and the headings of the captures (for the trace).
    pub turn_commands: u32,
}

pub enum Next {
    /// Turn with this command.
    Turn(robot_action::Command),
    /// Every direction that can be had is held.
    Done,
}

impl LookAround {
    pub fn start(
        config: &EpisodeConfig,
        latest: &BTreeMap<String, Arc<ViewObservation>>,
        pose: Pose,
    ) -> Self {
        let mut held = BTreeMap::new();
        capture(&mut held, config, latest, pose, pose.yaw);
        Self {
            reference_yaw: pose.yaw,
            quarters: 0,
            held,
            turn_commands: 0,
        }
    }

    /// Advances with the newest observation: capture when the next quarter heading is
    /// reached, else keep turning toward it.
    pub fn step(
        &mut self,
        config: &EpisodeConfig,
        latest: &BTreeMap<String, Arc<ViewObservation>>,
        pose: Pose,
    ) -> Next {
        let limit = 3 * (FRAC_PI_2 / config.command.turn_angle_rad).ceil() as u32 + 12;
        loop {
            if self.held.len() == DIRECTIONS.len()
                || self.quarters >= 3
                || self.turn_commands > limit
            {
                return Next::Done;
            }
            let target = wrap(self.reference_yaw + f64::from(self.quarters + 1) * FRAC_PI_2);
            let err = wrap(target - pose.yaw);
            if err.abs() <= tolerance(&config.command) {
                self.quarters += 1;
                capture(&mut self.held, config, latest, pose, self.reference_yaw);
                continue;
            }
            self.turn_commands += 1;
            return Next::Turn(rotation(&config.command, pose, err));
        }
    }
}

fn tolerance(c: &CommandSettings) -> f64 {
    match c.form {
        CommandFormKind::Discrete => c.turn_angle_rad / 2.0 + 1e-6,
        _ => 5f64.to_radians(),
    }
}

/// One in-place rotation toward `err` radians (CCW positive) in the episode's form.
fn rotation(c: &CommandSettings, pose: Pose, err: f64) -> robot_action::Command {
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
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn nearest_direction_within_45_degrees() {
        assert_eq!(direction_of(0.1), Some("front"));
        assert_eq!(direction_of(1.5), Some("left"));
        assert_eq!(direction_of(-3.0), Some("back"));
        assert_eq!(direction_of(-1.2), Some("right"));
    }
}
