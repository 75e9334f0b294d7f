//! HTTP handlers (axum): health, readiness, the JSON mirror of the API under `/v1/` and the
//! OpenAPI document on the tenant listener; metrics (every tenant's spend) and health on
//! the admin listener only. Bodies are the proto messages in proto3 JSON form.
use super::front_door::Admitted;
use crate::error::ServiceError;
use crate::service::Core;
use crate::tenants::Tenant;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, Path, Query, State};
use axum::http::{StatusCode, header, request::Parts};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use lavira_proto::v1 as pb;
use prometheus_client::registry::Registry;
use serde::de::DeserializeOwned;
use std::sync::Arc;
use tracing::Instrument;

#[derive(Clone)]
pub struct HttpState {
    pub core: Arc<Core>,
    pub registry: Arc<Registry>,
}

/// The tenant-facing router. At most `max_in_flight` requests are handled at once; more
/// are refused at once with 503 and `Retry-After` (load shedding, not queueing).
pub fn router(state: HttpState, max_body: usize, max_in_flight: usize) -> Router {
    let shed = tower::ServiceBuilder::new()
        .layer(axum::error_handling::HandleErrorLayer::new(overloaded))
        .load_shed()
        .layer(tower::limit::GlobalConcurrencyLimitLayer::new(
            max_in_flight,
        ));
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/openapi.json", get(openapi))
        .route("/v1/episodes", post(create_episode).get(list_episodes))
        .route("/v1/episodes/{id}", get(get_episode))
        .route("/v1/episodes/{id}/observations", post(observe))
        .route("/v1/episodes/{id}/end", post(end_episode))
        .route("/v1/episodes/{id}/trace", get(trace))
        .route("/v1/episodes/{id}/map.png", get(map_png))
        .route(
            "/v1/episodes/{id}/decisions/{index}/views/{file}",
            get(decision_view),
        )
        .route("/v1/usage", get(usage))
        .route("/v1/budgets", get(budgets))
        .merge(super::ui::router())
        .fallback(|| async { ServiceError::not_found("route").into_response() })
        .layer(DefaultBodyLimit::max(max_body))
        .layer(shed)
        // Outside the in-flight cap: a refused request never takes a slot.
        .layer(axum::middleware::from_fn_with_state(
            state.core.clone(),
            super::front_door::http,
        ))
        .with_state(state)
}

/// The operator's router (the admin listener): metrics and health.
pub fn admin_router(state: HttpState) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .fallback(|| async { ServiceError::not_found("route").into_response() })
        .with_state(state)
}

/// What the load-shedding layer answers when the server is at `max_requests_in_flight`.
async fn overloaded(_: tower::BoxError) -> Response {
    let e = ServiceError::ResourceExhausted(
        "the server is handling as many requests as it may; retry shortly".into(),
    );
    (
        StatusCode::SERVICE_UNAVAILABLE,
        [(header::RETRY_AFTER, "1")],
        Json(e.body()),
    )
        .into_response()
}

/// Who is calling, as the front door (`front_door::http`) found before the body was read:
/// the tenant, or why the request is refused.
pub struct Caller(Result<Tenant, ServiceError>);

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(Caller(match parts.extensions.get::<Admitted>() {
            Some(Admitted(outcome)) => outcome.clone(),
            // Only a router built without the front door gets here.
            None => Err(ServiceError::internal(
                "the request bypassed authentication",
            )),
        }))
    }
}

fn tenant(_: &HttpState, caller: &Caller) -> Result<Tenant, ServiceError> {
    caller.0.clone()
}

/// A request body, refused in the API's error shape: 413 RESOURCE_EXHAUSTED over
/// `max_message_bytes` (as gRPC answers RESOURCE_EXHAUSTED), 400 INVALID_ARGUMENT when it
/// cannot be read.
pub struct RawBody(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for RawBody {
    type Rejection = Response;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, Response> {
        Bytes::from_request(req, state)
            .await
            .map(RawBody)
            .map_err(|e| {
                // Cut off by the front door's deadline or size (`body_guard`).
                if let Some(r) = super::front_door::body_refusal(Some(&e)) {
                    return r.error().into_response();
                }
                if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    let err = ServiceError::ResourceExhausted(format!(
                        "the body is larger than the server's limit: {}",
                        e.body_text()
                    ));
                    (StatusCode::PAYLOAD_TOO_LARGE, Json(err.body())).into_response()
                } else {
                    ServiceError::invalid("body", e.body_text()).into_response()
                }
            })
    }
}

/// Parses a JSON body into a proto message; the error names the JSON path that failed.
pub fn parse_json<T: DeserializeOwned>(body: &Bytes) -> Result<T, ServiceError> {
    if body.is_empty() {
        return Err(ServiceError::invalid("body", "a JSON body is required"));
    }
    let mut de = serde_json::Deserializer::from_slice(body);
    serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let field = if path == "." || path.is_empty() {
            "body".to_string()
        } else {
            path
        };
        ServiceError::invalid(field, e.into_inner().to_string())
    })
}

/// [`parse_json`] on the blocking pool: observation bodies run to megabytes of base64.
async fn parse_json_off_runtime<T: DeserializeOwned + Send + 'static>(
    body: Bytes,
) -> Result<T, ServiceError> {
    tokio::task::spawn_blocking(move || parse_json(&body))
        .await
        .map_err(|e| ServiceError::internal_from("parsing task failed", e))?
}

fn json_response<T: serde::Serialize>(value: &T) -> Response {
    match serde_json::to_vec(value) {
        Ok(bytes) => ([(header::CONTENT_TYPE, "application/json")], bytes).into_response(),
        Err(e) => ServiceError::internal_from("encoding response", e).into_response(),
    }
}

/// Authenticates, runs `f` in a span, counts the outcome, and renders the result.
async fn call<R, Fut>(
    state: &HttpState,
    caller: &Caller,
    method: &'static str,
    episode: &str,
    f: impl FnOnce(Arc<Core>, Tenant) -> Fut,
) -> Response
where
    R: serde::Serialize + Send + 'static,
    Fut: std::future::Future<Output = Result<R, ServiceError>>,
{
    let result = match tenant(state, caller) {
        Ok(t) => {
            let span = tracing::info_span!("http", method, tenant = %t.id, episode = %episode);
            f(state.core.clone(), t).instrument(span).await
        }
        Err(e) => Err(e),
    };
    match result {
        Ok(v) => {
            state.core.metrics.count("http", method, "OK");
            // Traces and decisions encode to megabytes: off the async workers.
            tokio::task::spawn_blocking(move || json_response(&v))
                .await
                .unwrap_or_else(|e| {
                    ServiceError::internal_from("encoding task failed", e).into_response()
                })
        }
        Err(e) => {
            state.core.metrics.count("http", method, e.code());
            e.into_response()
        }
    }
}

async fn healthz() -> impl IntoResponse {
    Json(serde_json::json!({ "status": "ok" }))
}

async fn readyz(State(state): State<HttpState>) -> Response {
    match state.core.ready().await {
        Ok(()) => Json(serde_json::json!({ "status": "ready" })).into_response(),
        Err(e) => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(serde_json::json!({ "status": "not ready", "reason": e.to_string() })),
        )
            .into_response(),
    }
}

async fn metrics(State(state): State<HttpState>) -> Response {
    state.core.metrics.refresh(state.core.live_episodes());
    let mut text = String::new();
    match prometheus_client::encoding::text::encode(&mut text, &state.registry) {
        Ok(()) => (
            [(
                header::CONTENT_TYPE,
                "application/openmetrics-text; version=1.0.0; charset=utf-8",
            )],
            text,
        )
            .into_response(),
        Err(e) => ServiceError::internal_from("encoding metrics", e).into_response(),
    }
}

async fn openapi() -> Response {
    json_response(&super::openapi::document())
}

async fn create_episode(
    State(s): State<HttpState>,
    caller: Caller,
    RawBody(body): RawBody,
) -> Response {
    call(&s, &caller, "CreateEpisode", "", |core, t| async move {
        let req: pb::CreateEpisodeRequest = parse_json(&body)?;
        core.create_episode(&t, req).await
    })
    .await
}

/// A query string's parameters, read one by one so each error names its parameter.
type QueryPairs = Result<Query<Vec<(String, String)>>, axum::extract::rejection::QueryRejection>;

/// The query's parameters, refusing a key the endpoint does not read (an old or misspelt
/// one, `since` for `since_unix_s`, would otherwise be dropped and widen the answer
/// silently) or a key given twice, naming it.
fn query_params(pairs: QueryPairs, known: &[&str]) -> Result<Vec<(String, String)>, ServiceError> {
    let Query(pairs) = pairs.map_err(|e| ServiceError::invalid("query", e.body_text()))?;
    for (i, (key, _)) in pairs.iter().enumerate() {
        if !known.contains(&key.as_str()) {
            return Err(ServiceError::invalid(
                crate::field_limits::echo(key),
                format!("unknown query parameter; expected {}", known.join(", ")),
            ));
        }
        if pairs[..i].iter().any(|(k, _)| k == key) {
            return Err(ServiceError::invalid(key.as_str(), "given more than once"));
        }
    }
    Ok(pairs)
}

/// Parameter `key` read as a `T` (`what` says what it must be); absent: the default.
fn query_value<T: std::str::FromStr + Default>(
    pairs: &[(String, String)],
    key: &str,
    what: &str,
) -> Result<T, ServiceError> {
    match pairs.iter().find(|(k, _)| k == key) {
        None => Ok(T::default()),
        Some((_, v)) => v.parse().map_err(|_| {
            ServiceError::invalid(
                key,
                format!("{:?} is not {what}", crate::field_limits::echo(v)),
            )
        }),
    }
}

async fn list_episodes(State(s): State<HttpState>, caller: Caller, pairs: QueryPairs) -> Response {
    call(&s, &caller, "ListEpisodes", "", |core, t| async move {
        let q = query_params(pairs, &["page_size", "page_token"])?;
        core.list_episodes(
            &t,
            pb::ListEpisodesRequest {
                page_size: query_value(&q, "page_size", "a whole number 1..=500")?,
                page_token: query_value(&q, "page_token", "a page token")?,
            },
        )
        .await
    })
    .await
}

async fn get_episode(
    State(s): State<HttpState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Response {
    call(
        &s,
        &caller,
        "GetEpisode",
        &id.clone(),
        |core, t| async move { core.get_episode(&t, &id).await },
    )
    .await
}

async fn end_episode(
    State(s): State<HttpState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Response {
    call(
        &s,
        &caller,
        "EndEpisode",
        &id.clone(),
        |core, t| async move { core.end_episode(&t, &id).await },
    )
    .await
}

async fn observe(
    State(s): State<HttpState>,
    caller: Caller,
    Path(id): Path<String>,
    RawBody(body): RawBody,
) -> Response {
    call(&s, &caller, "Observe", &id.clone(), |core, t| async move {
        let mut req: pb::ObserveRequest = parse_json_off_runtime(body).await?;
        if !req.episode_id.is_empty() && req.episode_id != id {
            return Err(ServiceError::invalid(
                "episode_id",
                "differs from the episode id in the path",
            ));
        }
        req.episode_id = id;
        Core::observe_detached(core, t, req).await
    })
    .await
}

async fn trace(State(s): State<HttpState>, caller: Caller, Path(id): Path<String>) -> Response {
    call(&s, &caller, "GetTrace", &id.clone(), |core, t| async move {
        core.trace(&t, &id).await
    })
    .await
}

/// A binary answer (an image): authenticated and counted like [`call`], served with its
/// content type and caching headers.
async fn binary<Fut>(
    state: &HttpState,
    caller: &Caller,
    method: &'static str,
    headers: [(header::HeaderName, &'static str); 3],
    f: impl FnOnce(Arc<Core>, Tenant) -> Fut,
) -> Response
where
    Fut: std::future::Future<Output = Result<Vec<u8>, ServiceError>>,
{
    let result = match tenant(state, caller) {
        Ok(t) => f(state.core.clone(), t).await,
        Err(e) => Err(e),
    };
    state.core.metrics.count(
        "http",
        method,
        result.as_ref().map_or_else(|e| e.code(), |_| "OK"),
    );
    match result {
        Ok(bytes) => (headers, bytes).into_response(),
        Err(e) => e.into_response(),
    }
}

async fn map_png(State(s): State<HttpState>, caller: Caller, Path(id): Path<String>) -> Response {
    // The map changes with every observation: never cached.
    let headers = [
        (header::CONTENT_TYPE, "image/png"),
        (header::CACHE_CONTROL, "no-store"),
        (header::VARY, "authorization"),
    ];
    binary(&s, &caller, "GetMap", headers, |core, t| async move {
        core.map(&t, &id, false).await.map(|m| m.png)
    })
    .await
}

/// `GET /v1/episodes/{id}/decisions/{index}/views/{name}.jpg`: one image a model stage was
/// sent. A decision's images never change once kept, so the browser may keep them — per
/// key (`Vary`): a browser signed in with another tenant's key must ask again, not reuse.
async fn decision_view(
    State(s): State<HttpState>,
    caller: Caller,
    Path((id, index, file)): Path<(String, String, String)>,
) -> Response {
    let headers = [
        (header::CONTENT_TYPE, "image/jpeg"),
        (header::CACHE_CONTROL, "private, max-age=86400, immutable"),
        (header::VARY, "authorization"),
    ];
    binary(
        &s,
        &caller,
        "GetDecisionView",
        headers,
        |core, t| async move {
            let index: u32 = index.parse().map_err(|_| {
                ServiceError::invalid("decision_index", "must be a decision's index (0, 1, …)")
            })?;
            let name = file.strip_suffix(".jpg").ok_or_else(|| {
                ServiceError::not_found(format!("view {file:?}: views are served as NAME.jpg"))
            })?;
            core.decision_view(&t, &id, index, name)
                .await
                .map(|v| v.jpeg)
        },
    )
    .await
}

async fn budgets(State(s): State<HttpState>, caller: Caller) -> Response {
    call(&s, &caller, "GetBudgets", "", |core, t| async move {
        core.budgets(&t).await
    })
    .await
}

async fn usage(State(s): State<HttpState>, caller: Caller, pairs: QueryPairs) -> Response {
    call(&s, &caller, "GetUsage", "", |core, t| async move {
        let q = query_params(
            pairs,
            &["episode_id", "tenant_id", "since_unix_s", "until_unix_s"],
        )?;
        core.usage(
            &t,
            pb::GetUsageRequest {
                episode_id: query_value(&q, "episode_id", "an episode id")?,
                tenant_id: query_value(&q, "tenant_id", "a tenant id")?,
                since_unix_s: query_value(&q, "since_unix_s", "a number of unix seconds")?,
                until_unix_s: query_value(&q, "until_unix_s", "a number of unix seconds")?,
            },
        )
        .await
    })
    .await
}
