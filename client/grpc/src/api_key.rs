//! Where the command line's API key comes from: `--key-file` or `LAVIRA_API_KEY`, never
//! argv (a key on the command line is visible to every user of the machine in `ps`). The
//! development key is used only for a server on a loopback address, where it is the one the
//! server's built-in development tenant accepts.
use std::path::Path;

/// The key of the server's development tenant (used when no tenants are configured).
pub const DEV_KEY: &str = "dev-key";

/// Where a key came from, for the message the command line prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeySource {
    File,
    Environment,
    /// No key given and the server is on a loopback address.
    DevelopmentDefault,
}

#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("reading the key file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("the key file {0} is empty")]
    Empty(String),
    #[error(
        "no API key for {0}: set LAVIRA_API_KEY or pass --key-file (the development key is \
         used only for a server on a loopback address)"
    )]
    Missing(String),
}

/// The key for `server`: the file's first line when `key_file` is given, else `env_key`
/// (the value of `LAVIRA_API_KEY`), else the development key for a loopback server.
pub fn resolve(
    server: &str,
    key_file: Option<&Path>,
    env_key: Option<String>,
) -> Result<(String, KeySource), KeyError> {
    if let Some(path) = key_file {
        let text = std::fs::read_to_string(path).map_err(|source| KeyError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let key = text.lines().next().unwrap_or("").trim().to_string();
        if key.is_empty() {
            return Err(KeyError::Empty(path.display().to_string()));
        }
        return Ok((key, KeySource::File));
    }
    if let Some(key) = env_key
        .map(|k| k.trim().to_string())
        .filter(|k| !k.is_empty())
    {
        return Ok((key, KeySource::Environment));
    }
    if is_loopback(server) {
        return Ok((DEV_KEY.to_string(), KeySource::DevelopmentDefault));
    }
    Err(KeyError::Missing(server.to_string()))
}

/// Whether the URL's host is `localhost` or a loopback IP address.
pub fn is_loopback(server: &str) -> bool {
    let Ok(uri) = server.parse::<tonic::codegen::http::Uri>() else {
        return false;
    };
    let Some(host) = uri.host() else {
        return false;
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_development_key_is_only_for_loopback_servers() {
        for s in [
            "http://127.0.0.1:50051",
            "http://localhost:50051",
            "https://[::1]:443",
            "http://127.8.0.1",
        ] {
            assert!(is_loopback(s), "{s}");
            assert_eq!(
                resolve(s, None, None).unwrap(),
                (DEV_KEY.to_string(), KeySource::DevelopmentDefault)
            );
        }
        for s in [
            "https://nav.example.org:443",
            "http://10.0.0.5:50051",
            "http://localhost.example.org",
            "not a url",
        ] {
            assert!(!is_loopback(s), "{s}");
            assert!(matches!(resolve(s, None, None), Err(KeyError::Missing(_))));
        }
    }

    #[test]
    fn a_key_file_wins_over_the_environment() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("key");
        std::fs::write(&file, "from-file\n").unwrap();
        let remote = "https://nav.example.org";
        assert_eq!(
            resolve(remote, Some(&file), Some("from-env".into())).unwrap(),
            ("from-file".to_string(), KeySource::File)
        );
        assert_eq!(
            resolve(remote, None, Some("from-env".into())).unwrap(),
            ("from-env".to_string(), KeySource::Environment)
        );
        assert!(matches!(
            resolve(remote, None, Some("  ".into())),
            Err(KeyError::Missing(_))
        ));
        std::fs::write(&file, "\n").unwrap();
        assert!(matches!(
            resolve(remote, Some(&file), None),
            Err(KeyError::Empty(_))
        ));
    }
}
