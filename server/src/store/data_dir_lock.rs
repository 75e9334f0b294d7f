//! One server per data directory: an exclusive lock on `<data_dir>/lock` (std's
//! `File::try_lock`, `flock` on Linux), taken at start-up and held for the life of the
//! process.
//!
//! Two servers on one directory would each keep their own budget accounts and in-memory
//! episode state over the same SQLite files. The lock file holds the owner's pid, so the
//! refusal can name it. `flock` locks go with the open file: they are released when the
//! process exits, however it exits, so a stale file never blocks a restart.

use std::fs::{File, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

pub const FILE_NAME: &str = "lock";

#[derive(Debug, thiserror::Error)]
pub enum DataDirLockError {
    #[error("data directory {dir} is in use by another lavira-server ({owner}); lock file {lock}")]
    InUse {
        dir: PathBuf,
        lock: PathBuf,
        /// "pid 1234", or what is known when the file holds no pid yet.
        owner: String,
    },
    #[error("locking data directory {dir}: {source}")]
    Io {
        dir: PathBuf,
        source: std::io::Error,
    },
}

/// Held lock on a data directory; dropping it releases the lock.
#[derive(Debug)]
pub struct DataDirLock {
    _file: File,
    path: PathBuf,
}

impl DataDirLock {
    /// Takes the lock on `data_dir` (created if missing) without waiting, and writes our
    /// pid into it; fails naming the holder's pid when another process has it.
    pub fn acquire(data_dir: &Path) -> Result<DataDirLock, DataDirLockError> {
        let io = |source| DataDirLockError::Io {
            dir: data_dir.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(data_dir).map_err(io)?;
        let path = data_dir.join(FILE_NAME);
        // Not truncated on open: the holder's pid must survive our failed attempt.
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::Error(e)) => return Err(io(e)),
            Err(TryLockError::WouldBlock) => return Err(Self::in_use(data_dir, path, &mut file)),
        }
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(file, "{}", std::process::id()).map_err(io)?;
        file.sync_all().map_err(io)?;
        Ok(DataDirLock { _file: file, path })
    }

    /// The refusal when another process holds the lock, naming its pid from the file.
    fn in_use(data_dir: &Path, lock: PathBuf, file: &mut File) -> DataDirLockError {
        let mut text = String::new();
        let owner = match file.read_to_string(&mut text) {
            Ok(_) => match text.trim().parse::<u32>() {
                Ok(pid) => format!("pid {pid}"),
                Err(_) => "pid not yet written".to_owned(),
            },
            Err(e) => format!("pid unreadable: {e}"),
        };
        DataDirLockError::InUse {
            dir: data_dir.to_path_buf(),
            lock,
            owner,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_fails_naming_the_pid_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let first = DataDirLock::acquire(&data).unwrap();
        assert_eq!(
            std::fs::read_to_string(first.path()).unwrap().trim(),
            std::process::id().to_string()
        );
        // flock conflicts between two open files even within one process.
        let err = DataDirLock::acquire(&data).unwrap_err().to_string();
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        assert!(err.contains(&data.display().to_string()), "{err}");
        drop(first);
        let again = DataDirLock::acquire(&data).unwrap();
        assert_eq!(
            std::fs::read_to_string(again.path()).unwrap().trim(),
            std::process::id().to_string()
        );
    }

    #[tokio::test]
    async fn a_second_server_on_one_data_dir_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let settings = || crate::config::Settings {
            grpc_addr: "127.0.0.1:0".parse().unwrap(),
            http_addr: "127.0.0.1:0".parse().unwrap(),
            admin_addr: "127.0.0.1:0".parse().unwrap(),
            data_dir: dir.path().to_path_buf(),
            ..Default::default()
        };
        let first = crate::server::RunningServer::start(settings())
            .await
            .unwrap();
        let err = crate::server::RunningServer::start(settings())
            .await
            .err()
            .unwrap();
        assert!(
            format!("{err:#}").contains(&format!("pid {}", std::process::id())),
            "{err:#}"
        );
        first.shutdown().await;
        let second = crate::server::RunningServer::start(settings())
            .await
            .unwrap();
        second.shutdown().await;
    }
}
