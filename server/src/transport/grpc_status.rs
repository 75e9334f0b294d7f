//! The gRPC side of the service's errors: the status of each [`ServiceError`], with a
//! `google.rpc.BadRequest` naming the field of an INVALID_ARGUMENT, and the status codes the
//! proto promises for requests tonic refuses before a handler runs.
//!
//! tonic answers a request that is not valid protobuf with INTERNAL (the prost codec's
//! choice) and one over `max_message_bytes` with OUT_OF_RANGE (its decoder's); the API
//! promises INVALID_ARGUMENT and RESOURCE_EXHAUSTED. Unary refusals are trailers-only
//! responses, rewritten here by a layer over the gRPC server; a `Drive` stream meets the
//! same statuses as items of its inbound stream, mapped with [`promised`].
use crate::error::ServiceError;
use axum::http::{HeaderMap, HeaderValue, Response};
use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

/// The gRPC code of each error (ARCHITECTURE.md §3, "Errors").
pub fn grpc_code(e: &ServiceError) -> Code {
    match e {
        ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
        ServiceError::NotFound { .. } => Code::NotFound,
        ServiceError::Unauthenticated(_) => Code::Unauthenticated,
        ServiceError::PermissionDenied(_) => Code::PermissionDenied,
        ServiceError::ResourceExhausted(_) => Code::ResourceExhausted,
        ServiceError::FailedPrecondition(_) => Code::FailedPrecondition,
        ServiceError::Unavailable { .. } => Code::Unavailable,
        ServiceError::Internal { .. } => Code::Internal,
    }
}

/// The message names the field for people; the `BadRequest` detail names it for programs
/// (the gRPC rich error model, read by every gRPC ecosystem's status helpers).
impl From<ServiceError> for Status {
    fn from(err: ServiceError) -> Self {
        err.log_if_internal();
        let code = grpc_code(&err);
        match &err {
            ServiceError::InvalidArgument { field, message } => Status::with_error_details(
                code,
                err.detail(),
                ErrorDetails::with_bad_request_violation(field.clone(), message.clone()),
            ),
            _ => Status::new(code, err.detail()),
        }
    }
}

/// What prost's `DecodeError` says first; the service's own INTERNAL errors say
/// "internal error: …", so nothing of ours is rewritten.
const PROTOBUF_DECODE_ERROR: &str = "failed to decode Protobuf message";

/// The code the proto promises for a status tonic produced while reading a request.
fn promised_code(code: Code, message: &str) -> Code {
    match code {
        // The service never answers OUT_OF_RANGE itself: only the message-size limit does.
        Code::OutOfRange => Code::ResourceExhausted,
        Code::Internal if message.starts_with(PROTOBUF_DECODE_ERROR) => Code::InvalidArgument,
        other => other,
    }
}

/// A status from a request stream, with the promised code.
pub fn promised(status: Status) -> Status {
    let code = promised_code(status.code(), status.message());
    if code == status.code() {
        return status;
    }
    Status::with_metadata(code, status.message(), status.metadata().clone())
}

fn rewrite_headers(headers: &mut HeaderMap) {
    let Some(code) = headers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<i32>().ok())
    else {
        return;
    };
    // grpc-message is percent-encoded; the prefix compared has only spaces to decode.
    let message = headers
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .map(|m| m.replace("%20", " "))
        .unwrap_or_default();
    let code = Code::from_i32(code);
    let promised = promised_code(code, &message);
    if promised != code {
        headers.insert("grpc-status", HeaderValue::from(promised as i32));
    }
}

/// For `tower::util::MapResponseLayer` over the gRPC server: rewrites a trailers-only
/// refusal's code. Streamed responses carry their status in trailers and pass untouched.
pub fn promised_response<B>(mut response: Response<B>) -> Response<B> {
    rewrite_headers(response.headers_mut());
    response
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn codec_and_limit_refusals_get_the_promised_codes() {
        let s = promised(Status::internal(
            "failed to decode Protobuf message: invalid wire type",
        ));
        assert_eq!(s.code(), Code::InvalidArgument);
        let s = promised(Status::out_of_range(
            "Error, decoded message length too large: found 9 bytes, the limit is: 4 bytes",
        ));
        assert_eq!(s.code(), Code::ResourceExhausted);
        // The service's own errors are left as they are.
        let s = promised(Status::internal("internal error: store task failed"));
        assert_eq!(s.code(), Code::Internal);

        let trailers_only = |code: Code, message: &str| {
            Status::new(code, message)
                .into_http::<()>()
                .headers()
                .clone()
        };
        let mut h = trailers_only(Code::Internal, "failed to decode Protobuf message: x");
        rewrite_headers(&mut h);
        assert_eq!(h["grpc-status"], "3");
        let mut h = trailers_only(Code::OutOfRange, "too large");
        rewrite_headers(&mut h);
        assert_eq!(h["grpc-status"], "8");
        let mut h = trailers_only(Code::Internal, "internal error: bug");
        rewrite_headers(&mut h);
        assert_eq!(h["grpc-status"], "13");
    }
}
