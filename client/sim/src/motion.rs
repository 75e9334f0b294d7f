//! Robot motion by command form, with collision against the navigable grid (which already
//! keeps the robot radius clear of obstacles).

use super::scene::Scene;
use super::{Point2, Pose, wrap_angle};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DiscreteAction {
    Stop,
    MoveForward,
    TurnLeft,
    TurnRight,
}

/// One command in any of the service's forms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Motion {
    Discrete(DiscreteAction),
    /// Unicycle command held for `valid_for_s` seconds.
    Velocity {
        linear_mps: f64,
        angular_radps: f64,
        valid_for_s: f64,
    },
    /// Rotate by `rotate_rad` (CCW), then advance `advance_m`.
    Primitive {
        rotate_rad: f64,
        advance_m: f64,
    },
    /// Drive to each pose in turn (straight lines), ending at the last pose's yaw.
    Waypoints(Vec<Pose>),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionConfig {
    pub forward_step_m: f64,
    pub turn_angle_rad: f64,
    /// Integration step for velocity commands, seconds.
    pub velocity_dt_s: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            forward_step_m: 0.25,
            turn_angle_rad: 15f64.to_radians(),
            velocity_dt_s: 0.02,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionOutcome {
    pub pose: Pose,
    /// Euclidean distance travelled, metres.
    pub distance_m: f64,
    /// A translation was cut short by an obstacle.
    pub collided: bool,
    /// The command was STOP.
    pub stopped: bool,
    /// Positions passed through, start excluded, end included: the end of every straight
    /// piece (waypoints, primitive) or integration step (velocity).
    pub path: Vec<Point2>,
}

impl Scene {
    /// Applies one command to a robot at `pose`.
    pub fn apply_motion(&self, pose: Pose, motion: &Motion, cfg: &MotionConfig) -> MotionOutcome {
        let mut out = MotionOutcome {
            pose,
            distance_m: 0.0,
            collided: false,
            stopped: false,
            path: Vec::new(),
        };
        match motion {
            Motion::Discrete(DiscreteAction::Stop) => out.stopped = true,
            Motion::Discrete(DiscreteAction::MoveForward) => {
                self.translate(&mut out, cfg.forward_step_m, cfg);
            }
            Motion::Discrete(DiscreteAction::TurnLeft) => {
                out.pose.yaw = wrap_angle(out.pose.yaw + cfg.turn_angle_rad);
            }
            Motion::Discrete(DiscreteAction::TurnRight) => {
                out.pose.yaw = wrap_angle(out.pose.yaw - cfg.turn_angle_rad);
            }
            Motion::Velocity {
                linear_mps,
                angular_radps,
                valid_for_s,
            } => {
                let total = if valid_for_s.is_finite() {
                    valid_for_s.clamp(0.0, 60.0)
                } else {
                    0.0
                };
                let (v, w) = (finite_or_zero(*linear_mps), finite_or_zero(*angular_radps));
                let dt = cfg.velocity_dt_s.max(1e-3);
                let mut t = 0.0;
                while t < total - 1e-12 {
                    let step = dt.min(total - t);
                    // Midpoint heading for the translation of this step.
                    let yaw_mid = out.pose.yaw + w * step / 2.0;
                    if !out.collided && v != 0.0 {
                        let yaw = out.pose.yaw;
                        out.pose.yaw = yaw_mid;
                        self.translate(&mut out, v * step, cfg);
                        out.pose.yaw = yaw;
                    }
                    out.pose.yaw = wrap_angle(out.pose.yaw + w * step);
                    t += step;
                }
            }
            Motion::Primitive {
                rotate_rad,
                advance_m,
            } => {
                out.pose.yaw = wrap_angle(out.pose.yaw + finite_or_zero(*rotate_rad));
                self.translate(&mut out, finite_or_zero(*advance_m), cfg);
            }
            Motion::Waypoints(poses) => {
                for target in poses {
                    let d = out.pose.position().distance(target.position());
                    if d > 1e-6 {
                        out.pose.yaw = (target.y - out.pose.y).atan2(target.x - out.pose.x);
                        self.translate(&mut out, d, cfg);
                        if out.collided {
                            break;
                        }
                    }
                    if target.yaw.is_finite() {
                        out.pose.yaw = wrap_angle(target.yaw);
                    }
                }
            }
        }
        out
    }

    /// Moves along the current heading by `dist` (negative backs up), stopping just before
    /// the first cell that is not navigable.
    fn translate(&self, out: &mut MotionOutcome, dist: f64, _cfg: &MotionConfig) {
        if dist == 0.0 || !dist.is_finite() {
            return;
        }
        let (s, c) = out.pose.yaw.sin_cos();
        let sign = dist.signum();
        let start = out.pose.position();
        let toward = Point2::new(start.x + sign * c, start.y + sign * s);
        let free = self.grid.free_travel(start, toward, dist.abs());
        if free < dist.abs() {
            out.collided = true;
        }
        out.pose.x = start.x + sign * c * free;
        out.pose.y = start.y + sign * s * free;
        out.distance_m += free;
        if free > 0.0 {
            out.path.push(out.pose.position());
        }
    }
}

fn finite_or_zero(v: f64) -> f64 {
    if v.is_finite() { v } else { 0.0 }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::scene::{SceneConfig, ScenePlan};

    fn room() -> Scene {
        ScenePlan::empty_room("office", 6.0, 4.0).build(0, &SceneConfig::default())
    }

    #[test]
    fn forward_steps_stop_at_the_wall_with_the_robot_radius() {
        let scene = room();
        let cfg = MotionConfig::default();
        let mut pose = Pose::new(4.0, 2.0, 0.0);
        let fwd = Motion::Discrete(DiscreteAction::MoveForward);
        let first = scene.apply_motion(pose, &fwd, &cfg);
        assert!((first.pose.x - 4.25).abs() < 1e-9 && !first.collided);
        let mut collided = false;
        for _ in 0..20 {
            let o = scene.apply_motion(pose, &fwd, &cfg);
            pose = o.pose;
            collided |= o.collided;
        }
        assert!(collided);
        // Wall inner face at 5.95, robot radius 0.18 (+ half a cell of margin).
        assert!(
            pose.x < 5.95 - 0.18 && pose.x > 5.95 - 0.18 - 0.1,
            "x {}",
            pose.x
        );
    }

    #[test]
    fn turns_velocity_primitive_and_waypoints() {
        let scene = room();
        let cfg = MotionConfig::default();
        let p = Pose::new(2.0, 2.0, 0.0);
        let l = scene.apply_motion(p, &Motion::Discrete(DiscreteAction::TurnLeft), &cfg);
        assert!((l.pose.yaw - 15f64.to_radians()).abs() < 1e-9 && l.pose.x == 2.0);
        // Quarter circle: v = 0.5, w = π/4 for 2 s → radius 0.637 m.
        let v = scene.apply_motion(
            p,
            &Motion::Velocity {
                linear_mps: 0.5,
                angular_radps: std::f64::consts::FRAC_PI_4,
                valid_for_s: 2.0,
            },
            &cfg,
        );
        let r = 0.5 / std::f64::consts::FRAC_PI_4;
        assert!(
            (v.pose.x - (2.0 + r)).abs() < 0.01 && (v.pose.y - (2.0 + r)).abs() < 0.01,
            "{:?}",
            v.pose
        );
        assert!((v.pose.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        let pr = scene.apply_motion(
            p,
            &Motion::Primitive {
                rotate_rad: std::f64::consts::FRAC_PI_2,
                advance_m: 1.0,
            },
            &cfg,
        );
        assert!((pr.pose.y - 3.0).abs() < 1e-9 && (pr.pose.x - 2.0).abs() < 1e-9);
        // Advancing into the wall is cut short.
        let pr2 = scene.apply_motion(
            p,
            &Motion::Primitive {
                rotate_rad: std::f64::consts::FRAC_PI_2,
                advance_m: 5.0,
            },
            &cfg,
        );
        assert!(pr2.collided && pr2.pose.y < 3.95 - 0.18);
        let wp = scene.apply_motion(
            p,
            &Motion::Waypoints(vec![Pose::new(3.0, 2.0, 0.0), Pose::new(3.0, 3.0, 1.0)]),
            &cfg,
        );
        assert!(
            (wp.pose.x - 3.0).abs() < 1e-9
                && (wp.pose.y - 3.0).abs() < 1e-9
                && (wp.pose.yaw - 1.0).abs() < 1e-9
        );
        assert!((wp.distance_m - 2.0).abs() < 1e-9);
        let stop = scene.apply_motion(p, &Motion::Discrete(DiscreteAction::Stop), &cfg);
        assert!(stop.stopped && stop.pose == p);
    }
}
