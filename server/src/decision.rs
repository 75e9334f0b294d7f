//! The three-stage decision and the per-episode runtime it works on.
//!
//! Every observation updates the map and asks Robot Action for the command. When there is no
//! target (or it was reached, timed out or got stuck) a decision runs: Language Action plans,
//! then for `navigate` Vision Action grounds the plan as a box in the chosen view and Robot
//! Action projects it to a world target; `backtrack` takes a stored waypoint (no vision call);
//! `stop` stops. The model calls run without the episode lock (see `service::observe`), so
//! observations arriving meanwhile still update the map and get a hold command.
use crate::episode_config::{CommandFormKind, DepthKind, EpisodeConfig, ViewSpec};
use crate::language_action::{
    self, BacktrackMode, HistoryEntry, HistoryMode, LanguageAction, LanguageDecision,
    LanguageInput, PromptMessage, PromptPart, Waypoint,
};
pub use crate::look_around::CapturedView;
use crate::model::{
    self, CallContext, ChatRequest, ImagePart, Message, ModelError, ModelLayer, Part,
    ResponseFormat, Role, Stage, StructuredOutcome,
};
use crate::observation::{Pose, RgbEncoding, RgbImage, ViewObservation};
use crate::progress::{self, LastDecision, NoProgress, Shortfall};
use crate::prompts::PromptSet;
use crate::robot_action::{
    self, BoundingBox, CameraModel, CommandForm, ControllerConfig, DepthImage, DepthSemantics,
    Intrinsics, PixelSelection, Pose2, RobotAction, RobotActionConfig, RobotActionSnapshot,
    TargetSource,
};
use crate::vision_action::{self, BoxConvention, BoxFix, VisionAnswer, VisionDecision};
use lavira_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::sync::Arc;
use std::time::Instant;

/// Side of the history thumbnails sent to the planner.
const THUMB_W: u32 = 160;
const THUMB_H: u32 = 120;
/// Waypoints nearer than this to the robot are not offered for backtracking (it is there).
const WAYPOINT_HERE_M: f64 = 0.5;

/// One earlier decision, as kept for the planner's history.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HistoryRecord {
    pub index: u32,
    pub step: u32,
    pub pose: [f64; 3],
    pub action: String,
    pub target_description: String,
    /// JPEG of the front view at that decision, encoded once when it was taken. Persisted
    /// with the decision's row ([`Runtime::attach_thumbnails`]); runtime snapshots from
    /// before that carry it here as base64.
    #[serde(rename = "thumbnail_jpeg_b64", with = "thumbnail_b64", default)]
    pub thumbnail_jpeg: Option<bytes::Bytes>,
}

/// `Option<Bytes>` as an optional base64 string.
mod thumbnail_b64 {
    use base64::Engine as _;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<bytes::Bytes>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(b) => s.serialize_some(&base64::engine::general_purpose::STANDARD.encode(b)),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bytes::Bytes>, D::Error> {
        let text: Option<String> = Option::deserialize(d)?;
        text.map(|t| {
            base64::engine::general_purpose::STANDARD
                .decode(t)
                .map(bytes::Bytes::from)
                .map_err(serde::de::Error::custom)
        })
        .transpose()
    }
}

/// What survives a restart (with the map, stored next to it).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PersistedRuntime {
    robot: RobotActionSnapshot,
    waypoints: Vec<Waypoint>,
    history: Vec<HistoryRecord>,
    visited_targets: Vec<String>,
    trajectory: Vec<[f32; 2]>,
    current_target: Option<[f64; 2]>,
    last_path: Vec<[f64; 2]>,
    #[serde(default)]
    no_progress: Vec<NoProgress>,
    #[serde(default)]
    last_decision: Option<LastDecision>,
    #[serde(default)]
    turn_to: Option<f64>,
    #[serde(default)]
    turn_commands: u32,
    #[serde(default)]
    last_fingerprint: Option<u64>,
}

/// The per-episode runtime.
pub struct Runtime {
    pub robot: RobotAction,
    pub waypoints: Vec<Waypoint>,
    pub history: Vec<HistoryRecord>,
    pub visited_targets: Vec<String>,
    pub trajectory: Vec<[f32; 2]>,
    pub current_target: Option<[f64; 2]>,
    pub last_path: Vec<[f64; 2]>,
    /// A look-around in progress (not persisted: after a restart it starts again).
    pub look_around: Option<crate::look_around::LookAround>,
    /// Decisions that got nowhere, where they were taken.
    pub no_progress: Vec<NoProgress>,
    /// The last decision, until the next one judges whether it got anywhere.
    pub last_decision: Option<LastDecision>,
    /// The world heading an in-place turn before the next decision goes to (a change of
    /// view after decisions without progress), and the turn commands issued for it.
    pub turn_to: Option<f64>,
    pub turn_commands: u32,
    /// [`crate::progress::fingerprint`] of the last decision's requests.
    pub last_fingerprint: Option<u64>,
}

const STATE_MAGIC: &[u8; 4] = b"LVR1";

impl Runtime {
    pub fn new(config: &EpisodeConfig) -> Self {
        Self {
            robot: RobotAction::new(robot_config(config)),
            waypoints: Vec::new(),
            history: Vec::new(),
            visited_targets: Vec::new(),
            trajectory: Vec::new(),
            current_target: None,
            last_path: Vec::new(),
            look_around: None,
            no_progress: Vec::new(),
            last_decision: None,
            turn_to: None,
            turn_commands: 0,
            last_fingerprint: None,
        }
    }

    /// Encodes the runtime: magic, JSON length, JSON, then the map's own compact bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let mut robot = self.robot.snapshot().map_err(|e| e.to_string())?;
        let map = robot.map.take().unwrap_or_default();
        let state = PersistedRuntime {
            robot,
            waypoints: self.waypoints.clone(),
            // The thumbnails are stored once, with their decisions' rows.
            history: self
                .history
                .iter()
                .map(|h| HistoryRecord {
                    thumbnail_jpeg: None,
                    ..h.clone()
                })
                .collect(),
            visited_targets: self.visited_targets.clone(),
            trajectory: self.trajectory.clone(),
            current_target: self.current_target,
            last_path: self.last_path.clone(),
            no_progress: self.no_progress.clone(),
            last_decision: self.last_decision.clone(),
            turn_to: self.turn_to,
            turn_commands: self.turn_commands,
            last_fingerprint: self.last_fingerprint,
        };
        let json = serde_json::to_vec(&state).map_err(|e| e.to_string())?;
        let mut out = Vec::with_capacity(8 + json.len() + map.len());
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&map);
        Ok(out)
    }

    /// Puts back the history thumbnails stored with the decisions (index, JPEG).
    pub fn attach_thumbnails(&mut self, thumbnails: impl IntoIterator<Item = (u32, Vec<u8>)>) {
        for (index, jpeg) in thumbnails {
            if let Some(h) = self.history.iter_mut().find(|h| h.index == index) {
                h.thumbnail_jpeg = Some(bytes::Bytes::from(jpeg));
            }
        }
    }

    pub fn from_bytes(config: &EpisodeConfig, bytes: &[u8]) -> Result<Self, String> {
        if bytes.is_empty() {
            return Ok(Self::new(config));
        }
        if bytes.len() < 8 || &bytes[..4] != STATE_MAGIC {
            return Err("runtime state has an unknown format".into());
        }
        let len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
        let json = bytes.get(8..8 + len).ok_or("runtime state is truncated")?;
        let map = &bytes[8 + len..];
        let mut state: PersistedRuntime =
            serde_json::from_slice(json).map_err(|e| e.to_string())?;
        if !map.is_empty() {
            state.robot.map = Some(map.to_vec());
        }
        let robot = RobotAction::restore(state.robot).map_err(|e| e.to_string())?;
        Ok(Self {
            robot,
            waypoints: state.waypoints,
            history: state.history,
            visited_targets: state.visited_targets,
            trajectory: state.trajectory,
            current_target: state.current_target,
            last_path: state.last_path,
            look_around: None,
            no_progress: state.no_progress,
            last_decision: state.last_decision,
            turn_to: state.turn_to,
            turn_commands: state.turn_commands,
            last_fingerprint: state.last_fingerprint,
        })
    }
}

pub fn camera_model(v: &ViewSpec) -> CameraModel {
    CameraModel {
        intrinsics: Intrinsics::new(v.fx, v.fy, v.cx, v.cy),
        width: v.width,
        height: v.height,
        mount_height: v.mount_height_m,
        mount_offset: [0.0, 0.0],
        yaw_offset: v.yaw_offset_rad,
        pitch: v.pitch_rad,
        depth: match v.depth {
            DepthKind::ZDepth => DepthSemantics::ZDepth,
            DepthKind::RayDistance => DepthSemantics::RayDistance,
        },
        min_depth: v.min_depth_m,
        max_depth: v.max_depth_m,
    }
}

pub fn depth_image(v: &ViewObservation) -> DepthImage {
    DepthImage {
        width: v.depth.width,
        height: v.depth.height,
        data: v.depth.metres.clone(),
    }
}

pub fn robot_config(c: &EpisodeConfig) -> RobotActionConfig {
    let form = match c.command.form {
        CommandFormKind::Discrete => CommandForm::Discrete,
        CommandFormKind::Velocity => CommandForm::Velocity,
        CommandFormKind::Waypoints => CommandForm::Waypoints,
        CommandFormKind::Primitive => CommandForm::Primitive,
    };
    let mut rc = RobotActionConfig::with_form(form);
    rc.pixel_selection = match pb::PixelSelection::try_from(c.ablation.pixel) {
        Ok(pb::PixelSelection::ModelPoint) => PixelSelection::ModelPoint,
        Ok(pb::PixelSelection::BoxMedianDepth) => PixelSelection::BoxMedianDepth,
        _ => PixelSelection::BottomCentre,
    };
    let cc: &mut ControllerConfig = &mut rc.controller;
    cc.forward_step = c.command.forward_step_m;
    cc.turn_angle = c.command.turn_angle_rad;
    cc.max_linear = c.command.max_linear_mps;
    cc.max_angular = c.command.max_angular_radps;
    cc.max_linear_accel = c.command.max_linear_accel_mps2;
    cc.control_period = c.command.control_period_s;
    cc.waypoint_max_spacing = c.command.waypoint_spacing_m;
    cc.max_advance = c.command.max_advance_m;
    rc.map.robot_radius = c.robot_radius_m;
    rc
}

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

/// An image ready for a model: JPEG bytes and size.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelImage {
    pub jpeg: bytes::Bytes,
    pub width: u32,
    pub height: u32,
}

/// The pixels as packed rgb8: borrowed when they arrived raw, decoded otherwise.
fn rgb8(rgb: &RgbImage) -> Result<Cow<'_, [u8]>, String> {
    match rgb.encoding {
        RgbEncoding::Raw => Ok(Cow::Borrowed(&rgb.bytes)),
        _ => rgb.to_rgb8().map(Cow::Owned),
    }
}

/// JPEG for the model, resized so its longest side is at most `max_side`.
pub fn model_image(rgb: &RgbImage, max_side: Option<u32>) -> Result<ModelImage, String> {
    let fits = max_side.is_none_or(|m| rgb.width.max(rgb.height) <= m);
    if rgb.encoding == RgbEncoding::Jpeg && fits {
        return Ok(ModelImage {
            jpeg: bytes::Bytes::from(rgb.bytes.clone()),
            width: rgb.width,
            height: rgb.height,
        });
    }
    let pixels = rgb8(rgb)?;
    match max_side {
        Some(m) if rgb.width.max(rgb.height) > m => {
            let scale = f64::from(m) / f64::from(rgb.width.max(rgb.height));
            let w = ((f64::from(rgb.width) * scale).round() as u32).max(1);
            let h = ((f64::from(rgb.height) * scale).round() as u32).max(1);
            let small = shrink(&pixels, rgb.width, rgb.height, w, h)?;
            encode_jpeg(&small, w, h)
        }
        _ => encode_jpeg(&pixels, rgb.width, rgb.height),
    }
}

/// Resizes packed rgb8 to `w`×`h`: an exact box average when the sides divide evenly (the
/// thumbnails: a few additions per pixel), a triangle filter otherwise.
fn shrink(pixels: &[u8], width: u32, height: u32, w: u32, h: u32) -> Result<Vec<u8>, String> {
    let too_short = || "RGB buffer does not match its size".to_string();
    if pixels.len() < width as usize * height as usize * 3 {
        return Err(too_short());
    }
    if w > 0 && h > 0 && width.is_multiple_of(w) && height.is_multiple_of(h) {
        let (fx, fy) = ((width / w) as usize, (height / h) as usize);
        let (width, w) = (width as usize, w as usize);
        let mut sums = vec![0u32; w * 3];
        let mut out = Vec::with_capacity(w * h as usize * 3);
        for row in pixels
            .chunks_exact(width * 3)
            .collect::<Vec<_>>()
            .chunks_exact(fy)
        {
            sums.iter_mut().for_each(|s| *s = 0);
            for line in row {
                for (sum, block) in sums.chunks_exact_mut(3).zip(line.chunks_exact(fx * 3)) {
                    for px in block.chunks_exact(3) {
                        if let ([sr, sg, sb], [r, g, b]) = (&mut *sum, px) {
                            *sr += u32::from(*r);
                            *sg += u32::from(*g);
                            *sb += u32::from(*b);
                        }
                    }
                }
            }
            let n = (fx * fy) as u32;
            out.extend(sums.iter().map(|s| ((s + n / 2) / n) as u8));
        }
        return Ok(out);
    }
    let img = image::ImageBuffer::<image::Rgb<u8>, &[u8]>::from_raw(width, height, pixels)
        .ok_or_else(too_short)?;
    Ok(image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle).into_raw())
}

/// JPEG at quality 85. `jpeg-encoder` (with its AVX2 path) is several times faster than
/// `image`'s encoder, which dominated the server time of a decision.
fn encode_jpeg(pixels: &[u8], w: u32, h: u32) -> Result<ModelImage, String> {
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| "image too wide for JPEG".to_string())?,
        u16::try_from(h).map_err(|_| "image too tall for JPEG".to_string())?,
    );
    let mut out = Vec::with_capacity((w * h / 4) as usize);
    jpeg_encoder::Encoder::new(&mut out, 85)
        .encode(pixels, w16, h16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(ModelImage {
        jpeg: bytes::Bytes::from(out),
        width: w,
        height: h,
    })
}

/// The small JPEG of a view kept in the planner's history.
pub fn thumbnail(rgb: &RgbImage) -> Option<ModelImage> {
    let pixels = rgb8(rgb).ok()?;
    let small = shrink(&pixels, rgb.width, rgb.height, THUMB_W, THUMB_H).ok()?;
    encode_jpeg(&small, THUMB_W, THUMB_H).ok()
}

/// Runs CPU-heavy image work (JPEG encoding: milliseconds per view) on the blocking pool,
/// so other episodes' requests are not held up behind it on the async workers.
async fn off_runtime<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, String> + Send + 'static,
) -> Result<T, DecisionError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| DecisionError::Internal(format!("image task failed: {e}")))?
        .map_err(DecisionError::Internal)
}

/// Everything a decision needs, captured under the episode lock.
pub struct DecisionInput {
    pub tenant: String,
    pub episode: String,
    pub config: Arc<EpisodeConfig>,
    pub index: u32,
    pub step: u32,
    pub pose: Pose,
    /// One image per offered direction, with the camera and pose it was taken with.
    pub views: Vec<CapturedView>,
    /// Rotation commands of the look-around before this decision (0 without one).
    pub look_around_turns: u32,
    pub history: Vec<HistoryRecord>,
    pub waypoints: Vec<Waypoint>,
    pub visited_targets: Vec<String>,
    /// Directions of `views` tried at this spot without progress, with what stopped them.
    pub tried_here: Vec<(String, String)>,
    /// [`crate::progress::fingerprint`] of this decision's requests.
    pub fingerprint: u64,
}

/// What the model stages produced; applied to the runtime under the lock afterwards.
pub struct DecisionOutput {
    pub language: LanguageDecision,
    pub view: Option<String>,
    pub vision: Option<VisionAnswer>,
    pub pixel_box: Option<vision_action::PixelBox>,
    pub model_point: Option<(f64, f64)>,
    pub fallbacks: Vec<String>,
    pub usage: Vec<pb::StageUsage>,
    pub language_ms: f64,
    pub vision_ms: f64,
    /// Time spent waiting on model providers (excluded from server time).
    pub model_wait_ms: f64,
    pub details: serde_json::Value,
    /// The front view's history thumbnail, encoded with this decision's images.
    pub thumbnail: Option<ModelImage>,
    /// What asking the Vision Action again takes (a navigate decision grounded by a model).
    pub vision_retry: Option<VisionRetry>,
    /// What the box's target fell short by, when it did and the Vision Action was asked
    /// again.
    pub reasked: Option<Shortfall>,
}

/// The Vision Action's call, kept to ask again with the reason its box was no progress.
pub struct VisionRetry {
    ctx: CallContext,
    request: ChatRequest,
    profile_name: String,
    model: String,
    conv: BoxConvention,
    sent: (u32, u32),
    original: (u32, u32),
    want_point: bool,
    answer_text: String,
}

/// The box of a navigate decision and the view it is in: what [`shortfall_of`] checks.
#[derive(Clone)]
pub struct Grounded {
    view: CapturedView,
    pixel_box: vision_action::PixelBox,
    model_point: Option<(f64, f64)>,
    pose: Pose,
    min_progress_m: f64,
}

impl DecisionOutput {
    /// The box to check for progress, when asking again is possible.
    pub fn grounded(&self, input: &DecisionInput) -> Option<Grounded> {
        let LanguageAction::Navigate { direction } = &self.language.action else {
            return None;
        };
        let stop_after = self
            .vision
            .as_ref()
            .is_some_and(|v| v.decision == VisionDecision::Stop);
        let min = input.config.progress.min_progress_m;
        if stop_after || min <= 0.0 || self.vision_retry.is_none() || self.reasked.is_some() {
            return None;
        }
        Some(Grounded {
            view: input
                .views
                .iter()
                .find(|v| &v.direction == direction)?
                .clone(),
            pixel_box: self.pixel_box?,
            model_point: self.model_point,
            pose: input.pose,
            min_progress_m: min,
        })
    }
}

/// Projects a box in `view` as the decision would, without setting a target.
fn project(
    robot: &RobotAction,
    view: &CapturedView,
    b: vision_action::PixelBox,
    model_point: Option<(f64, f64)>,
) -> Result<robot_action::ProjectedTarget, robot_action::RobotActionError> {
    // Project with the camera and pose the image was taken with (look-around views were
    // taken at other headings).
    let camera = camera_model(&view.spec);
    let depth = depth_image(&view.obs);
    let pose2 = Pose2::new(view.pose.x, view.pose.y, view.pose.yaw);
    let (bbox, selection) = match model_point {
        Some((u, v)) => (
            BoundingBox::new(u - 1.0, v - 1.0, u + 1.0, v + 1.0),
            Some(PixelSelection::ModelPoint),
        ),
        None => (BoundingBox::new(b.x1, b.y1, b.x2, b.y2), None),
    };
    robot.project_target(&camera, &pose2, &bbox, selection, &depth)
}

/// Whether the grounded box's target would be no progress, and why. Reads the runtime only.
pub fn shortfall_of(rt: &Runtime, g: &Grounded) -> Option<Shortfall> {
    let t = project(&rt.robot, &g.view, g.pixel_box, g.model_point).ok()?;
    progress::shortfall(
        rt.robot.map(),
        [g.pose.x, g.pose.y],
        t.raw_world,
        t.world,
        t.free,
        g.min_progress_m,
    )
}

/// Asks the Vision Action once more, with the reason its box was no progress; a usable
/// answer replaces the box. The call is billed and traced like the first.
pub async fn reask_vision(
    models: &ModelLayer,
    prompts: &PromptSet,
    out: &mut DecisionOutput,
    short: Shortfall,
    min_progress_m: f64,
) -> Result<(), DecisionError> {
    let Some(retry) = out.vision_retry.take() else {
        return Ok(());
    };
    let vars = std::collections::BTreeMap::from([
        ("reason", short.reason.clone()),
        ("min_progress", format!("{min_progress_m:.1}")),
    ]);
    let text: String = prompts
        .vision_retry
        .render(&vars, &[])
        .map_err(DecisionError::Internal)?
        .into_iter()
        .filter_map(|p| match p {
            crate::prompts::Piece::Text(t) => Some(t),
            crate::prompts::Piece::Slot(_) => None,
        })
        .collect();
    let mut request = retry.request;
    request.messages.push(Message {
        role: Role::Assistant,
        parts: vec![Part::Text(retry.answer_text)],
    });
    request.messages.push(Message {
        role: Role::User,
        parts: vec![Part::Text(text)],
    });
    let (conv, sent, original, want_point) =
        (retry.conv, retry.sent, retry.original, retry.want_point);
    let validator = move |v: &serde_json::Value| {
        let a = vision_action::validate(v, want_point)?;
        vision_action::to_original(a.raw_box, conv, sent, original)?;
        Ok(a)
    };
    let started = Instant::now();
    let result = models
        .call_structured(&retry.ctx, request, validator, &prompts.repair.text)
        .await;
    let mut records = StageRecords::default();
    let settled = records.settle(
        Stage::VisionAction,
        &retry.profile_name,
        &retry.model,
        result,
    )?;
    out.usage.extend(records.usage);
    out.model_wait_ms += records.model_wait_ms;
    out.vision_ms += started.elapsed().as_secs_f64() * 1000.0;
    out.fallbacks.extend(records.fallbacks);
    if let Some(raw) = records.details.remove("vision_raw") {
        out.details["vision_retry_raw"] = raw;
    }
    let note = format!(
        "vision_action: target {:.2} m away ({}); asked again",
        short.distance, short.reason
    );
    match settled {
        Ok(answer) => match vision_action::to_original(answer.raw_box, conv, sent, original) {
            Ok((b, _)) => {
                out.fallbacks.push(note);
                out.pixel_box = Some(b);
                out.model_point = answer
                    .raw_point
                    .and_then(|p| vision_action::point_to_original(p, conv, sent, original).ok());
                out.details["vision_retry_parsed"] = serde_json::json!({
                    "bbox_2d": answer.raw_box, "point_2d": answer.raw_point,
                    "description": answer.description, "decision": answer.decision
                });
                out.vision = Some(answer);
            }
            Err(e) => out.fallbacks.push(format!("{note}: {e}; first box kept")),
        },
        Err(error) => out.fallbacks.push(format!(
            "{note}: invalid after repair ({error}); first box kept"
        )),
    }
    out.reasked = Some(short);
    Ok(())
}

#[derive(Debug, thiserror::Error)]
pub enum DecisionError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{0}")]
    Internal(String),
}

fn history_mode(c: &EpisodeConfig) -> HistoryMode {
    match pb::HistoryMode::try_from(c.ablation.history) {
        Ok(pb::HistoryMode::ActionsOnly) => HistoryMode::ActionsOnly,
        Ok(pb::HistoryMode::TextAndActions) => HistoryMode::TextAndActions,
        Ok(pb::HistoryMode::ImagesOnly) => HistoryMode::ImagesOnly,
        Ok(pb::HistoryMode::None) => HistoryMode::None,
        _ => HistoryMode::ImagesAndActions,
    }
}

fn backtrack_mode(c: &EpisodeConfig) -> BacktrackMode {
    match pb::BacktrackMode::try_from(c.ablation.backtrack) {
        Ok(pb::BacktrackMode::LastOnly) => BacktrackMode::LastOnly,
        Ok(pb::BacktrackMode::Off) => BacktrackMode::Off,
        _ => BacktrackMode::Any,
    }
}

fn to_messages(msgs: Vec<PromptMessage<ModelImage>>) -> Vec<Message> {
    msgs.into_iter()
        .map(|m| Message {
            role: if m.system { Role::System } else { Role::User },
            parts: m
                .parts
                .into_iter()
                .map(|p| match p {
                    PromptPart::Text(t) => Part::Text(t),
                    PromptPart::Image(img) => Part::Image(ImagePart {
                        bytes: img.jpeg,
                        mime: "image/jpeg".into(),
                        width: img.width,
                        height: img.height,
                        detail: None,
                    }),
                })
                .collect(),
        })
        .collect()
}

fn stage_usage(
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

/// What the model stages of one decision accumulate for the trace.
#[derive(Default)]
struct StageRecords {
    fallbacks: Vec<String>,
    usage: Vec<pb::StageUsage>,
    details: serde_json::Map<String, serde_json::Value>,
    model_wait_ms: f64,
}

impl StageRecords {
    /// Accounts one stage's structured call (usage, provider wait, raw answers) whether or
    /// not its answer was usable. `Ok(Err(reason))` when it was invalid even after the repair
    /// round-trip: the caller takes its recorded fallback.
    fn settle<T>(
        &mut self,
        stage: Stage,
        profile: &str,
        model: &str,
        result: Result<StructuredOutcome<T>, ModelError>,
    ) -> Result<Result<T, String>, DecisionError> {
        let (calls, raw, answer) = match result {
            Ok(out) => {
                if out.repaired {
                    self.fallbacks.push(format!("{stage}: repaired"));
                }
                (out.calls, out.raw_texts, Ok(out.value))
            }
            // Both round-trips were made and paid for: they belong in the trace too.
            Err(ModelError::InvalidOutput { error, calls, .. }) => {
                let raw = calls.iter().map(|c| c.text.clone()).collect();
                (calls, raw, Err(error))
            }
            Err(e) => return Err(e.into()),
        };
        self.model_wait_ms += calls
            .iter()
            .map(|c| c.provider_wait.as_secs_f64() * 1000.0)
            .sum::<f64>();
        self.usage
            .extend(stage_usage(stage, profile, model, &calls));
        let key = match stage {
            Stage::LanguageAction => "language_raw",
            Stage::VisionAction => "vision_raw",
        };
        self.details.insert(key.into(), serde_json::json!(raw));
        Ok(answer)
    }
}

fn convention(p: &model::ModelProfile) -> BoxConvention {
    match p.box_format {
        model::profile::BoxFormat::Qwen25VlAbsoluteResized => BoxConvention::QwenResizedAbsolute {
            min_pixels: p.image_policy.min_pixels.unwrap_or(4 * 28 * 28),
            max_pixels: p.image_policy.max_pixels.unwrap_or(16384 * 28 * 28),
        },
        model::profile::BoxFormat::Normalized1000Xyxy => BoxConvention::Normalized1000Xyxy,
        model::profile::BoxFormat::Normalized1000Yxyx => BoxConvention::Normalized1000Yxyx,
        model::profile::BoxFormat::Normalized1Xyxy => BoxConvention::Normalized1Xyxy,
        model::profile::BoxFormat::AbsoluteXyxy => BoxConvention::AbsoluteXyxy,
    }
}

fn cache_mode(c: &EpisodeConfig) -> Option<model::CacheMode> {
    match c.cache_mode {
        pb::CacheMode::On => Some(model::CacheMode::On),
        pb::CacheMode::Off => Some(model::CacheMode::Off),
        pb::CacheMode::ReadOnly => Some(model::CacheMode::ReadOnly),
        pb::CacheMode::WriteOnly => Some(model::CacheMode::WriteOnly),
        pb::CacheMode::Unspecified => None,
    }
}

fn context(input: &DecisionInput, stage: Stage, profile: Option<String>) -> CallContext {
    let mut ctx = CallContext::new(input.tenant.clone(), input.episode.clone(), stage);
    ctx.profile = profile;
    ctx.cache_mode = cache_mode(&input.config);
    ctx.episode_budget = Some(model::BudgetLimits {
        usd: input.config.budget_usd,
        tokens: input.config.budget_tokens,
    });
    ctx
}

/// Encodes the views for the planner (at `max_side`) and the front view's thumbnail off the
/// async runtime, one blocking task per image so the encodings run on all cores. Each view
/// is encoded once per decision; Vision Action reuses the encoding of the view it grounds in.
async fn encode_views(
    views: &[CapturedView],
    max_side: Option<u32>,
    planner: bool,
) -> Result<(Vec<ModelImage>, Option<ModelImage>), DecisionError> {
    let front = views
        .iter()
        .find(|v| v.direction == "front")
        .or(views.first())
        .map(|v| v.obs.clone());
    let thumb = off_runtime(move || Ok(front.and_then(|o| thumbnail(&o.rgb))));
    let images = views.iter().filter(|_| planner).map(|v| {
        let obs = v.obs.clone();
        off_runtime(move || model_image(&obs.rgb, max_side))
    });
    let (images, thumb) =
        futures::future::try_join(futures::future::try_join_all(images), thumb).await?;
    Ok((images, thumb))
}

/// Runs the model stages of one decision. No episode lock is held here.
pub async fn run_models(
    models: &ModelLayer,
    prompts: &PromptSet,
    input: &DecisionInput,
) -> Result<DecisionOutput, DecisionError> {
    let mut records = StageRecords::default();
    let views = &input.views;
    let directions: Vec<String> = views.iter().map(|v| v.direction.clone()).collect();
    let here = (input.pose.x, input.pose.y);
    let offered: Vec<Waypoint> =
        language_action::offered_waypoints(&input.waypoints, backtrack_mode(&input.config))
            .iter()
            .filter(|w| ((w.x - here.0).powi(2) + (w.y - here.1).powi(2)).sqrt() > WAYPOINT_HERE_M)
            .cloned()
            .collect();
    let offered_ids: Vec<u32> = offered.iter().map(|w| w.id).collect();
    let user = Some(
        input
            .config
            .model_user
            .clone()
            .unwrap_or_else(|| input.episode.clone()),
    );

    // Language Action.
    let la_started = Instant::now();
    let la_mode = pb::LanguageActionMode::try_from(input.config.ablation.language_action)
        .unwrap_or(pb::LanguageActionMode::Model);
    let planner = la_mode != pb::LanguageActionMode::AlwaysFront;
    let la_ctx = context(
        input,
        Stage::LanguageAction,
        input.config.language_profile.clone(),
    );
    let la_profile = if planner {
        Some(
            models
                .resolve_profile(&la_ctx)
                .map(|(n, p)| (n.to_string(), p.clone()))?,
        )
    } else {
        None
    };
    let planner_side = la_profile
        .as_ref()
        .and_then(|(_, p)| p.image_policy.max_side);
    let encoding = Instant::now();
    let (view_images, thumb) = encode_views(views, planner_side, planner).await?;
    records.details.insert(
        "image_encoding_ms".into(),
        serde_json::json!(encoding.elapsed().as_secs_f64() * 1000.0),
    );
    let language = match la_profile {
        None => LanguageDecision {
            progress: String::new(),
            reasoning: "ablation: no Language Action".into(),
            action: LanguageAction::Navigate {
                direction: directions
                    .first()
                    .cloned()
                    .unwrap_or_else(|| "front".into()),
            },
        },
        Some((profile_name, profile)) => {
            let history = input
                .history
                .iter()
                .map(|h| HistoryEntry {
                    index: h.index,
                    step: h.step,
                    pose: (h.pose[0], h.pose[1], h.pose[2]),
                    action: h.action.clone(),
                    observation_text: h.target_description.clone(),
                    image: h.thumbnail_jpeg.clone().map(|jpeg| ModelImage {
                        jpeg,
                        width: THUMB_W,
                        height: THUMB_H,
                    }),
                })
                .collect();
            // Offer exactly the filtered waypoints (the prompt applies no further filter).
            let la_input = LanguageInput {
                instruction: &input.config.instruction,
                views: directions
                    .iter()
                    .cloned()
                    .zip(view_images.iter().cloned())
                    .collect(),
                headings: views.iter().map(CapturedView::heading).collect(),
                history,
                waypoints: &offered,
                history_mode: history_mode(&input.config),
                backtrack: BacktrackMode::Any,
                tried_here: input.tried_here.clone(),
            };
            let messages =
                language_action::render(prompts, &la_input).map_err(DecisionError::Internal)?;
            let request = ChatRequest {
                messages: to_messages(messages),
                response_format: ResponseFormat::JsonSchema {
                    name: Stage::LanguageAction.as_str().into(),
                    schema: language_action::schema(&directions, &offered_ids),
                    strict: false,
                },
                user: user.clone(),
                prompt_version: prompts.language_version(),
                ..Default::default()
            };
            let dirs = directions.clone();
            let ids = offered_ids.clone();
            let validator = move |v: &serde_json::Value| language_action::validate(v, &dirs, &ids);
            let result = models
                .call_structured(&la_ctx, request, validator, &prompts.repair.text)
                .await;
            match records.settle(Stage::LanguageAction, &profile_name, &profile.model, result)? {
                Ok(decision) => decision,
                Err(error) => {
                    records.fallbacks.push(format!(
                        "language_action: invalid after repair ({error}); navigate front"
                    ));
                    LanguageDecision {
                        progress: String::new(),
                        reasoning: "fallback".into(),
                        action: LanguageAction::Navigate {
                            direction: directions
                                .iter()
                                .find(|d| *d == "front")
                                .or(directions.first())
                                .cloned()
                                .unwrap_or_else(|| "front".into()),
                        },
                    }
                }
            }
        }
    };
    let language_ms = la_started.elapsed().as_secs_f64() * 1000.0;
    records.details.insert(
        "language_prompt_version".into(),
        serde_json::json!(prompts.language_version()),
    );
    records
        .details
        .insert("language_parsed".into(), serde_json::json!(language));

    // Vision Action, for navigate only.
    let va_started = Instant::now();
    let mut vision = None;
    let mut pixel_box = None;
    let mut model_point = None;
    let mut view_name = None;
    let mut vision_retry = None;
    if let LanguageAction::Navigate { direction } = &language.action {
        let (index, view) = views
            .iter()
            .enumerate()
            .find(|(_, v)| &v.direction == direction)
            .ok_or_else(|| DecisionError::Internal(format!("view {direction} has no image")))?;
        view_name = Some(view.obs.name.clone());
        let original = (view.obs.rgb.width, view.obs.rgb.height);
        let va_mode = pb::VisionActionMode::try_from(input.config.ablation.vision_action)
            .unwrap_or(pb::VisionActionMode::Model);
        let want_point = input.config.ablation.pixel == pb::PixelSelection::ModelPoint as i32;
        if va_mode == pb::VisionActionMode::FixedPoint {
            records
                .fallbacks
                .push("ablation: no Vision Action; fixed point ahead".into());
            pixel_box = Some(vision_action::fallback_box(original));
        } else {
            let ctx = context(
                input,
                Stage::VisionAction,
                input.config.vision_profile.clone(),
            );
            let (profile_name, profile) = models
                .resolve_profile(&ctx)
                .map(|(n, p)| (n.to_string(), p.clone()))?;
            let conv = convention(&profile);
            let max_side = profile.image_policy.max_side;
            let img = match view_images.get(index) {
                Some(img) if planner && max_side == planner_side => img.clone(),
                _ => {
                    let obs = view.obs.clone();
                    off_runtime(move || model_image(&obs.rgb, max_side)).await?
                }
            };
            let sent = (img.width, img.height);
            let va_input = vision_action::VisionInput {
                instruction: &input.config.instruction,
                progress: &language.progress,
                direction,
                heading: view.heading(),
                image: img,
                sent_size: sent,
                visited_targets: &input.visited_targets,
                convention: conv,
                want_point,
            };
            let messages =
                vision_action::render(prompts, &va_input).map_err(DecisionError::Internal)?;
            let request = ChatRequest {
                messages: to_messages(messages),
                response_format: ResponseFormat::JsonSchema {
                    name: Stage::VisionAction.as_str().into(),
                    schema: vision_action::schema(want_point),
                    strict: false,
                },
                user: user.clone(),
                prompt_version: prompts.vision_version(),
                ..Default::default()
            };
            // A box must also convert to pixels; otherwise it is as bad as invalid JSON.
            let validator = move |v: &serde_json::Value| {
                let a = vision_action::validate(v, want_point)?;
                vision_action::to_original(a.raw_box, conv, sent, original)?;
                Ok(a)
            };
            let retry_request = request.clone();
            let result = models
                .call_structured(&ctx, request, validator, &prompts.repair.text)
                .await;
            match records.settle(Stage::VisionAction, &profile_name, &profile.model, result)? {
                Ok(answer) => {
                    let answer_text = records
                        .details
                        .get("vision_raw")
                        .and_then(|r| r.as_array())
                        .and_then(|r| r.last())
                        .and_then(|r| r.as_str())
                        .unwrap_or_default()
                        .to_string();
                    vision_retry = Some(VisionRetry {
                        ctx: ctx.clone(),
                        request: retry_request,
                        profile_name: profile_name.clone(),
                        model: profile.model.clone(),
                        conv,
                        sent,
                        original,
                        want_point,
                        answer_text,
                    });
                    match vision_action::to_original(answer.raw_box, conv, sent, original) {
                        Ok((b, fix)) => {
                            if fix == BoxFix::Clamped {
                                records
                                    .fallbacks
                                    .push("vision_action: box clamped to the image".into());
                            }
                            pixel_box = Some(b);
                        }
                        Err(e) => {
                            records
                                .fallbacks
                                .push(format!("vision_action: {e}; lower centre of the image"));
                            pixel_box = Some(vision_action::fallback_box(original));
                        }
                    }
                    if let Some(p) = answer.raw_point {
                        match vision_action::point_to_original(p, conv, sent, original) {
                            Ok(pt) => model_point = Some(pt),
                            Err(e) => records.fallbacks.push(format!("vision_action: point {e}")),
                        }
                    }
                    vision = Some(answer);
                }
                Err(error) => {
                    records.fallbacks.push(format!(
                        "vision_action: invalid after repair ({error}); lower centre of the image"
                    ));
                    pixel_box = Some(vision_action::fallback_box(original));
                }
            }
            records.details.insert(
                "vision_prompt_version".into(),
                serde_json::json!(prompts.vision_version()),
            );
        }
    }
    let vision_ms = va_started.elapsed().as_secs_f64() * 1000.0;
    if let Some(v) = &vision {
        records.details.insert(
            "vision_parsed".into(),
            serde_json::json!({
                "bbox_2d": v.raw_box, "point_2d": v.raw_point,
                "description": v.description, "decision": v.decision
            }),
        );
    }
    Ok(DecisionOutput {
        language,
        view: view_name,
        vision,
        pixel_box,
        model_point,
        fallbacks: records.fallbacks,
        usage: records.usage,
        language_ms,
        vision_ms,
        model_wait_ms: records.model_wait_ms,
        details: serde_json::Value::Object(records.details),
        thumbnail: thumb,
        vision_retry,
        reasked: None,
    })
}

/// The world target of a decision, after projection (navigate) or lookup (backtrack).
pub struct AppliedTarget {
    pub target: Option<[f64; 2]>,
    pub source: Option<TargetSource>,
    pub pixel: Option<[f64; 2]>,
    pub depth: Option<f64>,
    pub description: String,
    pub stop: bool,
    /// What kept the target short of the episode's minimum progress, when something did.
    pub limit: Option<String>,
}

/// Turns the model output into a Robot Action target. Runs under the episode lock.
pub fn apply(
    runtime: &mut Runtime,
    input: &DecisionInput,
    out: &mut DecisionOutput,
) -> AppliedTarget {
    match &out.language.action {
        LanguageAction::Stop => AppliedTarget {
            target: None,
            source: None,
            pixel: None,
            depth: None,
            description: "stop".into(),
            stop: true,
            limit: None,
        },
        LanguageAction::Backtrack { waypoint_id } => {
            let w = runtime
                .waypoints
                .iter()
                .find(|w| w.id == *waypoint_id)
                .cloned();
            match w {
                Some(w) => {
                    let p = [w.x, w.y];
                    let away = ((w.x - input.pose.x).powi(2) + (w.y - input.pose.y).powi(2)).sqrt();
                    let min = input.config.progress.min_progress_m;
                    let limit =
                        (away < min).then(|| format!("waypoint W{} only {away:.1} m away", w.id));
                    if let Err(e) = runtime.robot.set_target(p, TargetSource::Backtrack) {
                        out.fallbacks.push(format!("backtrack: {e}"));
                    }
                    AppliedTarget {
                        target: Some(p),
                        source: Some(TargetSource::Backtrack),
                        pixel: None,
                        depth: None,
                        description: format!("waypoint W{}", w.id),
                        stop: false,
                        limit,
                    }
                }
                None => {
                    out.fallbacks
                        .push(format!("backtrack: no waypoint {waypoint_id}"));
                    AppliedTarget {
                        target: None,
                        source: None,
                        pixel: None,
                        depth: None,
                        description: String::new(),
                        stop: false,
                        limit: None,
                    }
                }
            }
        }
        LanguageAction::Navigate { direction } => {
            let captured = input.views.iter().find(|v| &v.direction == direction);
            let (Some(view), Some(b)) = (captured, out.pixel_box) else {
                out.fallbacks
                    .push(format!("navigate {direction}: no image to ground in"));
                return AppliedTarget {
                    target: None,
                    source: None,
                    pixel: None,
                    depth: None,
                    description: String::new(),
                    stop: false,
                    limit: None,
                };
            };
            let stop_after = out
                .vision
                .as_ref()
                .is_some_and(|v| v.decision == VisionDecision::Stop);
            let source = if stop_after {
                TargetSource::VisionStop
            } else {
                TargetSource::Vision
            };
            match project(&runtime.robot, view, b, out.model_point) {
                Ok(mut t) => {
                    let mut limit = None;
                    if t.pulled_back {
                        out.fallbacks.push(if t.free {
                            "target pulled back toward the robot onto a free cell".into()
                        } else {
                            "no free cell on the ray to the target".into()
                        });
                    }
                    if t.range_fallback {
                        out.fallbacks
                            .push("no valid depth at the pixel: range limit used".into());
                    }
                    let mut description = out
                        .vision
                        .as_ref()
                        .map(|v| v.description.clone())
                        .unwrap_or_default();
                    let robot = [input.pose.x, input.pose.y];
                    let min = input.config.progress.min_progress_m;
                    let short = (!stop_after)
                        .then(|| {
                            progress::shortfall(
                                runtime.robot.map(),
                                robot,
                                t.raw_world,
                                t.world,
                                t.free,
                                min,
                            )
                        })
                        .flatten();
                    if let Some(short) = short {
                        let aim = if short.distance > 0.05 || t.pulled_back {
                            (t.raw_world[1] - robot[1]).atan2(t.raw_world[0] - robot[0])
                        } else {
                            view.heading()
                        };
                        let found = runtime.robot.map().and_then(|m| {
                            progress::farther_target(m, robot, &input.views, direction, aim, min)
                        });
                        match found {
                            Some(f) => {
                                out.fallbacks.push(format!(
                                    "no progress: target {:.2} m away ({}); free floor {:.1} m \
                                     {} instead",
                                    short.distance,
                                    short.reason,
                                    f.distance,
                                    if &f.direction == direction {
                                        format!("farther {direction}")
                                    } else {
                                        format!("{} (other direction)", f.direction)
                                    }
                                ));
                                t.world = f.target;
                                description =
                                    format!("free floor {:.1} m {}", f.distance, f.direction);
                            }
                            None => out.fallbacks.push(format!(
                                "no progress: target {:.2} m away ({}); no view has {min:.1} m \
                                 of free floor, target kept",
                                short.distance, short.reason
                            )),
                        }
                        limit = Some(short.reason);
                    }
                    if let Err(e) = runtime.robot.set_target(t.world, source) {
                        out.fallbacks.push(format!("target: {e}"));
                    }
                    AppliedTarget {
                        target: Some(t.world),
                        source: Some(source),
                        pixel: Some(t.pixel),
                        depth: Some(t.depth),
                        description,
                        stop: false,
                        limit,
                    }
                }
                Err(e) => {
                    out.fallbacks.push(format!("projection failed: {e}"));
                    AppliedTarget {
                        target: None,
                        source: None,
                        pixel: None,
                        depth: None,
                        description: String::new(),
                        stop: false,
                        limit: None,
                    }
                }
            }
        }
    }
}

/// A short text of the action for the history and the trace.
pub fn action_text(l: &LanguageDecision, target: &AppliedTarget) -> String {
    match &l.action {
        LanguageAction::Navigate { direction } if target.description.is_empty() => {
            format!("navigate {direction}")
        }
        LanguageAction::Navigate { direction } => {
            format!("navigate {direction} -> {}", target.description)
        }
        LanguageAction::Backtrack { waypoint_id } => format!("backtrack to W{waypoint_id}"),
        LanguageAction::Stop => "stop".into(),
    }
}

/// The trace's form of the planner's action.
pub fn pb_action(l: &LanguageAction) -> pb::DecisionAction {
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

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn raw(width: u32, height: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> RgbImage {
        RgbImage {
            width,
            height,
            encoding: RgbEncoding::Raw,
            bytes: (0..height)
                .flat_map(|y| (0..width).map(move |x| (x, y)))
                .flat_map(|(x, y)| f(x, y))
                .collect(),
        }
    }

    #[test]
    fn shrink_averages_whole_blocks() {
        // 4x2 → 2x1: each output pixel is the rounded mean of a 2x2 block.
        let px: Vec<u8> = [
            [0, 10, 255],
            [2, 10, 255],
            [100, 0, 0],
            [101, 0, 0],
            [0, 11, 255],
            [1, 11, 255],
            [100, 0, 0],
            [102, 0, 1],
        ]
        .concat();
        assert_eq!(
            shrink(&px, 4, 2, 2, 1).unwrap(),
            vec![1, 11, 255, 101, 0, 0]
        );
        assert!(shrink(&px[..5], 4, 2, 2, 1).is_err(), "short buffer");
        // Sides that do not divide evenly take the filtered path, at the asked size.
        assert_eq!(shrink(&px, 4, 2, 3, 1).unwrap().len(), 9);
    }

    #[test]
    fn thumbnail_is_a_small_jpeg_of_the_view() {
        let img = raw(
            640,
            480,
            |x, _| if x < 320 { [250, 0, 0] } else { [0, 0, 250] },
        );
        let t = thumbnail(&img).unwrap();
        assert_eq!((t.width, t.height), (THUMB_W, THUMB_H));
        let back = image::load_from_memory(&t.jpeg).unwrap().to_rgb8();
        assert_eq!(back.dimensions(), (THUMB_W, THUMB_H));
        let left = back.get_pixel(20, 60).0;
        let right = back.get_pixel(140, 60).0;
        assert!(left[0] > 200 && left[2] < 50, "{left:?}");
        assert!(right[2] > 200 && right[0] < 50, "{right:?}");
    }

    #[test]
    fn model_image_resizes_to_the_longest_side() {
        let img = raw(640, 480, |x, y| [(x % 256) as u8, (y % 256) as u8, 7]);
        let full = model_image(&img, None).unwrap();
        assert_eq!((full.width, full.height), (640, 480));
        let small = model_image(&img, Some(320)).unwrap();
        assert_eq!((small.width, small.height), (320, 240));
        let decoded = image::load_from_memory(&small.jpeg).unwrap();
        assert_eq!((decoded.width(), decoded.height()), (320, 240));
    }

    #[test]
    fn snapshots_without_the_progress_fields_still_load() {
        let (_, config) = crate::episode_config::resolve(
            pb::CreateEpisodeRequest {
                instruction: "go".into(),
                ..Default::default()
            },
            &crate::config::EpisodeDefaults::default(),
        )
        .unwrap();
        let mut rt = Runtime::new(&config);
        rt.no_progress.push(NoProgress {
            decision: 3,
            at: [1.0, 2.0],
            direction: "front".into(),
            heading: 0.5,
            reason: "blocked 0.5 m ahead".into(),
        });
        rt.turn_to = Some(0.8);
        rt.last_fingerprint = Some(7);
        let bytes = rt.to_bytes().unwrap();
        let back = Runtime::from_bytes(&config, &bytes).unwrap();
        assert_eq!(back.no_progress, rt.no_progress);
        assert_eq!((back.turn_to, back.last_fingerprint), (Some(0.8), Some(7)));
        // The same snapshot as written before these fields existed.
        let len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
        let mut json: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
        for key in [
            "no_progress",
            "last_decision",
            "turn_to",
            "turn_commands",
            "last_fingerprint",
        ] {
            json.as_object_mut().unwrap().remove(key).unwrap();
        }
        let json = serde_json::to_vec(&json).unwrap();
        let mut old = STATE_MAGIC.to_vec();
        old.extend_from_slice(&(json.len() as u32).to_le_bytes());
        old.extend_from_slice(&json);
        old.extend_from_slice(&bytes[8 + len..]);
        let back = Runtime::from_bytes(&config, &old).unwrap();
        assert!(back.no_progress.is_empty() && back.turn_to.is_none());
        assert!(back.last_decision.is_none() && back.last_fingerprint.is_none());
    }

    #[test]
    fn history_thumbnails_persist_as_base64_under_their_old_name() {
        let h = HistoryRecord {
            index: 1,
            step: 2,
            pose: [0.0, 1.0, 0.5],
            action: "navigate front".into(),
            target_description: "door".into(),
            thumbnail_jpeg: Some(bytes::Bytes::from_static(b"\xff\xd8jpeg")),
        };
        let v = serde_json::to_value(&h).unwrap();
        assert_eq!(v["thumbnail_jpeg_b64"], "/9hqcGVn");
        let back: HistoryRecord = serde_json::from_value(v).unwrap();
        assert_eq!(back, h);
        let none = HistoryRecord {
            thumbnail_jpeg: None,
            ..h
        };
        let back: HistoryRecord =
            serde_json::from_value(serde_json::to_value(&none).unwrap()).unwrap();
        assert_eq!(back, none);
    }
}
