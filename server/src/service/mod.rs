//! The transport-free service core. Both the gRPC and the HTTP handlers authenticate, translate
//! their request into these calls, and translate the result back; nothing else.
use crate::config::Settings;
use crate::decision::{self, DecisionInput, Runtime};
use crate::episode_config::{self, EpisodeConfig};
use crate::error::ServiceError;
use crate::model::{ModelError, ModelLayer};
use crate::observation;
use crate::prompts::PromptSet;
use crate::store::{DecisionRecord, EpisodeRecord, EpisodeStore, ObservationRecord, StoreError};
use crate::tenants::{Tenant, TenantRegistry};
use lavira_proto::v1 as pb;
use prost::Message;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

pub mod metrics;
pub mod usage;

pub use metrics::ServiceMetrics;

/// An episode loaded in memory: its row, its decoded configuration and its runtime.
pub struct LiveEpisode {
    pub record: EpisodeRecord,
    /// Shared with the work an observation hands off (decoding, the model stages): a
    /// pointer copy per observation, not the configuration's views and strings.
    pub config: Arc<EpisodeConfig>,
    pub resolved: pb::CreateEpisodeRequest,
    pub runtime: Runtime,
}

pub struct Core {
    pub settings: Arc<Settings>,
    pub tenants: Arc<TenantRegistry>,
    store: Arc<dyn EpisodeStore>,
    live: std::sync::Mutex<HashMap<String, Arc<tokio::sync::Mutex<LiveEpisode>>>>,
    pub metrics: Arc<ServiceMetrics>,
    pub models: ModelLayer,
    pub prompts: Arc<PromptSet>,
}

pub fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::OpenLimit { tenant, limit } => ServiceError::ResourceExhausted(format!(
                "tenant {tenant} has reached its limit of {limit} open episodes; end one first"
            )),
            StoreError::Backend(m) => ServiceError::Unavailable(format!("episode store: {m}")),
        }
    }
}

const ACTIVE: i32 = pb::EpisodeStatus::Active as i32;

impl Core {
    pub fn new(
        settings: Arc<Settings>,
        tenants: Arc<TenantRegistry>,
        store: Arc<dyn EpisodeStore>,
        metrics: Arc<ServiceMetrics>,
        models: ModelLayer,
        prompts: Arc<PromptSet>,
    ) -> Self {
        Self {
            settings,
            tenants,
            store,
            live: std::sync::Mutex::new(HashMap::new()),
            metrics,
            models,
            prompts,
        }
    }

    /// Readiness: the store answers.
    pub async fn ready(&self) -> Result<(), ServiceError> {
        self.blocking(|s| s.list_episodes("", 1, None).map(|_| ()))
            .await
    }

    pub fn authenticate(&self, authorization: Option<&str>) -> Result<Tenant, ServiceError> {
        self.tenants.authenticate(authorization)
    }

    async fn blocking<T: Send + 'static>(
        &self,
        f: impl FnOnce(&dyn EpisodeStore) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, ServiceError> {
        let store = self.store.clone();
        tokio::task::spawn_blocking(move || f(store.as_ref()))
            .await
            .map_err(|e| ServiceError::Internal(format!("store task failed: {e}")))?
            .map_err(ServiceError::from)
    }

    pub async fn create_episode(
        &self,
        tenant: &Tenant,
        req: pb::CreateEpisodeRequest,
    ) -> Result<pb::Episode, ServiceError> {
        let (resolved, config) = episode_config::resolve(req, &self.settings.episode_defaults)?;
        self.check_profiles(&config)?;
        let now = now_s();
        let record = EpisodeRecord {
            id: uuid::Uuid::new_v4().simple().to_string(),
            tenant: tenant.id.clone(),
            status: ACTIVE,
            end_reason: String::new(),
            config: resolved.encode_to_vec(),
            created_at: now,
            updated_at: now,
            steps: 0,
            decisions: 0,
            observations: 0,
            last_pose: None,
            path_length_m: 0.0,
            state: Vec::new(),
        };
        let max_open = tenant.max_open_episodes;
        let r = record.clone();
        self.blocking(move |s| s.create_episode(&r, max_open))
            .await?;
        self.metrics.episodes_created.inc();
        tracing::info!(episode = %record.id, tenant = %tenant.id, "episode created");
        let episode = to_pb_episode(&record, &resolved);
        let runtime = Runtime::new(&config);
        self.insert_live(LiveEpisode {
            record,
            config: Arc::new(config),
            resolved,
            runtime,
        });
        Ok(episode)
    }

    fn insert_live(&self, ep: LiveEpisode) -> Arc<tokio::sync::Mutex<LiveEpisode>> {
        let id = ep.record.id.clone();
        let arc = Arc::new(tokio::sync::Mutex::new(ep));
        if let Ok(mut live) = self.live.lock() {
            live.insert(id, arc.clone());
        }
        arc
    }

    /// The live episode, loaded from the store on first use (after a restart).
    async fn episode(
        &self,
        tenant: &Tenant,
        id: &str,
    ) -> Result<Arc<tokio::sync::Mutex<LiveEpisode>>, ServiceError> {
        if id.is_empty() {
            return Err(ServiceError::invalid("episode_id", "is required"));
        }
        let cached = self.live.lock().ok().and_then(|l| l.get(id).cloned());
        if let Some(ep) = cached {
            // Another tenant's episode does not exist for this caller.
            if ep.lock().await.record.tenant == tenant.id {
                return Ok(ep);
            }
            return Err(ServiceError::not_found(format!("episode {id}")));
        }
        let (t, i) = (tenant.id.clone(), id.to_string());
        let record = self
            .blocking(move |s| s.get_episode(&t, &i))
            .await?
            .ok_or_else(|| ServiceError::not_found(format!("episode {id}")))?;
        let stored = pb::CreateEpisodeRequest::decode(record.config.as_slice())
            .map_err(|e| ServiceError::Internal(format!("stored config of {id}: {e}")))?;
        let (resolved, config) =
            episode_config::resolve(stored, &self.settings.episode_defaults)
                .map_err(|e| ServiceError::Internal(format!("stored config of {id}: {e}")))?;
        let mut runtime = Runtime::from_bytes(&config, &record.state)
            .map_err(|e| ServiceError::Internal(format!("stored state of {id}: {e}")))?;
        if !runtime.history.is_empty() {
            // Only the thumbnails: the decisions themselves are read when a trace asks.
            let i = id.to_string();
            let thumbnails = self.blocking(move |s| s.thumbnails(&i)).await?;
            runtime.attach_thumbnails(thumbnails);
        }
        // Two loaders may race; keep whichever got in first.
        let mut live = self
            .live
            .lock()
            .map_err(|_| ServiceError::Internal("episode table poisoned".into()))?;
        let entry = live
            .entry(id.to_string())
            .or_insert_with(|| {
                Arc::new(tokio::sync::Mutex::new(LiveEpisode {
                    record,
                    config: Arc::new(config),
                    resolved,
                    runtime,
                }))
            })
            .clone();
        Ok(entry)
    }

    pub async fn get_episode(
        &self,
        tenant: &Tenant,
        id: &str,
    ) -> Result<pb::Episode, ServiceError> {
        let ep = self.episode(tenant, id).await?;
        let ep = ep.lock().await;
        Ok(to_pb_episode(&ep.record, &ep.resolved))
    }

    pub async fn list_episodes(
        &self,
        tenant: &Tenant,
        req: pb::ListEpisodesRequest,
    ) -> Result<pb::ListEpisodesResponse, ServiceError> {
        let page_size = match req.page_size {
            0 => 50,
            n @ 1..=500 => n,
            n => {
                return Err(ServiceError::invalid(
                    "page_size",
                    format!("{n} is out of range 1..=500"),
                ));
            }
        };
        let cursor = if req.page_token.is_empty() {
            None
        } else {
            Some(
                req.page_token
                    .strip_prefix("p")
                    .and_then(|s| s.parse::<i64>().ok())
                    .ok_or_else(|| {
                        ServiceError::invalid("page_token", "is not a token this server issued")
                    })?,
            )
        };
        let t = tenant.id.clone();
        let page = self
            .blocking(move |s| s.list_episodes(&t, page_size, cursor))
            .await?;
        let mut episodes = Vec::with_capacity(page.episodes.len());
        for r in &page.episodes {
            // Live copies are newer than the rows for episodes in use.
            let live = self.live.lock().ok().and_then(|l| l.get(&r.id).cloned());
            match live {
                Some(ep) => {
                    let ep = ep.lock().await;
                    episodes.push(to_pb_episode(&ep.record, &ep.resolved));
                }
                None => {
                    let cfg =
                        pb::CreateEpisodeRequest::decode(r.config.as_slice()).unwrap_or_default();
                    episodes.push(to_pb_episode(r, &cfg));
                }
            }
        }
        Ok(pb::ListEpisodesResponse {
            episodes,
            next_page_token: page
                .next_cursor
                .map(|c| format!("p{c}"))
                .unwrap_or_default(),
        })
    }

    pub async fn end_episode(
        &self,
        tenant: &Tenant,
        id: &str,
    ) -> Result<pb::Episode, ServiceError> {
        let ep = self.episode(tenant, id).await?;
        let mut ep = ep.lock().await;
        if ep.record.status == ACTIVE {
            let mut record = ep.record.clone();
            record.status = pb::EpisodeStatus::Ended as i32;
            record.end_reason = "ended by client".into();
            record.updated_at = now_s();
            let r = record.clone();
            self.blocking(move |s| s.update_episode(&r)).await?;
            ep.record = record;
            tracing::info!(episode = %id, "episode ended by client");
        }
        Ok(to_pb_episode(&ep.record, &ep.resolved))
    }

    /// Runs `observe` in its own task, so a client that disconnects mid-call does not cancel
    /// an observation (or a decision) half-way.
    pub async fn observe_detached(
        core: Arc<Core>,
        tenant: Tenant,
        req: pb::ObserveRequest,
    ) -> Result<pb::ObserveResponse, ServiceError> {
        use tracing::Instrument;
        tokio::spawn(async move { core.observe(&tenant, req).await }.in_current_span())
            .await
            .map_err(|e| ServiceError::Internal(format!("observation task failed: {e}")))?
    }

    pub async fn observe(
        &self,
        tenant: &Tenant,
        req: pb::ObserveRequest,
    ) -> Result<pb::ObserveResponse, ServiceError> {
        let started = std::time::Instant::now();
        let arc = self.episode(tenant, &req.episode_id).await?;
        let mut guard = arc.lock().await;
        let ep = &mut *guard;
        if let Some(seq) = req.sequence {
            let id = ep.record.id.clone();
            if let Some(bytes) = self
                .blocking(move |s| s.observation_by_sequence(&id, seq))
                .await?
            {
                return pb::ObserveResponse::decode(bytes.as_slice())
                    .map_err(|e| ServiceError::Internal(format!("stored response: {e}")));
            }
        }
        if ep.record.status != ACTIVE {
            return Err(ServiceError::FailedPrecondition(format!(
                "episode {} is no longer active ({})",
                ep.record.id, ep.record.end_reason
            )));
        }
        // Validate everything before touching the episode. Decoding converts megabytes of
        // pixels (and fully decodes JPEG/PNG uploads): off the async workers, so other
        // episodes' requests are not held up behind it.
        let config = Arc::clone(&ep.config);
        let obs = tokio::task::spawn_blocking(move || observation::decode(req, &config))
            .await
            .map_err(|e| ServiceError::Internal(format!("decoding task failed: {e}")))??;

        // Phase 1, under the lock: pose bookkeeping, map update, rules, command.
        let mut record = ep.record.clone();
        if let Some([x, y, _]) = record.last_pose {
            record.path_length_m += ((obs.pose.x - x).powi(2) + (obs.pose.y - y).powi(2)).sqrt();
        }
        record.last_pose = Some([obs.pose.x, obs.pose.y, obs.pose.yaw]);
        record.observations += 1;
        record.updated_at = now_s();
        let pose2 = crate::robot_action::Pose2::new(obs.pose.x, obs.pose.y, obs.pose.yaw);
        let mut cameras = Vec::with_capacity(obs.views.len());
        for v in &obs.views {
            let spec = ep
                .config
                .view(&v.name)
                .ok_or_else(|| ServiceError::Internal(format!("view {} vanished", v.name)))?;
            cameras.push((decision::camera_model(spec), decision::depth_image(v)));
        }
        let views: Vec<_> = cameras.iter().map(|(c, d)| (*c, d)).collect();
        let step = ep
            .runtime
            .robot
            .observe(&pose2, &views)
            .map_err(|e| ServiceError::invalid("views", e.to_string()))?;
        for v in obs.views.iter() {
            ep.runtime
                .latest_views
                .insert(v.name.clone(), Arc::new(v.clone()));
        }
        ep.runtime
            .trajectory
            .push([obs.pose.x as f32, obs.pose.y as f32]);
        if let Some(plan) = &step.plan {
            ep.runtime.last_path = plan.path.clone();
        }

        use crate::robot_action::TargetStatus;
        let wall = record.updated_at - record.created_at;
        let outcome = if wall > ep.config.limits.max_wall_time_s {
            Some(finish(
                &mut record,
                "max_wall_time",
                pb::EpisodeStatus::Failed,
            ))
        } else if record.steps >= ep.config.limits.max_steps {
            Some(finish(&mut record, "max_steps", pb::EpisodeStatus::Failed))
        } else {
            match &step.target_status {
                TargetStatus::Active { recovering, .. } => {
                    record.steps += 1;
                    let reason = if *recovering {
                        "recovery"
                    } else {
                        "follow path"
                    };
                    Some(StepOutcome {
                        command: decision::to_pb_command(&step.command, reason),
                        decision: None,
                    })
                }
                TargetStatus::Stopped => {
                    Some(finish(&mut record, "stop", pb::EpisodeStatus::Stopped))
                }
                TargetStatus::Ended {
                    stop_episode: true, ..
                } => Some(finish(
                    &mut record,
                    "vision stop target reached",
                    pb::EpisodeStatus::Stopped,
                )),
                TargetStatus::NoTarget | TargetStatus::Ended { .. } => {
                    if ep.runtime.deciding {
                        Some(StepOutcome {
                            command: decision::hold_command("decision in progress"),
                            decision: None,
                        })
                    } else if record.decisions >= ep.config.limits.max_decisions {
                        Some(finish(
                            &mut record,
                            "max_decisions",
                            pb::EpisodeStatus::Failed,
                        ))
                    } else {
                        None
                    }
                }
            }
        };
        if let Some(outcome) = outcome {
            ep.runtime.current_target = ep.runtime.robot.target().map(|t| t.point);
            let response = self.commit(ep, record, &obs, outcome, started).await?;
            return Ok(response);
        }

        // The views of this decision: this observation's, or gathered by a look-around.
        use crate::look_around::{self, FrameAt, LookAround, Next};
        let at = FrameAt {
            pose: obs.pose,
            step: record.steps,
        };
        let (views, look_around_trace) =
            if !ep.config.look_around || look_around::rig_covers_all(&ep.config) {
                let mut held = std::collections::BTreeMap::new();
                look_around::capture(
                    &mut held,
                    &ep.config,
                    &ep.runtime.latest_views,
                    at,
                    obs.pose.yaw,
                );
                (look_around::ordered(&held), None)
            } else {
                let la = ep.runtime.look_around.get_or_insert_with(|| {
                    LookAround::start(&ep.config, &ep.runtime.latest_views, at)
                });
                match la.step(&ep.config, &ep.runtime.latest_views, at) {
                    Next::Turn(cmd) => {
                        record.steps += 1;
                        let outcome = StepOutcome {
                            command: decision::to_pb_command(&cmd, "look-around"),
                            decision: None,
                        };
                        return self.commit(ep, record, &obs, outcome, started).await;
                    }
                    Next::Done => {
                        let trace = (la.turn_commands, la.trace(&ep.config));
                        let held = std::mem::take(&mut la.held);
                        ep.runtime.look_around = None;
                        (look_around::ordered(&held), Some(trace))
                    }
                }
            };
        let look_around_turns = look_around_trace.as_ref().map_or(0, |(turns, _)| *turns);
        if views.is_empty() {
            let outcome = StepOutcome {
                command: decision::hold_command("no view covers a planner direction"),
                decision: None,
            };
            return self.commit(ep, record, &obs, outcome, started).await;
        }

        // Phase 2, without the lock: the model stages.
        let input = DecisionInput {
            tenant: tenant.id.clone(),
            episode: record.id.clone(),
            config: Arc::clone(&ep.config),
            index: record.decisions,
            step: record.steps,
            pose: obs.pose,
            views,
            look_around_turns,
            history: ep.runtime.history.clone(),
            waypoints: ep.runtime.waypoints.clone(),
            visited_targets: ep.runtime.visited_targets.clone(),
        };
        ep.runtime.deciding = true;
        ep.record = record;
        drop(guard);
        let decision_started = std::time::Instant::now();
        let result = decision::run_models(&self.models, &self.prompts, &input).await;

        // Phase 3, under the lock again: apply the decision and answer.
        let mut guard = arc.lock().await;
        let ep = &mut *guard;
        ep.runtime.deciding = false;
        if ep.record.status != ACTIVE {
            // Ended by the client while the models were answering: nothing to apply.
            return Err(ServiceError::FailedPrecondition(format!(
                "episode {} ended during the decision ({})",
                ep.record.id, ep.record.end_reason
            )));
        }
        let mut record = ep.record.clone();
        let mut out = match result {
            Ok(out) => out,
            Err(e) => {
                let err = match e {
                    decision::DecisionError::Model(m) => model_error(m),
                    decision::DecisionError::Internal(m) => ServiceError::Internal(m),
                };
                if matches!(err, ServiceError::ResourceExhausted(_)) {
                    record.status = pb::EpisodeStatus::Failed as i32;
                    record.end_reason = format!("budget: {err}");
                }
                // Keep the map and counters of this observation; the client may retry it.
                record.state = ep
                    .runtime
                    .to_bytes()
                    .map_err(|e| ServiceError::Internal(format!("runtime state: {e}")))?;
                let r = record.clone();
                self.blocking(move |s| s.update_episode(&r)).await?;
                ep.record = record;
                return Err(err);
            }
        };
        let robot_started = std::time::Instant::now();
        let applied = decision::apply(&mut ep.runtime, &input, &mut out);
        let waypoint_id = ep.runtime.waypoints.len() as u32;
        ep.runtime.waypoints.push(crate::language_action::Waypoint {
            id: waypoint_id,
            x: input.pose.x,
            y: input.pose.y,
            description: if waypoint_id == 0 {
                "start".to_string()
            } else {
                format!("decision {} position", input.index)
            },
        });
        let action = decision::action_text(&out.language, &applied);
        ep.runtime.history.push(decision::HistoryRecord {
            index: input.index,
            step: input.step,
            pose: [input.pose.x, input.pose.y, input.pose.yaw],
            action: action.clone(),
            target_description: applied.description.clone(),
            thumbnail_jpeg: out.thumbnail.take().map(|t| t.jpeg),
        });
        if !applied.description.is_empty() {
            ep.runtime.visited_targets.push(applied.description.clone());
        }
        record.decisions += 1;
        // Replan from the same pose so this answer already carries a motion.
        let (command, path) = if applied.stop {
            ep.runtime.robot.stop();
            let o = finish(&mut record, "stop", pb::EpisodeStatus::Stopped);
            (o.command, Vec::new())
        } else {
            let cameras: Vec<(
                crate::robot_action::CameraModel,
                &crate::robot_action::DepthImage,
            )> = Vec::new();
            match ep.runtime.robot.observe(&pose2, &cameras) {
                Ok(s2) => match &s2.target_status {
                    TargetStatus::Active { .. } => {
                        record.steps += 1;
                        (
                            decision::to_pb_command(&s2.command, "follow path"),
                            s2.plan.map(|p| p.path).unwrap_or_default(),
                        )
                    }
                    TargetStatus::Ended {
                        stop_episode: true, ..
                    } => {
                        let o = finish(
                            &mut record,
                            "vision stop target reached",
                            pb::EpisodeStatus::Stopped,
                        );
                        (o.command, Vec::new())
                    }
                    _ => (
                        decision::hold_command("target already reached; deciding again"),
                        Vec::new(),
                    ),
                },
                Err(e) => {
                    out.fallbacks.push(format!("replanning failed: {e}"));
                    (decision::hold_command("replanning failed"), Vec::new())
                }
            }
        };
        ep.runtime.last_path = path.clone();
        ep.runtime.current_target = ep.runtime.robot.target().map(|t| t.point);
        let robot_ms = robot_started.elapsed().as_secs_f64() * 1000.0;
        let server_ms =
            (decision_started.elapsed().as_secs_f64() * 1000.0 - out.model_wait_ms).max(0.0);
        self.metrics
            .decision_server_seconds
            .observe(server_ms / 1000.0);
        let to_p2 = |p: [f64; 2]| pb::Point2 { x: p[0], y: p[1] };
        let mut details = out.details.clone();
        details["server_ms_excluding_models"] = serde_json::json!(server_ms);
        details["look_around_turns"] = serde_json::json!(input.look_around_turns);
        if let Some((_, trace)) = look_around_trace {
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
        let decision_pb = pb::Decision {
            index: input.index,
            time: now_s(),
            pose: Some(pb::Pose {
                x: input.pose.x,
                y: input.pose.y,
                yaw: input.pose.yaw,
            }),
            step: input.step,
            views: input.views.iter().map(|v| v.direction.clone()).collect(),
            action: decision::action_name(&out.language.action).into(),
            direction: match &out.language.action {
                crate::language_action::LanguageAction::Navigate { direction } => direction.clone(),
                _ => String::new(),
            },
            backtrack_waypoint: match &out.language.action {
                crate::language_action::LanguageAction::Backtrack { waypoint_id } => {
                    Some(*waypoint_id)
                }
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
            robot_ms,
            details_json: details.to_string(),
            waypoint_id: Some(waypoint_id),
        };
        tracing::info!(
            episode = %record.id,
            decision = input.index,
            action = %action,
            fallbacks = out.fallbacks.len(),
            "decision"
        );
        let response = self
            .commit(
                ep,
                record,
                &obs,
                StepOutcome {
                    command,
                    decision: Some(decision_pb),
                },
                started,
            )
            .await?;
        Ok(response)
    }

    /// Persists the observation (with its decision, if any) and the runtime, then answers.
    async fn commit(
        &self,
        ep: &mut LiveEpisode,
        mut record: EpisodeRecord,
        obs: &observation::Observation,
        outcome: StepOutcome,
        started: std::time::Instant,
    ) -> Result<pb::ObserveResponse, ServiceError> {
        record.state = ep
            .runtime
            .to_bytes()
            .map_err(|e| ServiceError::Internal(format!("runtime state: {e}")))?;
        let response = pb::ObserveResponse {
            command: Some(outcome.command),
            decision: outcome.decision.clone(),
            status: record.status,
            step: record.steps,
            sequence: obs.sequence,
            server_ms: started.elapsed().as_secs_f64() * 1000.0,
        };
        let observation_row = ObservationRecord {
            index: record.observations - 1,
            sequence: obs.sequence,
            timestamp_s: obs.timestamp_s,
            pose: [obs.pose.x, obs.pose.y, obs.pose.yaw],
            response: response.encode_to_vec(),
        };
        let decision_row = outcome.decision.as_ref().map(|d| DecisionRecord {
            index: d.index,
            decision: d.encode_to_vec(),
            thumbnail: ep
                .runtime
                .history
                .iter()
                .rev()
                .find(|h| h.index == d.index)
                .and_then(|h| h.thumbnail_jpeg.as_ref())
                .map(|t| t.to_vec()),
        });
        let r = record.clone();
        self.blocking(move |s| s.commit_observation(&r, &observation_row, decision_row.as_ref()))
            .await?;
        ep.record = record;
        self.metrics
            .observe_seconds
            .observe(started.elapsed().as_secs_f64());
        Ok(response)
    }

    fn check_profiles(&self, config: &EpisodeConfig) -> Result<(), ServiceError> {
        for (field, name) in [
            ("profiles.language_action", &config.language_profile),
            ("profiles.vision_action", &config.vision_profile),
        ] {
            if let Some(n) = name
                && !self.models.config().profiles.contains_key(n)
            {
                return Err(ServiceError::invalid(
                    field,
                    format!(
                        "unknown model profile {n:?}; configured: {}",
                        self.models
                            .config()
                            .profiles
                            .keys()
                            .cloned()
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
        }
        Ok(())
    }

    pub async fn trace(&self, tenant: &Tenant, id: &str) -> Result<pb::Trace, ServiceError> {
        let ep = self.episode(tenant, id).await?;
        let episode_id = ep.lock().await.record.id.clone();
        let e = episode_id.clone();
        let rows = self.blocking(move |s| s.decisions(&e)).await?;
        let mut decisions = Vec::with_capacity(rows.len());
        for r in rows {
            decisions.push(
                pb::Decision::decode(r.decision.as_slice())
                    .map_err(|e| ServiceError::Internal(format!("stored decision: {e}")))?,
            );
        }
        Ok(pb::Trace {
            episode_id,
            decisions,
        })
    }

    pub async fn trajectory(
        &self,
        tenant: &Tenant,
        id: &str,
    ) -> Result<Vec<ObservationRecord>, ServiceError> {
        let ep = self.episode(tenant, id).await?;
        let e = ep.lock().await.record.id.clone();
        self.blocking(move |s| s.observations(&e)).await
    }

    pub async fn map(&self, tenant: &Tenant, id: &str) -> Result<pb::MapImage, ServiceError> {
        let ep = self.episode(tenant, id).await?;
        let ep = ep.lock().await;
        let rt = &ep.runtime;
        let map = rt.robot.map().ok_or_else(|| {
            ServiceError::FailedPrecondition(format!(
                "episode {id} has no map yet: send an observation"
            ))
        })?;
        let waypoints: Vec<(u32, [f64; 2])> =
            rt.waypoints.iter().map(|w| (w.id, [w.x, w.y])).collect();
        let overlay = crate::map_picture::Overlay {
            trajectory: &rt.trajectory,
            waypoints: &waypoints,
            target: rt.current_target,
            path: &rt.last_path,
            robot: ep.record.last_pose,
        };
        let (png, width, height) =
            crate::map_picture::draw(map, &overlay).map_err(ServiceError::Internal)?;
        Ok(pb::MapImage {
            png,
            width,
            height,
            resolution_m: map.cell_size(),
        })
    }

    pub async fn usage(
        &self,
        tenant: &Tenant,
        req: pb::GetUsageRequest,
    ) -> Result<pb::UsageReport, ServiceError> {
        if !req.tenant_id.is_empty() && req.tenant_id != tenant.id && !tenant.admin {
            return Err(ServiceError::PermissionDenied(
                "tenant_id: only admin tenants may read another tenant's usage".into(),
            ));
        }
        for (field, v) in [("since", req.since), ("until", req.until)] {
            if !v.is_finite() || v < 0.0 {
                return Err(ServiceError::invalid(field, "must be unix seconds >= 0"));
            }
        }
        if !req.episode_id.is_empty() {
            self.episode(tenant, &req.episode_id).await?;
        }
        let tenant_id = if req.tenant_id.is_empty() {
            tenant.id.clone()
        } else {
            req.tenant_id.clone()
        };
        let to_time = |s: f64| {
            (s > 0.0).then(|| std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(s))
        };
        let filter = crate::model::UsageFilter {
            tenant: Some(tenant_id.clone()),
            episode: (!req.episode_id.is_empty()).then(|| req.episode_id.clone()),
            since: to_time(req.since),
            until: to_time(req.until),
        };
        let models = self.models.clone();
        let summary = tokio::task::spawn_blocking(move || models.usage(&filter))
            .await
            .map_err(|e| ServiceError::Internal(format!("usage task: {e}")))?
            .map_err(model_error)?;
        Ok(crate::service::usage::to_pb(
            tenant_id,
            req.episode_id,
            &summary,
        ))
    }
}

/// Maps a model-layer failure to the service boundary.
pub fn model_error(e: ModelError) -> ServiceError {
    use crate::model::ErrorKind;
    let message = e.to_string();
    match e.kind() {
        ErrorKind::ResourceExhausted => ServiceError::ResourceExhausted(message),
        ErrorKind::Unavailable => ServiceError::Unavailable(message),
        ErrorKind::InvalidArgument => ServiceError::invalid("profiles", message),
        ErrorKind::InvalidOutput => ServiceError::Unavailable(message),
        ErrorKind::Refused => ServiceError::FailedPrecondition(message),
        ErrorKind::Internal => ServiceError::Internal(message),
    }
}

pub struct StepOutcome {
    pub command: pb::Command,
    pub decision: Option<pb::Decision>,
}

fn finish(record: &mut EpisodeRecord, reason: &str, status: pb::EpisodeStatus) -> StepOutcome {
    record.status = status as i32;
    record.end_reason = reason.into();
    StepOutcome {
        command: pb::Command {
            kind: pb::CommandKind::Stop as i32,
            body: Some(pb::command::Body::Discrete(pb::DiscreteAction::Stop as i32)),
            reason: reason.into(),
        },
        decision: None,
    }
}

pub fn to_pb_episode(r: &EpisodeRecord, config: &pb::CreateEpisodeRequest) -> pb::Episode {
    pb::Episode {
        id: r.id.clone(),
        tenant_id: r.tenant.clone(),
        status: r.status,
        end_reason: r.end_reason.clone(),
        config: Some(config.clone()),
        created_at: r.created_at,
        updated_at: r.updated_at,
        steps: r.steps,
        decisions: r.decisions,
        observations: r.observations,
        last_pose: r.last_pose.map(|[x, y, yaw]| pb::Pose { x, y, yaw }),
        path_length_m: r.path_length_m,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests;
