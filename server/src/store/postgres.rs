//! PostgreSQL, the store several replicas share (`database_url`): episodes, observations,
//! decisions and runtime snapshots here; the model layer's cache, ledger and budget
//! reservations in the same database (`crate::model::database`).
//!
//! The store trait is synchronous (the core calls it on the blocking pool), the driver is
//! async: [`PgDatabase`] owns a small runtime of its own that drives the connections, and
//! a blocking caller waits on it with `block_on`; async callers spawn onto it. Plain TCP
//! (`NoTls`): the database belongs on a private network, or behind a TLS sidecar.
//!
//! An episode is served by one replica at a time: its row carries a lease (holder, expiry
//! on the database's clock) and a version bumped by every write. A replica takes the lease
//! before it touches the episode, reloads its copy when the version moved on, and writes
//! only while it still holds the lease at the version it read (the version is the fencing
//! token), so a replica whose lease ran out cannot overwrite what another committed since.
use super::{
    DecisionRecord, EntryChanges, EntryRow, EpisodeRecord, EpisodeStore, Lease, ObservationRecord,
    Page, StoreError, ViewListing, ViewRecord,
};
use crate::error::BoxError;
use deadpool_postgres::{Manager, ManagerConfig, Pool, RecyclingMethod};
use std::future::Future;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;
use tokio_postgres::NoTls;
use tokio_postgres::types::ToSql;

/// What failed talking to PostgreSQL; the driver's own error is the source (its text, and
/// the server's message beneath it, show with [`crate::error::WithCauses`]).
#[derive(Debug, thiserror::Error)]
pub enum PgError {
    #[error("database_url is not a PostgreSQL connection URL")]
    Url(#[source] tokio_postgres::Error),
    #[error("postgres query failed")]
    Query(#[from] tokio_postgres::Error),
    #[error("postgres connection pool")]
    Pool(#[from] deadpool_postgres::PoolError),
    #[error("postgres: {context}")]
    Setup {
        context: &'static str,
        #[source]
        source: BoxError,
    },
    #[error(
        "postgres schema version {found} is newer than this build knows ({known}); \
         refusing to use it (was it written by a newer lavira-server?)"
    )]
    TooNew { found: i64, known: i64 },
    #[error("postgres schema migration {version} ({name}) failed")]
    Step {
        version: i64,
        name: &'static str,
        source: tokio_postgres::Error,
    },
    /// The start's retries ran out ([`PgDatabase::connect`]); the last failure beneath.
    #[error("not reachable after {attempts} attempts in {waited_s:.1} s")]
    GaveUp {
        attempts: u32,
        waited_s: f64,
        #[source]
        source: Box<PgError>,
    },
}

impl PgError {
    /// Whether the same request may succeed a moment later: the server cannot be reached
    /// (refused, reset, timed out, name not resolved yet) or is starting or stopping
    /// (SQLSTATE class 57P, too many connections). Not a malformed URL, a refused password
    /// or a schema too new: retrying those only delays the error.
    pub fn is_transient(&self) -> bool {
        fn driver(e: &tokio_postgres::Error) -> bool {
            match e.as_db_error() {
                Some(db) => {
                    let code = db.code().code();
                    code.starts_with("57P") || code == "53300"
                }
                // Connection-level failures carry the socket's error as their source, or
                // are the connection closing under us.
                None => {
                    e.is_closed()
                        || std::error::Error::source(e)
                            .is_some_and(|s| s.downcast_ref::<std::io::Error>().is_some())
                }
            }
        }
        match self {
            PgError::Query(e) | PgError::Step { source: e, .. } => driver(e),
            PgError::Pool(deadpool_postgres::PoolError::Backend(e)) => driver(e),
            PgError::Pool(deadpool_postgres::PoolError::Timeout(_)) => true,
            PgError::GaveUp { source, .. } => source.is_transient(),
            _ => false,
        }
    }

    pub fn setup(context: &'static str, source: impl Into<BoxError>) -> Self {
        PgError::Setup {
            context,
            source: source.into(),
        }
    }
}

/// One step of the schema, SQL run in the migration's transaction.
pub struct PgMigration {
    pub name: &'static str,
    pub sql: &'static str,
}

/// The schema, in order: append new steps, never edit applied ones. One table per concept.
pub const MIGRATIONS: &[PgMigration] = &[
    PgMigration {
        name: "episodes, observations and decisions",
        sql: "CREATE TABLE episodes (
                  seq BIGSERIAL PRIMARY KEY,
                  id TEXT NOT NULL UNIQUE,
                  tenant TEXT NOT NULL,
                  status INTEGER NOT NULL,
                  end_reason TEXT NOT NULL,
                  config BYTEA NOT NULL,
                  created_at DOUBLE PRECISION NOT NULL,
                  updated_at DOUBLE PRECISION NOT NULL,
                  steps BIGINT NOT NULL,
                  decisions BIGINT NOT NULL,
                  observations BIGINT NOT NULL,
                  last_pose DOUBLE PRECISION[],
                  path_length_m DOUBLE PRECISION NOT NULL,
                  state BYTEA NOT NULL,
                  last_timestamp_s DOUBLE PRECISION,
                  version BIGINT NOT NULL DEFAULT 0,
                  lease_holder TEXT,
                  lease_until TIMESTAMPTZ
              );
              CREATE INDEX episodes_tenant ON episodes (tenant, seq);
              CREATE INDEX episodes_open ON episodes (tenant) WHERE status = 1;
              CREATE TABLE observations (
                  episode_id TEXT NOT NULL REFERENCES episodes(id),
                  idx BIGINT NOT NULL,
                  sequence BIGINT,
                  timestamp_s DOUBLE PRECISION NOT NULL,
                  x DOUBLE PRECISION NOT NULL,
                  y DOUBLE PRECISION NOT NULL,
                  yaw DOUBLE PRECISION NOT NULL,
                  response BYTEA NOT NULL,
                  PRIMARY KEY (episode_id, idx)
              );
              CREATE UNIQUE INDEX observations_sequence
                  ON observations (episode_id, sequence) WHERE sequence IS NOT NULL;
              CREATE TABLE decisions (
                  episode_id TEXT NOT NULL REFERENCES episodes(id),
                  idx BIGINT NOT NULL,
                  decision BYTEA NOT NULL,
                  thumbnail BYTEA,
                  PRIMARY KEY (episode_id, idx)
              );",
    },
    PgMigration {
        name: "model_cache, model_calls and budget_reservations",
        sql: "CREATE TABLE model_cache (
                  key BYTEA PRIMARY KEY,
                  answer TEXT NOT NULL,
                  created_ms BIGINT NOT NULL
              );
              CREATE INDEX model_cache_created ON model_cache (created_ms);
              CREATE TABLE model_calls (
                  id BIGSERIAL PRIMARY KEY,
                  at_ms BIGINT NOT NULL,
                  tenant TEXT NOT NULL,
                  episode TEXT NOT NULL,
                  stage TEXT NOT NULL,
                  profile TEXT NOT NULL,
                  model TEXT NOT NULL,
                  input_tokens BIGINT,
                  cached_input_tokens BIGINT,
                  output_tokens BIGINT,
                  cost_pico BIGINT,
                  latency_us BIGINT NOT NULL,
                  attempts BIGINT NOT NULL,
                  cache_hit BOOLEAN NOT NULL,
                  saved_input_tokens BIGINT,
                  saved_output_tokens BIGINT,
                  saved_cost_pico BIGINT,
                  outcome TEXT NOT NULL,
                  estimated BOOLEAN NOT NULL DEFAULT FALSE
              );
              CREATE INDEX model_calls_tenant_at ON model_calls (tenant, at_ms);
              CREATE INDEX model_calls_episode ON model_calls (episode);
              CREATE TABLE budget_accounts (
                  scope TEXT PRIMARY KEY,
                  spent_cost_pico BIGINT NOT NULL,
                  spent_tokens BIGINT NOT NULL
              );
              CREATE TABLE budget_reservations (
                  id TEXT NOT NULL,
                  scope TEXT NOT NULL,
                  cost_pico BIGINT NOT NULL,
                  tokens BIGINT NOT NULL,
                  expires_at TIMESTAMPTZ NOT NULL,
                  PRIMARY KEY (id, scope)
              );
              CREATE INDEX budget_reservations_scope ON budget_reservations (scope);",
    },
    PgMigration {
        // Apart from `decisions`: pruned by size and age without touching the trace.
        name: "decision_views: the images each model stage was sent",
        sql: "CREATE TABLE decision_views (
                  episode_id TEXT NOT NULL REFERENCES episodes(id),
                  idx BIGINT NOT NULL,
                  name TEXT NOT NULL,
                  stage TEXT NOT NULL,
                  width BIGINT NOT NULL,
                  height BIGINT NOT NULL,
                  bytes BIGINT NOT NULL,
                  stored_at DOUBLE PRECISION NOT NULL,
                  jpeg BYTEA NOT NULL,
                  PRIMARY KEY (episode_id, idx, name)
              );
              CREATE INDEX decision_views_stored_at ON decision_views (stored_at);",
    },
    PgMigration {
        // Written per change, so an observation's write does not grow with the episode.
        name: "episode_entries: the runtime's growing collections as rows",
        sql: "CREATE TABLE episode_entries (
                  episode_id TEXT NOT NULL REFERENCES episodes(id),
                  kind SMALLINT NOT NULL,
                  key BIGINT NOT NULL,
                  body BYTEA NOT NULL,
                  PRIMARY KEY (episode_id, kind, key)
              );",
    },
];

/// Applies a commit's entry changes in its transaction.
async fn write_entries(
    tx: &deadpool_postgres::Transaction<'_>,
    episode: &str,
    changes: &EntryChanges,
) -> Result<(), PgError> {
    if changes.is_empty() {
        return Ok(());
    }
    let upsert = tx
        .prepare_cached(
            "INSERT INTO episode_entries (episode_id, kind, key, body) VALUES ($1, $2, $3, $4)
             ON CONFLICT (episode_id, kind, key) DO UPDATE SET body = EXCLUDED.body",
        )
        .await?;
    for e in &changes.upserts {
        tx.execute(
            &upsert,
            &[&episode, &i16::from(e.kind), &i64::from(e.key), &e.body],
        )
        .await?;
    }
    let delete = tx
        .prepare_cached(
            "DELETE FROM episode_entries WHERE episode_id = $1 AND kind = $2 AND key = $3",
        )
        .await?;
    for (kind, key) in &changes.deletes {
        tx.execute(&delete, &[&episode, &i16::from(*kind), &i64::from(*key)])
            .await?;
    }
    Ok(())
}

/// The advisory lock key migrations hold (any constant works; this spells "lavira").
const MIGRATION_LOCK: i64 = 0x6c61_7669_7261;

/// Connections per replica. Each observation's commit holds one briefly; model-layer writes
/// and reads share them.
const POOL_SIZE: usize = 16;

/// The connection pool and the runtime that drives it, shared by the episode store and the
/// model layer of one process.
pub struct PgDatabase {
    pool: Pool,
    handle: tokio::runtime::Handle,
    /// Dropped with `shutdown_background`: a runtime may not be dropped in async context.
    runtime: Option<tokio::runtime::Runtime>,
}

impl Drop for PgDatabase {
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

impl PgDatabase {
    fn build(url: &str) -> Result<Self, PgError> {
        let config = tokio_postgres::Config::from_str(url).map_err(PgError::Url)?;
        let manager = Manager::from_config(
            config,
            NoTls,
            ManagerConfig {
                recycling_method: RecyclingMethod::Fast,
            },
        );
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("lavira-pg")
            .enable_all()
            .build()
            .map_err(|e| PgError::setup("starting its runtime", e))?;
        let pool = Pool::builder(manager)
            .max_size(POOL_SIZE)
            .runtime(deadpool_postgres::Runtime::Tokio1)
            .wait_timeout(Some(Duration::from_secs(10)))
            .create_timeout(Some(Duration::from_secs(10)))
            .build()
            .map_err(|e| PgError::setup("building the pool", e))?;
        Ok(Self {
            pool,
            handle: runtime.handle().clone(),
            runtime: Some(runtime),
        })
    }

    /// Connects and brings the schema up to date (from async code: the server's start).
    /// While the database cannot be reached yet ([`PgError::is_transient`]: a container
    /// still starting, PostgreSQL initialising), tries again after pauses of 0.25 s doubling
    /// up to 5 s, for up to `wait` in all, each failed try logged; then the last error, in
    /// [`PgError::GaveUp`] when there was more than one try.
    pub async fn connect(url: &str, wait: Duration) -> Result<Arc<Self>, PgError> {
        let db = Arc::new(Self::build(url)?);
        let started = std::time::Instant::now();
        let mut pause = Duration::from_millis(250);
        let mut attempts = 0u32;
        loop {
            attempts += 1;
            let pool = db.pool.clone();
            let e = match db.run(async move { migrate(&pool).await }).await {
                Ok(()) => return Ok(db),
                Err(e) => e,
            };
            let waited = started.elapsed();
            if !e.is_transient() || waited + pause > wait {
                return Err(if attempts == 1 {
                    e
                } else {
                    PgError::GaveUp {
                        attempts,
                        waited_s: waited.as_secs_f64(),
                        source: Box::new(e),
                    }
                });
            }
            tracing::warn!(
                attempt = attempts,
                retry_in_s = pause.as_secs_f64(),
                error = %crate::error::WithCauses(&e),
                "database not reachable yet; trying again"
            );
            tokio::time::sleep(pause).await;
            pause = (pause * 2).min(Duration::from_secs(5));
        }
    }

    /// As [`PgDatabase::connect`], from a thread outside any runtime (tests, tools).
    pub fn connect_blocking(url: &str) -> Result<Arc<Self>, PgError> {
        let db = Arc::new(Self::build(url)?);
        db.block(migrate(&db.pool))?;
        Ok(db)
    }

    pub fn pool(&self) -> &Pool {
        &self.pool
    }

    /// The runtime that drives the connections (for work started without waiting on it).
    pub fn handle(&self) -> &tokio::runtime::Handle {
        &self.handle
    }

    /// Runs `f` to completion on the database runtime, blocking this thread: for the
    /// blocking pool and plain threads, never for async code.
    pub fn block<T>(&self, f: impl Future<Output = Result<T, PgError>>) -> Result<T, PgError> {
        self.handle.block_on(f)
    }

    /// Runs `f` on the database runtime and waits for it without blocking.
    pub async fn run<T: Send + 'static>(
        &self,
        f: impl Future<Output = Result<T, PgError>> + Send + 'static,
    ) -> Result<T, PgError> {
        self.handle
            .spawn(f)
            .await
            .map_err(|e| PgError::setup("a database task failed", e))?
    }
}

/// Applies the missing steps of [`MIGRATIONS`] in one transaction holding an advisory lock,
/// so replicas starting together apply each step once and none starts on a half-made schema.
async fn migrate(pool: &Pool) -> Result<(), PgError> {
    let mut client = pool.get().await?;
    let tx = client.transaction().await?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])
        .await?;
    // Looked up first: `CREATE TABLE IF NOT EXISTS` would log a server notice at every start.
    let exists: bool = tx
        .query_one("SELECT to_regclass('schema_migrations') IS NOT NULL", &[])
        .await?
        .try_get(0)?;
    if !exists {
        tx.batch_execute(
            "CREATE TABLE schema_migrations (
                 version BIGINT PRIMARY KEY,
                 name TEXT NOT NULL,
                 applied_at TIMESTAMPTZ NOT NULL DEFAULT now()
             )",
        )
        .await?;
    }
    let found: i64 = tx
        .query_one(
            "SELECT COALESCE(MAX(version), 0) FROM schema_migrations",
            &[],
        )
        .await?
        .try_get(0)?;
    let known = MIGRATIONS.len() as i64;
    if found > known {
        return Err(PgError::TooNew { found, known });
    }
    for (i, step) in MIGRATIONS.iter().enumerate().skip(found as usize) {
        let version = i as i64 + 1;
        let failed = |source| PgError::Step {
            version,
            name: step.name,
            source,
        };
        tx.batch_execute(step.sql).await.map_err(failed)?;
        tx.execute(
            "INSERT INTO schema_migrations (version, name) VALUES ($1, $2)",
            &[&version, &step.name],
        )
        .await
        .map_err(failed)?;
        tracing::info!(version, name = step.name, "postgres schema migrated");
    }
    tx.commit().await?;
    Ok(())
}

/// The episode store on PostgreSQL.
pub struct PgStore {
    db: Arc<PgDatabase>,
    /// This process's name in lease rows: unique per start, so a restarted replica does not
    /// mistake its predecessor's lease for its own.
    holder: String,
}

const ACTIVE: i32 = 1;

fn backend(e: impl Into<crate::error::BoxError>) -> StoreError {
    StoreError::Backend(e.into())
}

fn count(v: i64) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

const EPISODE_COLUMNS: &str = "id, tenant, status, end_reason, config, created_at, updated_at, \
     steps, decisions, observations, last_pose, path_length_m, state, last_timestamp_s, seq, \
     version";

fn row_to_episode(row: &tokio_postgres::Row) -> Result<(EpisodeRecord, i64), PgError> {
    let pose: Option<Vec<f64>> = row.try_get(10)?;
    Ok((
        EpisodeRecord {
            id: row.try_get(0)?,
            tenant: row.try_get(1)?,
            status: row.try_get(2)?,
            end_reason: row.try_get(3)?,
            config: row.try_get(4)?,
            created_at: row.try_get(5)?,
            updated_at: row.try_get(6)?,
            steps: count(row.try_get(7)?),
            decisions: count(row.try_get(8)?),
            observations: count(row.try_get(9)?),
            last_pose: pose.and_then(|p| Some([*p.first()?, *p.get(1)?, *p.get(2)?])),
            path_length_m: row.try_get(11)?,
            state: row.try_get(12)?,
            last_timestamp_s: row.try_get(13)?,
            version: row.try_get(15)?,
        },
        row.try_get(14)?,
    ))
}

/// An episode's fields as statement parameters: `$1` the id, `$2`–`$12` what every write of
/// the row sets; the insert and the fenced update append their own after them.
struct EpisodeValues {
    steps: i64,
    decisions: i64,
    observations: i64,
    pose: Option<Vec<f64>>,
}

impl EpisodeValues {
    fn of(r: &EpisodeRecord) -> Self {
        EpisodeValues {
            steps: i64::from(r.steps),
            decisions: i64::from(r.decisions),
            observations: i64::from(r.observations),
            pose: r.last_pose.map(|p| p.to_vec()),
        }
    }

    fn params<'a>(&'a self, r: &'a EpisodeRecord) -> Vec<&'a (dyn ToSql + Sync)> {
        vec![
            &r.id,
            &r.status,
            &r.end_reason,
            &r.config,
            &r.updated_at,
            &self.steps,
            &self.decisions,
            &self.observations,
            &self.pose,
            &r.path_length_m,
            &r.state,
            &r.last_timestamp_s,
        ]
    }
}

/// Writes the row if this process holds the lease at the version the record was read at;
/// `keep_lease`: a decision still runs here, the lease stays. Returns whether it wrote.
async fn write_episode(
    tx: &deadpool_postgres::Transaction<'_>,
    r: &EpisodeRecord,
    holder: &str,
    keep_lease: bool,
) -> Result<bool, PgError> {
    let values = EpisodeValues::of(r);
    let mut params = values.params(r);
    params.extend([&r.version as &(dyn ToSql + Sync), &holder, &keep_lease]);
    let n = tx
        .execute(
            "UPDATE episodes SET status = $2, end_reason = $3, config = $4, updated_at = $5,
                 steps = $6, decisions = $7, observations = $8, last_pose = $9,
                 path_length_m = $10, state = $11, last_timestamp_s = $12,
                 version = version + 1,
                 lease_holder = CASE WHEN $15 THEN lease_holder END,
                 lease_until = CASE WHEN $15 THEN lease_until END
             WHERE id = $1 AND version = $13 AND lease_holder = $14",
            &params,
        )
        .await?;
    Ok(n == 1)
}

fn fenced(id: &str) -> StoreError {
    StoreError::Fenced {
        episode: id.to_owned(),
    }
}

impl PgStore {
    pub fn new(db: Arc<PgDatabase>) -> Self {
        Self {
            db,
            holder: uuid::Uuid::new_v4().simple().to_string(),
        }
    }

    fn block<T>(&self, f: impl Future<Output = Result<T, PgError>>) -> Result<T, StoreError> {
        self.db.block(f).map_err(backend)
    }

    async fn client(&self) -> Result<deadpool_postgres::Client, PgError> {
        Ok(self.db.pool.get().await?)
    }
}

/// The ids of rows the `query` returns, as `T` from column 0 onwards via `f`.
async fn query_map<T>(
    client: &deadpool_postgres::Client,
    sql: &str,
    params: &[&(dyn ToSql + Sync)],
    f: impl Fn(&tokio_postgres::Row) -> Result<T, PgError>,
) -> Result<Vec<T>, PgError> {
    let stmt = client.prepare_cached(sql).await?;
    client.query(&stmt, params).await?.iter().map(f).collect()
}

impl EpisodeStore for PgStore {
    fn create_episode(&self, r: &EpisodeRecord, max_open: u32) -> Result<(), StoreError> {
        let inserted = self.block(async {
            let mut client = self.client().await?;
            let tx = client.transaction().await?;
            // Replicas creating episodes for one tenant at once count one after another.
            tx.execute(
                "SELECT pg_advisory_xact_lock(hashtext('open:' || $1))",
                &[&r.tenant],
            )
            .await?;
            let open: i64 = tx
                .query_one(
                    "SELECT COUNT(*) FROM episodes WHERE tenant = $1 AND status = $2",
                    &[&r.tenant, &ACTIVE],
                )
                .await?
                .try_get(0)?;
            if open >= i64::from(max_open) {
                return Ok(false);
            }
            let values = EpisodeValues::of(r);
            let mut params = values.params(r);
            params.extend([&r.tenant as &(dyn ToSql + Sync), &r.created_at, &r.version]);
            tx.execute(
                "INSERT INTO episodes (id, status, end_reason, config, updated_at, steps,
                     decisions, observations, last_pose, path_length_m, state,
                     last_timestamp_s, tenant, created_at, version)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15)",
                &params,
            )
            .await?;
            tx.commit().await?;
            Ok(true)
        })?;
        if inserted {
            Ok(())
        } else {
            Err(StoreError::OpenLimit {
                tenant: r.tenant.clone(),
                limit: max_open,
            })
        }
    }

    fn get_episode(&self, tenant: &str, id: &str) -> Result<Option<EpisodeRecord>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            let sql =
                format!("SELECT {EPISODE_COLUMNS} FROM episodes WHERE id = $1 AND tenant = $2");
            let rows = query_map(&client, &sql, &[&id, &tenant], row_to_episode).await?;
            Ok(rows.into_iter().next().map(|(r, _)| r))
        })
    }

    fn list_episodes(
        &self,
        tenant: &str,
        limit: u32,
        cursor: Option<i64>,
    ) -> Result<Page, StoreError> {
        let rows = self.block(async {
            let client = self.client().await?;
            let sql = format!(
                "SELECT {EPISODE_COLUMNS} FROM episodes WHERE tenant = $1 AND seq < $2
                 ORDER BY seq DESC LIMIT $3"
            );
            let after = cursor.unwrap_or(i64::MAX);
            let n = i64::from(limit) + 1;
            query_map(&client, &sql, &[&tenant, &after, &n], row_to_episode).await
        })?;
        Ok(super::page(rows, limit))
    }

    fn update_episode(&self, r: &EpisodeRecord) -> Result<(), StoreError> {
        let written = self.block(async {
            let mut client = self.client().await?;
            let tx = client.transaction().await?;
            let written = write_episode(&tx, r, &self.holder, false).await?;
            tx.commit().await?;
            Ok(written)
        })?;
        if written { Ok(()) } else { Err(fenced(&r.id)) }
    }

    fn commit_observation(
        &self,
        r: &EpisodeRecord,
        o: &ObservationRecord,
        d: Option<&DecisionRecord>,
        entries: &EntryChanges,
        keep_lease: bool,
    ) -> Result<(), StoreError> {
        let written = self.block(async {
            let mut client = self.client().await?;
            let tx = client.transaction().await?;
            if !write_episode(&tx, r, &self.holder, keep_lease).await? {
                // Dropped unfinished: rolled back.
                return Ok(false);
            }
            write_entries(&tx, &r.id, entries).await?;
            let sequence = o.sequence.map(|s| s as i64);
            tx.execute(
                "INSERT INTO observations (episode_id, idx, sequence, timestamp_s, x, y, yaw,
                     response)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
                &[
                    &r.id,
                    &i64::from(o.index),
                    &sequence,
                    &o.timestamp_s,
                    &o.pose[0],
                    &o.pose[1],
                    &o.pose[2],
                    &o.response,
                ],
            )
            .await?;
            if let Some(d) = d {
                tx.execute(
                    "INSERT INTO decisions (episode_id, idx, decision, thumbnail)
                     VALUES ($1, $2, $3, $4)
                     ON CONFLICT (episode_id, idx)
                     DO UPDATE SET decision = EXCLUDED.decision, thumbnail = EXCLUDED.thumbnail",
                    &[&r.id, &i64::from(d.index), &d.decision, &d.thumbnail],
                )
                .await?;
            }
            tx.commit().await?;
            Ok(true)
        })?;
        if written { Ok(()) } else { Err(fenced(&r.id)) }
    }

    fn observation_by_sequence(
        &self,
        episode: &str,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            let rows = query_map(
                &client,
                "SELECT response FROM observations WHERE episode_id = $1 AND sequence = $2",
                &[&episode, &(sequence as i64)],
                |row| Ok(row.try_get::<_, Vec<u8>>(0)?),
            )
            .await?;
            Ok(rows.into_iter().next())
        })
    }

    fn observations(&self, episode: &str) -> Result<Vec<ObservationRecord>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            query_map(
                &client,
                "SELECT idx, sequence, timestamp_s, x, y, yaw, response FROM observations
                 WHERE episode_id = $1 ORDER BY idx",
                &[&episode],
                |row| {
                    Ok(ObservationRecord {
                        index: count(row.try_get(0)?),
                        sequence: row.try_get::<_, Option<i64>>(1)?.map(|s| s as u64),
                        timestamp_s: row.try_get(2)?,
                        pose: [row.try_get(3)?, row.try_get(4)?, row.try_get(5)?],
                        response: row.try_get(6)?,
                    })
                },
            )
            .await
        })
    }

    fn decisions(&self, episode: &str) -> Result<Vec<DecisionRecord>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            query_map(
                &client,
                "SELECT idx, decision, thumbnail FROM decisions WHERE episode_id = $1
                 ORDER BY idx",
                &[&episode],
                |row| {
                    Ok(DecisionRecord {
                        index: count(row.try_get(0)?),
                        decision: row.try_get(1)?,
                        thumbnail: row.try_get(2)?,
                    })
                },
            )
            .await
        })
    }

    fn thumbnails(&self, episode: &str) -> Result<Vec<(u32, Vec<u8>)>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            query_map(
                &client,
                "SELECT idx, thumbnail FROM decisions
                 WHERE episode_id = $1 AND thumbnail IS NOT NULL ORDER BY idx",
                &[&episode],
                |row| Ok((count(row.try_get(0)?), row.try_get(1)?)),
            )
            .await
        })
    }

    fn entries(&self, episode: &str) -> Result<Vec<EntryRow>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            query_map(
                &client,
                "SELECT kind, key, body FROM episode_entries WHERE episode_id = $1
                 ORDER BY kind, key",
                &[&episode],
                |row| {
                    Ok(EntryRow {
                        kind: u8::try_from(row.try_get::<_, i16>(0)?).unwrap_or(u8::MAX),
                        key: count(row.try_get(1)?),
                        body: row.try_get(2)?,
                    })
                },
            )
            .await
        })
    }

    fn poses(&self, episode: &str) -> Result<Vec<[f64; 3]>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            query_map(
                &client,
                "SELECT x, y, yaw FROM observations WHERE episode_id = $1 ORDER BY idx",
                &[&episode],
                |row| Ok([row.try_get(0)?, row.try_get(1)?, row.try_get(2)?]),
            )
            .await
        })
    }

    fn shared(&self) -> bool {
        true
    }

    fn take_lease(&self, tenant: &str, id: &str, ttl: Duration) -> Result<Lease, StoreError> {
        self.block(async {
            let client = self.client().await?;
            let secs = ttl.as_secs_f64();
            let taken = query_map(
                &client,
                "UPDATE episodes
                 SET lease_holder = $3, lease_until = clock_timestamp() + make_interval(secs => $4)
                 WHERE id = $1 AND tenant = $2
                     AND (lease_holder IS NULL OR lease_holder = $3
                          OR lease_until < clock_timestamp())
                 RETURNING version",
                &[&id, &tenant, &self.holder, &secs],
                |row| Ok(row.try_get::<_, i64>(0)?),
            )
            .await?;
            if let Some(version) = taken.first() {
                return Ok(Lease::Taken { version: *version });
            }
            let exists = query_map(
                &client,
                "SELECT 1 FROM episodes WHERE id = $1 AND tenant = $2",
                &[&id, &tenant],
                |_| Ok(()),
            )
            .await?;
            Ok(if exists.is_empty() {
                Lease::Missing
            } else {
                Lease::Busy
            })
        })
    }

    fn renew_lease(&self, id: &str, ttl: Duration) -> Result<bool, StoreError> {
        self.block(async {
            let client = self.client().await?;
            let n = client
                .execute(
                    "UPDATE episodes
                     SET lease_until = clock_timestamp() + make_interval(secs => $3)
                     WHERE id = $1 AND lease_holder = $2",
                    &[&id, &self.holder, &ttl.as_secs_f64()],
                )
                .await?;
            Ok(n == 1)
        })
    }

    fn release_lease(&self, id: &str) -> Result<(), StoreError> {
        self.block(async {
            let client = self.client().await?;
            client
                .execute(
                    "UPDATE episodes SET lease_holder = NULL, lease_until = NULL
                     WHERE id = $1 AND lease_holder = $2",
                    &[&id, &self.holder],
                )
                .await?;
            Ok(())
        })
    }

    fn put_views(
        &self,
        episode: &str,
        decision: u32,
        views: &[ViewRecord],
        at: f64,
        max_episode_bytes: u64,
    ) -> Result<(), StoreError> {
        self.block(async {
            let mut client = self.client().await?;
            let tx = client.transaction().await?;
            let insert = tx
                .prepare_cached(
                    "INSERT INTO decision_views
                         (episode_id, idx, name, stage, width, height, bytes, stored_at, jpeg)
                     VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)
                     ON CONFLICT (episode_id, idx, name) DO UPDATE SET
                         stage = EXCLUDED.stage, width = EXCLUDED.width,
                         height = EXCLUDED.height, bytes = EXCLUDED.bytes,
                         stored_at = EXCLUDED.stored_at, jpeg = EXCLUDED.jpeg",
                )
                .await?;
            for v in views {
                let bytes = i64::try_from(v.jpeg.len()).unwrap_or(i64::MAX);
                tx.execute(
                    &insert,
                    &[
                        &episode,
                        &i64::from(decision),
                        &v.name,
                        &v.stage,
                        &i64::from(v.width),
                        &i64::from(v.height),
                        &bytes,
                        &at,
                        &v.jpeg,
                    ],
                )
                .await?;
            }
            // Over the cap: the oldest decisions' images go first, whole decisions (the
            // same rule as the SQLite store).
            let per_decision = tx
                .query(
                    "SELECT idx, CAST(SUM(bytes) AS BIGINT) FROM decision_views
                     WHERE episode_id = $1 GROUP BY idx ORDER BY idx DESC",
                    &[&episode],
                )
                .await?;
            let mut kept = 0u64;
            let mut first_dropped = None;
            for row in &per_decision {
                let bytes: i64 = row.try_get(1)?;
                kept = kept.saturating_add(u64::try_from(bytes).unwrap_or(0));
                if kept > max_episode_bytes {
                    first_dropped = Some(row.try_get::<_, i64>(0)?);
                    break;
                }
            }
            if let Some(idx) = first_dropped {
                tx.execute(
                    "DELETE FROM decision_views WHERE episode_id = $1 AND idx <= $2",
                    &[&episode, &idx],
                )
                .await?;
            }
            tx.commit().await?;
            Ok(())
        })
    }

    fn view(
        &self,
        episode: &str,
        decision: u32,
        name: &str,
    ) -> Result<Option<ViewRecord>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            let rows = query_map(
                &client,
                "SELECT name, stage, width, height, jpeg FROM decision_views
                 WHERE episode_id = $1 AND idx = $2 AND name = $3",
                &[&episode, &i64::from(decision), &name],
                |row| {
                    Ok(ViewRecord {
                        name: row.try_get(0)?,
                        stage: row.try_get(1)?,
                        width: count(row.try_get(2)?),
                        height: count(row.try_get(3)?),
                        jpeg: row.try_get(4)?,
                    })
                },
            )
            .await?;
            Ok(rows.into_iter().next())
        })
    }

    fn view_listing(&self, episode: &str) -> Result<Vec<ViewListing>, StoreError> {
        self.block(async {
            let client = self.client().await?;
            query_map(
                &client,
                "SELECT idx, name, stage, width, height, bytes FROM decision_views
                 WHERE episode_id = $1 ORDER BY idx, name",
                &[&episode],
                |row| {
                    Ok(ViewListing {
                        decision: count(row.try_get(0)?),
                        name: row.try_get(1)?,
                        stage: row.try_get(2)?,
                        width: count(row.try_get(3)?),
                        height: count(row.try_get(4)?),
                        bytes: u64::try_from(row.try_get::<_, i64>(5)?).unwrap_or(0),
                    })
                },
            )
            .await
        })
    }

    fn prune_views(&self, before: f64) -> Result<u64, StoreError> {
        self.block(async {
            let client = self.client().await?;
            Ok(client
                .execute(
                    "DELETE FROM decision_views WHERE stored_at < $1",
                    &[&before],
                )
                .await?)
        })
    }
}
