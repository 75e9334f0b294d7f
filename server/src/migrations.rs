//! Versioned schema migrations of the service's SQLite files.
//!
//! A file's schema version is its `PRAGMA user_version`: the number of steps of its
//! ordered list already applied. Opening applies the missing steps, each once, in its own
//! transaction together with the version bump, so a crash leaves the file at a whole
//! step. A file written by a newer build (a version past the list) is refused: this build
//! would misread it or write rows the newer one does not expect.
//!
//! Files made before versioning have version 0 and may already hold some of the early
//! steps' tables and columns, so the steps that existed then are written to be idempotent
//! (`IF NOT EXISTS`, a column added only when missing). Later steps need not be.

use rusqlite::{Connection, Transaction, TransactionBehavior};

/// One schema change.
#[derive(Clone, Copy)]
pub struct Migration {
    /// What the step does, for errors and logs.
    pub name: &'static str,
    pub apply: fn(&Transaction<'_>) -> rusqlite::Result<()>,
}

#[derive(Debug, thiserror::Error)]
pub enum MigrationError {
    #[error(
        "{file}: schema version {found} is newer than this build knows ({known}); \
         refusing to open it (was it written by a newer lavira-server?)"
    )]
    TooNew {
        file: String,
        found: i64,
        known: i64,
    },
    #[error("{file}: schema migration {version} ({name}) failed: {source}")]
    Step {
        file: String,
        version: i64,
        name: &'static str,
        source: rusqlite::Error,
    },
    #[error("{file}: reading the schema version: {source}")]
    Version {
        file: String,
        source: rusqlite::Error,
    },
}

fn user_version(conn: &Connection) -> rusqlite::Result<i64> {
    conn.query_row("PRAGMA user_version", [], |r| r.get(0))
}

/// Brings `conn` (the file `file`, named in errors) up to `steps.len()`; returns the
/// version it was at.
pub fn migrate(
    conn: &mut Connection,
    file: &str,
    steps: &[Migration],
) -> Result<i64, MigrationError> {
    let known = i64::try_from(steps.len()).unwrap_or(i64::MAX);
    let version_err = |source| MigrationError::Version {
        file: file.to_owned(),
        source,
    };
    let found = user_version(conn).map_err(version_err)?;
    if found > known {
        return Err(MigrationError::TooNew {
            file: file.to_owned(),
            found,
            known,
        });
    }
    for (i, step) in steps.iter().enumerate() {
        let version = i64::try_from(i + 1).unwrap_or(i64::MAX);
        let step_err = |source| MigrationError::Step {
            file: file.to_owned(),
            version,
            name: step.name,
            source,
        };
        // IMMEDIATE takes the write lock first, so two processes opening the same old
        // file cannot both apply a step; the version is read again under it.
        let tx = conn
            .transaction_with_behavior(TransactionBehavior::Immediate)
            .map_err(step_err)?;
        let now = user_version(&tx).map_err(step_err)?;
        if now > known {
            return Err(MigrationError::TooNew {
                file: file.to_owned(),
                found: now,
                known,
            });
        }
        if now >= version {
            continue;
        }
        (step.apply)(&tx).map_err(step_err)?;
        // The pragma takes no parameters; `version` is our own integer.
        tx.execute_batch(&format!("PRAGMA user_version = {version}"))
            .map_err(step_err)?;
        tx.commit().map_err(step_err)?;
        tracing::info!(file, version, step = step.name, "schema migrated");
    }
    Ok(found)
}

/// Whether `table` has `column` (for steps that must be idempotent on unversioned files).
pub fn has_column(conn: &Connection, table: &str, column: &str) -> rusqlite::Result<bool> {
    let n: i64 = conn.query_row(
        "SELECT COUNT(*) FROM pragma_table_info(?1) WHERE name = ?2",
        [table, column],
        |r| r.get(0),
    )?;
    Ok(n > 0)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const STEPS: &[Migration] = &[
        Migration {
            name: "table t",
            apply: |tx| tx.execute_batch("CREATE TABLE IF NOT EXISTS t (a INTEGER)"),
        },
        Migration {
            name: "t.b",
            apply: |tx| {
                if !has_column(tx, "t", "b")? {
                    tx.execute_batch("ALTER TABLE t ADD COLUMN b TEXT")?;
                }
                Ok(())
            },
        },
    ];

    #[test]
    fn steps_apply_once_and_a_newer_file_is_refused() {
        let mut conn = Connection::open_in_memory().unwrap();
        assert_eq!(migrate(&mut conn, "x", STEPS).unwrap(), 0);
        assert_eq!(user_version(&conn).unwrap(), 2);
        conn.execute("INSERT INTO t VALUES (1, 'one')", []).unwrap();
        assert_eq!(migrate(&mut conn, "x", STEPS).unwrap(), 2);
        conn.execute_batch("PRAGMA user_version = 3").unwrap();
        let err = migrate(&mut conn, "x.sqlite3", STEPS).unwrap_err();
        assert!(
            err.to_string()
                .contains("x.sqlite3: schema version 3 is newer than this build knows (2)"),
            "{err}"
        );
    }

    #[test]
    fn a_failing_step_leaves_the_file_at_the_previous_version() {
        let steps = [
            STEPS[0],
            Migration {
                name: "broken",
                apply: |tx| tx.execute_batch("CREATE TABLE t2 (a); ALTER TABLE nope ADD c"),
            },
        ];
        let mut conn = Connection::open_in_memory().unwrap();
        let err = migrate(&mut conn, "x", &steps).unwrap_err();
        assert!(err.to_string().contains("migration 2 (broken)"), "{err}");
        assert_eq!(user_version(&conn).unwrap(), 1);
        assert!(!has_column(&conn, "t2", "a").unwrap(), "rolled back");
    }
}
