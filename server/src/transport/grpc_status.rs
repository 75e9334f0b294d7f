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
        ServiceError::ResourceExhausted(_) | ServiceError::Throttled { .. } => {
            Code::ResourceExhausted
        }
        ServiceError::FailedPrecondition(_) => Code::FailedPrecondition,
        ServiceError::Unavailable { .. } => Code::Unavailable,
        ServiceError::Internal { .. } => Code::Internal,
    }
}

/// The message names the field for people; the `BadRequest` detail names it for programs,
/// and `RetryInfo` says when to come back (the gRPC rich error model, read by every gRPC
/// ecosystem's status helpers).
impl From<ServiceError> for Status {
    fn from(err: ServiceError) -> Self {
        err.log_if_internal();
        let code = grpc_code(&err);
        match (&err, err.retry_after()) {
            (ServiceError::InvalidArgument { field, message }, _) => Status::with_error_details(
                code,
                err.detail(),
                ErrorDetails::with_bad_request_violation(field.clone(), message.clone()),
            ),
            (_, Some(wait)) => Status::with_error_details(
                code,
                err.detail(),
                ErrorDetails::with_retry_info(Some(wait)),
            ),
            _ => Status::new(code, err.detail()),
        }
    }
}

/// What a request shed at `max_requests_in_flight` is answered.
pub fn overloaded() -> Status {
    ServiceError::ResourceExhausted(
        "the server is handling as many requests as it may; retry shortly".into(),
    )
    .into()
}

/// The field a refusal of the request as a whole names: tonic's codec refuses the
/// message before any of its fields is read.
const WHOLE_REQUEST: &str = "request";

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

/// The status the proto promises for one tonic produced: its code, and the detail that
/// code carries (`BadRequest` naming the request for INVALID_ARGUMENT, `RetryInfo` for
/// RESOURCE_EXHAUSTED).
fn promised_status(code: Code, message: &str) -> Status {
    let wait = crate::error::DEFAULT_RETRY_AFTER;
    match code {
        Code::InvalidArgument => Status::with_error_details(
            code,
            message,
            ErrorDetails::with_bad_request_violation(WHOLE_REQUEST, message),
        ),
        Code::ResourceExhausted | Code::Unavailable => {
            Status::with_error_details(code, message, ErrorDetails::with_retry_info(Some(wait)))
        }
        _ => Status::new(code, message),
    }
}

/// Whether a status of `code` must carry a detail it may lack when tonic made it.
fn wants_detail(code: Code) -> bool {
    matches!(
        code,
        Code::InvalidArgument | Code::ResourceExhausted | Code::Unavailable
    )
}

/// A status from a request stream, with the promised code and details. Statuses of our
/// own (they carry their details already) pass as they are.
pub fn promised(status: Status) -> Status {
    let code = promised_code(status.code(), status.message());
    if code == status.code() && (!wants_detail(code) || !status.details().is_empty()) {
        return status;
    }
    promised_status(code, status.message())
}

fn rewrite_headers(headers: &mut HeaderMap) {
    let Some(code) = headers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<i32>().ok())
    else {
        return;
    };
    let message = headers
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_owned();
    let code = Code::from_i32(code);
    let promised = promised_code(code, &percent_decode(&message));
    if promised != code {
        headers.insert("grpc-status", HeaderValue::from(promised as i32));
    }
    if wants_detail(promised) && !headers.contains_key(DETAILS) {
        // tonic percent-encodes the message; the detail repeats it decoded.
        let decoded = percent_decode(&message);
        let status = promised_status(promised, &decoded).into_http::<()>();
        if let Some(h) = status.headers().get(DETAILS) {
            headers.insert(DETAILS, h.clone());
        }
    }
}

const DETAILS: &str = "grpc-status-details-bin";

/// `grpc-message` decoded (gRPC percent-encodes it; invalid sequences are kept as sent).
fn percent_decode(m: &str) -> String {
    let bytes = m.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16);
        match (
            bytes[i],
            bytes.get(i + 1).copied().and_then(hex),
            bytes.get(i + 2).copied().and_then(hex),
        ) {
            (b'%', Some(h), Some(l)) => {
                out.push((h * 16 + l) as u8);
                i += 3;
            }
            (b, _, _) => {
                out.push(b);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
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
