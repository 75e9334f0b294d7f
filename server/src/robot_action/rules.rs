//! Episode-level rules for one target (ARCHITECTURE.md §4, "target rules").
//!
//! A target is reached within `reach_distance`; it times out after `timeout_steps`
//! low-level commands; a translation that moved less than `collision_min_move` (scaled to
//! the intended advance; 0.2 m of a 0.25 m FORWARD) marks collision cells ahead; if
//! translations stop bringing the robot closer for `stuck_steps` commands, a recovery
//! (back off where the form can, turn in place) runs, and after `max_recoveries` the
//! target is given up as stuck — unless `give_up_when_stuck` is off, when only the timeout
//! ends it (the LaViRA authors' code has no stuck rule: a 30-step timeout and collision
//! marks). Every ending is a [`TargetOutcome`]: ask for the next
//! decision.

use serde::{Deserialize, Serialize};

use super::controller::{Command, CommandForm, ControllerConfig, DiscreteAction};
use super::geometry::Pose2;

/// Rule parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RulesConfig {
    /// Target reached within this distance (m).
    pub reach_distance: f64,
    /// Target abandoned after this many low-level commands.
    pub timeout_steps: u32,
    /// A FORWARD that moved less than this (m) hit something.
    pub collision_min_move: f64,
    /// Collision patch: from/to this far ahead of the robot (m)…
    pub collision_ahead: (f64, f64),
    /// …and this far to each side (m).
    pub collision_half_width: f64,
    /// Progress of less than this (m) does not count.
    pub progress_epsilon: f64,
    /// Translations without progress before a recovery.
    pub stuck_steps: u32,
    /// Recoveries before giving up.
    pub max_recoveries: u32,
    /// End a target as [`TargetOutcome::Stuck`] once its recoveries are spent; when false
    /// it keeps following the plan until reached or timed out. Snapshots written before
    /// this field load with the default (true, the earlier behaviour).
    pub give_up_when_stuck: bool,
    /// Back-off distance of a recovery (m).
    pub backoff_distance: f64,
    /// Turn of a recovery (rad, CCW).
    pub recovery_turn: f64,
}

impl Default for RulesConfig {
    fn default() -> Self {
        Self {
            reach_distance: 0.75,
            timeout_steps: 30,
            collision_min_move: 0.2,
            collision_ahead: (0.2, 0.3),
            collision_half_width: 0.1,
            progress_epsilon: 0.05,
            stuck_steps: 6,
            max_recoveries: 1,
            give_up_when_stuck: true,
            backoff_distance: 0.25,
            recovery_turn: 90f64.to_radians(),
        }
    }
}

/// Where a target came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetSource {
    /// A Vision Action box with NAVIGATE.
    Vision,
    /// A Vision Action box with STOP: stop the episode once reached or timed out.
    VisionStop,
    /// A visited waypoint (Language Action backtrack).
    Backtrack,
}

/// Why a target ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetOutcome {
    /// Within the reach distance.
    Reached,
    /// Unreachable, and the robot got to the nearest reachable cell.
    ClosestReached,
    /// Too many low-level steps.
    TimedOut,
    /// No progress even after recovery.
    Stuck,
}

/// The tracker's state for the current target (serialisable).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetTracker {
    /// The target (world x, y).
    pub point: [f64; 2],
    /// Its source.
    pub source: TargetSource,
    /// Low-level commands issued for it.
    pub steps: u32,
    /// Best distance to it so far (m; geodesic when known).
    pub best_distance: f64,
    /// Translations without progress since the last improvement.
    pub no_progress: u32,
    /// Recoveries run.
    pub recoveries: u32,
    /// Pending recovery commands.
    pub recovery: Vec<Command>,
    /// Collision marks made.
    pub collisions: u32,
}

/// Where the robot stands relative to its target at an observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Straight-line distance to the target (m).
    pub euclid: f64,
    /// Distance along the plan (geodesic, m).
    pub distance: f64,
    /// The target is unreachable and the robot is at the nearest reachable cell.
    pub closest: bool,
    /// The previous command asked the robot to translate.
    pub last_was_translation: bool,
}

impl Progress {
    /// Bundles the fields.
    pub fn new(euclid: f64, distance: f64, closest: bool, last_was_translation: bool) -> Self {
        Self {
            euclid,
            distance,
            closest,
            last_was_translation,
        }
    }
}

/// What the tracker decides before a command is produced.
#[derive(Debug, Clone, PartialEq)]
pub enum RuleDecision {
    /// Keep following the plan.
    Continue,
    /// Emit this recovery command instead of following the plan.
    Recover(Command),
    /// The target ended.
    End(TargetOutcome),
}

impl TargetTracker {
    /// A fresh tracker.
    pub fn new(point: [f64; 2], source: TargetSource) -> Self {
        Self {
            point,
            source,
            steps: 0,
            best_distance: f64::INFINITY,
            no_progress: 0,
            recoveries: 0,
            recovery: Vec::new(),
            collisions: 0,
        }
    }

    /// Whether the last command `prev` from `prev_pose` to `pose` was blocked (a
    /// translation that moved much less than intended).
    pub fn blocked_move(
        config: &RulesConfig,
        controller: &ControllerConfig,
        prev: &Command,
        prev_pose: &Pose2,
        pose: &Pose2,
    ) -> bool {
        let intended = prev.intended_advance(controller);
        if intended < 0.05 {
            return false;
        }
        let moved = prev_pose.distance_to([pose.x, pose.y]);
        let ratio = config.collision_min_move / controller.forward_step.max(1e-6);
        moved < intended * ratio
    }

    /// Applies the rules at a new observation.
    pub fn decide(
        &mut self,
        config: &RulesConfig,
        controller: &ControllerConfig,
        form: CommandForm,
        progress: &Progress,
    ) -> RuleDecision {
        let Progress {
            euclid,
            distance,
            closest,
            last_was_translation,
        } = *progress;
        if euclid <= config.reach_distance {
            return RuleDecision::End(TargetOutcome::Reached);
        }
        if closest {
            return RuleDecision::End(TargetOutcome::ClosestReached);
        }
        if self.steps >= config.timeout_steps {
            return RuleDecision::End(TargetOutcome::TimedOut);
        }
        if !self.recovery.is_empty() {
            let cmd = self.recovery.remove(0);
            return RuleDecision::Recover(cmd);
        }
        if distance < self.best_distance - config.progress_epsilon
            || !self.best_distance.is_finite()
        {
            self.best_distance = distance;
            self.no_progress = 0;
        } else if last_was_translation {
            self.no_progress += 1;
        }
        if self.no_progress >= config.stuck_steps {
            if self.recoveries >= config.max_recoveries {
                if config.give_up_when_stuck {
                    return RuleDecision::End(TargetOutcome::Stuck);
                }
                // Recoveries spent and giving up is off: follow the plan; the timeout
                // ends the target.
                return RuleDecision::Continue;
            }
            self.recoveries += 1;
            self.no_progress = 0;
            self.best_distance = f64::INFINITY;
            self.recovery = recovery_commands(config, controller, form);
            if !self.recovery.is_empty() {
                let cmd = self.recovery.remove(0);
                return RuleDecision::Recover(cmd);
            }
        }
        RuleDecision::Continue
    }
}

/// The recovery sequence of a form: back off where possible, then turn in place. For the
/// waypoints form these are primitives; [`super::RobotAction`] renders them as waypoints.
pub fn recovery_commands(
    config: &RulesConfig,
    controller: &ControllerConfig,
    form: CommandForm,
) -> Vec<Command> {
    let turn = config.recovery_turn;
    match form {
        CommandForm::Discrete => {
            // VLN-CE has no backward action: turn in place only.
            let n = (turn.abs() / controller.turn_angle.max(1e-3))
                .round()
                .max(1.0) as usize;
            let action = if turn >= 0.0 {
                DiscreteAction::TurnLeft
            } else {
                DiscreteAction::TurnRight
            };
            vec![Command::Discrete { action }; n]
        }
        CommandForm::Velocity => {
            let dt = controller.control_period.max(1e-3);
            let back_speed = (config.backoff_distance / dt).min(controller.max_linear);
            let mut out = Vec::new();
            let mut left = config.backoff_distance;
            while left > 1e-6 {
                out.push(Command::Velocity {
                    linear: -back_speed,
                    angular: 0.0,
                    valid_for: (left / back_speed).min(dt),
                });
                left -= back_speed * dt;
            }
            let w = controller.max_angular.max(1e-3);
            out.push(Command::Velocity {
                linear: 0.0,
                angular: w * turn.signum(),
                valid_for: turn.abs() / w,
            });
            out
        }
        CommandForm::Primitive | CommandForm::Waypoints => vec![
            Command::Primitive {
                rotate: 0.0,
                advance: -config.backoff_distance,
            },
            Command::Primitive {
                rotate: turn,
                advance: 0.0,
            },
        ],
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn cfgs() -> (RulesConfig, ControllerConfig) {
        (RulesConfig::default(), ControllerConfig::default())
    }

    #[test]
    fn reached_and_timeout() {
        let (r, c) = cfgs();
        let mut t = TargetTracker::new([1.0, 0.0], TargetSource::Vision);
        assert_eq!(
            t.decide(
                &r,
                &c,
                CommandForm::Discrete,
                &Progress::new(0.7, 0.7, false, false)
            ),
            RuleDecision::End(TargetOutcome::Reached)
        );
        t.steps = 30;
        assert_eq!(
            t.decide(
                &r,
                &c,
                CommandForm::Discrete,
                &Progress::new(3.0, 3.0, false, false)
            ),
            RuleDecision::End(TargetOutcome::TimedOut)
        );
    }

    #[test]
    fn stuck_runs_one_recovery_then_gives_up() {
        let (r, c) = cfgs();
        let mut t = TargetTracker::new([5.0, 0.0], TargetSource::Vision);
        let mut recovered = 0;
        let mut outcome = None;
        for _ in 0..29 {
            match t.decide(
                &r,
                &c,
                CommandForm::Discrete,
                &Progress::new(5.0, 5.0, false, true),
            ) {
                RuleDecision::Recover(cmd) => {
                    assert!(matches!(
                        cmd,
                        Command::Discrete {
                            action: DiscreteAction::TurnLeft
                        }
                    ));
                    recovered += 1;
                }
                RuleDecision::End(o) => {
                    outcome = Some(o);
                    break;
                }
                RuleDecision::Continue => {}
            }
            t.steps += 1;
        }
        assert_eq!(recovered, 6); // 90° in 15° turns
        assert_eq!(outcome, Some(TargetOutcome::Stuck));
        assert!(
            t.steps < r.timeout_steps,
            "ended by the timeout, not the stuck rule"
        );
    }

    #[test]
    fn without_giving_up_a_stuck_target_recovers_then_times_out() {
        let (mut r, c) = cfgs();
        r.give_up_when_stuck = false;
        let mut t = TargetTracker::new([5.0, 0.0], TargetSource::Vision);
        let mut recovered = 0;
        let mut outcome = None;
        for _ in 0..40 {
            match t.decide(
                &r,
                &c,
                CommandForm::Discrete,
                &Progress::new(5.0, 5.0, false, true),
            ) {
                RuleDecision::Recover(_) => recovered += 1,
                RuleDecision::End(o) => {
                    outcome = Some(o);
                    break;
                }
                RuleDecision::Continue => {}
            }
            t.steps += 1;
        }
        // The same recovery as with giving up on (90° in 15° turns), then the timeout.
        assert_eq!(recovered, 6);
        assert_eq!(outcome, Some(TargetOutcome::TimedOut));
        assert_eq!(t.steps, r.timeout_steps);
    }

    #[test]
    fn rules_of_an_older_snapshot_give_up_when_stuck() {
        let mut old = serde_json::to_value(RulesConfig::default()).unwrap();
        old.as_object_mut().unwrap().remove("give_up_when_stuck");
        let back: RulesConfig = serde_json::from_value(old).unwrap();
        assert!(back.give_up_when_stuck);
        assert_eq!(back, RulesConfig::default());
    }

    #[test]
    fn progress_resets_stuck_and_turns_do_not_count() {
        let (r, c) = cfgs();
        let mut t = TargetTracker::new([5.0, 0.0], TargetSource::Vision);
        for k in 0..20 {
            // Turning (no translation) for a long time is not being stuck.
            let d = t.decide(
                &r,
                &c,
                CommandForm::Discrete,
                &Progress::new(5.0, 5.0, false, false),
            );
            assert_eq!(d, RuleDecision::Continue, "step {k}");
        }
        for k in 0..20 {
            let dist = 5.0 - 0.1 * f64::from(k);
            let d = t.decide(
                &r,
                &c,
                CommandForm::Discrete,
                &Progress::new(dist, dist, false, true),
            );
            assert_eq!(d, RuleDecision::Continue);
        }
    }

    #[test]
    fn blocked_forward_is_a_collision() {
        let (r, c) = cfgs();
        let fwd = Command::Discrete {
            action: DiscreteAction::Forward,
        };
        let a = Pose2::new(0.0, 0.0, 0.0);
        assert!(TargetTracker::blocked_move(
            &r,
            &c,
            &fwd,
            &a,
            &Pose2::new(0.1, 0.0, 0.0)
        ));
        assert!(!TargetTracker::blocked_move(
            &r,
            &c,
            &fwd,
            &a,
            &Pose2::new(0.24, 0.0, 0.0)
        ));
        let turn = Command::Discrete {
            action: DiscreteAction::TurnLeft,
        };
        assert!(!TargetTracker::blocked_move(&r, &c, &turn, &a, &a));
        let vel = Command::Velocity {
            linear: 0.4,
            angular: 0.0,
            valid_for: 0.5,
        };
        assert!(TargetTracker::blocked_move(
            &r,
            &c,
            &vel,
            &a,
            &Pose2::new(0.05, 0.0, 0.0)
        ));
    }

    #[test]
    fn velocity_recovery_backs_off_then_turns() {
        let (r, c) = cfgs();
        let cmds = recovery_commands(&r, &c, CommandForm::Velocity);
        let back: f64 = cmds
            .iter()
            .map(|c| match c {
                Command::Velocity {
                    linear, valid_for, ..
                } => linear * valid_for,
                _ => 0.0,
            })
            .sum();
        assert!((back + 0.25).abs() < 1e-9);
        let turned: f64 = cmds
            .iter()
            .map(|c| match c {
                Command::Velocity {
                    angular, valid_for, ..
                } => angular * valid_for,
                _ => 0.0,
            })
            .sum();
        assert!((turned - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }
}
