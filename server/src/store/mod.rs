//! Persistence of episodes, their observations and decisions.
//!
//! The core talks to an [`EpisodeStore`] trait so a shared store for several replicas can be
//! added without touching it; the embedded implementation is SQLite ([`sqlite::SqliteStore`]).
pub mod data_dir_lock;
mod legacy_rows;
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
    /// SQLite or the file system failed; the cause says how.
    #[error("store failure")]
    Backend(#[source] crate::error::BoxError),
}

pub struct Page {
    pub episodes: Vec<EpisodeRecord>,
    /// The cursor that continues after each episode (`positions[i]` resumes after
    /// `episodes[i]`), so a caller can end its page early.
    pub positions: Vec<i64>,
    pub next_cursor: Option<i64>,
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
    /// Replaces the episode row (status changes, state snapshots).
    fn update_episode(&self, record: &EpisodeRecord) -> Result<(), StoreError>;
    /// Atomically: the updated episode row, the observation, and the decision if one was taken.
    fn commit_observation(
        &self,
        record: &EpisodeRecord,
        observation: &ObservationRecord,
        decision: Option<&DecisionRecord>,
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
