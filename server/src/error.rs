//! The service boundary's one error type. Its mappings to gRPC and HTTP live with the
//! transports (`transport/grpc_status.rs`, `transport/http_error.rs`); this module knows
//! neither.

use std::sync::Arc;

/// A lower error, as the constructors take it (any error, or a message).
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// A lower error kept as the cause of a service error; shared, because a decision's answer
/// goes to the observation and to each of its retries (`service::live::PendingDecision`).
pub type Cause = Arc<dyn std::error::Error + Send + Sync>;

/// Shows an error with its causes, `what: cause: cause's cause` (for logs and messages; an
/// error's own `Display` leaves its `source` out). Some errors print their source in their
/// own text as well (deadpool's `PoolError`: "Error occurred while creating a new object:
/// {source}"); a cause whose text the error above it already shows is left out, so no
/// cause is told twice.
pub struct WithCauses<'a>(pub &'a (dyn std::error::Error + 'static));

impl std::fmt::Display for WithCauses<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut above = self.0.to_string();
        f.write_str(&above)?;
        let mut cause = self.0.source();
        while let Some(c) = cause {
            let text = c.to_string();
            if !above.contains(&text) {
                write!(f, ": {text}")?;
            }
            above = text;
            cause = c.source();
        }
        Ok(())
    }
}

/// The wait sent with a RESOURCE_EXHAUSTED or UNAVAILABLE that knows no better one.
pub const DEFAULT_RETRY_AFTER: std::time::Duration = std::time::Duration::from_secs(1);

#[derive(Debug, Clone, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed; `field` is the path of the offending field.
    #[error("{field}: {message}")]
    InvalidArgument { field: String, message: String },
    /// Unknown id, or another tenant's (which must look the same).
    #[error("{what} not found")]
    NotFound { what: String },
    #[error("{0}")]
    Unauthenticated(String),
    #[error("{0}")]
    PermissionDenied(String),
    /// A limit or a budget; the message names it.
    #[error("{0}")]
    ResourceExhausted(String),
    /// Refused for now, and known until when: failed-auth throttling, a tenant's request
    /// rate. RESOURCE_EXHAUSTED like the above, with the wait as `Retry-After` (HTTP) and
    /// `RetryInfo` (gRPC).
    #[error("{message}")]
    Throttled {
        message: String,
        retry_after: std::time::Duration,
    },
    /// The request is well-formed but the episode's state forbids it (e.g. it has ended).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A dependency (model provider, store) cannot serve now; retrying later may work.
    #[error("{message}")]
    Unavailable {
        message: String,
        #[source]
        source: Option<Cause>,
    },
    #[error("internal error: {message}")]
    Internal {
        message: String,
        #[source]
        source: Option<Cause>,
    },
}

impl ServiceError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn not_found(what: impl Into<String>) -> Self {
        Self::NotFound { what: what.into() }
    }

    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::Unavailable {
            message: message.into(),
            source: None,
        }
    }

    /// Unavailable because of `source`; `context` says what was being done.
    pub fn unavailable_from(context: impl Into<String>, source: impl Into<BoxError>) -> Self {
        Self::Unavailable {
            message: context.into(),
            source: Some(Arc::from(source.into())),
        }
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::Internal {
            message: message.into(),
            source: None,
        }
    }

    /// Internal because of `source`; `context` says what was being done.
    pub fn internal_from(context: impl Into<String>, source: impl Into<BoxError>) -> Self {
        Self::Internal {
            message: context.into(),
            source: Some(Arc::from(source.into())),
        }
    }

    /// Stable machine-readable code, shared by both transports.
    pub fn code(&self) -> &'static str {
        match self {
            Self::InvalidArgument { .. } => "INVALID_ARGUMENT",
            Self::NotFound { .. } => "NOT_FOUND",
            Self::Unauthenticated(_) => "UNAUTHENTICATED",
            Self::PermissionDenied(_) => "PERMISSION_DENIED",
            Self::ResourceExhausted(_) | Self::Throttled { .. } => "RESOURCE_EXHAUSTED",
            Self::FailedPrecondition(_) => "FAILED_PRECONDITION",
            Self::Unavailable { .. } => "UNAVAILABLE",
            Self::Internal { .. } => "INTERNAL",
        }
    }

    /// When a client may try again: the known wait of a throttled request, otherwise
    /// [`DEFAULT_RETRY_AFTER`] for the errors a retry can cure (RESOURCE_EXHAUSTED,
    /// UNAVAILABLE; the message says what else must change); `None` for the rest.
    pub fn retry_after(&self) -> Option<std::time::Duration> {
        match self {
            Self::Throttled { retry_after, .. } => Some(*retry_after),
            Self::ResourceExhausted(_) | Self::Unavailable { .. } => Some(DEFAULT_RETRY_AFTER),
            _ => None,
        }
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            Self::InvalidArgument { field, .. } => Some(field),
            _ => None,
        }
    }

    /// The message with its causes, `what: cause: cause's cause`: what both transports send
    /// and the log records. Causes are our own errors' texts, which carry no secrets (model
    /// providers' bodies are masked in the model layer).
    pub fn detail(&self) -> String {
        WithCauses(self).to_string()
    }

    /// The HTTP error body: `{"error": {"code", "message", "field"}}`.
    pub fn body(&self) -> serde_json::Value {
        serde_json::json!({
            "error": {
                "code": self.code(),
                "message": self.detail(),
                "field": self.field(),
            }
        })
    }

    /// Logs an internal error with its chain; the transports call it before answering.
    pub fn log_if_internal(&self) {
        if matches!(self, Self::Internal { .. }) {
            tracing::error!(error = %self.detail(), "internal error");
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn causes_are_kept_and_told() {
        let io = std::io::Error::other("disk full");
        let e = ServiceError::internal_from("writing the snapshot", io);
        assert_eq!(e.to_string(), "internal error: writing the snapshot");
        assert_eq!(
            e.detail(),
            "internal error: writing the snapshot: disk full"
        );
        let source = std::error::Error::source(&e).unwrap();
        assert_eq!(source.to_string(), "disk full");
        assert_eq!(e.body()["error"]["message"], e.detail());
        let e = ServiceError::unavailable("provider");
        assert_eq!(e.detail(), "provider");
        assert!(std::error::Error::source(&e).is_none());
    }

    /// An error that prints its source into its own text, as deadpool's `PoolError` does.
    #[derive(Debug)]
    struct Wrapping(std::io::Error);

    impl std::fmt::Display for Wrapping {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "creating a connection: {}", self.0)
        }
    }

    impl std::error::Error for Wrapping {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn a_cause_already_in_the_text_above_it_is_told_once() {
        let refused = || std::io::Error::other("connection refused");
        let e = ServiceError::unavailable_from("database", Wrapping(refused()));
        assert_eq!(
            e.detail(),
            "database: creating a connection: connection refused"
        );
        // A cause below a skipped one is still told when it adds something.
        let inner = ServiceError::internal_from("opening the pool", refused());
        let e = ServiceError::unavailable_from("database", inner);
        assert_eq!(
            e.detail(),
            "database: internal error: opening the pool: connection refused"
        );
    }

    /// The chain the issue quoted, from the real driver and pool types: a pool that cannot
    /// reach its server.
    #[cfg(feature = "postgres")]
    #[test]
    fn a_pool_error_tells_its_connection_error_once() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let url = format!("postgres://u@127.0.0.1:{port}/db");
        let err = rt.block_on(async {
            let config: tokio_postgres::Config = url.parse().unwrap();
            let manager = deadpool_postgres::Manager::new(config, tokio_postgres::NoTls);
            let pool = deadpool_postgres::Pool::builder(manager)
                .runtime(deadpool_postgres::Runtime::Tokio1)
                .build()
                .unwrap();
            pool.get().await.err().unwrap()
        });
        let text = WithCauses(&err).to_string();
        assert_eq!(
            text.matches("error connecting to server").count(),
            1,
            "{text}"
        );
        assert!(text.contains("refused"), "{text}");
    }
}
