//! Robot Action: the deterministic bottom stage of LaViRA (ARCHITECTURE.md §2, the flow;
//! §4, its parameters and command forms). Pure library code, no I/O, no async.
//!
//! Modules:
//! - [`geometry`]: [`Intrinsics`], [`CameraModel`], [`Pose2`], [`DepthImage`],
//!   [`BoundingBox`], [`PixelSelection`]; unproject/project; depth at a pixel (median of a
//!   3/5/7/9 window, range-limit fallback).
//! - [`mapping`]: [`OccupancyMap`] from posed depth views (obstacle/explored/collision/
//!   visited layers, dilation, speck removal, growth/recentring, compact snapshots).
//! - [`fmm`]: [`FmmSolver`], first- and second-order Fast Marching with early stop; its
//!   `command` module is the `lavira-server fmm` diagnostics command.
//! - [`planner`]: [`Planner`] → [`Plan`] (path, short-term goal, reachability).
//! - [`controller`]: [`Command`] in the four forms of [`CommandForm`].
//! - [`rules`]: [`TargetTracker`]: reached / timeout / stuck-with-recovery / collisions.
//!
//! The episode orchestration drives one [`RobotAction`] per episode:
//! 1. [`RobotAction::project_target`] turns a Vision Action box into a world point on the
//!    floor (pulled back toward the robot onto a free cell);
//! 2. [`RobotAction::set_target`] makes it the current target;
//! 3. [`RobotAction::observe`] on every observation updates the map, applies the rules
//!    and replans, returning a [`StepOutput`]: the command for the robot and the target
//!    status. [`TargetStatus::Ended`] means "ask for the next decision" (the command is
//!    then [`Command::Hold`], or [`Command::Stop`] for a `VisionStop` target);
//! 4. [`RobotAction::stop`] when the Language Action says stop.
//!
//! [`RobotAction::snapshot`] / [`RobotAction::restore`] persist the state across a server
//! restart (serde + the map's deflated layer bytes, a few KB).
//!
//! Memory per episode: the map keeps 3 bytes per cell (layers, planning mask, scratch):
//! 0.7 MB at the default 480 × 480; per-camera ray tables cache 16 bytes per sampled pixel
//! (≈1.2 MB for four views sampled at 160 × 120); the planner's buffers take up to 9 bytes
//! per marched cell (≈2.1 MB when the whole 480² map is marched, far less for the usual
//! local window). Only the map layers are persisted.

pub mod controller;
pub mod fmm;
pub mod geometry;
pub mod mapping;
pub mod planner;
pub mod rules;

pub use controller::{Command, CommandForm, ControllerConfig, DiscreteAction};
#[cfg(feature = "fmm-cli")]
pub use fmm::command::{FmmArgs, run_fmm_command};
pub use fmm::{EarlyStop, FmmOptions, FmmOrder, FmmSolver};
pub use geometry::{
    BoundingBox, CameraModel, DepthImage, DepthSemantics, GeometryError, Intrinsics,
    PixelSelection, Pose2,
};
pub use mapping::{MapConfig, MapError, OccupancyMap};
pub use planner::{Plan, PlanError, Planner, PlannerConfig};
pub use rules::{RulesConfig, TargetOutcome, TargetSource, TargetTracker};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use rules::RuleDecision;

/// Every Robot Action parameter, with the defaults of ARCHITECTURE.md §4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RobotActionConfig {
    /// Command form of the episode.
    pub form: CommandForm,
    /// Target pixel of a box.
    pub pixel_selection: PixelSelection,
    /// Pull-back step toward the robot when the target cell is blocked (m).
    pub pull_back_step: f64,
    /// Mapping.
    pub map: MapConfig,
    /// Planning.
    pub planner: PlannerConfig,
    /// Command forms.
    pub controller: ControllerConfig,
    /// Episode rules.
    pub rules: RulesConfig,
}

impl Default for RobotActionConfig {
    fn default() -> Self {
        Self {
            form: CommandForm::default(),
            pixel_selection: PixelSelection::default(),
            pull_back_step: 0.1,
            map: MapConfig::default(),
            planner: PlannerConfig::default(),
            controller: ControllerConfig::default(),
            rules: RulesConfig::default(),
        }
    }
}

impl RobotActionConfig {
    /// Defaults with the given form.
    pub fn with_form(form: CommandForm) -> Self {
        Self {
            form,
            ..Self::default()
        }
    }
}

/// Robot Action errors (bad input; never a corrupted episode).
#[derive(Debug, Error, PartialEq)]
pub enum RobotActionError {
    /// Camera or image problem.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// Map problem.
    #[error(transparent)]
    Map(#[from] MapError),
    /// Planning problem.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// A pose or point is not finite.
    #[error("{0} is not finite")]
    NotFinite(&'static str),
}

/// A box projected to the floor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProjectedTarget {
    /// The floor point to go to (world x, y), after any pull-back.
    pub world: [f64; 2],
    /// The floor point before pull-back.
    pub raw_world: [f64; 2],
    /// Pixel used (continuous coordinates).
    pub pixel: [f64; 2],
    /// Depth used (m).
    pub depth: f64,
    /// Whether the depth is the range-limit fallback.
    pub range_fallback: bool,
    /// Whether the point was pulled back toward the robot onto a free cell.
    pub pulled_back: bool,
    /// Whether `world` is on a free cell (false: none found on the ray).
    pub free: bool,
}

/// State of the current target after an observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum TargetStatus {
    /// No target set: waiting for a decision.
    NoTarget,
    /// Moving toward the target.
    Active {
        /// Low-level commands issued for it (including this one).
        steps: u32,
        /// Geodesic distance left (m).
        distance: f64,
        /// Whether the target itself is reachable on the current map.
        reachable: bool,
        /// Whether this command is part of a recovery.
        recovering: bool,
    },
    /// The target ended: ask for the next decision.
    Ended {
        /// Why.
        outcome: TargetOutcome,
        /// Whether the episode should stop (a `VisionStop` target).
        stop_episode: bool,
    },
    /// The episode was stopped.
    Stopped,
}

/// Result of one observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepOutput {
    /// Command for the robot.
    pub command: Command,
    /// Target status.
    pub target_status: TargetStatus,
    /// The plan used, if any (for pictures and diagnostics).
    pub plan: Option<Plan>,
    /// Collision cells marked at this observation.
    pub collision_cells: usize,
}

/// Serialisable state of a [`RobotAction`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotActionSnapshot {
    /// Parameters.
    pub config: RobotActionConfig,
    /// Map snapshot ([`OccupancyMap::to_bytes`]).
    pub map: Option<Vec<u8>>,
    /// Current target.
    pub target: Option<TargetTracker>,
    /// Pose at the last observation.
    pub last_pose: Option<Pose2>,
    /// Last command issued.
    pub last_command: Option<Command>,
    /// Whether the episode was stopped.
    pub stopped: bool,
}

/// Renders a recovery primitive as a waypoint for robots that only take waypoints.
fn recovery_in_form(form: CommandForm, pose: &Pose2, cmd: Command) -> Command {
    match (form, &cmd) {
        (CommandForm::Waypoints, Command::Primitive { rotate, advance }) => {
            let yaw = geometry::wrap_angle(pose.yaw + rotate);
            let p = Pose2::new(
                pose.x + advance * yaw.cos(),
                pose.y + advance * yaw.sin(),
                yaw,
            );
            Command::Waypoints {
                poses: vec![p],
                target: [p.x, p.y],
            }
        }
        _ => cmd,
    }
}

/// Robot Action state of one episode.
#[derive(Debug, Clone)]
pub struct RobotAction {
    config: RobotActionConfig,
    map: Option<OccupancyMap>,
    planner: Planner,
    target: Option<TargetTracker>,
    last_pose: Option<Pose2>,
    last_command: Option<Command>,
    stopped: bool,
}

fn finite_pose(p: &Pose2) -> bool {
    p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite() && p.x.abs() < 1e6 && p.y.abs() < 1e6
}

impl RobotAction {
    /// A new episode's Robot Action (the map starts at the first observation).
    pub fn new(config: RobotActionConfig) -> Self {
        Self {
            planner: Planner::new(config.planner.clone()),
            config,
            map: None,
            target: None,
            last_pose: None,
            last_command: None,
            stopped: false,
        }
    }

    /// Parameters.
    pub fn config(&self) -> &RobotActionConfig {
        &self.config
    }

    /// The map, once an observation arrived.
    pub fn map(&self) -> Option<&OccupancyMap> {
        self.map.as_ref()
    }

    /// The current target.
    pub fn target(&self) -> Option<&TargetTracker> {
        self.target.as_ref()
    }

    /// Sets the current target (replacing any other).
    pub fn set_target(
        &mut self,
        point: [f64; 2],
        source: TargetSource,
    ) -> Result<(), RobotActionError> {
        if !(point[0].is_finite() && point[1].is_finite()) {
            return Err(RobotActionError::NotFinite("target"));
        }
        self.target = Some(TargetTracker::new(point, source));
        self.stopped = false;
        Ok(())
    }

    /// Clears the target without stopping (e.g. a new Language Action is pending).
    pub fn clear_target(&mut self) {
        self.target = None;
    }

    /// Ends the episode: the Language Action said stop.
    pub fn stop(&mut self) -> Command {
        self.target = None;
        self.stopped = true;
        self.last_command = Some(Command::Stop);
        Command::Stop
    }

    /// Projects a Vision Action box seen by `camera` at `pose` to the floor, pulling it back
    /// toward the robot (along the ray, `pull_back_step`) if its cell is not free.
    pub fn project_target(
        &self,
        camera: &CameraModel,
        pose: &Pose2,
        bbox: &BoundingBox,
        selection: Option<PixelSelection>,
        depth: &DepthImage,
    ) -> Result<ProjectedTarget, RobotActionError> {
        if !finite_pose(pose) {
            return Err(RobotActionError::NotFinite("pose"));
        }
        let sel = selection.unwrap_or(self.config.pixel_selection);
        let pd = geometry::select_pixel(camera, depth, bbox, sel)?;
        let p = camera.unproject(pose, pd.u, pd.v, pd.depth);
        let raw = [p.x, p.y];
        let mut out = ProjectedTarget {
            world: raw,
            raw_world: raw,
            pixel: [pd.u, pd.v],
            depth: pd.depth,
            range_fallback: pd.range_fallback,
            pulled_back: false,
            free: true,
        };
        let Some(map) = &self.map else {
            return Ok(out);
        };
        if map.traversable_at(raw) {
            return Ok(out);
        }
        let from = [pose.x, pose.y];
        let len = pose.distance_to(raw);
        let step = self.config.pull_back_step.max(0.01);
        let mut back = step;
        while back < len {
            let t = (len - back) / len;
            let q = [
                from[0] + t * (raw[0] - from[0]),
                from[1] + t * (raw[1] - from[1]),
            ];
            if map.traversable_at(q) {
                out.world = q;
                out.pulled_back = true;
                return Ok(out);
            }
            back += step;
        }
        out.world = from;
        out.pulled_back = true;
        out.free = false;
        Ok(out)
    }

    /// One observation: map update, rules, replanning, command.
    // Long by design: the Robot Action step in its order (validate, map, rules, replan,
    // command), each stage reading what the previous one decided.
    pub fn observe(
        &mut self,
        pose: &Pose2,
        views: &[(CameraModel, &DepthImage)],
    ) -> Result<StepOutput, RobotActionError> {
        if !finite_pose(pose) {
            return Err(RobotActionError::NotFinite("pose"));
        }
        // Validate every view before touching state, so bad input changes nothing.
        for (k, (cam, img)) in views.iter().enumerate() {
            img.check_for(cam)
                .map_err(|source| MapError::View { view: k, source })?;
        }
        let map = match self.map.as_mut() {
            Some(m) => m,
            None => self.map.insert(OccupancyMap::new(
                self.config.map.clone(),
                [pose.x, pose.y],
            )?),
        };
        map.update(pose, views)?;
        // The trail between observations, from the persisted last pose, so a restored
        // episode marks the same cells as one that never left memory.
        map.mark_visited(self.last_pose.map(|p| [p.x, p.y]), [pose.x, pose.y]);

        let mut collision_cells = 0;
        let mut last_was_translation = false;
        if let (Some(prev), Some(prev_pose)) = (&self.last_command, &self.last_pose) {
            last_was_translation = prev.intended_advance(&self.config.controller) > 0.05
                || matches!(prev, Command::Waypoints { .. });
            if TargetTracker::blocked_move(
                &self.config.rules,
                &self.config.controller,
                prev,
                prev_pose,
                pose,
            ) {
                let r = &self.config.rules;
                collision_cells =
                    map.mark_collision(pose, r.collision_ahead, r.collision_half_width);
                if let Some(t) = self.target.as_mut() {
                    t.collisions += 1;
                }
            }
        }
        self.last_pose = Some(*pose);

        if self.stopped {
            self.last_command = Some(Command::Stop);
            return Ok(StepOutput {
                command: Command::Stop,
                target_status: TargetStatus::Stopped,
                plan: None,
                collision_cells,
            });
        }
        let Some(target) = self.target.as_mut() else {
            self.last_command = Some(Command::Hold);
            return Ok(StepOutput {
                command: Command::Hold,
                target_status: TargetStatus::NoTarget,
                plan: None,
                collision_cells,
            });
        };
        let plan = self.planner.plan(map, pose, target.point)?;
        let euclid = pose.distance_to(target.point);
        let closest =
            !plan.reachable && pose.distance_to(plan.planned_goal) <= map.cell_size() * 2.0;
        let decision = target.decide(
            &self.config.rules,
            &self.config.controller,
            self.config.form,
            &rules::Progress::new(
                euclid,
                plan.geodesic_distance,
                closest,
                last_was_translation,
            ),
        );
        let (command, recovering) = match decision {
            RuleDecision::End(outcome) => {
                let stop_episode = target.source == TargetSource::VisionStop;
                self.target = None;
                let command = if stop_episode {
                    self.stopped = true;
                    Command::Stop
                } else {
                    Command::Hold
                };
                self.last_command = Some(command.clone());
                return Ok(StepOutput {
                    command,
                    target_status: TargetStatus::Ended {
                        outcome,
                        stop_episode,
                    },
                    plan: Some(plan),
                    collision_cells,
                });
            }
            RuleDecision::Recover(cmd) => (recovery_in_form(self.config.form, pose, cmd), true),
            RuleDecision::Continue => {
                let prev_linear = match &self.last_command {
                    Some(Command::Velocity { linear, .. }) => *linear,
                    _ => 0.0,
                };
                (
                    controller::command(
                        self.config.form,
                        &self.config.controller,
                        pose,
                        &plan,
                        map,
                        prev_linear,
                    ),
                    false,
                )
            }
        };
        target.steps += 1;
        let status = TargetStatus::Active {
            steps: target.steps,
            distance: plan.geodesic_distance,
            reachable: plan.reachable,
            recovering,
        };
        self.last_command = Some(command.clone());
        Ok(StepOutput {
            command,
            target_status: status,
            plan: Some(plan),
            collision_cells,
        })
    }

    /// Serialisable state.
    pub fn snapshot(&self) -> Result<RobotActionSnapshot, RobotActionError> {
        Ok(RobotActionSnapshot {
            config: self.config.clone(),
            map: self.map.as_ref().map(OccupancyMap::to_bytes).transpose()?,
            target: self.target.clone(),
            last_pose: self.last_pose,
            last_command: self.last_command.clone(),
            stopped: self.stopped,
        })
    }

    /// Restores a snapshot.
    pub fn restore(snapshot: RobotActionSnapshot) -> Result<Self, RobotActionError> {
        let map = snapshot
            .map
            .as_deref()
            .map(|b| OccupancyMap::from_bytes(snapshot.config.map.clone(), b))
            .transpose()?;
        Ok(Self {
            planner: Planner::new(snapshot.config.planner.clone()),
            config: snapshot.config,
            map,
            target: snapshot.target,
            last_pose: snapshot.last_pose,
            last_command: snapshot.last_command,
            stopped: snapshot.stopped,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn waypoint_robots_get_recoveries_as_waypoints() {
        let pose = Pose2::new(1.0, 2.0, 0.0);
        let back = recovery_in_form(
            CommandForm::Waypoints,
            &pose,
            Command::Primitive {
                rotate: 0.0,
                advance: -0.25,
            },
        );
        let Command::Waypoints { poses, .. } = back else {
            panic!("not waypoints: {back:?}");
        };
        assert!((poses[0].x - 0.75).abs() < 1e-9 && (poses[0].y - 2.0).abs() < 1e-9);
        let turn = recovery_in_form(
            CommandForm::Waypoints,
            &pose,
            Command::Primitive {
                rotate: 1.0,
                advance: 0.0,
            },
        );
        let Command::Waypoints { poses, .. } = turn else {
            panic!("not waypoints");
        };
        assert!((poses[0].yaw - 1.0).abs() < 1e-9);
        // Other forms keep their own recovery commands.
        let prim = Command::Primitive {
            rotate: 0.0,
            advance: -0.25,
        };
        assert_eq!(
            recovery_in_form(CommandForm::Primitive, &pose, prim.clone()),
            prim
        );
    }
}
