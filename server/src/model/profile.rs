//! Model profiles: which endpoint, model, prices and policies a stage uses.
//!
//! Loaded from `[profiles.<name>]` tables and a `[stages]` table. The API key is never
//! part of a profile: only the *name* of the environment variable holding it, read at
//! call time.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::error::ModelError;

/// Who serves the endpoint. Used for telemetry (`gen_ai.provider.name`) and for the
/// few places where providers differ (the oracle keys its answers by episode).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Provider {
    #[default]
    Openai,
    Vllm,
    Sglang,
    Ollama,
    Openrouter,
    Gemini,
    /// The simulator's oracle model: answers depend on the episode named in `user`.
    Oracle,
}

impl Provider {
    /// The OpenTelemetry `gen_ai.provider.name` value.
    pub fn as_str(self) -> &'static str {
        match self {
            Provider::Openai => "openai",
            Provider::Vllm => "vllm",
            Provider::Sglang => "sglang",
            Provider::Ollama => "ollama",
            Provider::Openrouter => "openrouter",
            Provider::Gemini => "gcp.gemini",
            Provider::Oracle => "lavira.oracle",
        }
    }

    /// Whether the provider holds answers to a schema sent with `strict: true` (OpenAI's
    /// structured outputs, and OpenRouter passing them through). Others get `strict: false`
    /// (vLLM and SGLang enforce a schema through guided decoding either way).
    pub fn enforces_strict_schemas(self) -> bool {
        matches!(self, Provider::Openai | Provider::Openrouter)
    }

    /// Whether the provider's models count thinking against the output cap and cannot turn
    /// it off (Gemini 2.5 Pro): the default cap must leave room for it.
    pub fn thinks_by_default(self) -> bool {
        matches!(self, Provider::Gemini)
    }
}

/// OpenAI's image `detail` setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Detail {
    Low,
    High,
    #[default]
    Auto,
}

impl Detail {
    pub fn as_str(self) -> &'static str {
        match self {
            Detail::Low => "low",
            Detail::High => "high",
            Detail::Auto => "auto",
        }
    }
}

/// Which formula estimates image tokens before a call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TokenFamily {
    #[default]
    Gpt4o,
    #[serde(rename = "qwen2_5_vl")]
    Qwen25Vl,
    Gemini,
    Other,
}

/// How images are sized and described to this model.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImagePolicy {
    /// Upper bound on width × height the model processor keeps (Qwen's `max_pixels`).
    pub max_pixels: Option<u64>,
    /// Lower bound on width × height (Qwen's `min_pixels`).
    pub min_pixels: Option<u64>,
    /// Longest side the caller should send; informational for the stage code.
    pub max_side: Option<u32>,
    pub detail: Detail,
    pub token_family: TokenFamily,
}

impl Default for ImagePolicy {
    fn default() -> Self {
        ImagePolicy {
            max_pixels: None,
            min_pixels: None,
            max_side: None,
            detail: Detail::Auto,
            token_family: TokenFamily::Gpt4o,
        }
    }
}

/// Bounding-box convention of the model's answers. Configured, never guessed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BoxFormat {
    /// Qwen2.5-VL: absolute pixels of the image after the processor's resize.
    #[serde(rename = "qwen2_5_vl_absolute_resized")]
    Qwen25VlAbsoluteResized,
    /// Qwen2-VL / Qwen3-VL / prompted GPT-4o: 0–1000, `[x1, y1, x2, y2]`.
    #[default]
    #[serde(rename = "normalized_1000_xyxy")]
    Normalized1000Xyxy,
    /// Gemini 2.x: 0–1000, `[y_min, x_min, y_max, x_max]`.
    #[serde(rename = "normalized_1000_yxyx")]
    Normalized1000Yxyx,
    /// 0–1, `[x1, y1, x2, y2]`.
    #[serde(rename = "normalized_1_xyxy")]
    Normalized1Xyxy,
    /// Absolute pixels of the image as sent.
    AbsoluteXyxy,
}

/// Whether the endpoint accepts `response_format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum StructuredOutput {
    #[default]
    JsonSchema,
    JsonObject,
    None,
}

/// Cache behaviour, per profile and overridable per episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CacheMode {
    #[default]
    On,
    Off,
    ReadOnly,
    WriteOnly,
}

impl CacheMode {
    pub fn reads(self) -> bool {
        matches!(self, CacheMode::On | CacheMode::ReadOnly)
    }
    pub fn writes(self) -> bool {
        matches!(self, CacheMode::On | CacheMode::WriteOnly)
    }
}

/// USD per million tokens.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Prices {
    pub input: f64,
    pub cached_input: f64,
    pub output: f64,
}

/// Retries on 429, 5xx, connection errors and timeouts.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetryPolicy {
    /// Attempts in total, the first included.
    pub max_attempts: u32,
    pub initial_backoff_ms: u64,
    pub max_backoff_ms: u64,
    /// Cap on the time spent in one call, retries and waits included.
    pub max_total_s: f64,
    /// First wait after a 429 that names no wait (no `Retry-After` or rate-limit reset
    /// header), doubling per attempt up to [`RetryPolicy::RATE_LIMITED_MAX_BACKOFF`]: rate
    /// limits are counted per minute, so the ordinary backoff would spend every attempt in
    /// the same window.
    pub rate_limited_backoff_ms: u64,
}

impl RetryPolicy {
    pub const RATE_LIMITED_MAX_BACKOFF: std::time::Duration = std::time::Duration::from_secs(60);
}

impl Default for RetryPolicy {
    fn default() -> Self {
        RetryPolicy {
            max_attempts: 4,
            initial_backoff_ms: 250,
            max_backoff_ms: 8_000,
            max_total_s: 120.0,
            rate_limited_backoff_ms: 5_000,
        }
    }
}

/// Circuit breaker: after `failure_threshold` failed calls in a row the profile fails
/// fast for `cooldown_s`, then lets one probe through.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct BreakerPolicy {
    pub failure_threshold: u32,
    pub cooldown_s: f64,
}

impl Default for BreakerPolicy {
    fn default() -> Self {
        BreakerPolicy {
            failure_threshold: 5,
            cooldown_s: 30.0,
        }
    }
}

fn default_temperature() -> f64 {
    0.0
}
/// The output cap of a profile that sets none: room for a short JSON answer.
const DEFAULT_MAX_TOKENS: u32 = 1024;
/// The output cap of a thinking model that sets none: its thinking counts against the cap,
/// so a short cap leaves the answer empty.
pub const THINKING_MAX_TOKENS: u32 = 16_384;
fn default_timeout_s() -> f64 {
    60.0
}
fn default_max_concurrency() -> usize {
    16
}
fn default_max_response_bytes() -> usize {
    8 << 20
}

/// One model endpoint and everything that decides how it is called and billed.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelProfile {
    /// e.g. `https://api.openai.com/v1`; `/chat/completions` is appended.
    pub base_url: String,
    pub model: String,
    /// Name of the environment variable holding the API key; none → no `Authorization`.
    #[serde(default)]
    pub api_key_env: Option<String>,
    #[serde(default)]
    pub provider: Provider,
    #[serde(default = "default_temperature")]
    pub temperature: f64,
    /// Output token cap; unset: 1024, or 16384 for a model that thinks first (`reasoning`, or
    /// a provider whose models always think, Gemini). See [`ModelProfile::output_cap`].
    #[serde(default)]
    pub max_tokens: Option<u32>,
    /// The model reasons before it answers (OpenAI o-series and GPT-5, Qwen3 thinking...):
    /// the default output cap leaves room for it, and OpenAI's endpoint is sent
    /// `max_completion_tokens` and no temperature, as its reasoning models require.
    #[serde(default)]
    pub reasoning: bool,
    /// Timeout of one HTTP attempt.
    #[serde(default = "default_timeout_s")]
    pub timeout_s: f64,
    #[serde(default)]
    pub image_policy: ImagePolicy,
    #[serde(default)]
    pub box_format: BoxFormat,
    #[serde(default)]
    pub prices: Prices,
    #[serde(default)]
    pub structured_output: StructuredOutput,
    #[serde(default)]
    pub cache: CacheMode,
    #[serde(default = "default_max_concurrency")]
    pub max_concurrency: usize,
    /// Largest response body read; a larger one is refused (and, for an abandoned
    /// attempt, accounted at the estimate).
    #[serde(default = "default_max_response_bytes")]
    pub max_response_bytes: usize,
    #[serde(default)]
    pub retry: RetryPolicy,
    #[serde(default)]
    pub breaker: BreakerPolicy,
}

impl ModelProfile {
    /// A profile with defaults for everything but the endpoint.
    pub fn new(base_url: impl Into<String>, model: impl Into<String>) -> Self {
        ModelProfile {
            base_url: base_url.into(),
            model: model.into(),
            api_key_env: None,
            provider: Provider::Openai,
            temperature: default_temperature(),
            max_tokens: None,
            reasoning: false,
            timeout_s: default_timeout_s(),
            image_policy: ImagePolicy::default(),
            box_format: BoxFormat::default(),
            prices: Prices::default(),
            structured_output: StructuredOutput::default(),
            cache: CacheMode::default(),
            max_concurrency: default_max_concurrency(),
            max_response_bytes: default_max_response_bytes(),
            retry: RetryPolicy::default(),
            breaker: BreakerPolicy::default(),
        }
    }

    /// The simulator's oracle model (see the client issue).
    pub fn oracle() -> Self {
        let mut p = ModelProfile::new("http://127.0.0.1:8090/v1", "oracle");
        p.provider = Provider::Oracle;
        p.box_format = BoxFormat::Normalized1000Xyxy;
        p
    }

    /// OpenAI GPT-4o, key from `OPENAI_API_KEY`, list prices per million tokens.
    pub fn openai_gpt_4o() -> Self {
        let mut p = ModelProfile::new("https://api.openai.com/v1", "gpt-4o");
        p.api_key_env = Some("OPENAI_API_KEY".to_owned());
        p.provider = Provider::Openai;
        p.image_policy.detail = Detail::High;
        p.image_policy.token_family = TokenFamily::Gpt4o;
        p.box_format = BoxFormat::Normalized1000Xyxy;
        p.prices = Prices {
            input: 2.50,
            cached_input: 1.25,
            output: 10.00,
        };
        p
    }

    /// Qwen2.5-VL-32B served by a local vLLM.
    pub fn vllm_qwen2_5_vl_32b() -> Self {
        let mut p = ModelProfile::new("http://127.0.0.1:8000/v1", "Qwen/Qwen2.5-VL-32B-Instruct");
        p.provider = Provider::Vllm;
        p.image_policy.token_family = TokenFamily::Qwen25Vl;
        p.image_policy.min_pixels = Some(QWEN_MIN_PIXELS);
        p.image_policy.max_pixels = Some(QWEN_MAX_PIXELS);
        p.box_format = BoxFormat::Qwen25VlAbsoluteResized;
        p
    }

    /// The output token cap calls are made with when the request sets none.
    pub fn output_cap(&self) -> u32 {
        self.max_tokens
            .unwrap_or(if self.reasoning || self.provider.thinks_by_default() {
                THINKING_MAX_TOKENS
            } else {
                DEFAULT_MAX_TOKENS
            })
    }

    /// Whether the endpoint wants OpenAI's reasoning-model parameters.
    pub fn openai_reasoning(&self) -> bool {
        self.reasoning && self.provider == Provider::Openai
    }

    pub fn timeout(&self) -> Duration {
        secs(self.timeout_s)
    }

    /// Reads the API key from the environment at call time. `Ok(None)` when the profile
    /// needs none.
    pub fn api_key(&self, profile_name: &str) -> Result<Option<String>, ModelError> {
        match &self.api_key_env {
            None => Ok(None),
            Some(var) => match std::env::var(var) {
                Ok(v) if !v.is_empty() => Ok(Some(v)),
                _ => Err(ModelError::config(format!(
                    "profiles.{profile_name}.api_key_env: environment variable {var} is not set"
                ))),
            },
        }
    }

    fn validate(&self, name: &str) -> Result<(), ModelError> {
        let field =
            |f: &str, why: &str| Err(ModelError::config(format!("profiles.{name}.{f}: {why}")));
        if !(self.base_url.starts_with("http://") || self.base_url.starts_with("https://")) {
            return field("base_url", "must start with http:// or https://");
        }
        if self.model.is_empty() {
            return field("model", "must not be empty");
        }
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0 && self.timeout_s <= 3600.0) {
            return field("timeout_s", "must be a number of seconds in (0, 3600]");
        }
        if !(self.temperature.is_finite() && self.temperature >= 0.0) {
            return field("temperature", "must be a non-negative number");
        }
        if !(1..=4096).contains(&self.max_concurrency) {
            return field("max_concurrency", "must be between 1 and 4096");
        }
        if self.max_response_bytes < 1024 {
            return field("max_response_bytes", "must be at least 1024");
        }
        if self.retry.max_attempts == 0 {
            return field("retry.max_attempts", "must be at least 1");
        }
        if !(self.retry.max_total_s.is_finite()
            && self.retry.max_total_s > 0.0
            && self.retry.max_total_s <= 86_400.0)
        {
            return field(
                "retry.max_total_s",
                "must be a number of seconds in (0, 86400]",
            );
        }
        if self.breaker.failure_threshold == 0 {
            return field("breaker.failure_threshold", "must be at least 1");
        }
        if !(self.breaker.cooldown_s.is_finite()
            && self.breaker.cooldown_s >= 0.0
            && self.breaker.cooldown_s <= 86_400.0)
        {
            return field(
                "breaker.cooldown_s",
                "must be a number of seconds in [0, 86400]",
            );
        }
        let Prices {
            input,
            cached_input,
            output,
        } = self.prices;
        for (f, v) in [
            ("prices.input", input),
            ("prices.cached_input", cached_input),
            ("prices.output", output),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return field(f, "must be a non-negative number of USD per million tokens");
            }
        }
        Ok(())
    }
}

/// Qwen2.5-VL processor defaults (`min_pixels = 4·28²`, `max_pixels = 16384·28²`).
pub const QWEN_MIN_PIXELS: u64 = 4 * 28 * 28;
pub const QWEN_MAX_PIXELS: u64 = 16384 * 28 * 28;

pub(crate) fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s).unwrap_or(Duration::from_secs(60))
}

fn default_stage_profile() -> String {
    "oracle".to_owned()
}

/// Which profile each stage uses by default.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StagesConfig {
    #[serde(default = "default_stage_profile")]
    pub language_action: String,
    #[serde(default = "default_stage_profile")]
    pub vision_action: String,
}

impl Default for StagesConfig {
    fn default() -> Self {
        StagesConfig {
            language_action: default_stage_profile(),
            vision_action: default_stage_profile(),
        }
    }
}

/// The `[profiles.*]` and `[stages]` part of the server config.
///
/// Profiles given in the file are added to the built-in ones, `oracle`, `openai-gpt-4o` and
/// `vllm-qwen2.5-vl-32b`; a table named like a built-in one changes the keys it sets.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelsConfig {
    pub profiles: BTreeMap<String, ModelProfile>,
    pub stages: StagesConfig,
    /// Entries of the in-memory LRU in front of the persistent cache.
    pub memory_cache_entries: usize,
    /// Entries kept in the persistent cache; the oldest are deleted beyond this.
    pub disk_cache_entries: usize,
    /// Seconds a cached answer is served (from memory or disk) and kept; 0: forever.
    pub cache_max_age_s: f64,
    /// One cache for every tenant (a trusted evaluation server); by default each tenant
    /// has its own answers.
    pub cache_shared_across_tenants: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelsConfigFile {
    #[serde(default)]
    profiles: BTreeMap<String, ModelProfile>,
    #[serde(default)]
    stages: StagesConfig,
    #[serde(default)]
    model_cache: Option<MemoryCacheFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MemoryCacheFile {
    memory_entries: Option<usize>,
    disk_entries: Option<usize>,
    max_age_s: Option<f64>,
    share_across_tenants: Option<bool>,
}

impl<'de> Deserialize<'de> for ModelsConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let file = ModelsConfigFile::deserialize(d)?;
        let mut cfg = ModelsConfig::default();
        cfg.profiles.extend(file.profiles);
        cfg.stages = file.stages;
        if let Some(c) = file.model_cache {
            cfg.memory_cache_entries = c.memory_entries.unwrap_or(cfg.memory_cache_entries);
            cfg.disk_cache_entries = c.disk_entries.unwrap_or(cfg.disk_cache_entries);
            cfg.cache_max_age_s = c.max_age_s.unwrap_or(cfg.cache_max_age_s);
            cfg.cache_shared_across_tenants = c
                .share_across_tenants
                .unwrap_or(cfg.cache_shared_across_tenants);
        }
        Ok(cfg)
    }
}

impl Default for ModelsConfig {
    fn default() -> Self {
        let mut profiles = BTreeMap::new();
        profiles.insert("oracle".to_owned(), ModelProfile::oracle());
        profiles.insert("openai-gpt-4o".to_owned(), ModelProfile::openai_gpt_4o());
        profiles.insert(
            "vllm-qwen2.5-vl-32b".to_owned(),
            ModelProfile::vllm_qwen2_5_vl_32b(),
        );
        ModelsConfig {
            profiles,
            stages: StagesConfig::default(),
            memory_cache_entries: 4096,
            // Answers are ~1 KB of JSON: some 200 MB on disk at the cap.
            disk_cache_entries: 200_000,
            // Generous: a provider may update the model behind a name (`gpt-4o`) without
            // the request changing, so answers older than 30 days are asked again.
            cache_max_age_s: DEFAULT_CACHE_MAX_AGE_S,
            cache_shared_across_tenants: false,
        }
    }
}

/// 30 days.
pub const DEFAULT_CACHE_MAX_AGE_S: f64 = 30.0 * 24.0 * 3600.0;

impl ModelsConfig {
    /// How long a cached answer lives; `None` when it never expires.
    pub fn cache_max_age(&self) -> Option<Duration> {
        (self.cache_max_age_s > 0.0)
            .then(|| Duration::try_from_secs_f64(self.cache_max_age_s).ok())
            .flatten()
    }

    /// Reads the `[profiles.*]`, `[stages]` and `[model_cache]` tables of a whole TOML
    /// config file (other top-level tables are the caller's and are ignored here), adds
    /// them to the built-in defaults and validates the result.
    pub fn from_toml_str(s: &str) -> Result<Self, ModelError> {
        let table: toml::Table =
            toml::from_str(s).map_err(|e| ModelError::config_from("config", e))?;
        Self::from_toml_table(&table)
    }

    /// As [`ModelsConfig::from_toml_str`], from an already parsed file. A profile table
    /// named like a built-in one is laid over it: the keys it sets replace the built-in's,
    /// the others keep theirs (`LAVIRA_PROFILES__ORACLE__BASE_URL` alone moves the oracle).
    pub fn from_toml_table(table: &toml::Table) -> Result<Self, ModelError> {
        let mut models = toml::Table::new();
        for key in ["profiles", "stages", "model_cache"] {
            if let Some(v) = table.get(key) {
                models.insert(key.to_owned(), v.clone());
            }
        }
        if let Some(toml::Value::Table(profiles)) = models.get_mut("profiles") {
            let built_in = ModelsConfig::default().profiles;
            for (name, given) in profiles.iter_mut() {
                if let (Some(base), toml::Value::Table(keys)) = (built_in.get(name), &*given) {
                    let mut merged = toml::Table::try_from(base)
                        .map_err(|e| ModelError::config_from("built-in profile", e))?;
                    lay_over(&mut merged, keys);
                    *given = toml::Value::Table(merged);
                }
            }
        }
        let cfg: ModelsConfig = toml::Value::Table(models)
            .try_into()
            .map_err(|e| ModelError::config_from("models config", e))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every profile and that both stages name a known profile.
    pub fn validate(&self) -> Result<(), ModelError> {
        for (name, p) in &self.profiles {
            p.validate(name)?;
        }
        for (field, name) in [
            ("stages.language_action", &self.stages.language_action),
            ("stages.vision_action", &self.stages.vision_action),
        ] {
            if !self.profiles.contains_key(name) {
                return Err(ModelError::config(format!(
                    "{field}: unknown profile {name:?}"
                )));
            }
        }
        if self.memory_cache_entries == 0 {
            return Err(ModelError::config(
                "model_cache.memory_entries: must be at least 1".to_owned(),
            ));
        }
        if self.disk_cache_entries == 0 {
            return Err(ModelError::config(
                "model_cache.disk_entries: must be at least 1".to_owned(),
            ));
        }
        if !(self.cache_max_age_s.is_finite() && self.cache_max_age_s >= 0.0) {
            return Err(ModelError::config(
                "model_cache.max_age_s: must be a number of seconds >= 0 (0: never expire)"
                    .to_owned(),
            ));
        }
        Ok(())
    }
}

/// `over`'s keys written into `base`, tables merged key by key (`prices.input` alone keeps
/// the other prices).
fn lay_over(base: &mut toml::Table, over: &toml::Table) {
    for (key, value) in over {
        match (base.get_mut(key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => lay_over(b, o),
            _ => {
                base.insert(key.clone(), value.clone());
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn defaults_use_oracle_for_both_stages() {
        let cfg = ModelsConfig::default();
        cfg.validate().unwrap();
        assert_eq!(cfg.stages.language_action, "oracle");
        assert_eq!(cfg.stages.vision_action, "oracle");
        let o = &cfg.profiles["oracle"];
        assert_eq!(o.base_url, "http://127.0.0.1:8090/v1");
        assert_eq!(o.api_key_env, None);
        assert_eq!(o.box_format, BoxFormat::Normalized1000Xyxy);
        let g = &cfg.profiles["openai-gpt-4o"];
        assert_eq!(g.api_key_env.as_deref(), Some("OPENAI_API_KEY"));
        assert_eq!(g.prices.cached_input, 1.25);
        let q = &cfg.profiles["vllm-qwen2.5-vl-32b"];
        assert_eq!(q.model, "Qwen/Qwen2.5-VL-32B-Instruct");
        assert_eq!(q.box_format, BoxFormat::Qwen25VlAbsoluteResized);
    }

    #[test]
    fn parses_profiles_and_stages() {
        let cfg = ModelsConfig::from_toml_str(
            r#"
            [profiles.local]
            base_url = "http://127.0.0.1:9000/v1"
            model = "m"
            provider = "sglang"
            box_format = "normalized_1000_yxyx"
            structured_output = "json_object"
            cache = "read_only"
            image_policy = { detail = "low", token_family = "qwen2_5_vl", max_pixels = 1000000 }
            prices = { input = 0.1, output = 0.2 }
            retry = { max_attempts = 2 }

            [stages]
            language_action = "openai-gpt-4o"
            vision_action = "local"
            "#,
        )
        .unwrap();
        let p = &cfg.profiles["local"];
        assert_eq!(p.provider, Provider::Sglang);
        assert_eq!(p.box_format, BoxFormat::Normalized1000Yxyx);
        assert_eq!(p.structured_output, StructuredOutput::JsonObject);
        assert_eq!(p.cache, CacheMode::ReadOnly);
        assert_eq!(p.image_policy.detail, Detail::Low);
        assert_eq!(p.image_policy.token_family, TokenFamily::Qwen25Vl);
        assert_eq!(p.retry.max_attempts, 2);
        assert_eq!(p.retry.initial_backoff_ms, 250);
        assert_eq!(p.prices.cached_input, 0.0);
        assert!(cfg.profiles.contains_key("oracle"));
        assert_eq!(cfg.stages.vision_action, "local");
    }

    #[test]
    fn a_partial_profile_is_laid_over_the_built_in_one_of_its_name() {
        // Every built-in profile survives the round trip through TOML unchanged.
        let built_in = ModelsConfig::default().profiles;
        for name in built_in.keys() {
            let cfg = ModelsConfig::from_toml_str(&format!("[profiles.\"{name}\"]\n")).unwrap();
            assert_eq!(cfg.profiles[name], built_in[name], "{name}");
        }
        let cfg = ModelsConfig::from_toml_str(
            "[profiles.oracle]\nbase_url = \"http://oracle.lab:8090/v1\"\n\
             [profiles.openai-gpt-4o]\nprices = { input = 1.0 }\n",
        )
        .unwrap();
        let mut oracle = ModelProfile::oracle();
        oracle.base_url = "http://oracle.lab:8090/v1".into();
        assert_eq!(cfg.profiles["oracle"], oracle);
        let g = &cfg.profiles["openai-gpt-4o"];
        assert_eq!(g.prices.input, 1.0);
        assert_eq!(g.prices.output, 10.0, "the other prices stay");
        assert_eq!(g.model, "gpt-4o");
        // A profile of a new name is whole or refused, naming what it lacks.
        let err =
            ModelsConfig::from_toml_str("[profiles.x]\nbase_url = \"http://a/v1\"\n").unwrap_err();
        assert!(err.to_string().contains("model"), "{err}");
    }

    #[test]
    fn unknown_stage_profile_names_the_field() {
        let err = ModelsConfig::from_toml_str("[stages]\nvision_action = \"nope\"\n").unwrap_err();
        assert!(err.to_string().contains("stages.vision_action"), "{err}");
    }

    #[test]
    fn bad_profile_field_is_named() {
        let err =
            ModelsConfig::from_toml_str("[profiles.x]\nbase_url = \"ftp://a\"\nmodel = \"m\"\n")
                .unwrap_err();
        assert!(err.to_string().contains("profiles.x.base_url"), "{err}");
    }

    #[test]
    fn the_cache_max_age_defaults_to_30_days_and_0_turns_it_off() {
        let age = |toml: &str| ModelsConfig::from_toml_str(toml).map(|c| c.cache_max_age());
        assert_eq!(age("").unwrap(), Some(Duration::from_secs(30 * 24 * 3600)));
        assert_eq!(
            age("[model_cache]\nmax_age_s = 3600\n").unwrap(),
            Some(Duration::from_secs(3600))
        );
        assert_eq!(
            age("[model_cache]\nmax_age_s = 0.25\n").unwrap(),
            Some(Duration::from_millis(250))
        );
        assert_eq!(age("[model_cache]\nmax_age_s = 0\n").unwrap(), None);
        let err = age("[model_cache]\nmax_age_s = -1\n").unwrap_err();
        assert!(err.to_string().contains("model_cache.max_age_s"), "{err}");
    }

    #[test]
    fn example_config_parses() {
        let text = format!(
            "[server]\nlisten = \"x\"\n{}",
            include_str!("../../config.example.toml")
        );
        let cfg = ModelsConfig::from_toml_str(&text).unwrap();
        assert_eq!(cfg.stages.language_action, "openai-gpt-4o");
        assert!(cfg.profiles.contains_key("gemini-2-5-pro"));
        assert_eq!(cfg.cache_max_age_s, DEFAULT_CACHE_MAX_AGE_S);
        assert!(
            cfg.profiles.contains_key("vllm-qwen2.5-vl-32b"),
            "built-ins stay"
        );
    }
}
