//! The two transports. The front door authenticates each request before its body is read;
//! each handler then translates, calls the core, translates back.
pub mod body_guard;
pub mod client_address;
pub mod connections;
pub mod front_door;
pub mod grpc;
pub mod grpc_status;
pub mod http;
pub mod http_error;
pub mod openapi;
pub mod ui;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use crate::error::ServiceError;
    use tonic_types::StatusExt;

    #[test]
    fn every_variant_maps_consistently() {
        let all = [
            ServiceError::invalid("views[0].rgb", "bad"),
            ServiceError::not_found("episode x"),
            ServiceError::Unauthenticated("no key".into()),
            ServiceError::PermissionDenied("admin only".into()),
            ServiceError::ResourceExhausted("budget".into()),
            ServiceError::Throttled {
                message: "slow down".into(),
                retry_after: std::time::Duration::from_secs(7),
            },
            ServiceError::FailedPrecondition("ended".into()),
            ServiceError::unavailable("provider"),
            ServiceError::internal("bug"),
        ];
        let expected = [
            (400, tonic::Code::InvalidArgument),
            (404, tonic::Code::NotFound),
            (401, tonic::Code::Unauthenticated),
            (403, tonic::Code::PermissionDenied),
            (429, tonic::Code::ResourceExhausted),
            (429, tonic::Code::ResourceExhausted),
            (409, tonic::Code::FailedPrecondition),
            (503, tonic::Code::Unavailable),
            (500, tonic::Code::Internal),
        ];
        for (e, (http, grpc)) in all.into_iter().zip(expected) {
            assert_eq!(super::http_error::http_status(&e).as_u16(), http, "{e:?}");
            // Every 429 and 503 says when to come back, in both transports.
            let wait = e.retry_after();
            assert_eq!(wait.is_some(), http == 429 || http == 503, "{e:?}");
            let response = axum::response::IntoResponse::into_response(e.clone());
            let header = response
                .headers()
                .get("retry-after")
                .map(|v| v.to_str().unwrap().to_owned());
            let retry = tonic::Status::from(e.clone()).get_details_retry_info();
            match wait {
                Some(w) => {
                    let secs = w.as_secs().max(1).to_string();
                    assert_eq!(header.as_deref(), Some(secs.as_str()), "{e:?}");
                    assert_eq!(retry.and_then(|r| r.retry_delay), Some(w), "{e:?}");
                }
                None => assert!(header.is_none() && retry.is_none(), "{e:?}"),
            }
            assert_eq!(super::grpc_status::grpc_code(&e), grpc, "{e:?}");
            assert_eq!(e.body()["error"]["code"], e.code());
            let field = e.field().map(str::to_owned);
            let status: tonic::Status = e.into();
            assert_eq!(status.code(), grpc);
            // Only INVALID_ARGUMENT carries a BadRequest, with the one field it names.
            let violations = status
                .get_details_bad_request()
                .map(|b| b.field_violations)
                .unwrap_or_default();
            assert_eq!(violations.first().map(|v| v.field.clone()), field);
            if let Some(field) = field {
                assert_eq!(violations.len(), 1);
                assert!(status.message().contains(&field));
                assert_eq!(violations[0].description, "bad");
                assert!(status.metadata().get("lavira-field").is_none());
            }
        }
    }
}
