//! The service boundary's one error type, with its exhaustive mappings to gRPC and HTTP.
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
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
    /// The request is well-formed but the episode's state forbids it (e.g. it has ended).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A dependency (model provider, store) cannot serve now; retrying later may work.
    #[error("{0}")]
    Unavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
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

    /// Stable machine-readable code, shared by both transports.
    pub fn code(&self) -> &'static str {
        match self {
            Self::InvalidArgument { .. } => "INVALID_ARGUMENT",
            Self::NotFound { .. } => "NOT_FOUND",
            Self::Unauthenticated(_) => "UNAUTHENTICATED",
            Self::PermissionDenied(_) => "PERMISSION_DENIED",
            Self::ResourceExhausted(_) => "RESOURCE_EXHAUSTED",
            Self::FailedPrecondition(_) => "FAILED_PRECONDITION",
            Self::Unavailable(_) => "UNAVAILABLE",
            Self::Internal(_) => "INTERNAL",
        }
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            Self::InvalidArgument { field, .. } => Some(field),
            _ => None,
        }
    }

    pub fn http_status(&self) -> StatusCode {
        match self {
            Self::InvalidArgument { .. } => StatusCode::BAD_REQUEST,
            Self::NotFound { .. } => StatusCode::NOT_FOUND,
            Self::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            Self::PermissionDenied(_) => StatusCode::FORBIDDEN,
            Self::ResourceExhausted(_) => StatusCode::TOO_MANY_REQUESTS,
            Self::FailedPrecondition(_) => StatusCode::CONFLICT,
            Self::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            Self::InvalidArgument { .. } => tonic::Code::InvalidArgument,
            Self::NotFound { .. } => tonic::Code::NotFound,
            Self::Unauthenticated(_) => tonic::Code::Unauthenticated,
            Self::PermissionDenied(_) => tonic::Code::PermissionDenied,
            Self::ResourceExhausted(_) => tonic::Code::ResourceExhausted,
            Self::FailedPrecondition(_) => tonic::Code::FailedPrecondition,
            Self::Unavailable(_) => tonic::Code::Unavailable,
            Self::Internal(_) => tonic::Code::Internal,
        }
    }

    pub fn body(&self) -> serde_json::Value {
        serde_json::json!({
            "error": {
                "code": self.code(),
                "message": self.to_string(),
                "field": self.field(),
            }
        })
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(err: ServiceError) -> Self {
        let mut status = tonic::Status::new(err.grpc_code(), err.to_string());
        if let Some(field) = err.field()
            && let Ok(value) = field.parse()
        {
            status.metadata_mut().insert("lavira-field", value);
        }
        status
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        if matches!(self, Self::Internal(_)) {
            tracing::error!(error = %self, "internal error");
        }
        (self.http_status(), axum::Json(self.body())).into_response()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_maps_consistently() {
        let all = [
            ServiceError::invalid("views[0].rgb", "bad"),
            ServiceError::not_found("episode x"),
            ServiceError::Unauthenticated("no key".into()),
            ServiceError::PermissionDenied("admin only".into()),
            ServiceError::ResourceExhausted("budget".into()),
            ServiceError::FailedPrecondition("ended".into()),
            ServiceError::Unavailable("provider".into()),
            ServiceError::Internal("bug".into()),
        ];
        let expected = [
            (400, tonic::Code::InvalidArgument),
            (404, tonic::Code::NotFound),
            (401, tonic::Code::Unauthenticated),
            (403, tonic::Code::PermissionDenied),
            (429, tonic::Code::ResourceExhausted),
            (409, tonic::Code::FailedPrecondition),
            (503, tonic::Code::Unavailable),
            (500, tonic::Code::Internal),
        ];
        for (e, (http, grpc)) in all.iter().zip(expected) {
            assert_eq!(e.http_status().as_u16(), http, "{e:?}");
            assert_eq!(e.grpc_code(), grpc, "{e:?}");
            let status: tonic::Status = e.clone().into();
            assert_eq!(status.code(), grpc);
            assert_eq!(e.body()["error"]["code"], e.code());
        }
        let status: tonic::Status = all[0].clone().into();
        assert_eq!(
            status.metadata().get("lavira-field").unwrap(),
            "views[0].rgb"
        );
        assert!(status.message().contains("views[0].rgb"));
    }
}
