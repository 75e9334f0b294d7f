//! The episodes held in memory: the live table, the per-episode lock, the pending decision,
//! and eviction (an ended episode leaves at once, an idle one after `episode_idle_s`).
//!
//! A live episode's runtime is `None` once the episode is evicted or its in-memory state can
//! no longer be trusted (a failed commit, a failed blocking step): whoever holds the lock
//! then reloads the episode from the store, which has every acknowledged observation. So
//! the runtime never runs ahead of what was committed for longer than one failed call.
use crate::decision::Runtime;
use crate::episode_config::EpisodeConfig;
use crate::error::ServiceError;
use crate::store::EpisodeRecord;
use lavira_proto::v1 as pb;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// An episode loaded in memory: its row, its decoded configuration and its runtime.
pub struct LiveEpisode {
    pub record: EpisodeRecord,
    /// Shared with the work an observation hands off (decoding, the model stages): a
    /// pointer copy per observation, not the configuration's views and strings.
    pub config: Arc<EpisodeConfig>,
    pub resolved: pb::CreateEpisodeRequest,
    /// `None`: evicted or untrusted; reload from the store (see the module docs).
    pub runtime: Option<Runtime>,
    /// The decision in flight, if any (at most one per episode).
    pub pending: Option<PendingDecision>,
    pub last_used: Instant,
}

pub type Shared = Arc<tokio::sync::Mutex<LiveEpisode>>;

impl LiveEpisode {
    pub fn new(
        record: EpisodeRecord,
        config: Arc<EpisodeConfig>,
        resolved: pb::CreateEpisodeRequest,
        runtime: Runtime,
    ) -> Self {
        Self {
            record,
            config,
            resolved,
            runtime: Some(runtime),
            pending: None,
            last_used: Instant::now(),
        }
    }

    pub fn runtime(&self) -> Result<&Runtime, ServiceError> {
        self.runtime.as_ref().ok_or_else(evicted)
    }

    pub fn runtime_mut(&mut self) -> Result<&mut Runtime, ServiceError> {
        self.runtime.as_mut().ok_or_else(evicted)
    }

    /// Whether a decision is running now. A pending entry whose task is gone (it failed,
    /// panicked or was cancelled without answering) is cleared here, so it cannot hold the
    /// episode in "decision in progress".
    pub fn deciding(&mut self) -> bool {
        let running = self.pending.as_ref().is_some_and(PendingDecision::running);
        if !running {
            self.pending = None;
        }
        running
    }
}

pub(super) fn evicted() -> ServiceError {
    ServiceError::unavailable("episode state was reset; retry the call")
}

/// The answer of a decision in flight, for a retry of the observation that started it.
pub type Answer = Option<Result<pb::ObserveResponse, ServiceError>>;

/// The decision in flight for one observation: its reserved index and sequence, and where
/// its answer will appear.
pub struct PendingDecision {
    pub index: u32,
    pub sequence: Option<u64>,
    answer: watch::Receiver<Answer>,
}

/// Held by the task running the decision; dropping it unanswered (panic, cancellation)
/// ends the pending state: waiting retries are told to try again.
pub struct PendingAnswer(watch::Sender<Answer>);

impl PendingAnswer {
    pub fn send(self, answer: Result<pb::ObserveResponse, ServiceError>) {
        // No receiver left is fine: nobody retried.
        let _ = self.0.send(Some(answer));
    }
}

impl PendingDecision {
    pub fn new(index: u32, sequence: Option<u64>) -> (Self, PendingAnswer) {
        let (tx, rx) = watch::channel(None);
        (
            Self {
                index,
                sequence,
                answer: rx,
            },
            PendingAnswer(tx),
        )
    }

    fn running(&self) -> bool {
        self.answer.borrow().is_none() && self.answer.has_changed().is_ok()
    }

    /// A receiver for the answer (a retry of the same sequence waits on it).
    pub fn subscribe(&self) -> watch::Receiver<Answer> {
        self.answer.clone()
    }

    /// Waits for the answer of the decision behind `rx`.
    pub async fn wait(
        mut rx: watch::Receiver<Answer>,
    ) -> Result<pb::ObserveResponse, ServiceError> {
        match rx.wait_for(Option::is_some).await {
            Ok(answer) => match answer.as_ref() {
                Some(result) => result.clone(),
                None => Err(abandoned()),
            },
            Err(_) => Err(abandoned()),
        }
    }
}

fn abandoned() -> ServiceError {
    ServiceError::unavailable("the decision for this observation did not complete; send it again")
}

/// The live table: episode id → its tenant and shared live copy.
#[derive(Default)]
pub struct LiveTable {
    map: Mutex<HashMap<String, (String, Shared)>>,
    /// Observations in flight per episode id (waiting for its lock, stepping, deciding).
    in_flight: Mutex<HashMap<String, u32>>,
}

/// One observation's place among its episode's observations in flight; given back on drop.
pub struct ObservationSlot<'a> {
    table: &'a LiveTable,
    id: String,
}

impl Drop for ObservationSlot<'_> {
    fn drop(&mut self) {
        let mut in_flight = self
            .table
            .in_flight
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if let Some(n) = in_flight.get_mut(&self.id) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                in_flight.remove(&self.id);
            }
        }
    }
}

impl LiveTable {
    /// Counts an observation of episode `id` in flight, or refuses it when `max` are
    /// already: each would hold its body (up to `max_message_bytes`) while it waits.
    pub fn enter_observation(
        &self,
        id: &str,
        max: u32,
    ) -> Result<ObservationSlot<'_>, ServiceError> {
        let mut in_flight = self.in_flight.lock().unwrap_or_else(|e| e.into_inner());
        let n = in_flight.entry(id.to_owned()).or_insert(0);
        if *n >= max {
            return Err(ServiceError::ResourceExhausted(format!(
                "{max} observations of this episode are in flight already; send the next when one has been answered"
            )));
        }
        *n += 1;
        Ok(ObservationSlot {
            table: self,
            id: id.to_owned(),
        })
    }

    /// The episode, only if it is `tenant`'s: another tenant's id misses like an unknown
    /// one, without waiting for its lock, so both take the same path (a store lookup) and
    /// the timing does not tell that the episode exists.
    pub fn get(&self, tenant: &str, id: &str) -> Option<Shared> {
        self.map.lock().ok().and_then(|m| {
            m.get(id)
                .filter(|(owner, _)| owner == tenant)
                .map(|(_, ep)| ep.clone())
        })
    }

    /// Inserts unless another loader got in first; returns the copy in the table.
    pub fn insert_or_get(&self, id: &str, ep: LiveEpisode) -> Shared {
        match self.map.lock() {
            Ok(mut m) => m
                .entry(id.to_string())
                .or_insert_with(|| {
                    let tenant = ep.record.tenant.clone();
                    (tenant, Arc::new(tokio::sync::Mutex::new(ep)))
                })
                .1
                .clone(),
            Err(_) => Arc::new(tokio::sync::Mutex::new(ep)),
        }
    }

    /// Takes the episode out of memory. The caller holds its lock and clears its runtime,
    /// so a task still holding the old copy reloads instead of using it.
    pub fn remove(&self, id: &str) {
        if let Ok(mut m) = self.map.lock() {
            m.remove(id);
        }
    }

    pub fn len(&self) -> usize {
        self.map.lock().map(|m| m.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Evicts episodes unused for `idle` that nobody holds and that have no decision in
    /// flight; returns the (tenant, id) of those that left. Episodes in use are skipped,
    /// not waited for.
    pub fn evict_idle(&self, idle: Duration) -> Vec<(String, String)> {
        let entries: Vec<(String, Shared)> = match self.map.lock() {
            Ok(m) => m.iter().map(|(k, (_, v))| (k.clone(), v.clone())).collect(),
            Err(_) => return Vec::new(),
        };
        let mut evicted = Vec::new();
        for (id, ep) in entries {
            let Ok(mut guard) = ep.try_lock() else {
                continue;
            };
            if guard.last_used.elapsed() < idle || guard.deciding() {
                continue;
            }
            guard.runtime = None;
            self.remove(&id);
            evicted.push((guard.record.tenant.clone(), id));
        }
        evicted
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    /// A decision task that dies without answering (a panic, a cancelled task) cannot leave
    /// the episode "deciding": the entry clears itself and a waiting retry is told to retry.
    #[tokio::test]
    async fn a_pending_decision_whose_task_died_clears_itself() {
        let (pending, answer) = PendingDecision::new(3, Some(7));
        let waiter = tokio::spawn(PendingDecision::wait(pending.subscribe()));
        let (resolved, config) = crate::episode_config::resolve(
            pb::CreateEpisodeRequest {
                instruction: "walk to the sofa".into(),
                ..Default::default()
            },
            &crate::config::EpisodeDefaults::default(),
        )
        .unwrap();
        let runtime = Runtime::new(&config);
        let mut ep = LiveEpisode::new(
            EpisodeRecord {
                id: "e".into(),
                tenant: "t".into(),
                status: 1,
                end_reason: String::new(),
                config: Vec::new(),
                created_at: 0.0,
                updated_at: 0.0,
                steps: 0,
                decisions: 0,
                observations: 4,
                last_pose: None,
                last_timestamp_s: None,
                version: 0,
                path_length_m: 0.0,
                state: Vec::new(),
            },
            Arc::new(config),
            resolved,
            runtime,
        );
        ep.pending = Some(pending);
        assert!(ep.deciding());
        let task = std::thread::spawn(move || {
            let _answer = answer;
            panic!("the decision task dies");
        });
        assert!(task.join().is_err());
        assert!(!ep.deciding(), "no longer deciding");
        assert!(ep.pending.is_none(), "the entry is gone");
        match waiter.await.unwrap() {
            Err(e @ ServiceError::Unavailable { .. }) => {
                assert!(e.to_string().contains("send it again"), "{e}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[tokio::test]
    async fn a_retry_waiting_on_a_decision_gets_its_answer() {
        let (pending, answer) = PendingDecision::new(0, Some(1));
        let waiter = tokio::spawn(PendingDecision::wait(pending.subscribe()));
        let response = pb::ObserveResponse {
            step: 5,
            ..Default::default()
        };
        answer.send(Ok(response.clone()));
        assert_eq!(waiter.await.unwrap().unwrap(), response);
    }
}
