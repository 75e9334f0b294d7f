//! Server settings: built-in defaults, then the TOML file, then `LAVIRA_*` environment
//! variables, then command-line flags (later wins).
use crate::transport::client_address::Cidr;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// The operator's listener: `/metrics` (every tenant's spend) and health, never on
    /// the tenant-facing listeners. Loopback by default.
    pub admin_addr: SocketAddr,
    pub data_dir: PathBuf,
    /// PostgreSQL shared by several replicas (`postgres://user:password@host/db`); unset:
    /// SQLite files in `data_dir`, one process per directory.
    pub database_url: Option<DatabaseUrl>,
    /// How long the start waits for `database_url` to accept connections, retrying with
    /// growing pauses (PostgreSQL may still be starting), seconds; 0: one attempt.
    pub database_connect_wait_s: f64,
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
    /// Connection and request limits of the tenant-facing listeners.
    pub limits: Limits,
    /// How much of the images shown to the models is kept with the decisions.
    pub decision_media: DecisionMedia,
    /// Load balancers (addresses or CIDR blocks, `["10.0.0.0/8"]`) whose
    /// `X-Forwarded-For` / `Forwarded` headers name the client; from any other peer they
    /// are ignored. Per-address limits count the client so found. Empty: the TCP peer.
    pub trusted_proxies: Vec<String>,
}

/// Retention of the decisions' images (the JPEGs each model stage was sent), which the
/// viewer and `GetDecisionView` serve. Whether an episode keeps them at all is
/// `[episode_defaults] keep_decision_images` or the episode's own `keep_decision_images`.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecisionMedia {
    /// Bytes of images one episode may keep; past it its oldest decisions' images go first.
    pub max_episode_bytes: u64,
    /// Images older than this are deleted (checked at start-up and hourly), seconds;
    /// 0: kept as long as their episode.
    pub max_age_s: f64,
}

impl Default for DecisionMedia {
    fn default() -> Self {
        Self {
            max_episode_bytes: 64 * 1024 * 1024,
            max_age_s: 30.0 * 86_400.0,
        }
    }
}

/// What one client (or many) may hold of the server at once.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Open connections per listener; beyond it the server stops accepting until one
    /// closes (new clients wait in the kernel's backlog, not on our file descriptors).
    pub max_connections: usize,
    /// Requests handled at once per listener; beyond it a request is refused at once
    /// (gRPC RESOURCE_EXHAUSTED, HTTP 503 with `Retry-After`).
    pub max_requests_in_flight: usize,
    /// An HTTP/1 client must send a request's headers within this, seconds; it also
    /// bounds how long an idle keep-alive connection stays open.
    pub header_read_timeout_s: f64,
    /// HTTP/2 (gRPC) keepalive pings every this many seconds; a peer not answering
    /// within `keepalive_timeout_s` is disconnected.
    pub keepalive_interval_s: f64,
    pub keepalive_timeout_s: f64,
    /// Longest a unary request may take before the server answers it with an error
    /// (gRPC DEADLINE_EXCEEDED / HTTP 503), seconds. Longer than `decision_timeout_s`.
    pub request_timeout_s: f64,
    /// Observations of one episode in flight at once (the one deciding included); more
    /// are refused RESOURCE_EXHAUSTED rather than queued with their bodies.
    pub max_observations_in_flight_per_episode: u32,
    /// Failed authentications per client address per minute; beyond them the address's
    /// failures are answered RESOURCE_EXHAUSTED until the minute is over (a valid key is
    /// still admitted).
    pub auth_failures_per_minute: u32,
    /// A request body (HTTP), or each message of a gRPC request, must arrive within this
    /// once begun, seconds; a slower one is refused INVALID_ARGUMENT. Bodies are read only
    /// after the key was accepted.
    pub body_read_timeout_s: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_connections: 1024,
            max_requests_in_flight: 512,
            header_read_timeout_s: 10.0,
            keepalive_interval_s: 30.0,
            keepalive_timeout_s: 10.0,
            request_timeout_s: 600.0,
            max_observations_in_flight_per_episode: 4,
            auth_failures_per_minute: 30,
            body_read_timeout_s: 60.0,
        }
    }
}

impl Limits {
    pub fn header_read_timeout(&self) -> std::time::Duration {
        seconds(self.header_read_timeout_s, MAX_ENGINE_S)
    }
    pub fn keepalive_interval(&self) -> std::time::Duration {
        seconds(self.keepalive_interval_s, MAX_ENGINE_S)
    }
    pub fn keepalive_timeout(&self) -> std::time::Duration {
        seconds(self.keepalive_timeout_s, MAX_ENGINE_S)
    }
    pub fn request_timeout(&self) -> std::time::Duration {
        seconds(self.request_timeout_s, MAX_ENGINE_S)
    }
    pub fn body_read_timeout(&self) -> std::time::Duration {
        seconds(self.body_read_timeout_s, MAX_GRACE_S)
    }
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            admin_addr: SocketAddr::from(([127, 0, 0, 1], 9090)),
            data_dir: PathBuf::from("./data"),
            database_url: None,
            database_connect_wait_s: 60.0,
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
            limits: Limits::default(),
            decision_media: DecisionMedia::default(),
            trusted_proxies: Vec::new(),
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
    /// Requests per second the tenant may make (a token bucket holding one second's
    /// worth); beyond it RESOURCE_EXHAUSTED. Unlimited when unset.
    pub requests_per_s: Option<f64>,
    /// Decisions (model stages) the tenant may run at once; an observation needing one
    /// more is refused RESOURCE_EXHAUSTED. Unlimited when unset.
    pub max_concurrent_decisions: Option<u32>,
}

// The per-episode defaults live with the episode options they default (one direction of
// import between the two modules).
pub use crate::episode_config::EpisodeDefaults;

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
    /// Loads defaults ← file ← environment (the variables of [`ENV_SETTINGS`]: `LAVIRA_<KEY>`,
    /// `__` for nesting, each value read as its setting's type; other variables, the
    /// client's `LAVIRA_API_KEY` or a deployment's own among them, are not settings).
    pub fn load(
        file: Option<&std::path::Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigError> {
        match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: path.to_path_buf(),
                    source,
                })?;
                Self::from_toml(&path.display().to_string(), &text, env)
            }
            None => Self::from_toml("", "", env),
        }
    }

    /// [`Settings::load`] of a file's text (`name` is what errors call it).
    pub fn from_toml(
        name: &str,
        text: &str,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigError> {
        let mut root = text
            .parse::<toml::Table>()
            .map_err(|e| ConfigError::Invalid(format!("{name}: {e}")))?;
        for (key, value) in env {
            if let Some((path, value)) = env_setting(&key, &value)? {
                set_path(&mut root, &path, value);
            }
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
        if let Some(url) = &self.database_url
            && !(url.0.starts_with("postgres://") || url.0.starts_with("postgresql://"))
        {
            return Err(ConfigError::Invalid(format!(
                "database_url must be a postgres:// or postgresql:// URL, not {}",
                url.redacted()
            )));
        }
        for (i, p) in self.trusted_proxies.iter().enumerate() {
            p.parse::<Cidr>()
                .map_err(|e| ConfigError::Invalid(format!("trusted_proxies[{i}]: {e}")))?;
        }
        self.validate_numbers()?;
        Ok(())
    }

    /// `trusted_proxies` parsed (checked at load; an entry that slipped past is skipped).
    pub fn trusted_proxies(&self) -> Vec<Cidr> {
        self.trusted_proxies
            .iter()
            .filter_map(|p| p.parse().ok())
            .collect()
    }
}

/// A database connection URL. It may carry a password: `Debug` and [`DatabaseUrl::redacted`]
/// show it masked, so logging the settings never prints it.
#[derive(Clone, PartialEq, Eq, Deserialize)]
#[serde(transparent)]
pub struct DatabaseUrl(pub String);

impl DatabaseUrl {
    pub fn redacted(&self) -> String {
        redacted(&self.0)
    }
}

impl std::fmt::Debug for DatabaseUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.redacted())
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

    pub fn database_connect_wait(&self) -> std::time::Duration {
        seconds(self.database_connect_wait_s, MAX_GRACE_S)
    }

    /// The model part of the settings (`[profiles.*]`, `[stages]`, `[model_cache]`), as
    /// the model layer reads it: built-in profiles included, validated.
    pub fn models_config(&self) -> Result<crate::model::ModelsConfig, crate::model::ModelError> {
        let mut t = toml::Table::new();
        for (k, v) in [
            ("profiles", &self.profiles),
            ("stages", &self.stages),
            ("model_cache", &self.model_cache),
        ] {
            if !v.is_empty() {
                t.insert(k.into(), toml::Value::Table(v.clone()));
            }
        }
        crate::model::ModelsConfig::from_toml_table(&t)
    }
}

/// How an environment variable's value is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnvType {
    Text,
    Integer,
    Number,
    Boolean,
}

/// The settings an environment variable may set, by their dotted path (`*` stands for a
/// profile's name), with the type each value is read as. `LAVIRA_DATA_DIR=2024` is then a
/// directory named 2024, not an integer.
pub const ENV_SETTINGS: &[(&str, EnvType)] = &[
    ("grpc_addr", EnvType::Text),
    ("http_addr", EnvType::Text),
    ("admin_addr", EnvType::Text),
    ("data_dir", EnvType::Text),
    ("database_url", EnvType::Text),
    ("database_connect_wait_s", EnvType::Number),
    ("log_format", EnvType::Text),
    ("max_message_bytes", EnvType::Integer),
    ("shutdown_grace_s", EnvType::Number),
    ("shutdown_drain_s", EnvType::Number),
    ("episode_idle_s", EnvType::Number),
    ("decision_timeout_s", EnvType::Number),
    ("max_open_episodes_per_tenant", EnvType::Integer),
    ("prompts_dir", EnvType::Text),
    ("episode_defaults.max_decisions", EnvType::Integer),
    ("episode_defaults.max_steps", EnvType::Integer),
    ("episode_defaults.max_wall_time_s", EnvType::Number),
    ("episode_defaults.min_progress_m", EnvType::Number),
    ("episode_defaults.turn_after_no_progress", EnvType::Integer),
    ("episode_defaults.preset", EnvType::Text),
    ("episode_defaults.keep_decision_images", EnvType::Boolean),
    ("decision_media.max_episode_bytes", EnvType::Integer),
    ("decision_media.max_age_s", EnvType::Number),
    ("limits.max_connections", EnvType::Integer),
    ("limits.max_requests_in_flight", EnvType::Integer),
    ("limits.header_read_timeout_s", EnvType::Number),
    ("limits.keepalive_interval_s", EnvType::Number),
    ("limits.keepalive_timeout_s", EnvType::Number),
    ("limits.request_timeout_s", EnvType::Number),
    (
        "limits.max_observations_in_flight_per_episode",
        EnvType::Integer,
    ),
    ("limits.auth_failures_per_minute", EnvType::Integer),
    ("limits.body_read_timeout_s", EnvType::Number),
    ("model_cache.memory_entries", EnvType::Integer),
    ("model_cache.disk_entries", EnvType::Integer),
    ("model_cache.max_age_s", EnvType::Number),
    ("model_cache.share_across_tenants", EnvType::Boolean),
    ("stages.language_action", EnvType::Text),
    ("stages.vision_action", EnvType::Text),
    ("profiles.*.base_url", EnvType::Text),
    ("profiles.*.model", EnvType::Text),
    ("profiles.*.api_key_env", EnvType::Text),
    ("profiles.*.temperature", EnvType::Number),
    ("profiles.*.max_tokens", EnvType::Integer),
    ("profiles.*.reasoning", EnvType::Boolean),
    ("profiles.*.timeout_s", EnvType::Number),
];

/// The setting `key=value` sets, if `key` names one; a value of the wrong type is an error
/// naming the variable.
fn env_setting(key: &str, raw: &str) -> Result<Option<(Vec<String>, toml::Value)>, ConfigError> {
    let Some(rest) = key.strip_prefix("LAVIRA_") else {
        return Ok(None);
    };
    let path: Vec<String> = rest.split("__").map(|p| p.to_ascii_lowercase()).collect();
    let Some(kind) = ENV_SETTINGS.iter().find_map(|(pattern, kind)| {
        let parts: Vec<&str> = pattern.split('.').collect();
        (parts.len() == path.len()
            && parts
                .iter()
                .zip(&path)
                .all(|(p, k)| *p == "*" && !k.is_empty() || p == k))
        .then_some(*kind)
    }) else {
        return Ok(None);
    };
    let bad = |what: &str| ConfigError::Invalid(format!("{key}: expected {what}, got {raw:?}"));
    let value = match kind {
        EnvType::Text => toml::Value::String(raw.to_string()),
        EnvType::Integer => {
            toml::Value::Integer(raw.trim().parse().map_err(|_| bad("an integer"))?)
        }
        EnvType::Number => toml::Value::Float(raw.trim().parse().map_err(|_| bad("a number"))?),
        EnvType::Boolean => toml::Value::Boolean(match raw.trim() {
            "true" | "1" => true,
            "false" | "0" => false,
            _ => return Err(bad("true or false")),
        }),
    };
    Ok(Some((path, value)))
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

impl Settings {
    /// Every numeric setting in range (finite, within bounds), naming the key of the
    /// first that is not: a value that would panic or misbehave later fails at load.
    // Long by design: one check per numeric setting, in the sections' order; a flat list
    // is easier to audit against the settings than one split by section.
    fn validate_numbers(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, why: &str| Err(ConfigError::Invalid(format!("{key}: {why}")));
        let in_range = |key: &str, v: f64, lo: f64, hi: f64| {
            crate::episode_config::finite_in(key, v, lo, hi)
                .map(|_| ())
                .map_err(|e| ConfigError::Invalid(e.to_string()))
        };
        if self.max_message_bytes > MAX_MESSAGE_BYTES {
            return bad(
                "max_message_bytes",
                &format!("must be at most {MAX_MESSAGE_BYTES} bytes"),
            );
        }
        in_range("shutdown_grace_s", self.shutdown_grace_s, 0.0, MAX_GRACE_S)?;
        in_range(
            "database_connect_wait_s",
            self.database_connect_wait_s,
            0.0,
            MAX_GRACE_S,
        )?;
        in_range("shutdown_drain_s", self.shutdown_drain_s, 0.0, MAX_GRACE_S)?;
        in_range("episode_idle_s", self.episode_idle_s, 1.0, MAX_ENGINE_S)?;
        in_range(
            "decision_timeout_s",
            self.decision_timeout_s,
            0.1,
            MAX_ENGINE_S,
        )?;
        // Ten years: the largest age cap that still means "old".
        in_range(
            "decision_media.max_age_s",
            self.decision_media.max_age_s,
            0.0,
            10.0 * 365.0 * 86_400.0,
        )?;
        let l = &self.limits;
        for (key, v) in [
            ("limits.max_connections", l.max_connections),
            ("limits.max_requests_in_flight", l.max_requests_in_flight),
            (
                "limits.max_observations_in_flight_per_episode",
                l.max_observations_in_flight_per_episode as usize,
            ),
            (
                "limits.auth_failures_per_minute",
                l.auth_failures_per_minute as usize,
            ),
        ] {
            if v == 0 {
                return bad(key, "must be at least 1");
            }
        }
        if l.max_requests_in_flight > tokio::sync::Semaphore::MAX_PERMITS
            || l.max_connections > tokio::sync::Semaphore::MAX_PERMITS
        {
            return bad("limits", "connection and request limits are too large");
        }
        in_range(
            "limits.header_read_timeout_s",
            l.header_read_timeout_s,
            0.1,
            MAX_GRACE_S,
        )?;
        in_range(
            "limits.keepalive_interval_s",
            l.keepalive_interval_s,
            0.1,
            MAX_GRACE_S,
        )?;
        in_range(
            "limits.keepalive_timeout_s",
            l.keepalive_timeout_s,
            0.1,
            MAX_GRACE_S,
        )?;
        in_range(
            "limits.request_timeout_s",
            l.request_timeout_s,
            0.1,
            MAX_ENGINE_S,
        )?;
        in_range(
            "limits.body_read_timeout_s",
            l.body_read_timeout_s,
            0.1,
            MAX_GRACE_S,
        )?;
        if self.max_open_episodes_per_tenant == 0 {
            return bad("max_open_episodes_per_tenant", "must be at least 1");
        }
        let d = &self.episode_defaults;
        // The same bounds as an episode's own limits.
        use crate::field_limits::{MAX_DECISIONS, MAX_STEPS};
        if !(1..=MAX_DECISIONS).contains(&d.max_decisions) {
            return bad(
                "episode_defaults.max_decisions",
                &format!("must be in 1..={MAX_DECISIONS}"),
            );
        }
        if !(1..=MAX_STEPS).contains(&d.max_steps) {
            return bad(
                "episode_defaults.max_steps",
                &format!("must be in 1..={MAX_STEPS}"),
            );
        }
        // The same bounds as an episode's own `limits.max_wall_time_s`.
        in_range(
            "episode_defaults.max_wall_time_s",
            d.max_wall_time_s,
            0.0,
            MAX_WALL_TIME_S,
        )?;
        if d.max_wall_time_s == 0.0 {
            return bad("episode_defaults.max_wall_time_s", "must be greater than 0");
        }
        // The same bounds as an episode's own `progress` rules.
        in_range(
            "episode_defaults.min_progress_m",
            d.min_progress_m,
            0.0,
            crate::episode_config::MAX_MIN_PROGRESS_M,
        )?;
        if d.turn_after_no_progress > crate::episode_config::MAX_TURN_AFTER_NO_PROGRESS {
            return bad(
                "episode_defaults.turn_after_no_progress",
                "must be at most 20",
            );
        }
        for (i, t) in self.tenants.iter().enumerate() {
            if t.max_open_episodes == Some(0) {
                return bad(
                    &format!("tenants[{i}].max_open_episodes"),
                    "must be at least 1",
                );
            }
            for (key, usd) in [("daily_usd", t.daily_usd), ("total_usd", t.total_usd)] {
                if let Some(v) = usd {
                    in_range(&format!("tenants[{i}].{key}"), v, 0.0, f64::MAX)?;
                }
            }
            if let Some(r) = t.requests_per_s {
                in_range(&format!("tenants[{i}].requests_per_s"), r, 0.001, 1e6)?;
            }
            if t.max_concurrent_decisions == Some(0) {
                return bad(
                    &format!("tenants[{i}].max_concurrent_decisions"),
                    "must be at least 1",
                );
            }
        }
        Ok(())
    }
}

/// Largest `max_message_bytes`: 1 GiB.
const MAX_MESSAGE_BYTES: usize = 1 << 30;
/// Longest `shutdown_grace_s`: one hour.
const MAX_GRACE_S: f64 = 3600.0;
/// Longest `episode_defaults.max_wall_time_s`: 30 days.
const MAX_WALL_TIME_S: f64 = 30.0 * 86400.0;

/// `url` with every password in it replaced by `***`, for logs and errors: the URL's
/// `user:password@`, a `password=` (or `sslpassword=`) parameter of its query string, and
/// the same keys of a libpq `key=value` connection string (`host=db password=s3cret`).
fn redacted(url: &str) -> String {
    match url.split_once("://") {
        Some((scheme, rest)) => {
            // The query string starts at the first `?` after the authority; a `?` in the
            // password itself sits before the last `@` and is masked with it.
            let at = rest.rfind('@');
            let query_at = rest[at.map_or(0, |a| a + 1)..]
                .find('?')
                .map(|q| q + at.map_or(0, |a| a + 1));
            let (before_query, query) = match query_at {
                Some(q) => (&rest[..q], Some(&rest[q + 1..])),
                None => (rest, None),
            };
            let authority = match before_query.rsplit_once('@') {
                Some((credentials, host)) => match credentials.split_once(':') {
                    Some((user, _password)) => format!("{user}:***@{host}"),
                    None => before_query.to_owned(),
                },
                None => before_query.to_owned(),
            };
            let mut out = format!("{scheme}://{authority}");
            if let Some(query) = query {
                out.push('?');
                let pairs: Vec<String> = query
                    .split('&')
                    .map(|pair| match pair.split_once('=') {
                        Some((key, _)) if is_password_key(&percent_decoded(key)) => {
                            format!("{key}=***")
                        }
                        _ => pair.to_owned(),
                    })
                    .collect();
                out.push_str(&pairs.join("&"));
            }
            out
        }
        None => redacted_key_values(url),
    }
}

/// Whether a connection parameter holds a password (`password`, libpq's `sslpassword`).
fn is_password_key(key: &str) -> bool {
    key.trim().to_ascii_lowercase().ends_with("password")
}

/// `%xx` escapes decoded (a key spelled `pass%77ord` is still a password key); a malformed
/// escape is kept as written.
fn percent_decoded(s: &str) -> String {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16);
        if bytes[i] == b'%'
            && let (Some(h), Some(l)) = (
                bytes.get(i + 1).copied().and_then(hex),
                bytes.get(i + 2).copied().and_then(hex),
            )
        {
            out.push((h * 16 + l) as u8);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// A libpq `key=value` connection string with its password values replaced: keys and
/// other values as written, a value quoted `'…'` (with `\'` escapes) or up to the next
/// space. Text that does not parse as `key=value` is dropped from there on rather than
/// shown, since a password may hide in it.
fn redacted_key_values(s: &str) -> String {
    let mut out = Vec::new();
    let mut rest = s.trim_start();
    while !rest.is_empty() {
        let Some(eq) = rest.find('=') else {
            out.push("…".to_owned());
            break;
        };
        let key = rest[..eq].trim();
        if key.is_empty() || key.contains(char::is_whitespace) {
            out.push("…".to_owned());
            break;
        }
        let value_start = rest[eq + 1..].trim_start();
        let (value, next) = if let Some(quoted) = value_start.strip_prefix('\'') {
            let mut end = None;
            let mut escaped = false;
            for (i, c) in quoted.char_indices() {
                match c {
                    _ if escaped => escaped = false,
                    '\\' => escaped = true,
                    '\'' => {
                        end = Some(i);
                        break;
                    }
                    _ => {}
                }
            }
            match end {
                Some(e) => (&value_start[..e + 2], &quoted[e + 1..]),
                // An unterminated quote: the rest is its value.
                None => (value_start, ""),
            }
        } else {
            let e = value_start
                .find(char::is_whitespace)
                .unwrap_or(value_start.len());
            (&value_start[..e], &value_start[e..])
        };
        if is_password_key(key) {
            out.push(format!("{key}=***"));
        } else {
            out.push(format!("{key}={value}"));
        }
        rest = next.trim_start();
    }
    out.join(" ")
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_url_is_shown_without_its_password_and_otherwise_as_it_is() {
        assert_eq!(
            redacted("postgres://lavira:s3cret@db:5432/lavira"),
            "postgres://lavira:***@db:5432/lavira"
        );
        // A password holding `@`: everything before the last one is credentials.
        assert_eq!(
            redacted("postgres://lavira:p@ss@db/lavira"),
            "postgres://lavira:***@db/lavira"
        );
        assert_eq!(
            redacted("postgres://postgres@127.0.0.1:5432/lavira"),
            "postgres://postgres@127.0.0.1:5432/lavira"
        );
        // In the query string, which the driver reads as well (any case, escaped or not).
        assert_eq!(
            redacted("postgres://lavira@db/lavira?password=s3cret"),
            "postgres://lavira@db/lavira?password=***"
        );
        assert_eq!(
            redacted("postgresql://db/l?sslmode=disable&PassWord=s3cret&application_name=a"),
            "postgresql://db/l?sslmode=disable&PassWord=***&application_name=a"
        );
        assert_eq!(
            redacted("postgres://u:x@db/l?pass%77ord=s3cret&sslpassword=s3cret"),
            "postgres://u:***@db/l?pass%77ord=***&sslpassword=***"
        );
        // A `?` or `@` inside the password is part of the password.
        assert_eq!(
            redacted("postgres://u:a?b@c@db/l?x=1"),
            "postgres://u:***@db/l?x=1"
        );
        // libpq's key=value form: the password masked, quoted or not, the rest kept.
        assert_eq!(
            redacted("host=db port=5432 password=s3cret dbname=lavira"),
            "host=db port=5432 password=*** dbname=lavira"
        );
        assert_eq!(
            redacted("host=db password = 'se cr\\'et' user=u"),
            "host=db password=*** user=u"
        );
        assert_eq!(redacted("password='unterminated s3cret"), "password=***");
        // What does not parse is dropped, not shown.
        assert_eq!(redacted("host=db s3cret"), "host=db …");
        for url in [
            "postgres://u:s3cret@db/l",
            "postgres://u@db/l?password=s3cret",
            "host=db password=s3cret",
            "host=db PASSWORD='s3cret'",
            "s3cret",
            "host=db s3cret password=x",
        ] {
            assert!(
                !redacted(url).contains("s3cret"),
                "{url}: {}",
                redacted(url)
            );
        }
    }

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

    /// The deployment's own file with the environment `docker/compose.yaml` gives the server
    /// (its variables read from the file), plus a client's variables and a numeric data
    /// directory: only documented settings are read, each as its type.
    #[test]
    fn the_compose_environment_loads_the_docker_config() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let compose = std::fs::read_to_string(root.join("docker/compose.yaml")).unwrap();
        let mut env: Vec<(String, String)> = compose
            .lines()
            .filter_map(|l| {
                let (k, _) = l.trim().split_once(':')?;
                let k = k.trim();
                // A URL where the setting is checked as one.
                let value = if k == "LAVIRA_DATABASE_URL" {
                    "postgres://lavira:secret@postgres:5432/lavira"
                } else {
                    "value-from-compose"
                };
                (k.starts_with("LAVIRA_") || k.starts_with("OTEL_") || k.ends_with("_API_KEY"))
                    .then(|| (k.to_string(), value.to_string()))
            })
            .collect();
        assert!(env.iter().any(|(k, _)| k == "LAVIRA_TENANT_KEY"), "{env:?}");
        env.push(("LAVIRA_API_KEY".into(), "client-key".into()));
        env.push(("LAVIRA_SERVER".into(), "http://127.0.0.1:50051".into()));
        env.push(("LAVIRA_DATA_DIR".into(), "2024".into()));
        env.push(("LAVIRA_SHUTDOWN_GRACE_S".into(), "3".into()));
        let s = Settings::load(Some(&root.join("docker/config.toml")), env).unwrap();
        assert_eq!(s.data_dir, PathBuf::from("2024"));
        assert_eq!(s.shutdown_grace_s, 3.0);
        assert_eq!(s.tenants.len(), 1);
        assert_eq!(
            s.tenants[0].api_key_env.as_deref(),
            Some("LAVIRA_TENANT_KEY")
        );
    }

    #[test]
    fn a_setting_of_the_wrong_type_names_its_variable() {
        let err = Settings::load(
            None,
            vec![("LAVIRA_MAX_MESSAGE_BYTES".into(), "lots".into())],
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("LAVIRA_MAX_MESSAGE_BYTES"),
            "{err}"
        );
        let s = Settings::load(
            None,
            vec![(
                "LAVIRA_PROFILES__LOCAL__BASE_URL".into(),
                "http://127.0.0.1:1/v1".into(),
            )],
        )
        .unwrap();
        assert_eq!(
            s.profiles["local"]["base_url"].as_str(),
            Some("http://127.0.0.1:1/v1")
        );
    }

    /// `LAVIRA_PROFILES__<NAME>__BASE_URL` alone moves a profile: the file's one of that
    /// name, or the built-in one, keeps its other keys.
    #[test]
    fn a_partial_profile_from_the_environment_merges_over_the_file_and_the_built_in() {
        let file = "[profiles.planner]\nbase_url = \"https://api.openai.com/v1\"\n\
                    model = \"gpt-4o\"\napi_key_env = \"OPENAI_API_KEY\"\n\
                    [stages]\nlanguage_action = \"planner\"\n";
        let env = vec![
            (
                "LAVIRA_PROFILES__ORACLE__BASE_URL".to_string(),
                "http://oracle.lab:8090/v1".to_string(),
            ),
            (
                "LAVIRA_PROFILES__PLANNER__BASE_URL".to_string(),
                "https://llm.lab/v1".to_string(),
            ),
        ];
        let s = Settings::from_toml("c.toml", file, env).unwrap();
        let models = s.models_config().unwrap();
        let oracle = &models.profiles["oracle"];
        assert_eq!(oracle.base_url, "http://oracle.lab:8090/v1");
        assert_eq!(oracle.model, "oracle");
        assert_eq!(oracle.provider, crate::model::profile::Provider::Oracle);
        let planner = &models.profiles[&models.stages.language_action];
        assert_eq!(planner.base_url, "https://llm.lab/v1");
        assert_eq!(planner.model, "gpt-4o");
        assert_eq!(planner.api_key_env.as_deref(), Some("OPENAI_API_KEY"));
        // A profile no one defined needs its model too.
        let err = Settings::from_toml(
            "c.toml",
            "",
            vec![(
                "LAVIRA_PROFILES__NEW__BASE_URL".into(),
                "http://a/v1".into(),
            )],
        )
        .unwrap()
        .models_config()
        .unwrap_err();
        assert!(err.to_string().contains("model"), "{err}");
    }

    #[test]
    fn unknown_keys_and_bad_tenants_are_rejected() {
        // An unknown variable is not a setting, so not an error; an unknown key in the
        // file is.
        assert!(Settings::load(None, vec![("LAVIRA_NOPE".into(), "1".into())]).is_ok());
        let dir = std::env::temp_dir().join(format!("lavira-cfg2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.toml");
        std::fs::write(&file, "nope = 1\n").unwrap();
        let err = Settings::load(Some(&file), Vec::new()).unwrap_err();
        assert!(err.to_string().contains("nope"), "{err}");
        std::fs::write(&file, "[[tenants]]\nid = \"a\"\n").unwrap();
        let err = Settings::load(Some(&file), Vec::new()).unwrap_err();
        assert!(err.to_string().contains("exactly one"), "{err}");
    }

    /// The error of loading with one `LAVIRA_<KEY>=value` override.
    fn load_err(key: &str, value: &str) -> String {
        Settings::load(None, vec![(format!("LAVIRA_{key}"), value.to_string())])
            .err()
            .map(|e| e.to_string())
            .unwrap_or_else(|| format!("{key}={value} was accepted"))
    }

    #[test]
    fn every_numeric_setting_is_range_checked_naming_its_key() {
        for (env, value, key) in [
            ("SHUTDOWN_GRACE_S", "inf", "shutdown_grace_s"),
            ("SHUTDOWN_GRACE_S", "-1", "shutdown_grace_s"),
            ("SHUTDOWN_GRACE_S", "nan", "shutdown_grace_s"),
            ("SHUTDOWN_GRACE_S", "1e300", "shutdown_grace_s"),
            ("MAX_MESSAGE_BYTES", "10", "max_message_bytes"),
            ("LIMITS__MAX_CONNECTIONS", "0", "limits.max_connections"),
            (
                "LIMITS__MAX_REQUESTS_IN_FLIGHT",
                "0",
                "limits.max_requests_in_flight",
            ),
            (
                "LIMITS__HEADER_READ_TIMEOUT_S",
                "0",
                "limits.header_read_timeout_s",
            ),
            (
                "LIMITS__REQUEST_TIMEOUT_S",
                "inf",
                "limits.request_timeout_s",
            ),
            (
                "LIMITS__MAX_OBSERVATIONS_IN_FLIGHT_PER_EPISODE",
                "0",
                "limits.max_observations_in_flight_per_episode",
            ),
            (
                "LIMITS__AUTH_FAILURES_PER_MINUTE",
                "0",
                "limits.auth_failures_per_minute",
            ),
            (
                "LIMITS__BODY_READ_TIMEOUT_S",
                "0",
                "limits.body_read_timeout_s",
            ),
            ("MAX_MESSAGE_BYTES", "4294967296000", "max_message_bytes"),
            (
                "MAX_OPEN_EPISODES_PER_TENANT",
                "0",
                "max_open_episodes_per_tenant",
            ),
            (
                "EPISODE_DEFAULTS__MAX_DECISIONS",
                "0",
                "episode_defaults.max_decisions",
            ),
            (
                "EPISODE_DEFAULTS__MAX_STEPS",
                "0",
                "episode_defaults.max_steps",
            ),
            (
                "EPISODE_DEFAULTS__MAX_WALL_TIME_S",
                "0",
                "episode_defaults.max_wall_time_s",
            ),
            (
                "EPISODE_DEFAULTS__MAX_WALL_TIME_S",
                "inf",
                "episode_defaults.max_wall_time_s",
            ),
            (
                "EPISODE_DEFAULTS__MAX_WALL_TIME_S",
                "-5",
                "episode_defaults.max_wall_time_s",
            ),
        ] {
            let err = load_err(env, value);
            assert!(err.contains(key), "{env}={value}: {err}");
        }
        assert!(
            Settings::load(None, vec![("LAVIRA_SHUTDOWN_GRACE_S".into(), "2.5".into())]).is_ok()
        );
    }

    #[test]
    fn trusted_proxies_are_address_blocks_named_by_index_when_not() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "trusted_proxies = [\"10.0.0.0/8\", \"192.0.2.7\"]\n").unwrap();
        let s = Settings::load(Some(&file), Vec::new()).unwrap();
        assert_eq!(s.trusted_proxies().len(), 2);
        for bad in ["\"10.0.0.0/33\"", "\"load-balancer\""] {
            std::fs::write(&file, format!("trusted_proxies = [\"::1\", {bad}]\n")).unwrap();
            let err = Settings::load(Some(&file), Vec::new())
                .unwrap_err()
                .to_string();
            assert!(err.contains("trusted_proxies[1]"), "{bad}: {err}");
        }
    }

    #[test]
    fn tenant_numbers_are_range_checked_naming_the_tenant_index() {
        let dir = tempfile::tempdir().unwrap();
        for (line, key) in [
            ("max_open_episodes = 0", "tenants[0].max_open_episodes"),
            ("daily_usd = -1.0", "tenants[0].daily_usd"),
            ("total_usd = nan", "tenants[0].total_usd"),
            ("total_usd = inf", "tenants[0].total_usd"),
            ("requests_per_s = 0.0", "tenants[0].requests_per_s"),
            ("requests_per_s = nan", "tenants[0].requests_per_s"),
            (
                "max_concurrent_decisions = 0",
                "tenants[0].max_concurrent_decisions",
            ),
        ] {
            let file = dir.path().join("c.toml");
            std::fs::write(
                &file,
                format!("[[tenants]]\nid = \"a\"\napi_key_env = \"K\"\n{line}\n"),
            )
            .unwrap();
            let err = Settings::load(Some(&file), Vec::new())
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{line}: {err}");
        }
    }
}
