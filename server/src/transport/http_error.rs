//! The HTTP side of [`ServiceError`]: its status code and its JSON body.
use crate::error::ServiceError;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

/// The HTTP status of each error (ARCHITECTURE.md §3, "Errors").
pub fn http_status(e: &ServiceError) -> StatusCode {
    match e {
        ServiceError::InvalidArgument { .. } => StatusCode::BAD_REQUEST,
        ServiceError::NotFound { .. } => StatusCode::NOT_FOUND,
        ServiceError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
        ServiceError::PermissionDenied(_) => StatusCode::FORBIDDEN,
        ServiceError::ResourceExhausted(_) => StatusCode::TOO_MANY_REQUESTS,
        ServiceError::FailedPrecondition(_) => StatusCode::CONFLICT,
        ServiceError::Unavailable { .. } => StatusCode::SERVICE_UNAVAILABLE,
        ServiceError::Internal { .. } => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        self.log_if_internal();
        (http_status(&self), axum::Json(self.body())).into_response()
    }
}
