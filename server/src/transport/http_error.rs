//! The HTTP side of [`ServiceError`]: its status code and its JSON body.
use crate::error::ServiceError;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

/// The HTTP status of each error (ARCHITECTURE.md §3, "Errors").
pub fn http_status(e: &ServiceError) -> StatusCode {
    match e {
        ServiceError::InvalidArgument { .. } => StatusCode::BAD_REQUEST,
        ServiceError::NotFound { .. } => StatusCode::NOT_FOUND,
        ServiceError::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
        ServiceError::PermissionDenied(_) => StatusCode::FORBIDDEN,
        ServiceError::ResourceExhausted(_) | ServiceError::Throttled { .. } => {
            StatusCode::TOO_MANY_REQUESTS
        }
        ServiceError::FailedPrecondition(_) => StatusCode::CONFLICT,
        ServiceError::Unavailable { .. } => StatusCode::SERVICE_UNAVAILABLE,
        ServiceError::Internal { .. } => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// `Retry-After` in whole seconds, at least 1 (a client reading 0 would retry at once).
pub fn retry_after_seconds(wait: std::time::Duration) -> u64 {
    wait.as_secs_f64().ceil().max(1.0) as u64
}

impl IntoResponse for ServiceError {
    fn into_response(self) -> Response {
        self.log_if_internal();
        let mut response = (http_status(&self), axum::Json(self.body())).into_response();
        if let Some(wait) = self.retry_after() {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, retry_after_seconds(wait).into());
        }
        response
    }
}

/// Over a whole router: a 429 or 503 that left its layer without `Retry-After` (the
/// request timeout's, readiness's) gets the default one, so every such answer carries it.
pub async fn ensure_retry_after(
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let mut response = next.run(req).await;
    let status = response.status();
    if (status == StatusCode::TOO_MANY_REQUESTS || status == StatusCode::SERVICE_UNAVAILABLE)
        && !response.headers().contains_key(header::RETRY_AFTER)
    {
        response.headers_mut().insert(
            header::RETRY_AFTER,
            retry_after_seconds(crate::error::DEFAULT_RETRY_AFTER).into(),
        );
    }
    response
}
