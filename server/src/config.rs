//! Server settings: built-in defaults, then the TOML file, then `LAVIRA_*` environment
//! variables, then command-line flags (later wins).
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub data_dir: PathBuf,
    pub log_format: LogFormat,
    /// Largest accepted gRPC message or HTTP body, bytes.
    pub max_message_bytes: usize,
    /// How long graceful shutdown waits for in-flight requests, seconds.
    pub shutdown_grace_s: f64,
    /// Open (active) episodes a tenant may hold at once, unless the tenant says otherwise.
    pub max_open_episodes_per_tenant: u32,
    pub tenants: Vec<TenantConfig>,
    pub episode_defaults: EpisodeDefaults,
    /// Model profiles and stage defaults; kept as raw TOML here and parsed by the model layer.
    pub profiles: toml::Table,
    pub stages: toml::Table,
    pub model_cache: toml::Table,
    /// Directory with prompt templates overriding the built-in ones.
    pub prompts_dir: Option<PathBuf>,
    /// An active episode unused this long leaves memory (reloaded on its next call), seconds.
    pub episode_idle_s: f64,
    /// Longest a decision's model stages may take before it fails (retryable), seconds.
    pub decision_timeout_s: f64,
    /// At shutdown, how long the server reports not-ready (and refuses new observations)
    /// before it stops accepting connections, so load balancers move traffic first, seconds.
    pub shutdown_drain_s: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            data_dir: PathBuf::from("./data"),
            log_format: LogFormat::Pretty,
            max_message_bytes: 64 * 1024 * 1024,
            shutdown_grace_s: 10.0,
            max_open_episodes_per_tenant: 256,
            tenants: Vec::new(),
            episode_defaults: EpisodeDefaults::default(),
            profiles: toml::Table::new(),
            stages: toml::Table::new(),
            model_cache: toml::Table::new(),
            prompts_dir: None,
            episode_idle_s: 300.0,
            decision_timeout_s: 120.0,
            shutdown_drain_s: 0.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Pretty,
    Json,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TenantConfig {
    pub id: String,
    /// Hex SHA-256 of the key; the key itself never appears in the file.
    pub api_key_sha256: Option<String>,
    /// Name of an environment variable holding the key.
    pub api_key_env: Option<String>,
    pub max_open_episodes: Option<u32>,
    /// Admins may read other tenants' usage.
    #[serde(default)]
    pub admin: bool,
    /// Model spend limits (USD and tokens, per UTC day and in total).
    pub daily_usd: Option<f64>,
    pub daily_tokens: Option<u64>,
    pub total_usd: Option<f64>,
    pub total_tokens: Option<u64>,
}

/// Server-wide defaults for per-episode limits.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpisodeDefaults {
    pub max_decisions: u32,
    pub max_steps: u32,
    pub max_wall_time_s: f64,
}

impl Default for EpisodeDefaults {
    fn default() -> Self {
        Self {
            max_decisions: 20,
            max_steps: 500,
            max_wall_time_s: 1800.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

impl Settings {
    /// Loads defaults ← file ← environment (`LAVIRA_<KEY>`, `__` for nesting, values parsed
    /// as TOML scalars when they parse, else taken as strings).
    pub fn load(
        file: Option<&std::path::Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigError> {
        let mut root = match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: path.to_path_buf(),
                    source,
                })?;
                text.parse::<toml::Table>()
                    .map_err(|e| ConfigError::Invalid(format!("{}: {e}", path.display())))?
            }
            None => toml::Table::new(),
        };
        for (key, value) in env {
            let Some(rest) = key.strip_prefix("LAVIRA_") else {
                continue;
            };
            // Flags' own variables (LAVIRA_CONFIG) are not settings.
            if rest == "CONFIG" || rest.is_empty() {
                continue;
            }
            let path: Vec<String> = rest.split("__").map(|p| p.to_ascii_lowercase()).collect();
            set_path(&mut root, &path, parse_scalar(&value));
        }
        let settings: Settings = toml::Value::Table(root)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Invalid(e.to_string()))?;
        settings.validate()?;
        Ok(settings)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        if self.max_message_bytes < 1024 {
            return Err(ConfigError::Invalid(
                "max_message_bytes must be at least 1024".into(),
            ));
        }
        self.validate_engine()?;
        for t in &self.tenants {
            if t.id.is_empty() {
                return Err(ConfigError::Invalid(
                    "tenants[].id must not be empty".into(),
                ));
            }
            if t.api_key_sha256.is_some() == t.api_key_env.is_some() {
                return Err(ConfigError::Invalid(format!(
                    "tenant {}: set exactly one of api_key_sha256 and api_key_env",
                    t.id
                )));
            }
        }
        Ok(())
    }
}

/// Seconds as a duration, for settings checked by [`Settings::load`]; a value that slipped
/// past the check (a `Settings` built in code) is clamped, never a panic.
fn seconds(s: f64, max: f64) -> std::time::Duration {
    std::time::Duration::from_secs_f64(if s.is_finite() {
        s.clamp(0.0, max)
    } else {
        max
    })
}

/// Largest accepted value of the engine's time settings (one week).
const MAX_ENGINE_S: f64 = 7.0 * 86_400.0;

impl Settings {
    pub fn episode_idle(&self) -> std::time::Duration {
        seconds(self.episode_idle_s, MAX_ENGINE_S)
    }

    pub fn decision_timeout(&self) -> std::time::Duration {
        seconds(self.decision_timeout_s, MAX_ENGINE_S)
    }

    pub fn shutdown_grace(&self) -> std::time::Duration {
        seconds(self.shutdown_grace_s, MAX_ENGINE_S)
    }

    pub fn shutdown_drain(&self) -> std::time::Duration {
        seconds(self.shutdown_drain_s, MAX_ENGINE_S)
    }

    fn validate_engine(&self) -> Result<(), ConfigError> {
        for (key, v, min) in [
            ("episode_idle_s", self.episode_idle_s, 1.0),
            ("decision_timeout_s", self.decision_timeout_s, 0.1),
            ("shutdown_grace_s", self.shutdown_grace_s, 0.0),
            ("shutdown_drain_s", self.shutdown_drain_s, 0.0),
        ] {
            if !(v.is_finite() && (min..=MAX_ENGINE_S).contains(&v)) {
                return Err(ConfigError::Invalid(format!(
                    "{key} must be a number of seconds in {min}..={MAX_ENGINE_S}, got {v}"
                )));
            }
        }
        Ok(())
    }
}

fn parse_scalar(raw: &str) -> toml::Value {
    if let Ok(i) = raw.parse::<i64>() {
        return toml::Value::Integer(i);
    }
    if let Ok(f) = raw.parse::<f64>() {
        return toml::Value::Float(f);
    }
    match raw {
        "true" => toml::Value::Boolean(true),
        "false" => toml::Value::Boolean(false),
        _ => toml::Value::String(raw.to_string()),
    }
}

fn set_path(table: &mut toml::Table, path: &[String], value: toml::Value) {
    match path {
        [] => {}
        [last] => {
            table.insert(last.clone(), value);
        }
        [first, rest @ ..] => {
            let entry = table
                .entry(first.clone())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if !entry.is_table() {
                *entry = toml::Value::Table(toml::Table::new());
            }
            if let toml::Value::Table(inner) = entry {
                set_path(inner, rest, value);
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn env_overrides_file_and_nests() {
        let dir = std::env::temp_dir().join(format!("lavira-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.toml");
        std::fs::write(
            &file,
            "grpc_addr = \"127.0.0.1:6000\"\n[episode_defaults]\nmax_steps = 100\n",
        )
        .unwrap();
        let env = vec![
            ("LAVIRA_HTTP_ADDR".to_string(), "127.0.0.1:7000".to_string()),
            (
                "LAVIRA_EPISODE_DEFAULTS__MAX_DECISIONS".to_string(),
                "7".to_string(),
            ),
            ("OTHER".to_string(), "x".to_string()),
        ];
        let s = Settings::load(Some(&file), env).unwrap();
        assert_eq!(s.grpc_addr.port(), 6000);
        assert_eq!(s.http_addr.port(), 7000);
        assert_eq!(s.episode_defaults.max_steps, 100);
        assert_eq!(s.episode_defaults.max_decisions, 7);
    }

    #[test]
    fn the_model_cache_max_age_can_come_from_the_environment() {
        let env = vec![("LAVIRA_MODEL_CACHE__MAX_AGE_S".into(), "3600".into())];
        let s = Settings::load(None, env).unwrap();
        let mut t = toml::Table::new();
        t.insert("model_cache".into(), toml::Value::Table(s.model_cache));
        let cfg = crate::model::ModelsConfig::from_toml_table(&t).unwrap();
        assert_eq!(
            cfg.cache_max_age(),
            Some(std::time::Duration::from_secs(3600))
        );
    }

    #[test]
    fn unknown_keys_and_bad_tenants_are_rejected() {
        assert!(Settings::load(None, vec![("LAVIRA_NOPE".into(), "1".into())]).is_err());
        let dir = std::env::temp_dir().join(format!("lavira-cfg2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.toml");
        std::fs::write(&file, "[[tenants]]\nid = \"a\"\n").unwrap();
        let err = Settings::load(Some(&file), Vec::new()).unwrap_err();
        assert!(err.to_string().contains("exactly one"), "{err}");
    }
}
