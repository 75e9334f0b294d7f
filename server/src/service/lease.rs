//! Episodes across replicas: on a shared store (PostgreSQL) an episode is served by the
//! replica holding its lease (see `store::postgres`). The in-process lock still orders the
//! calls of one replica; the lease orders replicas.
//!
//! - An observation (or an end, or a map) takes the lease before it reads anything of the
//!   episode, waiting up to [`LEASE_WAIT`] while another replica holds it, then answers a
//!   retryable UNAVAILABLE. A copy whose version is behind the row's is reloaded first, so a
//!   replica never steps a runtime another replica has moved on from.
//! - Commits write only under the lease at the version read, and give it back, except
//!   while a decision runs here: then the lease stays (renewed every third of its
//!   [`LEASE_TTL`]) and observations reaching another replica wait, while this replica
//!   answers its own HOLD.
//! - A killed replica's lease runs out after [`LEASE_TTL`]; the next replica to take it
//!   reloads the episode as committed, every acknowledged observation included.
use super::Core;
use super::live::{LiveEpisode, Shared};
use crate::error::ServiceError;
use crate::store::Lease;
use crate::tenants::Tenant;
use std::time::{Duration, Instant};
use tokio::sync::OwnedMutexGuard;

/// How long a lease lasts unless renewed: the longest a killed replica keeps an episode.
pub const LEASE_TTL: Duration = Duration::from_secs(10);

/// How long an observation waits for another replica's lease (longer than [`LEASE_TTL`],
/// so a dead holder's lease runs out within it).
pub const LEASE_WAIT: Duration = Duration::from_secs(15);

impl Core {
    /// The episode locked in this process and, on a shared store, leased to it, with a
    /// copy as new as the store's.
    pub(super) async fn lock_leased(
        &self,
        tenant: &Tenant,
        id: &str,
    ) -> Result<(Shared, OwnedMutexGuard<LiveEpisode>), ServiceError> {
        let (arc, mut ep) = self.lock_live(tenant, id).await?;
        if self.shared {
            self.take_lease(tenant, &mut ep).await?;
        }
        Ok((arc, ep))
    }

    async fn take_lease(&self, tenant: &Tenant, ep: &mut LiveEpisode) -> Result<(), ServiceError> {
        let id = ep.record.id.clone();
        let started = Instant::now();
        let mut pause = Duration::from_millis(5);
        loop {
            let (t, i) = (tenant.id.clone(), id.clone());
            match self
                .blocking(move |s| s.take_lease(&t, &i, LEASE_TTL))
                .await?
            {
                Lease::Taken { version } => {
                    if version != ep.record.version {
                        // Another replica committed since this copy was made.
                        // Reloaded in place: the table keeps serving this copy. One ended
                        // there leaves the table, as an ended episode does.
                        *ep = self.load(tenant, &id).await?;
                        if ep.record.status != super::ACTIVE {
                            self.live.remove(&id);
                        }
                    }
                    return Ok(());
                }
                Lease::Missing => {
                    return Err(ServiceError::not_found(format!("episode {id}")));
                }
                Lease::Busy if started.elapsed() + pause > LEASE_WAIT => {
                    return Err(ServiceError::unavailable(format!(
                        "episode {id} is being served by another replica (its lease is held, \
                         a decision may be running there); send the call again"
                    )));
                }
                Lease::Busy => {
                    tokio::time::sleep(pause).await;
                    pause = (pause * 2).min(Duration::from_millis(100));
                }
            }
        }
    }

    /// Gives this replica's lease on `id` back (best effort: a lease kept by mistake runs
    /// out on its own, and fencing keeps a late writer out).
    pub(super) async fn release_lease(&self, id: &str) {
        if !self.shared {
            return;
        }
        let i = id.to_owned();
        if let Err(e) = self.blocking(move |s| s.release_lease(&i)).await {
            tracing::warn!(episode = %id, error = %crate::error::WithCauses(&e), "giving the episode's lease back failed");
        }
    }

    /// After a failed observation: the lease goes back unless a decision still runs here
    /// (or another call of this replica holds the episode and will give it back itself).
    pub(super) async fn release_after_failure(&self, tenant: &str, id: &str) {
        if !self.shared {
            return;
        }
        if let Some(arc) = self.live.get(tenant, id) {
            let Ok(mut ep) = arc.try_lock() else {
                return;
            };
            if ep.deciding() {
                return;
            }
        }
        self.release_lease(id).await;
    }

    /// Keeps the lease of an episode whose decision runs without the episode's lock, until
    /// the returned handle is dropped. `None` on a store of one process.
    pub(super) fn renew_lease_while_deciding(
        &self,
        id: &str,
    ) -> Option<tokio_util::task::AbortOnDropHandle<()>> {
        if !self.shared {
            return None;
        }
        let store = self.store.clone();
        let id = id.to_owned();
        let task = tokio::spawn(async move {
            loop {
                tokio::time::sleep(LEASE_TTL / 3).await;
                let (s, i) = (store.clone(), id.clone());
                let renewed = tokio::task::spawn_blocking(move || s.renew_lease(&i, LEASE_TTL))
                    .await
                    .map_err(|e| e.to_string())
                    .and_then(|r| r.map_err(|e| e.to_string()));
                match renewed {
                    Ok(true) => {}
                    Ok(false) => {
                        // Its commit will be fenced: the decision is lost, not misapplied.
                        tracing::warn!(episode = %id, "lost the episode's lease during a decision");
                        return;
                    }
                    Err(error) => {
                        tracing::warn!(episode = %id, %error, "renewing the episode's lease failed");
                    }
                }
            }
        });
        Some(tokio_util::task::AbortOnDropHandle::new(task))
    }
}
