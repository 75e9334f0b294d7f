//! SQLite in WAL mode with `synchronous = NORMAL`: a committed transaction survives a killed
//! process without an fsync per observation (it may be lost only on power failure).
use super::legacy_rows;
use super::{
    DecisionRecord, EntryChanges, EntryRow, EpisodeRecord, EpisodeStore, ObservationRecord, Page,
    StoreError, ViewListing, ViewRecord,
};
use crate::migrations::{Migration, has_column};
use rusqlite::{Connection, OptionalExtension, Transaction, params};
use std::path::Path;
use std::sync::Mutex;

pub struct SqliteStore {
    conn: Mutex<Connection>,
}

const ACTIVE: i32 = 1;

fn backend(e: impl Into<crate::error::BoxError>) -> StoreError {
    StoreError::Backend(e.into())
}

/// The schema of `episodes.sqlite3`, in order. Steps 1 and 2 predate versioning and are
/// idempotent (see [`crate::migrations`]); append new steps, never edit applied ones.
const MIGRATIONS: &[Migration] = &[
    Migration {
        name: "episodes, observations and decisions",
        apply: |tx| {
            tx.execute_batch(
                "CREATE TABLE IF NOT EXISTS episodes (
                     seq INTEGER PRIMARY KEY AUTOINCREMENT,
                     id TEXT NOT NULL UNIQUE,
                     tenant TEXT NOT NULL,
                     status INTEGER NOT NULL,
                     end_reason TEXT NOT NULL,
                     config BLOB NOT NULL,
                     created_at REAL NOT NULL,
                     updated_at REAL NOT NULL,
                     steps INTEGER NOT NULL,
                     decisions INTEGER NOT NULL,
                     observations INTEGER NOT NULL,
                     last_pose TEXT,
                     path_length_m REAL NOT NULL,
                     state BLOB NOT NULL
                 );
                 CREATE INDEX IF NOT EXISTS episodes_tenant ON episodes (tenant, seq);
                 CREATE TABLE IF NOT EXISTS observations (
                     episode_id TEXT NOT NULL REFERENCES episodes(id),
                     idx INTEGER NOT NULL,
                     sequence INTEGER,
                     timestamp_s REAL NOT NULL,
                     x REAL NOT NULL, y REAL NOT NULL, yaw REAL NOT NULL,
                     response BLOB NOT NULL,
                     PRIMARY KEY (episode_id, idx)
                 );
                 CREATE UNIQUE INDEX IF NOT EXISTS observations_sequence
                     ON observations (episode_id, sequence) WHERE sequence IS NOT NULL;
                 CREATE TABLE IF NOT EXISTS decisions (
                     episode_id TEXT NOT NULL REFERENCES episodes(id),
                     idx INTEGER NOT NULL,
                     decision BLOB NOT NULL,
                     PRIMARY KEY (episode_id, idx)
                 );",
            )
        },
    },
    Migration {
        name: "decisions.thumbnail",
        apply: |tx| {
            if !has_column(tx, "decisions", "thumbnail")? {
                tx.execute_batch("ALTER TABLE decisions ADD COLUMN thumbnail BLOB;")?;
            }
            Ok(())
        },
    },
    Migration {
        name: "episodes.last_timestamp_s",
        apply: |tx| {
            // Filled from the newest stored observation, so episodes in progress keep their
            // non-decreasing sensor clock across the upgrade.
            tx.execute_batch(
                "ALTER TABLE episodes ADD COLUMN last_timestamp_s REAL;
                 UPDATE episodes SET last_timestamp_s = (
                     SELECT o.timestamp_s FROM observations o
                     WHERE o.episode_id = episodes.id ORDER BY o.idx DESC LIMIT 1
                 );",
            )
        },
    },
    Migration {
        name: "lavira.v1 cleanup: decision action and stage enums, model_user a field",
        apply: |tx| {
            rewrite_blobs(tx, "decisions", "decision", legacy_rows::upgrade_decision)?;
            rewrite_blobs(
                tx,
                "observations",
                "response",
                legacy_rows::upgrade_response,
            )?;
            rewrite_blobs(tx, "episodes", "config", legacy_rows::upgrade_config)
        },
    },
    Migration {
        name: "decision_views: the images each model stage was sent",
        apply: |tx| {
            // Apart from `decisions`: pruned by size and age without touching the trace.
            tx.execute_batch(
                "CREATE TABLE IF NOT EXISTS decision_views (
                     episode_id TEXT NOT NULL REFERENCES episodes(id),
                     idx INTEGER NOT NULL,
                     name TEXT NOT NULL,
                     stage TEXT NOT NULL,
                     width INTEGER NOT NULL,
                     height INTEGER NOT NULL,
                     bytes INTEGER NOT NULL,
                     stored_at REAL NOT NULL,
                     jpeg BLOB NOT NULL,
                     PRIMARY KEY (episode_id, idx, name)
                 );
                 CREATE INDEX IF NOT EXISTS decision_views_stored_at
                     ON decision_views (stored_at);",
            )
        },
    },
    Migration {
        name: "episode_entries: the runtime's growing collections as rows",
        apply: |tx| {
            // Written per change, so an observation's write does not grow with the episode.
            tx.execute_batch(
                "CREATE TABLE episode_entries (
                     episode_id TEXT NOT NULL REFERENCES episodes(id),
                     kind INTEGER NOT NULL,
                     key INTEGER NOT NULL,
                     body BLOB NOT NULL,
                     PRIMARY KEY (episode_id, kind, key)
                 );",
            )
        },
    },
];

/// Applies a commit's entry changes in its transaction.
fn write_entries(tx: &Connection, episode: &str, changes: &EntryChanges) -> rusqlite::Result<()> {
    if changes.is_empty() {
        return Ok(());
    }
    let mut upsert = tx.prepare_cached(
        "INSERT OR REPLACE INTO episode_entries (episode_id, kind, key, body)
         VALUES (?1, ?2, ?3, ?4)",
    )?;
    for e in &changes.upserts {
        upsert.execute(params![episode, e.kind, e.key, e.body])?;
    }
    let mut delete = tx.prepare_cached(
        "DELETE FROM episode_entries WHERE episode_id = ?1 AND kind = ?2 AND key = ?3",
    )?;
    for (kind, key) in &changes.deletes {
        delete.execute(params![episode, kind, key])?;
    }
    Ok(())
}

/// Rewrites the messages in `table.column` with `upgrade`, in batches by rowid so a large
/// file is not read into memory at once. A blob that does not decode is left as it is: it
/// was unreadable before too, and one bad row must not keep the server from starting.
fn rewrite_blobs(
    tx: &Transaction<'_>,
    table: &str,
    column: &str,
    upgrade: fn(&[u8]) -> Result<Vec<u8>, prost::DecodeError>,
) -> rusqlite::Result<()> {
    const BATCH: i64 = 256;
    let mut select = tx.prepare(&format!(
        "SELECT rowid, {column} FROM {table} WHERE rowid > ?1 ORDER BY rowid LIMIT ?2"
    ))?;
    let mut update = tx.prepare(&format!(
        "UPDATE {table} SET {column} = ?2 WHERE rowid = ?1"
    ))?;
    let mut after = i64::MIN;
    loop {
        let rows = select
            .query_map(params![after, BATCH], |r| {
                Ok((r.get::<_, i64>(0)?, r.get::<_, Vec<u8>>(1)?))
            })?
            .collect::<rusqlite::Result<Vec<_>>>()?;
        let Some(&(last, _)) = rows.last() else {
            return Ok(());
        };
        for (rowid, bytes) in rows {
            match upgrade(&bytes) {
                Ok(new) if new != bytes => {
                    update.execute(params![rowid, new])?;
                }
                Ok(_) => {}
                Err(error) => {
                    tracing::warn!(table, rowid, %error, "stored message does not decode; left as it was");
                }
            }
        }
        after = last;
    }
}

impl SqliteStore {
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(backend)?;
        }
        let mut conn = Connection::open(path).map_err(backend)?;
        // Connection settings, not schema: outside the migrations' transactions.
        conn.execute_batch(
            "PRAGMA journal_mode = WAL;
             PRAGMA synchronous = NORMAL;
             PRAGMA foreign_keys = ON;
             PRAGMA busy_timeout = 5000;",
        )
        .map_err(backend)?;
        crate::migrations::migrate(&mut conn, &path.display().to_string(), MIGRATIONS)
            .map_err(backend)?;
        Ok(Self {
            conn: Mutex::new(conn),
        })
    }

    fn with<T>(
        &self,
        f: impl FnOnce(&mut Connection) -> rusqlite::Result<T>,
    ) -> Result<T, StoreError> {
        let mut guard = self
            .conn
            .lock()
            .map_err(|_| backend("store lock poisoned"))?;
        f(&mut guard).map_err(backend)
    }
}

impl SqliteStore {
    /// The rows `sql` (one `?1`: the episode id) selects, each read with `row`.
    fn episode_rows<T>(
        &self,
        sql: &str,
        episode: &str,
        row: impl FnMut(&rusqlite::Row<'_>) -> rusqlite::Result<T>,
    ) -> Result<Vec<T>, StoreError> {
        self.with(|conn| {
            let mut stmt = conn.prepare_cached(sql)?;
            stmt.query_map(params![episode], row)?
                .collect::<rusqlite::Result<Vec<_>>>()
        })
    }
}

fn pose_text(p: Option<[f64; 3]>) -> Option<String> {
    p.map(|[x, y, yaw]| format!("{x:?},{y:?},{yaw:?}"))
}

fn parse_pose(text: Option<String>) -> Option<[f64; 3]> {
    let text = text?;
    let mut it = text.split(',').map(|s| s.parse::<f64>().ok());
    Some([it.next()??, it.next()??, it.next()??])
}

const EPISODE_COLUMNS: &str = "id, tenant, status, end_reason, config, created_at, updated_at, \
     steps, decisions, observations, last_pose, path_length_m, state, last_timestamp_s, seq";

fn row_to_episode(row: &rusqlite::Row<'_>) -> rusqlite::Result<(EpisodeRecord, i64)> {
    Ok((
        EpisodeRecord {
            id: row.get(0)?,
            tenant: row.get(1)?,
            status: row.get(2)?,
            end_reason: row.get(3)?,
            config: row.get(4)?,
            created_at: row.get(5)?,
            updated_at: row.get(6)?,
            steps: row.get(7)?,
            decisions: row.get(8)?,
            observations: row.get(9)?,
            last_pose: parse_pose(row.get(10)?),
            path_length_m: row.get(11)?,
            state: row.get(12)?,
            last_timestamp_s: row.get(13)?,
            version: 0,
        },
        row.get(14)?,
    ))
}

fn write_episode(tx: &Connection, r: &EpisodeRecord) -> rusqlite::Result<usize> {
    tx.execute(
        "UPDATE episodes SET status = ?2, end_reason = ?3, config = ?4, updated_at = ?5,
             steps = ?6, decisions = ?7, observations = ?8, last_pose = ?9,
             path_length_m = ?10, state = ?11, last_timestamp_s = ?12
         WHERE id = ?1",
        params![
            r.id,
            r.status,
            r.end_reason,
            r.config,
            r.updated_at,
            r.steps,
            r.decisions,
            r.observations,
            pose_text(r.last_pose),
            r.path_length_m,
            r.state,
            r.last_timestamp_s
        ],
    )
}

impl EpisodeStore for SqliteStore {
    fn create_episode(&self, r: &EpisodeRecord, max_open: u32) -> Result<(), StoreError> {
        let inserted = self.with(|conn| {
            let tx = conn.transaction()?;
            let open: u32 = tx.query_row(
                "SELECT COUNT(*) FROM episodes WHERE tenant = ?1 AND status = ?2",
                params![r.tenant, ACTIVE],
                |row| row.get(0),
            )?;
            if open >= max_open {
                return Ok(false);
            }
            tx.execute(
                "INSERT INTO episodes (id, tenant, status, end_reason, config, created_at,
                     updated_at, steps, decisions, observations, last_pose, path_length_m, state,
                     last_timestamp_s)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)",
                params![
                    r.id,
                    r.tenant,
                    r.status,
                    r.end_reason,
                    r.config,
                    r.created_at,
                    r.updated_at,
                    r.steps,
                    r.decisions,
                    r.observations,
                    pose_text(r.last_pose),
                    r.path_length_m,
                    r.state,
                    r.last_timestamp_s
                ],
            )?;
            tx.commit()?;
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
        self.with(|conn| {
            conn.query_row(
                &format!("SELECT {EPISODE_COLUMNS} FROM episodes WHERE id = ?1 AND tenant = ?2"),
                params![id, tenant],
                row_to_episode,
            )
            .optional()
            .map(|o| o.map(|(r, _)| r))
        })
    }

    fn list_episodes(
        &self,
        tenant: &str,
        limit: u32,
        cursor: Option<i64>,
    ) -> Result<Page, StoreError> {
        let rows = self.with(|conn| {
            let mut stmt = conn.prepare_cached(&format!(
                "SELECT {EPISODE_COLUMNS} FROM episodes WHERE tenant = ?1 AND seq < ?2
                 ORDER BY seq DESC LIMIT ?3"
            ))?;
            let rows = stmt
                .query_map(
                    params![tenant, cursor.unwrap_or(i64::MAX), i64::from(limit) + 1],
                    row_to_episode,
                )?
                .collect::<rusqlite::Result<Vec<_>>>()?;
            Ok(rows)
        })?;
        Ok(super::page(rows, limit))
    }

    fn update_episode(&self, r: &EpisodeRecord) -> Result<(), StoreError> {
        self.with(|conn| write_episode(conn, r).map(|_| ()))
    }

    fn commit_observation(
        &self,
        r: &EpisodeRecord,
        o: &ObservationRecord,
        d: Option<&DecisionRecord>,
        entries: &EntryChanges,
        // One process per file: no lease to keep or give back.
        _keep_lease: bool,
    ) -> Result<(), StoreError> {
        self.with(|conn| {
            let tx = conn.transaction()?;
            write_episode(&tx, r)?;
            write_entries(&tx, &r.id, entries)?;
            tx.execute(
                "INSERT INTO observations (episode_id, idx, sequence, timestamp_s, x, y, yaw, response)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![
                    r.id,
                    o.index,
                    o.sequence.map(|s| s as i64),
                    o.timestamp_s,
                    o.pose[0],
                    o.pose[1],
                    o.pose[2],
                    o.response
                ],
            )?;
            if let Some(d) = d {
                tx.execute(
                    "INSERT OR REPLACE INTO decisions (episode_id, idx, decision, thumbnail)
                     VALUES (?1, ?2, ?3, ?4)",
                    params![r.id, d.index, d.decision, d.thumbnail],
                )?;
            }
            tx.commit()
        })
    }

    fn observation_by_sequence(
        &self,
        episode: &str,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        self.with(|conn| {
            conn.query_row(
                "SELECT response FROM observations WHERE episode_id = ?1 AND sequence = ?2",
                params![episode, sequence as i64],
                |row| row.get(0),
            )
            .optional()
        })
    }

    fn observations(&self, episode: &str) -> Result<Vec<ObservationRecord>, StoreError> {
        self.episode_rows(
            "SELECT idx, sequence, timestamp_s, x, y, yaw, response FROM observations
             WHERE episode_id = ?1 ORDER BY idx",
            episode,
            |row| {
                Ok(ObservationRecord {
                    index: row.get(0)?,
                    sequence: row.get::<_, Option<i64>>(1)?.map(|s| s as u64),
                    timestamp_s: row.get(2)?,
                    pose: [row.get(3)?, row.get(4)?, row.get(5)?],
                    response: row.get(6)?,
                })
            },
        )
    }

    fn decisions(&self, episode: &str) -> Result<Vec<DecisionRecord>, StoreError> {
        self.episode_rows(
            "SELECT idx, decision, thumbnail FROM decisions WHERE episode_id = ?1 ORDER BY idx",
            episode,
            |row| {
                Ok(DecisionRecord {
                    index: row.get(0)?,
                    decision: row.get(1)?,
                    thumbnail: row.get(2)?,
                })
            },
        )
    }

    fn thumbnails(&self, episode: &str) -> Result<Vec<(u32, Vec<u8>)>, StoreError> {
        self.episode_rows(
            "SELECT idx, thumbnail FROM decisions
             WHERE episode_id = ?1 AND thumbnail IS NOT NULL ORDER BY idx",
            episode,
            |row| Ok((row.get(0)?, row.get(1)?)),
        )
    }

    fn entries(&self, episode: &str) -> Result<Vec<EntryRow>, StoreError> {
        self.episode_rows(
            "SELECT kind, key, body FROM episode_entries
             WHERE episode_id = ?1 ORDER BY kind, key",
            episode,
            |row| {
                Ok(EntryRow {
                    kind: row.get(0)?,
                    key: row.get(1)?,
                    body: row.get(2)?,
                })
            },
        )
    }

    fn poses(&self, episode: &str) -> Result<Vec<[f64; 3]>, StoreError> {
        self.episode_rows(
            "SELECT x, y, yaw FROM observations WHERE episode_id = ?1 ORDER BY idx",
            episode,
            |row| Ok([row.get(0)?, row.get(1)?, row.get(2)?]),
        )
    }

    fn put_views(
        &self,
        episode: &str,
        decision: u32,
        views: &[ViewRecord],
        at: f64,
        max_episode_bytes: u64,
    ) -> Result<(), StoreError> {
        self.with(|conn| {
            let tx = conn.transaction()?;
            {
                let mut insert = tx.prepare_cached(
                    "INSERT OR REPLACE INTO decision_views
                         (episode_id, idx, name, stage, width, height, bytes, stored_at, jpeg)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                )?;
                for v in views {
                    insert.execute(params![
                        episode,
                        decision,
                        v.name,
                        v.stage,
                        v.width,
                        v.height,
                        v.jpeg.len() as i64,
                        at,
                        v.jpeg
                    ])?;
                }
                // Over the cap: the oldest decisions' images go first, whole decisions.
                let mut sizes = tx.prepare_cached(
                    "SELECT idx, SUM(bytes) FROM decision_views WHERE episode_id = ?1
                     GROUP BY idx ORDER BY idx DESC",
                )?;
                let per_decision = sizes
                    .query_map(params![episode], |r| {
                        Ok((r.get::<_, u32>(0)?, r.get::<_, i64>(1)?))
                    })?
                    .collect::<rusqlite::Result<Vec<_>>>()?;
                let mut kept = 0u64;
                let first_dropped = per_decision.into_iter().find_map(|(idx, bytes)| {
                    kept = kept.saturating_add(u64::try_from(bytes).unwrap_or(0));
                    (kept > max_episode_bytes).then_some(idx)
                });
                if let Some(idx) = first_dropped {
                    tx.execute(
                        "DELETE FROM decision_views WHERE episode_id = ?1 AND idx <= ?2",
                        params![episode, idx],
                    )?;
                }
            }
            tx.commit()
        })
    }

    fn view(
        &self,
        episode: &str,
        decision: u32,
        name: &str,
    ) -> Result<Option<ViewRecord>, StoreError> {
        self.with(|conn| {
            conn.query_row(
                "SELECT name, stage, width, height, jpeg FROM decision_views
                 WHERE episode_id = ?1 AND idx = ?2 AND name = ?3",
                params![episode, decision, name],
                |r| {
                    Ok(ViewRecord {
                        name: r.get(0)?,
                        stage: r.get(1)?,
                        width: r.get(2)?,
                        height: r.get(3)?,
                        jpeg: r.get(4)?,
                    })
                },
            )
            .optional()
        })
    }

    fn view_listing(&self, episode: &str) -> Result<Vec<ViewListing>, StoreError> {
        self.episode_rows(
            "SELECT idx, name, stage, width, height, bytes FROM decision_views
             WHERE episode_id = ?1 ORDER BY idx, name",
            episode,
            |r| {
                Ok(ViewListing {
                    decision: r.get(0)?,
                    name: r.get(1)?,
                    stage: r.get(2)?,
                    width: r.get(3)?,
                    height: r.get(4)?,
                    bytes: u64::try_from(r.get::<_, i64>(5)?).unwrap_or(0),
                })
            },
        )
    }

    fn prune_views(&self, before: f64) -> Result<u64, StoreError> {
        self.with(|conn| {
            conn.execute(
                "DELETE FROM decision_views WHERE stored_at < ?1",
                params![before],
            )
            .map(|n| n as u64)
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn record(id: &str, tenant: &str) -> EpisodeRecord {
        EpisodeRecord {
            id: id.into(),
            tenant: tenant.into(),
            status: ACTIVE,
            end_reason: String::new(),
            config: vec![1, 2, 3],
            created_at: 1.0,
            updated_at: 1.0,
            steps: 0,
            decisions: 0,
            observations: 0,
            last_pose: None,
            last_timestamp_s: None,
            version: 0,
            path_length_m: 0.0,
            state: Vec::new(),
        }
    }

    #[test]
    fn a_store_without_the_thumbnail_column_gains_it() {
        let dir = std::env::temp_dir().join(format!("lavira-store-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("episodes.sqlite3");
        Connection::open(&path)
            .unwrap()
            .execute_batch(
                "CREATE TABLE decisions (episode_id TEXT NOT NULL, idx INTEGER NOT NULL,
                     decision BLOB NOT NULL, PRIMARY KEY (episode_id, idx));
                 INSERT INTO decisions VALUES ('e0', 0, x'04');",
            )
            .unwrap();
        let store = SqliteStore::open(&path).unwrap();
        let old = store.decisions("e0").unwrap();
        assert_eq!(
            (old[0].decision.clone(), old[0].thumbnail.clone()),
            (vec![4], None)
        );
        // A decision without a thumbnail restores none.
        assert!(store.thumbnails("e0").unwrap().is_empty());
        store.create_episode(&record("e1", "a"), 10).unwrap();
        let obs = ObservationRecord {
            index: 0,
            sequence: None,
            timestamp_s: 0.0,
            pose: [0.0; 3],
            response: vec![],
        };
        let d = DecisionRecord {
            index: 0,
            decision: vec![5],
            thumbnail: Some(vec![1, 2]),
        };
        store
            .commit_observation(
                &record("e1", "a"),
                &obs,
                Some(&d),
                &Default::default(),
                false,
            )
            .unwrap();
        drop(store);
        // Opening again finds the column and leaves it be.
        let store = SqliteStore::open(&path).unwrap();
        assert_eq!(store.decisions("e1").unwrap(), vec![d]);
        drop(store);
        assert_eq!(version(&path), MIGRATIONS.len() as i64, "upgraded from 0");
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn version(path: &Path) -> i64 {
        Connection::open(path)
            .unwrap()
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .unwrap()
    }

    #[test]
    fn a_current_store_reopens_unchanged_and_a_newer_one_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.sqlite3");
        let d = DecisionRecord {
            index: 0,
            decision: vec![7],
            thumbnail: Some(vec![3]),
        };
        {
            let store = SqliteStore::open(&path).unwrap();
            store.create_episode(&record("e1", "a"), 10).unwrap();
            let obs = ObservationRecord {
                index: 0,
                sequence: Some(1),
                timestamp_s: 0.0,
                pose: [0.0; 3],
                response: vec![1],
            };
            store
                .commit_observation(
                    &record("e1", "a"),
                    &obs,
                    Some(&d),
                    &Default::default(),
                    false,
                )
                .unwrap();
        }
        let v = version(&path);
        assert_eq!(v, MIGRATIONS.len() as i64);
        let store = SqliteStore::open(&path).unwrap();
        assert_eq!(store.decisions("e1").unwrap(), vec![d]);
        assert_eq!(
            store.observation_by_sequence("e1", 1).unwrap(),
            Some(vec![1])
        );
        drop(store);
        assert_eq!(version(&path), v, "reopening migrates nothing");

        Connection::open(&path)
            .unwrap()
            .execute_batch(&format!("PRAGMA user_version = {}", v + 1))
            .unwrap();
        // As the server reports it at start-up: the error with its causes.
        let err = format!(
            "{:#}",
            anyhow::Error::from(SqliteStore::open(&path).err().unwrap())
        );
        assert!(err.contains("is newer than this build knows"), "{err}");
        assert!(err.contains("episodes.sqlite3"), "{err}");
    }

    #[test]
    fn a_store_of_the_previous_version_reads_in_the_current_form() {
        use super::legacy_rows::tests::{old_decision, old_response};
        use lavira_proto::v1 as pb;
        use prost::Message;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.sqlite3");
        let decision = old_decision(0, "stop", &[("language_action", true, 0.0)]);
        {
            // The file as the build before the cleanup left it: three steps.
            let mut conn = Connection::open(&path).unwrap();
            crate::migrations::migrate(&mut conn, "old", &MIGRATIONS[..3]).unwrap();
            let mut r = record("e1", "a");
            r.config = pb::CreateEpisodeRequest {
                instruction: "go".into(),
                labels: [("model_user".to_string(), "eval-1".to_string())].into(),
                ..Default::default()
            }
            .encode_to_vec();
            conn.execute(
                "INSERT INTO episodes (id, tenant, status, end_reason, config, created_at,
                     updated_at, steps, decisions, observations, path_length_m, state)
                 VALUES (?1, ?2, ?3, '', ?4, 1.0, 1.0, 1, 1, 1, 0.0, x'')",
                params![r.id, r.tenant, r.status, r.config],
            )
            .unwrap();
            conn.execute(
                "INSERT INTO observations VALUES ('e1', 0, 4, 0.0, 0.0, 0.0, 0.0, ?1)",
                params![old_response(1, decision.clone())],
            )
            .unwrap();
            conn.execute(
                "INSERT INTO decisions VALUES ('e1', 0, ?1, NULL)",
                params![decision],
            )
            .unwrap();
        }
        let store = SqliteStore::open(&path).unwrap();
        let config = store.get_episode("a", "e1").unwrap().unwrap().config;
        let config = pb::CreateEpisodeRequest::decode(config.as_slice()).unwrap();
        assert_eq!(config.model_user.as_deref(), Some("eval-1"));
        let d = &store.decisions("e1").unwrap()[0].decision;
        let d = pb::Decision::decode(d.as_slice()).unwrap();
        assert_eq!(d.action(), pb::DecisionAction::Stop);
        assert_eq!(d.usage[0].stage(), pb::Stage::LanguageAction);
        assert_eq!(d.usage[0].cost_usd, Some(0.0), "a cache hit costs nothing");
        let response = store.observation_by_sequence("e1", 4).unwrap().unwrap();
        let response = pb::ObserveResponse::decode(response.as_slice()).unwrap();
        assert_eq!(response.decision, Some(d));
        drop(store);
        assert_eq!(version(&path), MIGRATIONS.len() as i64);
    }
}
