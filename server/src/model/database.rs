//! The model layer's SQLite file (`<data_dir>/model.sqlite3`, WAL): the response cache
//! and the usage ledger.
//!
//! One connection behind a mutex: statements are short (a primary-key lookup or one
//! insert), and a cache hit served from memory never touches it.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use rusqlite::Connection;

use super::error::ModelError;

pub const FILE_NAME: &str = "model.sqlite3";

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS model_cache (
    key BLOB PRIMARY KEY,
    answer TEXT NOT NULL,
    created_ms INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS model_cache_created ON model_cache (created_ms);
CREATE TABLE IF NOT EXISTS model_calls (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    at_ms INTEGER NOT NULL,
    tenant TEXT NOT NULL,
    episode TEXT NOT NULL,
    stage TEXT NOT NULL,
    profile TEXT NOT NULL,
    model TEXT NOT NULL,
    input_tokens INTEGER,
    cached_input_tokens INTEGER,
    output_tokens INTEGER,
    cost_pico INTEGER,
    latency_us INTEGER NOT NULL,
    attempts INTEGER NOT NULL,
    cache_hit INTEGER NOT NULL,
    saved_input_tokens INTEGER,
    saved_output_tokens INTEGER,
    saved_cost_pico INTEGER,
    outcome TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS model_calls_tenant_at ON model_calls (tenant, at_ms);
CREATE INDEX IF NOT EXISTS model_calls_episode ON model_calls (episode);
";

#[derive(Clone)]
pub struct ModelDb {
    conn: Arc<Mutex<Connection>>,
    path: PathBuf,
}

impl ModelDb {
    pub fn open(data_dir: &Path) -> Result<ModelDb, ModelError> {
        std::fs::create_dir_all(data_dir).map_err(|e| {
            ModelError::Storage(format!("creating data dir {}: {e}", data_dir.display()))
        })?;
        let path = data_dir.join(FILE_NAME);
        let conn = Connection::open(&path)
            .map_err(|e| ModelError::Storage(format!("opening {}: {e}", path.display())))?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        conn.execute_batch(SCHEMA)?;
        Ok(ModelDb {
            conn: Arc::new(Mutex::new(conn)),
            path,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn lock(&self) -> MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }
}
