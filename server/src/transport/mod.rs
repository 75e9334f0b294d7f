//! The two transports. Each handler authenticates, translates, calls the core, translates back.
pub mod connections;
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
            (409, tonic::Code::FailedPrecondition),
            (503, tonic::Code::Unavailable),
            (500, tonic::Code::Internal),
        ];
        for (e, (http, grpc)) in all.into_iter().zip(expected) {
            assert_eq!(super::http_error::http_status(&e).as_u16(), http, "{e:?}");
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
