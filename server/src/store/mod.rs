//! Persistence of episodes, their observations and decisions.
//!
//! The core talks to an [`EpisodeStore`] trait: SQLite embedded ([`sqlite::SqliteStore`], the
//! default, one process per data directory) or PostgreSQL shared by several replicas
//! ([`postgres::PgStore`], `database_url`), where each episode is leased to one replica at
//! a time (see `postgres`).
use std::time::Duration;
pub mod data_dir_lock;
mod legacy_rows;
#[cfg(feature = "postgres")]
pub mod postgres;
pub mod sqlite;

/// One episode row. `config` and `state` are opaque bytes to the store: the encoded
/// `CreateEpisodeRequest` (defaults resolved) and the core's runtime snapshot. (One
/// migration looks inside the stored messages, to rewrite an older form: `legacy_rows`.)
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    pub id: String,
    pub tenant: String,
    pub status: i32,
    pub end_reason: String,
    pub config: Vec<u8>,
    pub created_at: f64,
    pub updated_at: f64,
    pub steps: u32,
    pub decisions: u32,
    pub observations: u32,
    pub last_pose: Option<[f64; 3]>,
    pub path_length_m: f64,
    pub state: Vec<u8>,
    /// The sensor time of the newest observation: the next may not be earlier.
    pub last_timestamp_s: Option<f64>,
    /// The row's generation on a shared store: every write bumps it, and a write is refused
    /// unless it names the version it was read at (always 0 on SQLite, which has one writer).
    pub version: i64,
}

/// One acknowledged observation: what came in (pose, time) and the encoded response.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationRecord {
    pub index: u32,
    pub sequence: Option<u64>,
    pub timestamp_s: f64,
    pub pose: [f64; 3],
    pub response: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DecisionRecord {
    pub index: u32,
    /// The encoded `lavira.v1.Decision`.
    pub decision: Vec<u8>,
    /// The planner's history thumbnail taken at this decision (JPEG). Stored once here
    /// rather than in every runtime snapshot, which is rewritten on each observation.
    pub thumbnail: Option<Vec<u8>>,
}

/// One entry of a runtime collection stored as rows beside the snapshot, so a write carries
/// what changed rather than the whole episode (`decision::runtime`): a history entry, a
/// waypoint, a direction tried without progress.
#[derive(Debug, Clone, PartialEq)]
pub struct EntryRow {
    /// Which collection (`decision::runtime::EntryKind`).
    pub kind: u8,
    /// Its key within the collection (a decision index, a waypoint id, a position).
    pub key: u32,
    /// The entry, serialised by the runtime.
    pub body: Vec<u8>,
}

/// The entry rows a commit changes: written (inserted or replaced) and deleted.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EntryChanges {
    pub upserts: Vec<EntryRow>,
    /// (kind, key) of the entries gone from their collections.
    pub deletes: Vec<(u8, u32)>,
}

impl EntryChanges {
    pub fn is_empty(&self) -> bool {
        self.upserts.is_empty() && self.deletes.is_empty()
    }
}

/// What restoring an episode's runtime reads beside its snapshot.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RuntimeParts {
    /// Every entry row, by kind then key.
    pub entries: Vec<EntryRow>,
    /// The poses of the acknowledged observations, by index: the trajectory.
    pub poses: Vec<[f64; 3]>,
    /// The history thumbnails (decision index, JPEG).
    pub thumbnails: Vec<(u32, Vec<u8>)>,
}

/// An image a model stage was sent for a decision: the JPEG exactly as it went out.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewRecord {
    /// `front`, `left`, `right`, `back` (the planner's views) or `grounding`.
    pub name: String,
    /// The stage it was sent to, as the ledger names it: `language_action`, `vision_action`.
    pub stage: String,
    pub width: u32,
    pub height: u32,
    pub jpeg: Vec<u8>,
}

/// A kept image without its bytes: what the trace lists.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewListing {
    pub decision: u32,
    pub name: String,
    pub stage: String,
    pub width: u32,
    pub height: u32,
    pub bytes: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("tenant {tenant} already has {limit} open episodes")]
    OpenLimit { tenant: String, limit: u32 },
    /// The write names a version or lease this replica no longer holds: another replica
    /// served the episode since (or holds it now). Nothing was written.
    #[error("episode {episode} changed on another replica")]
    Fenced { episode: String },
    /// The database or the file system failed; the cause says how.
    #[error("store failure")]
    Backend(#[source] crate::error::BoxError),
}

/// What taking an episode's lease found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lease {
    /// Held by this replica now; the row is at `version`.
    Taken { version: i64 },
    /// Another replica holds it and its lease has not run out.
    Busy,
    /// No such episode for this tenant.
    Missing,
}

pub struct Page {
    pub episodes: Vec<EpisodeRecord>,
    /// The cursor that continues after each episode (`positions[i]` resumes after
    /// `episodes[i]`), so a caller can end its page early.
    pub positions: Vec<i64>,
    pub next_cursor: Option<i64>,
}

/// A page of at most `limit` from rows read with one more than `limit` (the extra one tells
/// that more follow), each with its `seq`.
pub(crate) fn page(rows: Vec<(EpisodeRecord, i64)>, limit: u32) -> Page {
    let more = rows.len() > limit as usize;
    let mut episodes = Vec::with_capacity(rows.len());
    let mut positions = Vec::with_capacity(rows.len());
    let mut last_seq = None;
    for (r, seq) in rows.into_iter().take(limit as usize) {
        last_seq = Some(seq);
        episodes.push(r);
        positions.push(seq);
    }
    Page {
        episodes,
        positions,
        next_cursor: if more { last_seq } else { None },
    }
}

/// Synchronous by design: the core calls it from `spawn_blocking`.
pub trait EpisodeStore: Send + Sync + 'static {
    /// Inserts a new episode unless the tenant already has `max_open` active ones.
    fn create_episode(&self, record: &EpisodeRecord, max_open: u32) -> Result<(), StoreError>;
    /// The episode, only if it belongs to `tenant`.
    fn get_episode(&self, tenant: &str, id: &str) -> Result<Option<EpisodeRecord>, StoreError>;
    /// Newest first; `cursor` is the previous page's `next_cursor`.
    fn list_episodes(
        &self,
        tenant: &str,
        limit: u32,
        cursor: Option<i64>,
    ) -> Result<Page, StoreError>;
    /// Replaces the episode row (status changes, state snapshots); on a shared store it
    /// gives the lease back.
    fn update_episode(&self, record: &EpisodeRecord) -> Result<(), StoreError>;
    /// Atomically: the updated episode row, the observation, the decision if one was
    /// taken, and the runtime's changed entry rows. On a shared store only under this
    /// replica's lease at `record.version` ([`StoreError::Fenced`] otherwise), giving the
    /// lease back unless `keep_lease` (a decision still runs here).
    fn commit_observation(
        &self,
        record: &EpisodeRecord,
        observation: &ObservationRecord,
        decision: Option<&DecisionRecord>,
        entries: &EntryChanges,
        keep_lease: bool,
    ) -> Result<(), StoreError>;
    /// The stored response to an earlier observation with this client sequence number.
    fn observation_by_sequence(
        &self,
        episode: &str,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError>;
    fn observations(&self, episode: &str) -> Result<Vec<ObservationRecord>, StoreError>;
    /// Every decision, whole (for the trace).
    fn decisions(&self, episode: &str) -> Result<Vec<DecisionRecord>, StoreError>;
    /// Only the history thumbnails (decision index, JPEG), in decision order: what restoring
    /// an episode needs, without reading the decisions themselves.
    fn thumbnails(&self, episode: &str) -> Result<Vec<(u32, Vec<u8>)>, StoreError>;
    /// The runtime's entry rows, by kind then key.
    fn entries(&self, episode: &str) -> Result<Vec<EntryRow>, StoreError>;
    /// The acknowledged observations' poses, by index (the pose columns only).
    fn poses(&self, episode: &str) -> Result<Vec<[f64; 3]>, StoreError>;
    /// Everything restoring the runtime reads beside the snapshot.
    fn runtime_parts(&self, episode: &str) -> Result<RuntimeParts, StoreError> {
        Ok(RuntimeParts {
            entries: self.entries(episode)?,
            poses: self.poses(episode)?,
            thumbnails: self.thumbnails(episode)?,
        })
    }

    /// Whether several processes share this store: the core then leases each episode
    /// before it serves it, and reads rows rather than trusting its own copies.
    fn shared(&self) -> bool {
        false
    }
    /// Takes (or extends) the episode's lease for `ttl` unless another replica holds it.
    /// One process per store needs none: always taken.
    fn take_lease(&self, _tenant: &str, _id: &str, _ttl: Duration) -> Result<Lease, StoreError> {
        Ok(Lease::Taken { version: 0 })
    }
    /// Extends a lease this replica holds; `false` when it holds it no longer.
    fn renew_lease(&self, _id: &str, _ttl: Duration) -> Result<bool, StoreError> {
        Ok(true)
    }
    /// Gives a lease this replica holds back, so another may serve the episode at once.
    fn release_lease(&self, _id: &str) -> Result<(), StoreError> {
        Ok(())
    }

    /// Keeps the images of decision `decision` (stored at `at`, unix seconds), then deletes
    /// the episode's oldest decisions' images while it keeps more than `max_episode_bytes`
    /// (the new ones too, when they alone are more).
    fn put_views(
        &self,
        episode: &str,
        decision: u32,
        views: &[ViewRecord],
        at: f64,
        max_episode_bytes: u64,
    ) -> Result<(), StoreError>;
    /// One kept image.
    fn view(
        &self,
        episode: &str,
        decision: u32,
        name: &str,
    ) -> Result<Option<ViewRecord>, StoreError>;
    /// Every kept image of the episode, without bytes, by decision then name.
    fn view_listing(&self, episode: &str) -> Result<Vec<ViewListing>, StoreError>;
    /// Deletes the images stored before `before` (unix seconds); returns how many.
    fn prune_views(&self, before: f64) -> Result<u64, StoreError>;
}
