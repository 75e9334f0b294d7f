//! The four command forms (ARCHITECTURE.md §4) produced from a plan.
//!
//! - discrete (VLN-CE): FORWARD one step, or TURN toward the short-term goal when it is
//!   more than half a turn angle off the heading;
//! - velocity: pure pursuit on the path with speed, acceleration and angular-rate limits,
//!   slowing near obstacles and at the goal;
//! - waypoints: the simplified path as poses with spacing limits, plus the target;
//! - primitive: rotate toward the first path corner, then advance (capped).
//!
//! [`Command::Hold`] (no motion, waiting for the next decision) and [`Command::Stop`] (the
//! episode ends) are form-independent; a transport renders them natively (VLN-CE STOP,
//! zero velocity, empty waypoint list, zero primitive).

use serde::{Deserialize, Serialize};

use super::geometry::{Pose2, wrap_angle};
use super::mapping::{COLLISION, OBSTACLE, OccupancyMap};
use super::planner::Plan;

/// Which command form an episode speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandForm {
    /// Polyline of poses for robots with their own local planner.
    Waypoints,
    /// (linear, angular, valid-for) for thin clients.
    Velocity,
    /// VLN-CE actions.
    #[default]
    Discrete,
    /// Rotate then advance, for open-loop robots.
    Primitive,
}

/// VLN-CE discrete actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum DiscreteAction {
    /// Move forward one step.
    Forward,
    /// Turn left by the turn angle.
    TurnLeft,
    /// Turn right by the turn angle.
    TurnRight,
    /// End the episode.
    Stop,
}

/// One command to the robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Command {
    /// A VLN-CE action.
    Discrete {
        /// The action.
        action: DiscreteAction,
    },
    /// Body velocity, valid for `valid_for` seconds.
    Velocity {
        /// m/s, forward positive.
        linear: f64,
        /// rad/s, CCW positive.
        angular: f64,
        /// Seconds.
        valid_for: f64,
    },
    /// Path to follow.
    Waypoints {
        /// Poses in the world frame, excluding the robot's current pose.
        poses: Vec<Pose2>,
        /// The current target (world x, y).
        target: [f64; 2],
    },
    /// Open-loop primitive.
    Primitive {
        /// Rotate in place first (rad, CCW).
        rotate: f64,
        /// Then advance (m; negative backs off).
        advance: f64,
    },
    /// Stay put and wait for the next decision.
    Hold,
    /// The episode ends here.
    Stop,
}

impl Command {
    /// Distance this command intends to move the robot forward (m), for collision checks.
    /// Waypoint commands have no fixed expectation (the robot's own planner runs them).
    pub fn intended_advance(&self, config: &ControllerConfig) -> f64 {
        match self {
            Command::Discrete {
                action: DiscreteAction::Forward,
            } => config.forward_step,
            Command::Velocity {
                linear, valid_for, ..
            } => linear * valid_for,
            Command::Primitive { advance, .. } => *advance,
            _ => 0.0,
        }
    }
}

/// Command-form parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ControllerConfig {
    /// FORWARD step (m).
    pub forward_step: f64,
    /// TURN angle (rad).
    pub turn_angle: f64,
    /// Top speed (m/s).
    pub max_linear: f64,
    /// Top turn rate (rad/s).
    pub max_angular: f64,
    /// Acceleration limit (m/s²).
    pub max_linear_accel: f64,
    /// Validity of one velocity command (s).
    pub control_period: f64,
    /// Pure-pursuit lookahead (m).
    pub lookahead: f64,
    /// Turn in place when the lookahead point is further off the heading (rad).
    pub rotate_in_place_angle: f64,
    /// Start slowing down when an obstacle is nearer than this (m).
    pub slow_down_clearance: f64,
    /// Slowest fraction of top speed next to obstacles.
    pub min_speed_fraction: f64,
    /// Largest gap between waypoints (m).
    pub waypoint_max_spacing: f64,
    /// Smallest gap between waypoints (m).
    pub waypoint_min_spacing: f64,
    /// Largest primitive advance (m).
    pub max_advance: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            forward_step: 0.25,
            turn_angle: 15f64.to_radians(),
            max_linear: 0.5,
            max_angular: 1.0,
            max_linear_accel: 0.5,
            control_period: 0.5,
            lookahead: 0.5,
            rotate_in_place_angle: 60f64.to_radians(),
            slow_down_clearance: 0.5,
            min_speed_fraction: 0.3,
            waypoint_max_spacing: 1.0,
            waypoint_min_spacing: 0.25,
            max_advance: 1.0,
        }
    }
}

/// Command for `form` following `plan` from `pose`. `prev_linear` is the last velocity
/// command's linear speed (acceleration limit).
pub fn command(
    form: CommandForm,
    config: &ControllerConfig,
    pose: &Pose2,
    plan: &Plan,
    map: &OccupancyMap,
    prev_linear: f64,
) -> Command {
    match form {
        CommandForm::Discrete => discrete(config, pose, plan),
        CommandForm::Velocity => velocity(config, pose, plan, map, prev_linear),
        CommandForm::Waypoints => waypoints(config, plan),
        CommandForm::Primitive => primitive(config, pose, plan),
    }
}

fn discrete(config: &ControllerConfig, pose: &Pose2, plan: &Plan) -> Command {
    let delta = pose.bearing_to(plan.short_term_goal);
    let action = if pose.distance_to(plan.short_term_goal) < 1e-6 {
        DiscreteAction::Forward
    } else if delta > config.turn_angle / 2.0 {
        DiscreteAction::TurnLeft
    } else if delta < -config.turn_angle / 2.0 {
        DiscreteAction::TurnRight
    } else {
        DiscreteAction::Forward
    };
    Command::Discrete { action }
}

/// Point at arc length `l` along `path` (clamped to its end), and the length actually used.
fn point_along(path: &[[f64; 2]], l: f64) -> ([f64; 2], f64) {
    let mut left = l;
    let mut total = 0.0;
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let seg = (b[0] - a[0]).hypot(b[1] - a[1]);
        if seg >= left && seg > 0.0 {
            let t = left / seg;
            return (
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])],
                total + left,
            );
        }
        left -= seg;
        total += seg;
    }
    (path.last().copied().unwrap_or([0.0, 0.0]), total)
}

fn path_length(path: &[[f64; 2]]) -> f64 {
    path.windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

/// Distance (m) from the robot to the nearest obstacle or collision cell within `radius`.
fn clearance(map: &OccupancyMap, pose: &Pose2, radius: f64) -> f64 {
    let Some((r0, c0)) = map.world_to_cell([pose.x, pose.y]) else {
        return 0.0;
    };
    let s = map.cell_size();
    let k = (radius / s).ceil() as i64;
    let mut best = radius;
    let cells = map.cells();
    for dr in -k..=k {
        for dc in -k..=k {
            let (r, c) = (r0 as i64 + dr, c0 as i64 + dc);
            if r < 0 || c < 0 || r as usize >= map.rows() || c as usize >= map.cols() {
                continue;
            }
            let bits = cells
                .get(r as usize * map.cols() + c as usize)
                .copied()
                .unwrap_or(0);
            if bits & (OBSTACLE | COLLISION) != 0 {
                let d = ((dr * dr + dc * dc) as f64).sqrt() * s;
                best = best.min(d);
            }
        }
    }
    best
}

fn velocity(
    config: &ControllerConfig,
    pose: &Pose2,
    plan: &Plan,
    map: &OccupancyMap,
    prev_linear: f64,
) -> Command {
    let dt = config.control_period.max(1e-3);
    let remaining = path_length(&plan.path);
    if remaining < 1e-3 {
        return Command::Velocity {
            linear: 0.0,
            angular: 0.0,
            valid_for: dt,
        };
    }
    let (look, used) = point_along(&plan.path, config.lookahead);
    let alpha = pose.bearing_to(look);
    if alpha.abs() > config.rotate_in_place_angle {
        let w = (alpha / dt).clamp(-config.max_angular, config.max_angular);
        return Command::Velocity {
            linear: 0.0,
            angular: w,
            valid_for: dt,
        };
    }
    let l = used.max(1e-3);
    let kappa = 2.0 * alpha.sin() / l;
    let clear = clearance(map, pose, config.slow_down_clearance);
    let clear_factor =
        (clear / config.slow_down_clearance.max(1e-6)).clamp(config.min_speed_fraction, 1.0);
    let mut v = config.max_linear * clear_factor;
    v = v.min(prev_linear.max(0.0) + config.max_linear_accel * dt);
    // Stop at the goal: decelerate and never overshoot within one period.
    v = v.min((2.0 * config.max_linear_accel * remaining).sqrt());
    v = v.min(remaining / dt);
    let mut w = kappa * v;
    if w.abs() > config.max_angular {
        w = w.signum() * config.max_angular;
        v = (config.max_angular / kappa.abs()).min(v);
    }
    Command::Velocity {
        linear: v.max(0.0),
        angular: w,
        valid_for: dt,
    }
}

fn waypoints(config: &ControllerConfig, plan: &Plan) -> Command {
    let mut poses: Vec<Pose2> = Vec::new();
    let max = config.waypoint_max_spacing.max(0.05);
    let min = config.waypoint_min_spacing.clamp(0.0, max);
    let mut last = plan.path.first().copied().unwrap_or(plan.planned_goal);
    let n = plan.path.len();
    for (k, w) in plan.path.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let seg = (b[0] - a[0]).hypot(b[1] - a[1]);
        if seg < 1e-9 {
            continue;
        }
        let yaw = (b[1] - a[1]).atan2(b[0] - a[0]);
        let pieces = (seg / max).ceil().max(1.0) as usize;
        for p in 1..=pieces {
            let t = p as f64 / pieces as f64;
            let q = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let is_end = k + 2 == n && p == pieces;
            if !is_end && (q[0] - last[0]).hypot(q[1] - last[1]) < min {
                continue;
            }
            poses.push(Pose2::new(q[0], q[1], yaw));
            last = q;
        }
    }
    Command::Waypoints {
        poses,
        target: plan.requested_goal,
    }
}

fn primitive(config: &ControllerConfig, pose: &Pose2, plan: &Plan) -> Command {
    let Some(&next) = plan.path.get(1) else {
        return Command::Primitive {
            rotate: 0.0,
            advance: 0.0,
        };
    };
    let rotate = wrap_angle(pose.bearing_to(next));
    let advance = pose.distance_to(next).min(config.max_advance);
    Command::Primitive { rotate, advance }
}
