//! The transport-free service core. Both the gRPC and the HTTP handlers authenticate, translate
//! their request into these calls, and translate the result back; nothing else.
use crate::config::Settings;
use crate::episode_config::{self, EpisodeConfig};
use crate::error::ServiceError;
use crate::observation;
use crate::store::{DecisionRecord, EpisodeRecord, EpisodeStore, ObservationRecord, StoreError};
use crate::tenants::{Tenant, TenantRegistry};
use lavira_proto::v1 as pb;
use prost::Message;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

pub mod metrics;

pub use metrics::ServiceMetrics;

/// An episode loaded in memory: its row, its decoded configuration and its runtime.
pub struct LiveEpisode {
    pub record: EpisodeRecord,
    pub config: EpisodeConfig,
    pub resolved: pb::CreateEpisodeRequest,
}

pub struct Core {
    pub settings: Arc<Settings>,
    pub tenants: Arc<TenantRegistry>,
    store: Arc<dyn EpisodeStore>,
    live: std::sync::Mutex<HashMap<String, Arc<tokio::sync::Mutex<LiveEpisode>>>>,
    pub metrics: Arc<ServiceMetrics>,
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
    ) -> Self {
        Self {
            settings,
            tenants,
            store,
            live: std::sync::Mutex::new(HashMap::new()),
            metrics,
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
        self.insert_live(LiveEpisode {
            record,
            config,
            resolved,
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
                    config,
                    resolved,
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
        let ep = self.episode(tenant, &req.episode_id).await?;
        let mut ep = ep.lock().await;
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
        // Validate everything before touching the episode.
        let obs = observation::decode(&req, &ep.config)?;

        let mut record = ep.record.clone();
        if let Some([x, y, _]) = record.last_pose {
            record.path_length_m += ((obs.pose.x - x).powi(2) + (obs.pose.y - y).powi(2)).sqrt();
        }
        record.last_pose = Some([obs.pose.x, obs.pose.y, obs.pose.yaw]);
        record.observations += 1;
        record.updated_at = now_s();

        let outcome = self.step(&ep, &mut record, &obs);
        let response = pb::ObserveResponse {
            command: Some(outcome.command),
            decision: outcome.decision.clone(),
            status: record.status,
            step: record.steps,
            sequence: obs.sequence,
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

    /// Applies one validated observation to the episode's runtime and picks the command.
    fn step(
        &self,
        ep: &LiveEpisode,
        record: &mut EpisodeRecord,
        _obs: &observation::Observation,
    ) -> StepOutcome {
        let wall = record.updated_at - record.created_at;
        if wall > ep.config.limits.max_wall_time_s {
            return finish(record, "max_wall_time", pb::EpisodeStatus::Failed);
        }
        if record.steps >= ep.config.limits.max_steps {
            return finish(record, "max_steps", pb::EpisodeStatus::Failed);
        }
        StepOutcome {
            command: pb::Command {
                kind: pb::CommandKind::Hold as i32,
                body: None,
                reason: "no target yet".into(),
            },
            decision: None,
        }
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
        let _ep = self.episode(tenant, id).await?;
        Err(ServiceError::FailedPrecondition(format!(
            "episode {id} has no map yet"
        )))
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
        if !req.episode_id.is_empty() {
            self.episode(tenant, &req.episode_id).await?;
        }
        let tenant_id = if req.tenant_id.is_empty() {
            tenant.id.clone()
        } else {
            req.tenant_id.clone()
        };
        Ok(pb::UsageReport {
            tenant_id,
            episode_id: req.episode_id,
            totals: Some(pb::UsageTotals::default()),
            groups: Vec::new(),
        })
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
