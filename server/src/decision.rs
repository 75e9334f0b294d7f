//! The three-stage decision and the per-episode runtime it works on (DESIGN.md §2).
//!
//! Every observation updates the map and asks Robot Action for the command. When there is no
//! target (or it was reached, timed out or got stuck) a decision runs: Language Action plans,
//! then for `navigate` Vision Action grounds the plan as a box in the chosen view and Robot
//! Action projects it to a world target; `backtrack` takes a stored waypoint (no vision call);
//! `stop` stops. The model calls run without the episode lock (see `service`), so observations
//! arriving meanwhile still update the map and get a hold command.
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
use crate::prompts::PromptSet;
use crate::robot_action::{
    self, BoundingBox, CameraModel, CommandForm, ControllerConfig, DepthImage, DepthSemantics,
    Intrinsics, PixelSelection, Pose2, RobotAction, RobotActionConfig, RobotActionSnapshot,
    TargetSource,
};
use crate::vision_action::{self, BoxConvention, BoxFix, VisionAnswer, VisionDecision};
use base64::Engine as _;
use lavira_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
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
    /// Base64 JPEG of the front view at that decision.
    pub thumbnail_jpeg_b64: Option<String>,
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
    /// The newest images of each view (not persisted: the next observation refills them).
    pub latest_views: BTreeMap<String, Arc<ViewObservation>>,
    /// A decision is running for this episode.
    pub deciding: bool,
    /// A look-around in progress (not persisted: after a restart it starts again).
    pub look_around: Option<crate::look_around::LookAround>,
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
            latest_views: BTreeMap::new(),
            deciding: false,
            look_around: None,
        }
    }

    /// Encodes the runtime: magic, JSON length, JSON, then the map's own compact bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let mut robot = self.robot.snapshot().map_err(|e| e.to_string())?;
        let map = robot.map.take().unwrap_or_default();
        let state = PersistedRuntime {
            robot,
            waypoints: self.waypoints.clone(),
            history: self.history.clone(),
            visited_targets: self.visited_targets.clone(),
            trajectory: self.trajectory.clone(),
            current_target: self.current_target,
            last_path: self.last_path.clone(),
        };
        let json = serde_json::to_vec(&state).map_err(|e| e.to_string())?;
        let mut out = Vec::with_capacity(8 + json.len() + map.len());
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&map);
        Ok(out)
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
            latest_views: BTreeMap::new(),
            deciding: false,
            look_around: None,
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
    let pixels = rgb.to_rgb8()?;
    let img = image::RgbImage::from_raw(rgb.width, rgb.height, pixels)
        .ok_or("RGB buffer does not match its size")?;
    let img = match max_side {
        Some(m) if rgb.width.max(rgb.height) > m => {
            let scale = f64::from(m) / f64::from(rgb.width.max(rgb.height));
            let w = ((f64::from(rgb.width) * scale).round() as u32).max(1);
            let h = ((f64::from(rgb.height) * scale).round() as u32).max(1);
            image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
        }
        _ => img,
    };
    encode_jpeg(&img)
}

/// JPEG at quality 85. `jpeg-encoder` (SIMD) is several times faster than `image`'s encoder,
/// which dominated the server time of a decision.
fn encode_jpeg(img: &image::RgbImage) -> Result<ModelImage, String> {
    let (w, h) = (img.width(), img.height());
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| "image too wide for JPEG".to_string())?,
        u16::try_from(h).map_err(|_| "image too tall for JPEG".to_string())?,
    );
    let mut out = Vec::with_capacity((w * h / 4) as usize);
    jpeg_encoder::Encoder::new(&mut out, 85)
        .encode(img.as_raw(), w16, h16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(ModelImage {
        jpeg: bytes::Bytes::from(out),
        width: w,
        height: h,
    })
}

pub fn thumbnail(rgb: &RgbImage) -> Option<String> {
    let pixels = rgb.to_rgb8().ok()?;
    let img = image::RgbImage::from_raw(rgb.width, rgb.height, pixels)?;
    let small = image::imageops::resize(
        &img,
        THUMB_W,
        THUMB_H,
        image::imageops::FilterType::Triangle,
    );
    let m = encode_jpeg(&small).ok()?;
    Some(base64::engine::general_purpose::STANDARD.encode(&m.jpeg))
}

/// Everything a decision needs, captured under the episode lock.
pub struct DecisionInput {
    pub tenant: String,
    pub episode: String,
    pub config: EpisodeConfig,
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
    /// Time spent waiting on model calls (excluded from server time).
    pub model_wait_ms: f64,
    pub details: serde_json::Value,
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

fn stage_usage<T>(
    stage: Stage,
    profile: &str,
    model: &str,
    o: &StructuredOutcome<T>,
) -> Vec<pb::StageUsage> {
    o.calls
        .iter()
        .map(|c| pb::StageUsage {
            stage: stage.as_str().into(),
            profile: profile.into(),
            model: c
                .response_model
                .clone()
                .unwrap_or_else(|| model.to_string()),
            input_tokens: c.usage.input_tokens,
            cached_input_tokens: c.usage.cached_input_tokens,
            output_tokens: c.usage.output_tokens,
            cost_usd: c.cost.map(|x| x.usd()).unwrap_or(0.0),
            cache_hit: c.cache_hit,
            latency_ms: c.latency.as_secs_f64() * 1000.0,
            attempts: c.attempts,
        })
        .collect()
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

/// Runs the model stages of one decision. No episode lock is held here.
pub async fn run_models(
    models: &ModelLayer,
    prompts: &PromptSet,
    input: &DecisionInput,
) -> Result<DecisionOutput, DecisionError> {
    let mut fallbacks = Vec::new();
    let mut usage = Vec::new();
    let mut details = serde_json::Map::new();
    let mut model_wait_ms = 0.0;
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

    // Language Action.
    let la_started = Instant::now();
    let la_mode = pb::LanguageActionMode::try_from(input.config.ablation.language_action)
        .unwrap_or(pb::LanguageActionMode::Model);
    let language = if la_mode == pb::LanguageActionMode::AlwaysFront {
        LanguageDecision {
            progress: String::new(),
            reasoning: "ablation: no Language Action".into(),
            action: LanguageAction::Navigate {
                direction: directions
                    .first()
                    .cloned()
                    .unwrap_or_else(|| "front".into()),
            },
        }
    } else {
        let ctx = context(
            input,
            Stage::LanguageAction,
            input.config.language_profile.clone(),
        );
        let (profile_name, profile) = models
            .resolve_profile(&ctx)
            .map(|(n, p)| (n.to_string(), p.clone()))?;
        let max_side = profile.image_policy.max_side;
        let mut imgs = Vec::with_capacity(views.len());
        for v in views {
            imgs.push((
                v.direction.clone(),
                model_image(&v.obs.rgb, max_side).map_err(DecisionError::Internal)?,
            ));
        }
        let history = input
            .history
            .iter()
            .map(|h| HistoryEntry {
                index: h.index,
                step: h.step,
                pose: (h.pose[0], h.pose[1], h.pose[2]),
                action: h.action.clone(),
                observation_text: h.target_description.clone(),
                image: h.thumbnail_jpeg_b64.as_ref().and_then(|b| {
                    base64::engine::general_purpose::STANDARD
                        .decode(b)
                        .ok()
                        .map(|jpeg| ModelImage {
                            jpeg: bytes::Bytes::from(jpeg),
                            width: THUMB_W,
                            height: THUMB_H,
                        })
                }),
            })
            .collect();
        // Offer exactly the filtered waypoints (the prompt applies no further filter).
        let la_input = LanguageInput {
            instruction: &input.config.instruction,
            views: imgs,
            headings: views.iter().map(CapturedView::heading).collect(),
            history,
            waypoints: &offered,
            history_mode: history_mode(&input.config),
            backtrack: BacktrackMode::Any,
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
            user: Some(
                input
                    .config
                    .model_user
                    .clone()
                    .unwrap_or_else(|| input.episode.clone()),
            ),
            prompt_version: prompts.language_version(),
            ..Default::default()
        };
        let dirs = directions.clone();
        let ids = offered_ids.clone();
        let validator = move |v: &serde_json::Value| language_action::validate(v, &dirs, &ids);
        match models
            .call_structured(&ctx, request, validator, &prompts.repair.text)
            .await
        {
            Ok(out) => {
                model_wait_ms += out.latency.as_secs_f64() * 1000.0;
                usage.extend(stage_usage(
                    Stage::LanguageAction,
                    &profile_name,
                    &profile.model,
                    &out,
                ));
                details.insert("language_raw".into(), serde_json::json!(out.raw_texts));
                if out.repaired {
                    fallbacks.push("language_action: repaired".to_string());
                }
                out.value
            }
            // The failed calls are in the ledger; the trace keeps the raw answer.
            Err(ModelError::InvalidOutput {
                error, raw_text, ..
            }) => {
                details.insert("language_raw".into(), serde_json::json!([raw_text]));
                fallbacks.push(format!(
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
            Err(e) => return Err(e.into()),
        }
    };
    let language_ms = la_started.elapsed().as_secs_f64() * 1000.0;
    details.insert(
        "language_prompt_version".into(),
        serde_json::json!(prompts.language_version()),
    );
    details.insert("language_parsed".into(), serde_json::json!(language));

    // Vision Action, for navigate only.
    let va_started = Instant::now();
    let mut vision = None;
    let mut pixel_box = None;
    let mut model_point = None;
    let mut view_name = None;
    if let LanguageAction::Navigate { direction } = &language.action {
        let view = views
            .iter()
            .find(|v| &v.direction == direction)
            .ok_or_else(|| DecisionError::Internal(format!("view {direction} has no image")))?;
        view_name = Some(view.obs.name.clone());
        let original = (view.obs.rgb.width, view.obs.rgb.height);
        let va_mode = pb::VisionActionMode::try_from(input.config.ablation.vision_action)
            .unwrap_or(pb::VisionActionMode::Model);
        let want_point = input.config.ablation.pixel == pb::PixelSelection::ModelPoint as i32;
        if va_mode == pb::VisionActionMode::FixedPoint {
            fallbacks.push("ablation: no Vision Action; fixed point ahead".into());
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
            let img = model_image(&view.obs.rgb, profile.image_policy.max_side)
                .map_err(DecisionError::Internal)?;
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
                user: Some(
                    input
                        .config
                        .model_user
                        .clone()
                        .unwrap_or_else(|| input.episode.clone()),
                ),
                prompt_version: prompts.vision_version(),
                ..Default::default()
            };
            // A box must also convert to pixels; otherwise it is as bad as invalid JSON.
            let validator = move |v: &serde_json::Value| {
                let a = vision_action::validate(v, want_point)?;
                vision_action::to_original(a.raw_box, conv, sent, original)?;
                Ok(a)
            };
            match models
                .call_structured(&ctx, request, validator, &prompts.repair.text)
                .await
            {
                Ok(out) => {
                    model_wait_ms += out.latency.as_secs_f64() * 1000.0;
                    usage.extend(stage_usage(
                        Stage::VisionAction,
                        &profile_name,
                        &profile.model,
                        &out,
                    ));
                    details.insert("vision_raw".into(), serde_json::json!(out.raw_texts));
                    if out.repaired {
                        fallbacks.push("vision_action: repaired".to_string());
                    }
                    let answer = out.value;
                    match vision_action::to_original(answer.raw_box, conv, sent, original) {
                        Ok((b, fix)) => {
                            if fix == BoxFix::Clamped {
                                fallbacks.push("vision_action: box clamped to the image".into());
                            }
                            pixel_box = Some(b);
                        }
                        Err(e) => {
                            fallbacks
                                .push(format!("vision_action: {e}; lower centre of the image"));
                            pixel_box = Some(vision_action::fallback_box(original));
                        }
                    }
                    if let Some(p) = answer.raw_point {
                        match vision_action::point_to_original(p, conv, sent, original) {
                            Ok(pt) => model_point = Some(pt),
                            Err(e) => fallbacks.push(format!("vision_action: point {e}")),
                        }
                    }
                    vision = Some(answer);
                }
                Err(ModelError::InvalidOutput {
                    error, raw_text, ..
                }) => {
                    details.insert("vision_raw".into(), serde_json::json!([raw_text]));
                    fallbacks.push(format!(
                        "vision_action: invalid after repair ({error}); lower centre of the image"
                    ));
                    pixel_box = Some(vision_action::fallback_box(original));
                }
                Err(e) => return Err(e.into()),
            }
            details.insert(
                "vision_prompt_version".into(),
                serde_json::json!(prompts.vision_version()),
            );
        }
    }
    let vision_ms = va_started.elapsed().as_secs_f64() * 1000.0;
    if let Some(v) = &vision {
        details.insert(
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
        fallbacks,
        usage,
        language_ms,
        vision_ms,
        model_wait_ms,
        details: serde_json::Value::Object(details),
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
                };
            };
            // Project with the camera and pose the image was taken with (look-around views
            // were taken at other headings).
            let camera = camera_model(&view.spec);
            let depth = depth_image(&view.obs);
            let pose2 = Pose2::new(view.pose.x, view.pose.y, view.pose.yaw);
            let (bbox, selection) = match out.model_point {
                Some((u, v)) => (
                    BoundingBox::new(u - 1.0, v - 1.0, u + 1.0, v + 1.0),
                    Some(PixelSelection::ModelPoint),
                ),
                None => (BoundingBox::new(b.x1, b.y1, b.x2, b.y2), None),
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
            match runtime
                .robot
                .project_target(&camera, &pose2, &bbox, selection, &depth)
            {
                Ok(t) => {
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
                    if let Err(e) = runtime.robot.set_target(t.world, source) {
                        out.fallbacks.push(format!("target: {e}"));
                    }
                    let description = out
                        .vision
                        .as_ref()
                        .map(|v| v.description.clone())
                        .unwrap_or_default();
                    AppliedTarget {
                        target: Some(t.world),
                        source: Some(source),
                        pixel: Some(t.pixel),
                        depth: Some(t.depth),
                        description,
                        stop: false,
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

pub fn action_name(l: &LanguageAction) -> &'static str {
    match l {
        LanguageAction::Navigate { .. } => "navigate",
        LanguageAction::Backtrack { .. } => "backtrack",
        LanguageAction::Stop => "stop",
    }
}
