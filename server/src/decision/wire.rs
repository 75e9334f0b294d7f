//! The decision's wire conversions: commands, stage usage, the `Decision` record.
use super::{AppliedTarget, DecisionInput, DecisionOutput};
use crate::language_action::LanguageAction;
use crate::model::{self, Stage};
use crate::robot_action::{self};
use lavira_proto::v1 as pb;

pub fn to_pb_command(cmd: &robot_action::Command, reason: &str) -> pb::Command {
    use pb::command::Body;
    let (kind, body) = match cmd {
        robot_action::Command::Discrete { action } => {
            let a = match action {
                robot_action::DiscreteAction::Forward => pb::DiscreteAction::MoveForward,
                robot_action::DiscreteAction::TurnLeft => pb::DiscreteAction::TurnLeft,
                robot_action::DiscreteAction::TurnRight => pb::DiscreteAction::TurnRight,
                robot_action::DiscreteAction::Stop => pb::DiscreteAction::Stop,
            };
            let kind = if a == pb::DiscreteAction::Stop {
                pb::CommandKind::Stop
            } else {
                pb::CommandKind::Move
            };
            (kind, Some(Body::Discrete(a as i32)))
        }
        robot_action::Command::Velocity {
            linear,
            angular,
            valid_for,
        } => (
            pb::CommandKind::Move,
            Some(Body::Velocity(pb::VelocityCommand {
                linear_mps: *linear,
                angular_radps: *angular,
                valid_for_s: *valid_for,
            })),
        ),
        robot_action::Command::Waypoints { poses, target } => (
            pb::CommandKind::Move,
            Some(Body::Waypoints(pb::WaypointsCommand {
                poses: poses
                    .iter()
                    .map(|p| pb::Pose {
                        x: p.x,
                        y: p.y,
                        yaw: p.yaw,
                    })
                    .collect(),
                target: Some(pb::Pose {
                    x: target[0],
                    y: target[1],
                    yaw: 0.0,
                }),
            })),
        ),
        robot_action::Command::Primitive { rotate, advance } => (
            pb::CommandKind::Move,
            Some(Body::Primitive(pb::PrimitiveCommand {
                rotate_rad: *rotate,
                advance_m: *advance,
            })),
        ),
        robot_action::Command::Hold => (pb::CommandKind::Hold, None),
        robot_action::Command::Stop => (
            pb::CommandKind::Stop,
            Some(Body::Discrete(pb::DiscreteAction::Stop as i32)),
        ),
    };
    pb::Command {
        kind: kind as i32,
        body,
        reason: reason.to_string(),
    }
}

pub fn stop_command(reason: &str) -> pb::Command {
    to_pb_command(&robot_action::Command::Stop, reason)
}

pub fn hold_command(reason: &str) -> pb::Command {
    to_pb_command(&robot_action::Command::Hold, reason)
}

pub(super) fn stage_usage(
    stage: Stage,
    profile: &str,
    model: &str,
    calls: &[model::CallOutcome],
) -> Vec<pb::StageUsage> {
    calls
        .iter()
        .map(|c| pb::StageUsage {
            stage: pb_stage(stage).into(),
            profile: profile.into(),
            model: c
                .response_model
                .clone()
                .unwrap_or_else(|| model.to_string()),
            input_tokens: c.usage.input_tokens,
            cached_input_tokens: c.usage.cached_input_tokens,
            output_tokens: c.usage.output_tokens,
            // Unknown stays unknown (ARCHITECTURE.md §3, usage).
            cost_usd: c.cost.map(|x| x.usd()),
            cache_hit: c.cache_hit,
            latency_ms: c.latency.as_secs_f64() * 1000.0,
            attempts: c.attempts,
        })
        .collect()
}

/// The decision's times the record carries.
pub struct DecisionTimes {
    /// When the decision was applied, unix seconds (the service's clock).
    pub at_unix_s: f64,
    pub robot_ms: f64,
    pub server_ms: f64,
}

/// The wire form of a decision, as the trace and the answer carry it.
pub fn decision_record(
    input: &DecisionInput,
    out: &DecisionOutput,
    applied: &AppliedTarget,
    path: &[[f64; 2]],
    waypoint_id: Option<u32>,
    times: DecisionTimes,
    look_around_trace: Option<serde_json::Value>,
) -> pb::Decision {
    let to_p2 = |p: [f64; 2]| pb::Point2 { x: p[0], y: p[1] };
    let mut details = out.details.clone();
    details["server_ms_excluding_models"] = serde_json::json!(times.server_ms);
    details["look_around_turns"] = serde_json::json!(input.look_around_turns);
    if let Some(trace) = look_around_trace {
        details["look_around"] = trace;
    }
    details["views"] = serde_json::json!(
        input
            .views
            .iter()
            .map(|v| serde_json::json!({
                "direction": v.direction,
                "camera": v.spec.name,
                "heading": v.heading(),
                "pose": [v.pose.x, v.pose.y, v.pose.yaw],
                "step": v.step,
            }))
            .collect::<Vec<_>>()
    );
    pb::Decision {
        index: input.index,
        time_unix_s: times.at_unix_s,
        pose: Some(pb::Pose {
            x: input.pose.x,
            y: input.pose.y,
            yaw: input.pose.yaw,
        }),
        step: input.step,
        views: input.views.iter().map(|v| v.direction.clone()).collect(),
        action: pb_action(&out.language.action).into(),
        direction: match &out.language.action {
            LanguageAction::Navigate { direction } => direction.clone(),
            _ => String::new(),
        },
        backtrack_waypoint: match &out.language.action {
            LanguageAction::Backtrack { waypoint_id } => Some(*waypoint_id),
            _ => None,
        },
        progress: out.language.progress.clone(),
        reasoning: out.language.reasoning.clone(),
        bbox: out.pixel_box.map(|b| pb::BoundingBox {
            x1: b.x1,
            y1: b.y1,
            x2: b.x2,
            y2: b.y2,
        }),
        target_description: applied.description.clone(),
        pixel: applied.pixel.map(to_p2),
        pixel_depth_m: applied.depth,
        target: applied.target.map(to_p2),
        path: path.iter().map(|p| to_p2(*p)).collect(),
        fallbacks: out.fallbacks.clone(),
        usage: out.usage.clone(),
        language_ms: out.language_ms,
        vision_ms: out.vision_ms,
        robot_ms: times.robot_ms,
        details_json: details.to_string(),
        waypoint_id,
    }
}

/// The trace's form of the planner's action.
fn pb_action(l: &LanguageAction) -> pb::DecisionAction {
    match l {
        LanguageAction::Navigate { .. } => pb::DecisionAction::Navigate,
        LanguageAction::Backtrack { .. } => pb::DecisionAction::Backtrack,
        LanguageAction::Stop => pb::DecisionAction::Stop,
    }
}

/// The trace's form of a model stage.
pub fn pb_stage(s: Stage) -> pb::Stage {
    match s {
        Stage::LanguageAction => pb::Stage::LanguageAction,
        Stage::VisionAction => pb::Stage::VisionAction,
    }
}
