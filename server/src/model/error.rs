//! The model layer's one error type.

use std::sync::Arc;
use std::time::Duration;

use crate::error::{BoxError, Cause};

/// What the transports map an error to (gRPC code / HTTP status).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// `RESOURCE_EXHAUSTED` / 429.
    ResourceExhausted,
    /// `UNAVAILABLE` / 503.
    Unavailable,
    /// `INVALID_ARGUMENT` / 400.
    InvalidArgument,
    /// The model answered, but not in the stage's schema (the decision falls back).
    InvalidOutput,
    /// `FAILED_PRECONDITION` / 409: the provider refused this request as it is (too large,
    /// over the context window, malformed for it); the same request will be refused again.
    Refused,
    /// `INTERNAL` / 500: configuration or storage trouble on our side.
    Internal,
}

/// Whose budget refused a call: the tenant's (its episodes may go on once the budget is
/// raised or a new day starts) or the episode's own (the episode can spend no more).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BudgetScope {
    Tenant,
    Episode,
}

/// Errors of a model call. Cheap to clone so that single-flight followers can share one.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ModelError {
    /// A budget would be exceeded; `budget` names it (e.g. `tenant "t1" daily USD budget`).
    /// `committed` is what is spent and reserved; `needed` what this call would reserve.
    #[error("{budget} exhausted: limit {limit}, committed {committed}, this call needs {needed}")]
    BudgetExceeded {
        budget: String,
        limit: String,
        committed: String,
        needed: String,
        scope: BudgetScope,
    },
    /// The provider could not be reached or kept failing after retries.
    #[error("model provider {profile:?} unavailable after {attempts} attempt(s): {reason}")]
    Unavailable {
        profile: String,
        attempts: u32,
        reason: String,
    },
    /// The profile's circuit breaker is open: failing fast instead of queueing.
    #[error(
        "model provider {profile:?} unavailable: circuit breaker open for another {retry_in:?}"
    )]
    BreakerOpen { profile: String, retry_in: Duration },
    /// The call or its deadline timed out.
    #[error("model provider {profile:?} timed out after {after:?} ({attempts} attempt(s))")]
    Timeout {
        profile: String,
        after: Duration,
        attempts: u32,
    },
    /// The provider rejected the request (4xx other than 429): retrying will not help.
    /// `body` is a stable code and our request id, never the provider's body (that is in
    /// the server log, masked, under the same id).
    #[error("model provider {profile:?} rejected the request with HTTP {status}: {body}")]
    Rejected {
        profile: String,
        status: u16,
        body: String,
    },
    /// The model's answer did not validate, even after the repair round-trip.
    #[error("{stage} output invalid after repair: {error}")]
    InvalidOutput {
        stage: String,
        error: String,
        raw_text: String,
        /// Both round-trips: they were made and paid for even though the answer is unusable.
        calls: Vec<super::CallOutcome>,
    },
    /// A field names a profile that does not exist.
    #[error("{field}: unknown model profile {name:?}")]
    UnknownProfile { field: String, name: String },
    /// A request argument is unusable (e.g. an empty message list).
    #[error("{field}: {reason}")]
    InvalidRequest { field: String, reason: String },
    /// The model layer's configuration is unusable; `context` names the setting and why.
    #[error("model configuration: {context}")]
    Config {
        context: String,
        #[source]
        source: Option<Cause>,
    },
    /// The model layer's store (cache, ledger, budget book) failed; `context` says doing what.
    #[error("model store: {context}")]
    Storage {
        context: String,
        #[source]
        source: Option<Cause>,
    },
}

impl ModelError {
    pub fn config(context: impl Into<String>) -> Self {
        ModelError::Config {
            context: context.into(),
            source: None,
        }
    }

    /// A configuration error caused by `source` (a parse error, a failed load).
    pub fn config_from(context: impl Into<String>, source: impl Into<BoxError>) -> Self {
        ModelError::Config {
            context: context.into(),
            source: Some(Arc::from(source.into())),
        }
    }

    pub fn storage(context: impl Into<String>) -> Self {
        ModelError::Storage {
            context: context.into(),
            source: None,
        }
    }

    /// A store error caused by `source` (the database's own error).
    pub fn storage_from(context: impl Into<String>, source: impl Into<BoxError>) -> Self {
        ModelError::Storage {
            context: context.into(),
            source: Some(Arc::from(source.into())),
        }
    }

    pub fn kind(&self) -> ErrorKind {
        match self {
            ModelError::BudgetExceeded { .. } => ErrorKind::ResourceExhausted,
            ModelError::Unavailable { .. }
            | ModelError::BreakerOpen { .. }
            | ModelError::Timeout { .. } => ErrorKind::Unavailable,
            ModelError::UnknownProfile { .. } | ModelError::InvalidRequest { .. } => {
                ErrorKind::InvalidArgument
            }
            ModelError::InvalidOutput { .. } => ErrorKind::InvalidOutput,
            // Credentials, permissions or a wrong model name are our configuration; a
            // refused payload (413, 400, 422) is about this request, not a server fault.
            ModelError::Rejected { status, .. } if !matches!(status, 401 | 403 | 404) => {
                ErrorKind::Refused
            }
            ModelError::Rejected { .. }
            | ModelError::Config { .. }
            | ModelError::Storage { .. } => ErrorKind::Internal,
        }
    }

    /// The request field an `InvalidArgument` error is about.
    pub fn field(&self) -> Option<&str> {
        match self {
            ModelError::UnknownProfile { field, .. } | ModelError::InvalidRequest { field, .. } => {
                Some(field)
            }
            _ => None,
        }
    }

    /// The episode's own budget refused the call (a tenant budget leaves the episode be).
    pub fn episode_budget_spent(&self) -> bool {
        matches!(
            self,
            ModelError::BudgetExceeded {
                scope: BudgetScope::Episode,
                ..
            }
        )
    }

    /// Short label for the `outcome` metric label and the ledger.
    pub fn outcome(&self) -> &'static str {
        match self {
            ModelError::BudgetExceeded { .. } => "budget_exceeded",
            ModelError::Unavailable { .. } => "unavailable",
            ModelError::BreakerOpen { .. } => "breaker_open",
            ModelError::Timeout { .. } => "timeout",
            ModelError::Rejected { .. } => "rejected",
            ModelError::InvalidOutput { .. } => "invalid_output",
            ModelError::UnknownProfile { .. } | ModelError::InvalidRequest { .. } => {
                "invalid_argument"
            }
            ModelError::Config { .. } => "config_error",
            ModelError::Storage { .. } => "storage_error",
        }
    }
}

impl From<rusqlite::Error> for ModelError {
    fn from(e: rusqlite::Error) -> Self {
        ModelError::storage_from("SQLite", e)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;

    fn rejected(status: u16) -> ModelError {
        ModelError::Rejected {
            profile: "p".into(),
            status,
            body: String::new(),
        }
    }

    #[test]
    fn refused_requests_are_not_internal_errors() {
        for status in [400, 413, 422] {
            assert_eq!(rejected(status).kind(), ErrorKind::Refused, "{status}");
        }
        for status in [401, 403, 404] {
            assert_eq!(rejected(status).kind(), ErrorKind::Internal, "{status}");
        }
    }

    #[test]
    fn store_and_config_errors_keep_their_cause() {
        let sqlite = rusqlite::Error::InvalidColumnName("spent_usd".into());
        let e = ModelError::from(sqlite);
        assert_eq!(e.to_string(), "model store: SQLite");
        let cause = std::error::Error::source(&e).map(|c| c.to_string());
        assert_eq!(cause.as_deref(), Some("Invalid column name: spent_usd"));

        let toml_error = toml::from_str::<toml::Table>("profiles = [").unwrap_err();
        let e = ModelError::config_from("config", toml_error.clone());
        assert!(std::error::Error::source(&e).is_some());
        // The service boundary shows the whole chain, and keeps it as its own source.
        let service = crate::service::model_error(e);
        assert_eq!(service.code(), "INTERNAL");
        let detail = service.detail();
        assert!(
            detail.starts_with("internal error: model layer: model configuration: config: "),
            "{detail}"
        );
        assert!(detail.ends_with(&toml_error.to_string()), "{detail}");
    }
}
