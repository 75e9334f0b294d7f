//! The front door of both tenant listeners: every API request is authenticated from its
//! headers before a byte of its body is read, by the client's own address (through a
//! trusted load balancer, `client_address`), and its body is then read under a deadline
//! (`body_guard`). A request that fails authentication is answered at once and its body
//! never read; requests that need no key (health, reflection, the viewer's files) may send
//! only a small body.
//!
//! The handlers find the outcome in the request's extensions ([`Admitted`]), so each
//! request is authenticated, counted against its tenant's rate and throttled once.
use super::body_guard::{BodyRefusal, Framing, GuardedBody};
use crate::error::{BoxError, ServiceError};
use crate::service::Core;
use crate::tenants::Tenant;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{HeaderMap, header};
use axum::middleware::Next;
use axum::response::Response;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

/// Bytes a request without a key may send (an HTTP body, or each gRPC message of the
/// health and reflection services).
pub const UNAUTHENTICATED_BODY_BYTES: usize = 16 * 1024;

/// What the front door decided for an API request: its tenant, or why it was refused.
#[derive(Clone)]
pub struct Admitted(pub Result<Tenant, ServiceError>);

fn authorization(headers: &HeaderMap) -> Option<&str> {
    headers
        .get(header::AUTHORIZATION)
        .map(|v| v.to_str().unwrap_or_default())
}

/// The client's address: the peer, or the address a trusted proxy forwarded.
fn client(core: &Core, peer: Option<IpAddr>, headers: &HeaderMap) -> Option<IpAddr> {
    peer.map(|p| core.proxies.client(p, headers))
}

fn http_refusal(r: BodyRefusal) -> BoxError {
    Box::new(r)
}

/// The HTTP front door (`axum::middleware::from_fn_with_state` over the tenant router).
/// A refused request reaches its handler with an empty body, which answers and counts it
/// as usual; the body the client is still sending is dropped unread.
pub async fn http(State(core): State<Arc<Core>>, req: Request, next: Next) -> Response {
    let timeout = core.settings.limits.body_read_timeout();
    let (mut parts, body) = req.into_parts();
    let body = if parts.uri.path().starts_with("/v1/") {
        let peer = parts
            .extensions
            .get::<ConnectInfo<SocketAddr>>()
            .map(|c| c.0.ip());
        let admitted = core.authenticate(
            authorization(&parts.headers),
            client(&core, peer, &parts.headers),
        );
        let ok = admitted.is_ok();
        parts.extensions.insert(Admitted(admitted));
        if ok {
            axum::body::Body::new(GuardedBody::new(
                body,
                Framing::Whole,
                timeout,
                None,
                http_refusal,
            ))
        } else {
            axum::body::Body::empty()
        }
    } else {
        axum::body::Body::new(GuardedBody::new(
            body,
            Framing::Whole,
            timeout,
            Some(UNAUTHENTICATED_BODY_BYTES),
            http_refusal,
        ))
    };
    next.run(Request::from_parts(parts, body)).await
}

/// The refusal found in a body error's causes (axum wraps it twice over).
pub fn body_refusal<'e>(
    mut e: Option<&'e (dyn std::error::Error + 'static)>,
) -> Option<&'e BodyRefusal> {
    while let Some(err) = e {
        if let Some(r) = err.downcast_ref::<BodyRefusal>() {
            return Some(r);
        }
        e = err.source();
    }
    None
}

/// The methods of `lavira.v1.Navigation`, all of which need a key.
const NAVIGATION_METHODS: [&str; 11] = [
    "CreateEpisode",
    "GetEpisode",
    "ListEpisodes",
    "EndEpisode",
    "Observe",
    "Drive",
    "GetUsage",
    "GetTrace",
    "GetMap",
    "GetDecisionView",
    "GetBudgets",
];

fn navigation_method(path: &str) -> Option<&'static str> {
    let name = path.strip_prefix("/lavira.v1.Navigation/")?;
    NAVIGATION_METHODS.iter().find(|m| **m == name).copied()
}

fn grpc_refusal(r: BodyRefusal) -> BoxError {
    Box::new(tonic::Status::from(r.error()))
}

/// The gRPC front door, a tower layer in front of tonic's routes (and so of its message
/// decoding). It also answers a request the load-shedding layer below it refused, so that
/// the status carries a `RetryInfo` like every other RESOURCE_EXHAUSTED.
#[derive(Clone)]
pub struct GrpcLayer {
    core: Arc<Core>,
}

impl GrpcLayer {
    pub fn new(core: Arc<Core>) -> Self {
        Self { core }
    }
}

impl<S> tower::Layer<S> for GrpcLayer {
    type Service = GrpcFrontDoor<S>;

    fn layer(&self, inner: S) -> Self::Service {
        GrpcFrontDoor {
            core: self.core.clone(),
            inner,
        }
    }
}

#[derive(Clone)]
pub struct GrpcFrontDoor<S> {
    core: Arc<Core>,
    inner: S,
}

type GrpcRequest = axum::http::Request<tonic::body::Body>;
type GrpcResponse = axum::http::Response<tonic::body::Body>;

fn status_response(status: tonic::Status) -> GrpcResponse {
    status.into_http()
}

impl<S> tower::Service<GrpcRequest> for GrpcFrontDoor<S>
where
    S: tower::Service<GrpcRequest, Response = GrpcResponse> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Into<BoxError>,
{
    type Response = GrpcResponse;
    type Error = BoxError;
    type Future = Pin<Box<dyn Future<Output = Result<GrpcResponse, BoxError>> + Send>>;

    /// Always ready: readiness (a request slot) is asked of the inner service only for a
    /// request that is let in, so a refused one never holds a slot.
    fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), BoxError>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: GrpcRequest) -> Self::Future {
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let core = self.core.clone();
        Box::pin(async move {
            let timeout = core.settings.limits.body_read_timeout();
            let (mut parts, body) = req.into_parts();
            let cap = match navigation_method(parts.uri.path()) {
                Some(method) => {
                    let peer = parts
                        .extensions
                        .get::<tonic::transport::server::TcpConnectInfo>()
                        .and_then(|i| i.remote_addr())
                        .map(|a| a.ip());
                    let admitted = core.authenticate(
                        authorization(&parts.headers),
                        client(&core, peer, &parts.headers),
                    );
                    match admitted {
                        Ok(tenant) => parts.extensions.insert(Admitted(Ok(tenant))),
                        Err(e) => {
                            core.metrics.count("grpc", method, e.code());
                            return Ok(status_response(e.into()));
                        }
                    };
                    None
                }
                None => Some(UNAUTHENTICATED_BODY_BYTES),
            };
            let body = tonic::body::Body::new(GuardedBody::new(
                body,
                Framing::GrpcMessages,
                timeout,
                cap,
                grpc_refusal,
            ));
            let req = GrpcRequest::from_parts(parts, body);
            use tower::ServiceExt;
            let ready = inner.ready().await.map_err(Into::into);
            let result = match ready {
                Ok(svc) => svc.call(req).await.map_err(Into::into),
                Err(e) => Err(e),
            };
            match result {
                Err(e) if e.is::<tower::load_shed::error::Overloaded>() => {
                    Ok(status_response(super::grpc_status::overloaded()))
                }
                other => other,
            }
        })
    }
}
