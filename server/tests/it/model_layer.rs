//! The model layer against a real HTTP server standing in for the provider (an axum
//! stub bound to 127.0.0.1:0) and a real SQLite file in a temporary directory.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use bytes::Bytes;
use lavira_server::model::profile::{ModelProfile, Prices, Provider};
use lavira_server::model::{
    BudgetLimits, CacheMode, CallContext, ChatRequest, Cost, ErrorKind, INPUT_MARGIN, ImagePart,
    Message, ModelError, ModelLayer, ModelsConfig, Part, ResponseFormat, Role, Stage, TenantBudget,
    Usage, UsageFilter,
};
use prometheus_client::registry::Registry;
use serde_json::{Value, json};

/// What the stub answers to one request.
struct Reply {
    status: StatusCode,
    headers: Vec<(&'static str, String)>,
    body: Value,
    delay: Duration,
}

fn ok(content: &str, usage: Value) -> Reply {
    let mut body = json!({
        "id": "chatcmpl-1",
        "model": "stub-model-2026",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
    });
    if !usage.is_null() {
        // Either {"usage": …} or {"usageMetadata": …}.
        if let Value::Object(m) = usage {
            for (k, v) in m {
                body[k] = v;
            }
        }
    }
    Reply {
        status: StatusCode::OK,
        headers: vec![],
        body,
        delay: Duration::ZERO,
    }
}

fn openai_usage(prompt: u64, cached: Option<u64>, completion: u64) -> Value {
    let mut u = json!({"prompt_tokens": prompt, "completion_tokens": completion, "total_tokens": prompt + completion});
    if let Some(c) = cached {
        u["prompt_tokens_details"] = json!({"cached_tokens": c});
    }
    json!({ "usage": u })
}

type Script = Box<dyn Fn(usize, &Value) -> Reply + Send + Sync>;

struct StubState {
    calls: AtomicUsize,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
    bodies: Mutex<Vec<Value>>,
    auth: Mutex<Vec<Option<String>>>,
    script: Script,
}

struct Stub {
    state: Arc<StubState>,
    base_url: String,
}

impl Stub {
    async fn start(script: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static) -> Stub {
        let state = Arc::new(StubState {
            calls: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
            bodies: Mutex::new(Vec::new()),
            auth: Mutex::new(Vec::new()),
            script: Box::new(script),
        });
        let app = Router::new()
            .route("/v1/chat/completions", post(handle))
            .with_state(state.clone());
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move {
            axum::serve(listener, app).await.unwrap();
        });
        Stub {
            state,
            base_url: format!("http://{addr}/v1"),
        }
    }

    fn calls(&self) -> usize {
        self.state.calls.load(Ordering::SeqCst)
    }

    fn bodies(&self) -> Vec<Value> {
        self.state.bodies.lock().unwrap().clone()
    }
}

async fn handle(State(s): State<Arc<StubState>>, headers: HeaderMap, body: Bytes) -> Response {
    let n = s.calls.fetch_add(1, Ordering::SeqCst);
    let body: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
    s.bodies.lock().unwrap().push(body.clone());
    s.auth.lock().unwrap().push(
        headers
            .get("authorization")
            .map(|v| v.to_str().unwrap_or("").to_owned()),
    );
    let reply = (s.script)(n, &body);
    let now = s.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
    s.max_in_flight.fetch_max(now, Ordering::SeqCst);
    if !reply.delay.is_zero() {
        tokio::time::sleep(reply.delay).await;
    }
    s.in_flight.fetch_sub(1, Ordering::SeqCst);
    let mut resp = (reply.status, axum::Json(reply.body)).into_response();
    for (k, v) in reply.headers {
        resp.headers_mut().insert(k, v.parse().unwrap());
    }
    resp
}

fn stub_profile(stub: &Stub) -> ModelProfile {
    let mut p = ModelProfile::new(stub.base_url.clone(), "stub-model");
    p.provider = Provider::Vllm;
    p.prices = Prices {
        input: 2.50,
        cached_input: 1.25,
        output: 10.00,
    };
    p.max_tokens = Some(100);
    p.timeout_s = 5.0;
    p.retry.initial_backoff_ms = 10;
    p.retry.max_backoff_ms = 50;
    p
}

fn config(profile: ModelProfile) -> ModelsConfig {
    let mut cfg = ModelsConfig::default();
    cfg.profiles.insert("stub".into(), profile);
    cfg.stages.language_action = "stub".into();
    cfg.stages.vision_action = "stub".into();
    cfg
}

fn open(cfg: ModelsConfig, dir: &std::path::Path) -> (ModelLayer, Registry) {
    let mut reg = Registry::default();
    let layer = ModelLayer::open(cfg, dir, &mut reg).unwrap();
    (layer, reg)
}

fn ctx(episode: &str) -> CallContext {
    CallContext::new("tenant-a", episode, Stage::VisionAction)
}

fn image(seed: u8) -> ImagePart {
    let mut bytes = vec![0xff, 0xd8, 0xff, 0xe0];
    bytes.extend((0..2000u32).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)));
    ImagePart {
        bytes: Bytes::from(bytes),
        mime: "image/jpeg".into(),
        width: 640,
        height: 480,
        detail: None,
    }
}

fn request(text: &str, img: ImagePart) -> ChatRequest {
    ChatRequest {
        messages: vec![
            Message::text(Role::System, "You ground navigation targets."),
            Message {
                role: Role::User,
                parts: vec![Part::Text(text.into()), Part::Image(img)],
            },
        ],
        response_format: ResponseFormat::JsonSchema {
            name: "ignored".into(),
            schema: json!({"type": "object", "properties": {"action": {"type": "string"}}, "required": ["action"]}),
            strict: true,
        },
        prompt_version: "vision_action@1".into(),
        ..Default::default()
    }
}

fn action_validator(v: &Value) -> Result<String, String> {
    match v.get("action").and_then(Value::as_str) {
        Some(a @ ("NAVIGATE" | "STOP")) => Ok(a.to_owned()),
        Some(other) => Err(format!(
            "field `action` must be NAVIGATE or STOP, not {other:?}"
        )),
        None => Err("missing field `action`".to_owned()),
    }
}

const REPAIR: &str = "Your answer could not be used: {error}. Reply with the JSON object only.";

#[tokio::test]
async fn wire_body_carries_episode_stage_images_and_key() {
    let stub = Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(10, None, 2))).await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    // A variable cargo sets for the test process: no `set_var` racing other test threads.
    p.api_key_env = Some("CARGO_PKG_NAME".into());
    let key = env!("CARGO_PKG_NAME");
    let (layer, _reg) = open(config(p), dir.path());
    let out = layer
        .call_structured(
            &ctx("ep-42"),
            request("go to the door", image(1)),
            action_validator,
            REPAIR,
        )
        .await
        .unwrap();
    assert_eq!(out.value, "STOP");
    let body = &stub.bodies()[0];
    assert_eq!(body["user"], "ep-42");
    assert_eq!(body["model"], "stub-model");
    assert_eq!(body["response_format"]["type"], "json_schema");
    assert_eq!(
        body["response_format"]["json_schema"]["name"],
        "vision_action"
    );
    let url = body["messages"][1]["content"][1]["image_url"]["url"]
        .as_str()
        .unwrap();
    assert!(url.starts_with("data:image/jpeg;base64,/9j/4"), "{url:.40}");
    assert_eq!(
        stub.state.auth.lock().unwrap()[0],
        Some(format!("Bearer {key}"))
    );
    // The key is read at call time and is not part of the profile.
    let (_, prof) = layer.resolve_profile(&ctx("ep-42")).unwrap();
    assert!(!format!("{prof:?}").contains(key));
}

#[tokio::test]
async fn missing_api_key_names_the_variable_and_calls_nobody() {
    let stub = Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(1, None, 1))).await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.api_key_env = Some("LAVIRA_TEST_UNSET_API_KEY".into());
    let (layer, _reg) = open(config(p), dir.path());
    let err = layer
        .call(&ctx("ep"), request("go", image(0)))
        .await
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("profiles.stub.api_key_env") && msg.contains("LAVIRA_TEST_UNSET_API_KEY"),
        "{msg}"
    );
    assert_eq!(stub.calls(), 0);
}

#[tokio::test]
async fn usage_parsing_for_openai_vllm_and_gemini_shapes() {
    let shapes = vec![
        openai_usage(1000, Some(400), 100), // OpenAI with cached tokens
        openai_usage(1000, None, 100),      // vLLM: no prompt_tokens_details
        json!({"usageMetadata": {"promptTokenCount": 700, "candidatesTokenCount": 40, "cachedContentTokenCount": 512}}),
        json!({"usageMetadata": {"promptTokenCount": 700, "candidatesTokenCount": 40}}),
        Value::Null, // no usage at all
    ];
    let shapes_for_stub = shapes.clone();
    let stub =
        Stub::start(move |n, _| ok(r#"{"action": "STOP"}"#, shapes_for_stub[n].clone())).await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.cache = CacheMode::Off;
    let (layer, _reg) = open(config(p), dir.path());
    let mut outs = Vec::new();
    for i in 0..shapes.len() {
        outs.push(
            layer
                .call(&ctx("ep"), request(&format!("call {i}"), image(0)))
                .await
                .unwrap(),
        );
    }
    let u = |i, c, o| Usage {
        input_tokens: i,
        cached_input_tokens: c,
        output_tokens: o,
    };
    assert_eq!(outs[0].usage, u(Some(1000), Some(400), Some(100)));
    // 600 × $2.5/M + 400 × $1.25/M + 100 × $10/M
    assert_eq!(outs[0].cost, Some(Cost::from_usd(0.0015 + 0.0005 + 0.001)));
    assert_eq!(outs[1].usage, u(Some(1000), None, Some(100)));
    assert_eq!(outs[1].cost, Some(Cost::from_usd(0.0025 + 0.001)));
    assert_eq!(outs[2].usage, u(Some(700), Some(512), Some(40)));
    assert_eq!(outs[3].usage, u(Some(700), None, Some(40)));
    assert_eq!(
        outs[4].usage,
        Usage::default(),
        "absent usage is unknown, not zero"
    );
    assert_eq!(outs[4].cost, None);
    let totals = layer.usage(&UsageFilter::default()).unwrap().totals;
    assert_eq!(totals.calls, 5);
    assert_eq!(totals.calls_without_usage, 1);
    assert_eq!(totals.calls_without_cost, 1, "its cost is unknown, not 0");
    assert_eq!(totals.input_tokens, 1000 + 1000 + 700 + 700);
    assert_eq!(totals.cached_input_tokens, 400 + 512);
    assert_eq!(totals.output_tokens, 100 + 100 + 40 + 40);
    let entries = layer.ledger_entries(&UsageFilter::default()).unwrap();
    assert_eq!(entries[4].usage.input_tokens, None);
    assert_eq!(entries[1].usage.cached_input_tokens, None);
}

#[tokio::test]
async fn retries_429_honouring_retry_after_then_succeeds() {
    let stub = Stub::start(|n, _| {
        if n == 0 {
            Reply {
                status: StatusCode::TOO_MANY_REQUESTS,
                headers: vec![("retry-after", "1".into())],
                body: json!({"error": {"message": "rate limited"}}),
                delay: Duration::ZERO,
            }
        } else {
            ok(r#"{"action": "NAVIGATE"}"#, openai_usage(10, None, 3))
        }
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let t = Instant::now();
    let out = layer
        .call_structured(
            &ctx("ep"),
            request("go", image(0)),
            action_validator,
            REPAIR,
        )
        .await
        .unwrap();
    let waited = t.elapsed();
    assert_eq!(out.value, "NAVIGATE");
    assert_eq!(out.attempts, 2);
    assert_eq!(stub.calls(), 2);
    // Backoff alone would be ~10 ms: the second attempt waited for Retry-After.
    assert!(waited >= Duration::from_millis(950), "{waited:?}");
    let entries = layer.ledger_entries(&UsageFilter::default()).unwrap();
    assert_eq!(entries.len(), 1);
    assert_eq!(entries[0].attempts, 2);
}

#[tokio::test]
async fn an_absurd_retry_after_gives_up_at_once_instead_of_panicking() {
    for value in ["18446744073709551615", "Fri, 31 Dec 9999 23:59:59 GMT"] {
        let stub = Stub::start(move |_, _| Reply {
            status: StatusCode::TOO_MANY_REQUESTS,
            headers: vec![("retry-after", value.into())],
            body: json!({"error": {"message": "rate limited"}}),
            delay: Duration::ZERO,
        })
        .await;
        let dir = tempfile::tempdir().unwrap();
        let mut p = stub_profile(&stub);
        p.retry.max_attempts = 3;
        let (layer, _reg) = open(config(p), dir.path());
        let mut c = ctx("ep");
        c.deadline = Some(Instant::now() + Duration::from_secs(30));
        let t = Instant::now();
        let err = layer.call(&c, request("go", image(0))).await.unwrap_err();
        assert_eq!(err.kind(), ErrorKind::Unavailable, "{value}: {err}");
        assert!(
            err.to_string().contains("past the call's deadline"),
            "{err}"
        );
        assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
        assert_eq!(
            stub.calls(),
            1,
            "{value}: no retry can fit before the deadline"
        );
    }
}

#[tokio::test]
async fn server_errors_exhaust_attempts_then_breaker_fails_fast() {
    let stub = Stub::start(|_, _| Reply {
        status: StatusCode::SERVICE_UNAVAILABLE,
        headers: vec![],
        body: json!({"error": "overloaded"}),
        delay: Duration::ZERO,
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.retry.max_attempts = 3;
    p.breaker.failure_threshold = 2;
    p.breaker.cooldown_s = 60.0;
    let (layer, _reg) = open(config(p), dir.path());
    for i in 0..2 {
        let err = layer
            .call(&ctx("ep"), request(&format!("{i}"), image(0)))
            .await
            .unwrap_err();
        assert!(
            matches!(err, ModelError::Unavailable { attempts: 3, .. }),
            "{err}"
        );
        assert_eq!(err.kind(), ErrorKind::Unavailable);
    }
    assert_eq!(stub.calls(), 6);
    let t = Instant::now();
    let err = layer
        .call(&ctx("ep"), request("third", image(0)))
        .await
        .unwrap_err();
    assert!(matches!(err, ModelError::BreakerOpen { .. }), "{err}");
    assert_eq!(err.kind(), ErrorKind::Unavailable);
    assert!(t.elapsed() < Duration::from_millis(200));
    assert_eq!(stub.calls(), 6, "an open breaker makes no upstream call");
    // Failed calls are in the ledger, without usage, and reserve nothing.
    let totals = layer.usage(&UsageFilter::default()).unwrap().totals;
    assert_eq!(totals.failed_calls, 2);
    assert_eq!(totals.calls_without_usage, 0);
}

#[tokio::test]
async fn attempt_timeouts_are_retried_then_reported_as_timeout() {
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_secs(3),
        ..ok(r#"{"action": "STOP"}"#, openai_usage(1, None, 1))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.timeout_s = 0.2;
    p.retry.max_attempts = 2;
    let (layer, _reg) = open(config(p), dir.path());
    let t = Instant::now();
    let err = layer
        .call(&ctx("ep"), request("go", image(0)))
        .await
        .unwrap_err();
    assert!(
        matches!(err, ModelError::Timeout { attempts: 2, .. }),
        "{err}"
    );
    assert_eq!(err.kind(), ErrorKind::Unavailable);
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    assert_eq!(stub.calls(), 2);

    // The decision's deadline caps the call even when the profile allows more.
    let mut c = ctx("ep2");
    c.deadline = Some(Instant::now() + Duration::from_millis(300));
    let mut p = stub_profile(&stub);
    p.timeout_s = 10.0;
    let dir2 = tempfile::tempdir().unwrap();
    let (layer2, _reg2) = open(config(p), dir2.path());
    let t = Instant::now();
    let err = layer2.call(&c, request("go", image(0))).await.unwrap_err();
    assert!(matches!(err, ModelError::Timeout { .. }), "{err}");
    assert!(
        t.elapsed() < Duration::from_millis(1500),
        "{:?}",
        t.elapsed()
    );
}

#[tokio::test]
async fn garbage_then_repaired_json() {
    let stub = Stub::start(|n, _| {
        if n == 0 {
            ok(
                "I think we should head towards the kitchen.",
                openai_usage(50, None, 9),
            )
        } else {
            ok(
                "Sorry! ```json\n{\"action\": \"NAVIGATE\",}\n```",
                openai_usage(80, Some(40), 7),
            )
        }
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let out = layer
        .call_structured(
            &ctx("ep"),
            request("go", image(0)),
            action_validator,
            REPAIR,
        )
        .await
        .unwrap();
    assert_eq!(out.value, "NAVIGATE");
    assert!(out.repaired);
    assert_eq!(out.raw_texts.len(), 2);
    assert_eq!(out.calls.len(), 2);
    assert_eq!(
        out.usage,
        Usage {
            input_tokens: Some(130),
            cached_input_tokens: None,
            output_tokens: Some(16)
        }
    );
    assert_eq!(stub.calls(), 2);
    // The repair request replays the conversation, the bad answer, and what was wrong.
    let repair = &stub.bodies()[1];
    let msgs = repair["messages"].as_array().unwrap();
    assert_eq!(msgs.len(), 4);
    assert_eq!(msgs[2]["role"], "assistant");
    assert_eq!(
        msgs[2]["content"],
        "I think we should head towards the kitchen."
    );
    let told = msgs[3]["content"].as_str().unwrap();
    assert!(
        told.starts_with("Your answer could not be used: no JSON object found"),
        "{told}"
    );
}

#[tokio::test]
async fn invalid_after_repair_is_a_typed_error_after_exactly_two_calls() {
    let stub = Stub::start(|_, _| ok(r#"{"action": "DANCE"}"#, openai_usage(5, None, 5))).await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let err = layer
        .call_structured(
            &ctx("ep"),
            request("go", image(0)),
            action_validator,
            REPAIR,
        )
        .await
        .unwrap_err();
    match &err {
        ModelError::InvalidOutput {
            stage,
            error,
            raw_text,
            calls,
        } => {
            assert_eq!(calls.len(), 2, "both round-trips are reported");
            assert!(
                calls.iter().all(|c| c.usage.input_tokens == Some(5)),
                "{calls:?}"
            );
            assert_eq!(stage, "vision_action");
            assert!(error.contains("must be NAVIGATE or STOP"), "{error}");
            assert_eq!(raw_text, r#"{"action": "DANCE"}"#);
        }
        other => panic!("unexpected {other}"),
    }
    assert_eq!(err.kind(), ErrorKind::InvalidOutput);
    assert_eq!(stub.calls(), 2, "one repair round-trip, never a loop");
    // Both calls were paid for and are in the ledger.
    assert_eq!(
        layer
            .usage(&UsageFilter::default())
            .unwrap()
            .totals
            .input_tokens,
        10
    );
}

/// A thinking model that spends its whole cap thinking answers with no content and
/// `finish_reason: "length"` (Gemini 2.5 Pro under a short cap): reported as a cut, with
/// no repair (it would hit the same cap) and nothing cached.
#[tokio::test]
async fn an_answer_cut_at_the_output_cap_is_reported_as_such_not_repaired_not_cached() {
    let stub = Stub::start(|_, _| Reply {
        status: StatusCode::OK,
        headers: vec![],
        body: json!({
            "model": "gemini-2.5-pro",
            "choices": [{"index": 0, "message": {"role": "assistant", "content": null}, "finish_reason": "length"}],
            "usage": {"prompt_tokens": 900, "completion_tokens": 100, "total_tokens": 1000}
        }),
        delay: Duration::ZERO,
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    for round in 0..2 {
        let err = layer
            .call_structured(
                &ctx("ep"),
                request("go", image(0)),
                action_validator,
                REPAIR,
            )
            .await
            .unwrap_err();
        let ModelError::InvalidOutput { error, calls, .. } = &err else {
            panic!("unexpected {err}");
        };
        assert!(error.contains("answer was empty"), "{error}");
        assert!(error.contains("output cap of 100 tokens"), "{error}");
        assert!(!error.contains("no JSON"), "not a parse error: {error}");
        assert_eq!(calls.len(), 1, "no repair round-trip");
        assert!(calls[0].truncated && !calls[0].cache_hit, "round {round}");
    }
    assert_eq!(stub.calls(), 2, "the cut answer was not cached");
    // A thinking model's default cap leaves room: 16384 unless the profile sets one.
    let mut p = stub_profile(&stub);
    p.max_tokens = None;
    assert_eq!(p.output_cap(), 1024);
    p.provider = Provider::Gemini;
    assert_eq!(p.output_cap(), 16384);
}

#[tokio::test]
async fn cache_hit_makes_no_upstream_call_and_costs_nothing() {
    let stub =
        Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(1000, Some(200), 50))).await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, reg) = open(config(stub_profile(&stub)), dir.path());
    let first = layer
        .call(&ctx("ep-1"), request("go", image(7)))
        .await
        .unwrap();
    assert!(!first.cache_hit);
    let paid = first.cost.unwrap();
    assert!(paid > Cost::ZERO);
    // Another episode asking the same thing of a non-oracle model hits.
    let second = layer
        .call(&ctx("ep-2"), request("go", image(7)))
        .await
        .unwrap();
    assert_eq!(stub.calls(), 1);
    assert!(second.cache_hit);
    assert_eq!(second.text, first.text);
    assert_eq!(second.cost, Some(Cost::ZERO));
    assert_eq!(second.usage, Usage::zero());
    assert_eq!(second.saved_usage, Some(first.usage));
    let s = layer.usage(&UsageFilter::default()).unwrap();
    assert_eq!(s.totals.calls, 2);
    assert_eq!(s.totals.cache_hits, 1);
    assert_eq!(s.totals.cost, paid);
    assert_eq!(s.totals.input_tokens, 1000);
    assert_eq!(s.totals.saved_input_tokens, 1000);
    assert_eq!(s.totals.saved_output_tokens, 50);
    assert_eq!(s.totals.saved_cost, paid);
    let ep2 = layer
        .usage(&UsageFilter {
            episode: Some("ep-2".into()),
            ..Default::default()
        })
        .unwrap()
        .totals;
    assert_eq!(ep2.cost, Cost::ZERO);
    let mut text = String::new();
    prometheus_client::encoding::text::encode(&mut text, &reg).unwrap();
    assert!(
        text.contains("lavira_model_cache_hits_total{profile=\"stub\",stage=\"vision_action\"} 1"),
        "{text}"
    );
    assert!(
        text.contains(
            "lavira_model_cache_misses_total{profile=\"stub\",stage=\"vision_action\"} 1"
        ),
        "{text}"
    );
    assert!(text.contains("lavira_model_requests_total{profile=\"stub\",stage=\"vision_action\",outcome=\"cache_hit\"} 1"), "{text}");

    // Cache modes: off and write-only always call upstream; read-only never writes.
    let mut c = ctx("ep-3");
    c.cache_mode = Some(CacheMode::Off);
    assert!(
        !layer
            .call(&c, request("go", image(7)))
            .await
            .unwrap()
            .cache_hit
    );
    c.cache_mode = Some(CacheMode::WriteOnly);
    assert!(
        !layer
            .call(&c, request("go", image(7)))
            .await
            .unwrap()
            .cache_hit
    );
    c.cache_mode = Some(CacheMode::ReadOnly);
    assert!(
        layer
            .call(&c, request("go", image(7)))
            .await
            .unwrap()
            .cache_hit
    );
    assert!(
        !layer
            .call(&c, request("new", image(7)))
            .await
            .unwrap()
            .cache_hit
    );
    assert!(
        !layer
            .call(&c, request("new", image(7)))
            .await
            .unwrap()
            .cache_hit,
        "read-only did not store"
    );
    assert_eq!(stub.calls(), 5);
}

#[tokio::test]
async fn requests_differing_in_one_image_byte_miss() {
    let stub = Stub::start(|n, _| {
        ok(
            &format!("{{\"action\": \"STOP\", \"n\": {n}}}"),
            openai_usage(10, None, 2),
        )
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let a = image(3);
    let mut bytes = a.bytes.to_vec();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    let b = ImagePart {
        bytes: Bytes::from(bytes),
        ..a.clone()
    };
    let ra = layer.call(&ctx("ep"), request("go", a)).await.unwrap();
    let rb = layer.call(&ctx("ep"), request("go", b)).await.unwrap();
    assert!(!ra.cache_hit && !rb.cache_hit);
    assert_ne!(ra.text, rb.text);
    assert_eq!(stub.calls(), 2);
}

#[tokio::test]
async fn fifty_concurrent_identical_requests_make_one_upstream_call() {
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_millis(300),
        ..ok(r#"{"action": "NAVIGATE"}"#, openai_usage(500, None, 20))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let mut tasks = Vec::new();
    for i in 0..50 {
        let layer = layer.clone();
        tasks.push(tokio::spawn(async move {
            layer
                .call_structured(
                    &ctx(&format!("ep-{i}")),
                    request("same", image(9)),
                    action_validator,
                    REPAIR,
                )
                .await
        }));
    }
    let mut hits = 0;
    for t in tasks {
        let out = t.await.unwrap().unwrap();
        assert_eq!(out.value, "NAVIGATE");
        hits += usize::from(out.cache_hit);
    }
    assert_eq!(stub.calls(), 1);
    assert_eq!(hits, 49);
    let totals = layer.usage(&UsageFilter::default()).unwrap().totals;
    assert_eq!(totals.calls, 50);
    assert_eq!(totals.cache_hits, 49);
    assert_eq!(
        totals.input_tokens, 500,
        "the one upstream call is billed once"
    );
}

#[tokio::test]
async fn hundred_concurrent_calls_overshoot_a_budget_by_at_most_one_reservation() {
    // Each call really costs 100 × $2.5/M + 50 × $10/M = $0.00075.
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_millis(100),
        ..ok(r#"{"action": "STOP"}"#, openai_usage(100, None, 50))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.cache = CacheMode::Off;
    let (layer, _reg) = open(config(p), dir.path());
    layer
        .call(&ctx("warmup"), request("warm up", image(0)))
        .await
        .unwrap();
    let est = layer
        .estimate(&ctx("ep"), &request("call 00", image(0)))
        .unwrap();
    // $0.00075 spent: exactly one more reservation fits.
    let limit_usd = 0.00075 + est.cost.usd();
    layer.set_tenant_budget(
        "tenant-a",
        TenantBudget {
            total: BudgetLimits {
                usd: Some(limit_usd),
                tokens: None,
            },
            ..Default::default()
        },
    );
    let mut tasks = Vec::new();
    for i in 0..100 {
        let layer = layer.clone();
        tasks.push(tokio::spawn(async move {
            layer
                .call(
                    &ctx(&format!("ep-{i}")),
                    request(&format!("call {i:02}"), image(0)),
                )
                .await
        }));
    }
    let (mut ok_n, mut refused) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            Ok(_) => ok_n += 1,
            Err(e) => {
                assert_eq!(e.kind(), ErrorKind::ResourceExhausted);
                assert!(
                    e.to_string()
                        .contains("tenant \"tenant-a\" total USD budget"),
                    "{e}"
                );
                refused += 1;
            }
        }
    }
    assert_eq!(ok_n + refused, 100);
    assert!(ok_n >= 1, "the remaining budget admits a call");
    assert_eq!(stub.calls(), 1 + ok_n);
    let spent = layer.usage(&UsageFilter::default()).unwrap().totals.cost;
    let limit = Cost::from_usd(limit_usd);
    assert!(
        spent.0 <= limit.0 + est.cost.0,
        "spent {} > limit {} + one reservation {}",
        spent.usd(),
        limit.usd(),
        est.cost.usd()
    );
    // A budget check that ran after the calls would have let all 100 through.
    assert_eq!(ok_n, 1, "{ok_n} calls admitted");
}

#[tokio::test]
async fn ledger_totals_equal_the_sum_of_reported_usage() {
    let usages: Vec<(u64, Option<u64>, u64)> = (0..40u64)
        .map(|i| {
            (
                97 * i + 13,
                if i % 3 == 0 { None } else { Some(7 * i) },
                11 * i + 1,
            )
        })
        .collect();
    let for_stub = usages.clone();
    let stub = Stub::start(move |n, _| {
        let (p, c, o) = for_stub[n % for_stub.len()];
        ok(r#"{"action": "STOP"}"#, openai_usage(p, c, o))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.cache = CacheMode::Off;
    // Prices with fractions of a picodollar per token would round: pick awkward ones.
    p.prices = Prices {
        input: 0.15,
        cached_input: 0.075,
        output: 0.6,
    };
    let (layer, _reg) = open(config(p), dir.path());
    let mut sum_cost = Cost::ZERO;
    for (i, _) in usages.iter().enumerate() {
        let mut c = CallContext::new(
            if i % 2 == 0 { "t-even" } else { "t-odd" },
            format!("ep-{}", i % 5),
            Stage::LanguageAction,
        );
        c.stage = if i % 4 == 0 {
            Stage::VisionAction
        } else {
            Stage::LanguageAction
        };
        let out = layer
            .call(&c, request(&format!("q{i}"), image(0)))
            .await
            .unwrap();
        sum_cost = sum_cost.saturating_add(out.cost.unwrap());
    }
    let s = layer.usage(&UsageFilter::default()).unwrap();
    assert_eq!(s.totals.calls, 40);
    assert_eq!(
        s.totals.input_tokens,
        usages.iter().map(|u| u.0).sum::<u64>()
    );
    assert_eq!(
        s.totals.cached_input_tokens,
        usages.iter().filter_map(|u| u.1).sum::<u64>()
    );
    assert_eq!(
        s.totals.output_tokens,
        usages.iter().map(|u| u.2).sum::<u64>()
    );
    assert_eq!(s.totals.cost, sum_cost);
    // The breakdowns partition the totals exactly.
    for groups in [&s.by_tenant, &s.by_episode, &s.by_stage, &s.by_model] {
        assert_eq!(
            groups.iter().map(|g| g.totals.input_tokens).sum::<u64>(),
            s.totals.input_tokens
        );
        assert_eq!(
            groups.iter().map(|g| g.totals.cost.0).sum::<u64>(),
            s.totals.cost.0
        );
        assert_eq!(groups.iter().map(|g| g.totals.calls).sum::<u64>(), 40);
    }
    assert_eq!(s.by_tenant.len(), 2);
    assert_eq!(s.by_episode.len(), 5);
    let even = layer
        .usage(&UsageFilter {
            tenant: Some("t-even".into()),
            ..Default::default()
        })
        .unwrap()
        .totals;
    assert_eq!(
        even.input_tokens,
        usages.iter().step_by(2).map(|u| u.0).sum::<u64>()
    );
}

#[tokio::test]
async fn a_restart_keeps_the_cache() {
    let stub = Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(300, None, 30))).await;
    let dir = tempfile::tempdir().unwrap();
    {
        let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
        let out = layer
            .call(&ctx("ep"), request("go", image(5)))
            .await
            .unwrap();
        assert!(!out.cache_hit);
    }
    assert!(dir.path().join("model.sqlite3").exists());
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let out = layer
        .call(&ctx("ep"), request("go", image(5)))
        .await
        .unwrap();
    assert!(
        out.cache_hit,
        "served from the SQLite table after a restart"
    );
    assert_eq!(out.text, r#"{"action": "STOP"}"#);
    assert_eq!(stub.calls(), 1);
    // The ledger survived too.
    assert_eq!(
        layer.usage(&UsageFilter::default()).unwrap().totals.calls,
        2
    );
}

#[tokio::test]
async fn an_answer_older_than_the_max_age_is_asked_again() {
    let stub = Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(300, None, 30))).await;
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(stub_profile(&stub));
    cfg.cache_max_age_s = 0.3;
    let call = |layer: ModelLayer| async move {
        layer
            .call(&ctx("ep"), request("go", image(6)))
            .await
            .unwrap()
            .cache_hit
    };
    {
        let (layer, _reg) = open(cfg.clone(), dir.path());
        assert!(!call(layer.clone()).await);
        assert!(call(layer.clone()).await, "fresh: served from memory");
        tokio::time::sleep(Duration::from_millis(400)).await;
        assert!(!call(layer.clone()).await, "expired in memory");
        assert_eq!(stub.calls(), 2);
    }
    // The second answer, written again, expires on disk as well.
    tokio::time::sleep(Duration::from_millis(400)).await;
    let (layer, _reg) = open(cfg, dir.path());
    assert!(!call(layer).await, "expired on disk");
    assert_eq!(stub.calls(), 3);
}

#[tokio::test]
async fn unknown_profile_names_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(ModelsConfig::default(), dir.path());
    let mut c = ctx("ep");
    c.profile = Some("nope".into());
    let err = layer.call(&c, request("go", image(0))).await.unwrap_err();
    assert_eq!(err.kind(), ErrorKind::InvalidArgument);
    assert!(err.to_string().contains("profiles.vision_action"), "{err}");
}

#[tokio::test]
async fn concurrency_limit_per_profile_holds() {
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_millis(150),
        ..ok(r#"{"action": "STOP"}"#, openai_usage(10, None, 2))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.max_concurrency = 2;
    let (layer, _reg) = open(config(p), dir.path());
    let mut tasks = Vec::new();
    for i in 0..8 {
        let layer = layer.clone();
        tasks.push(tokio::spawn(async move {
            layer
                .call(&ctx("ep"), request(&format!("distinct {i}"), image(0)))
                .await
        }));
    }
    for t in tasks {
        t.await.unwrap().unwrap();
    }
    assert_eq!(stub.calls(), 8);
    assert_eq!(stub.state.max_in_flight.load(Ordering::SeqCst), 2);
}

#[tokio::test]
async fn budget_spend_survives_a_restart() {
    let stub = Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(100, None, 50))).await;
    let dir = tempfile::tempdir().unwrap();
    // One call's reservation (some 650 tokens) fits; after its 150 spent, another does not.
    let budget = TenantBudget {
        daily: BudgetLimits {
            usd: None,
            tokens: Some(700),
        },
        ..Default::default()
    };
    {
        let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
        layer.set_tenant_budget("tenant-a", budget);
        layer
            .call(&ctx("ep"), request("first", image(0)))
            .await
            .unwrap();
    }
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    layer.set_tenant_budget("tenant-a", budget);
    let err = layer
        .call(&ctx("ep"), request("second", image(0)))
        .await
        .unwrap_err();
    assert_eq!(err.kind(), ErrorKind::ResourceExhausted);
    assert!(
        err.to_string()
            .contains("tenant \"tenant-a\" daily token budget"),
        "{err}"
    );
    assert_eq!(stub.calls(), 1);
    // A cache hit costs nothing and is still served.
    assert!(
        layer
            .call(&ctx("ep"), request("first", image(0)))
            .await
            .unwrap()
            .cache_hit
    );
    // Another tenant is unaffected.
    let other = CallContext::new("tenant-b", "ep", Stage::VisionAction);
    assert!(
        layer
            .call(&other, request("second", image(0)))
            .await
            .is_ok()
    );
}

#[tokio::test]
async fn answers_arriving_after_the_timeout_are_billed_in_the_ledger_and_the_budget() {
    // Each attempt is answered 600 ms in, after its 200 ms timeout, with its usage.
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_millis(600),
        ..ok(r#"{"action": "STOP"}"#, openai_usage(700, None, 350))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.timeout_s = 0.2;
    p.retry.max_attempts = 2;
    let (layer, _reg) = open(config(p), dir.path());
    layer.set_tenant_budget(
        "tenant-a",
        TenantBudget {
            daily: BudgetLimits {
                usd: None,
                tokens: Some(2_000),
            },
            ..Default::default()
        },
    );
    let err = layer
        .call(&ctx("ep"), request("slow", image(0)))
        .await
        .unwrap_err();
    assert!(
        matches!(err, ModelError::Timeout { attempts: 2, .. }),
        "{err}"
    );
    layer.flush().await;
    let entries = layer.ledger_entries(&UsageFilter::default()).unwrap();
    let abandoned: Vec<_> = entries
        .iter()
        .filter(|e| e.outcome == "abandoned")
        .collect();
    assert_eq!(abandoned.len(), 2, "{entries:?}");
    for e in &abandoned {
        assert_eq!(e.usage.input_tokens, Some(700));
        assert_eq!(e.usage.output_tokens, Some(350));
        assert!(!e.estimated);
        assert!(e.cost.unwrap().0 > 0);
    }
    let totals = layer.usage(&UsageFilter::default()).unwrap().totals;
    assert_eq!((totals.input_tokens, totals.output_tokens), (1_400, 700));
    assert_eq!((totals.calls, totals.failed_calls), (1, 1));
    assert_eq!(
        (totals.abandoned_attempts, totals.estimated_entries),
        (2, 0)
    );
    // 2,100 tokens settled against a 2,000-token daily budget: the next call is refused.
    let err = layer
        .call(&ctx("ep"), request("next", image(0)))
        .await
        .unwrap_err();
    assert_eq!(err.kind(), ErrorKind::ResourceExhausted, "{err}");
}

#[tokio::test]
async fn abandoned_attempts_unread_at_shutdown_are_billed_at_the_estimate() {
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_secs(30),
        ..ok(r#"{"action": "STOP"}"#, openai_usage(700, None, 350))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.timeout_s = 0.2;
    p.retry.max_attempts = 1;
    let (layer, _reg) = open(config(p), dir.path());
    let req = request("slow", image(0));
    let est = layer.estimate(&ctx("ep"), &req).unwrap();
    layer.call(&ctx("ep"), req).await.unwrap_err();
    let t = Instant::now();
    layer.shutdown(Duration::from_millis(100)).await;
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    let entries = layer.ledger_entries(&UsageFilter::default()).unwrap();
    let e = entries.iter().find(|e| e.outcome == "abandoned").unwrap();
    assert!(e.estimated);
    assert_eq!(e.usage.input_tokens, Some(est.input_tokens));
    assert_eq!(e.usage.output_tokens, Some(est.output_tokens));
    assert_eq!(e.cost, Some(est.cost));
    let totals = layer.usage(&UsageFilter::default()).unwrap().totals;
    assert_eq!(totals.estimated_entries, 1);
}

#[tokio::test]
async fn an_abandoned_attempt_still_holds_its_concurrency_slot() {
    let stub = Stub::start(|_, _| Reply {
        delay: Duration::from_millis(600),
        ..ok(r#"{"action": "STOP"}"#, openai_usage(10, None, 5))
    })
    .await;
    let dir = tempfile::tempdir().unwrap();
    let mut p = stub_profile(&stub);
    p.timeout_s = 0.2;
    p.retry.max_attempts = 2;
    p.max_concurrency = 1;
    let (layer, _reg) = open(config(p), dir.path());
    layer
        .call(&ctx("ep"), request("slow", image(0)))
        .await
        .unwrap_err();
    // The retry waited for the slot the abandoned attempt still held, and gave up.
    assert_eq!(stub.calls(), 1);
    layer.flush().await;
    assert_eq!(stub.state.max_in_flight.load(Ordering::SeqCst), 1);
    let totals = layer.usage(&UsageFilter::default()).unwrap().totals;
    assert_eq!(totals.abandoned_attempts, 1);
}

#[tokio::test]
async fn the_cache_is_per_tenant_unless_shared() {
    for shared in [false, true] {
        let stub =
            Stub::start(|_, _| ok(r#"{"action": "STOP"}"#, openai_usage(1000, None, 50))).await;
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = config(stub_profile(&stub));
        cfg.cache_shared_across_tenants = shared;
        let (layer, _reg) = open(cfg, dir.path());
        let a = CallContext::new("tenant-a", "ep-a", Stage::VisionAction);
        let b = CallContext::new("tenant-b", "ep-b", Stage::VisionAction);
        assert!(
            !layer
                .call(&a, request("go", image(1)))
                .await
                .unwrap()
                .cache_hit
        );
        // The same tenant asking again hits either way.
        assert!(
            layer
                .call(&a, request("go", image(1)))
                .await
                .unwrap()
                .cache_hit
        );
        let other = layer.call(&b, request("go", image(1))).await.unwrap();
        assert_eq!(other.cache_hit, shared, "shared = {shared}");
        assert_eq!(stub.calls(), if shared { 1 } else { 2 });
    }
    // The setting is read from `[model_cache]`.
    let cfg = ModelsConfig::from_toml_str("[model_cache]\nshare_across_tenants = true\n").unwrap();
    assert!(cfg.cache_shared_across_tenants);
    assert!(!ModelsConfig::default().cache_shared_across_tenants);
}

/// The figure after `label` in a budget refusal (`… (N spent, M reserved)`).
fn refusal_figure(message: &str, label: &str) -> u64 {
    let end = message.find(&format!(" {label}")).unwrap();
    let start = message[..end].rfind([' ', '(']).unwrap() + 1;
    message[start..end].parse().unwrap()
}

/// 100 concurrent calls against a tenant token budget, with a provider reporting a
/// quarter of our estimate, the estimate, and eight times it. In every case spend stays
/// within the limit plus one call's reservation, and no call is refused before spend is
/// within one reservation of the limit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn budgets_hold_whatever_the_provider_reports() {
    use std::sync::atomic::AtomicU64;
    const CALLS: usize = 100;
    for (name, input_ratio, output) in [
        ("under", 0.25, 10),
        ("accurate", 1.0, 50),
        ("over", 8.0, 100),
    ] {
        for limit in [100_000u64, 5_000] {
            let counted = Arc::new(AtomicU64::new(0));
            let c = counted.clone();
            let stub = Stub::start(move |_, _| {
                let input = (c.load(Ordering::SeqCst) as f64 * input_ratio) as u64;
                Reply {
                    delay: Duration::from_millis(50),
                    ..ok(r#"{"action": "STOP"}"#, openai_usage(input, None, output))
                }
            })
            .await;
            let dir = tempfile::tempdir().unwrap();
            let mut p = stub_profile(&stub);
            p.cache = CacheMode::Off;
            p.max_concurrency = 32;
            let max_tokens = u64::from(p.output_cap());
            let (layer, _reg) = open(config(p), dir.path());
            layer.set_tenant_budget(
                "tenant-a",
                TenantBudget {
                    total: BudgetLimits {
                        usd: None,
                        tokens: Some(limit),
                    },
                    ..Default::default()
                },
            );
            let first = layer
                .estimate(&ctx("ep"), &request("call 000", image(0)))
                .unwrap();
            // What the tokenizer counted, before the margin: what an accurate provider reports.
            counted.store(
                ((first.uncalibrated_tokens - max_tokens) as f64 / INPUT_MARGIN) as u64,
                Ordering::SeqCst,
            );
            let mut tasks = Vec::new();
            for i in 0..CALLS {
                let layer = layer.clone();
                tasks.push(tokio::spawn(async move {
                    let r = request(&format!("call {i:03}"), image(0));
                    let result = layer.call(&ctx(&format!("ep-{i}")), r.clone()).await;
                    // The reservation this call was (or would have been) made with.
                    let est = layer.estimate(&ctx("ep"), &r).unwrap();
                    (result, est)
                }));
            }
            let (mut admitted, mut refused) = (0, 0);
            let mut spent_at_first_refusal: Option<u64> = None;
            let mut largest_reservation = 0u64;
            for t in tasks {
                let (result, est) = t.await.unwrap();
                largest_reservation = largest_reservation.max(est.input_tokens + est.output_tokens);
                match result {
                    Ok(_) => admitted += 1,
                    Err(e) => {
                        assert_eq!(e.kind(), ErrorKind::ResourceExhausted, "{e}");
                        assert!(!e.episode_budget_spent(), "{e}");
                        let spent = refusal_figure(&e.to_string(), "spent");
                        spent_at_first_refusal =
                            Some(spent_at_first_refusal.map_or(spent, |s| s.min(spent)));
                        refused += 1;
                    }
                }
            }
            layer.flush().await;
            let t = layer.usage(&UsageFilter::default()).unwrap().totals;
            let spent = t.input_tokens + t.output_tokens;
            eprintln!(
                "{name:>8} limit {limit:>7}: reservation {}..{largest_reservation} tokens, \
                 {admitted} admitted, {refused} refused, spent {spent}, spent at the first \
                 refusal {spent_at_first_refusal:?}",
                first.input_tokens + first.output_tokens
            );
            assert_eq!(admitted + refused, CALLS);
            assert!(
                spent <= limit + largest_reservation,
                "{name}: spent {spent} > limit {limit} + one reservation {largest_reservation}"
            );
            // The bound asked for is limit − 100 reservations; calls kept out by others'
            // reservations wait for them, so refusals start within one reservation.
            if let Some(s) = spent_at_first_refusal {
                let floor = limit.saturating_sub(largest_reservation);
                assert!(s >= floor, "{name}: refused at {s} spent, under {floor}");
            }
        }
    }
}

/// A log writer into a shared buffer.
#[derive(Clone, Default)]
struct LogBuffer(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for LogBuffer {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// A 401 quoting the key's tail and the organisation: the tenant's error carries a stable
/// code and our request id, none of the body; the log line has the body, masked, under
/// the same id.
#[tokio::test]
async fn provider_error_bodies_stay_out_of_tenant_messages_and_are_masked_in_logs() {
    let key_tail = "T3stKeyTail9Zq";
    let body = json!({"error": {
        "message": format!("Incorrect API key provided: sk-proj-************{key_tail}. You can find your API key at https://platform.openai.com/account/api-keys."),
        "type": "invalid_request_error", "code": "invalid_api_key",
        "organization": "org-Qm7X2pLk9WvR4t",
    }});
    let stub = Stub::start(move |_, _| Reply {
        status: StatusCode::UNAUTHORIZED,
        headers: vec![],
        body: body.clone(),
        delay: Duration::ZERO,
    })
    .await;
    let logs = LogBuffer::default();
    let writer = logs.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    let _guard = tracing::subscriber::set_default(subscriber);
    let dir = tempfile::tempdir().unwrap();
    let (layer, _reg) = open(config(stub_profile(&stub)), dir.path());
    let err = layer
        .call(&ctx("ep"), request("go", image(0)))
        .await
        .unwrap_err();
    let message = err.to_string();
    for leaked in [
        key_tail,
        "sk-",
        "org-",
        "Incorrect API key",
        "Qm7X2pLk9WvR4t",
    ] {
        assert!(!message.contains(leaked), "{leaked} in {message}");
    }
    assert!(
        message.contains("provider_error: unauthorized (request "),
        "{message}"
    );
    let id = message
        .split("(request ")
        .nth(1)
        .unwrap()
        .trim_end_matches(')');
    let log = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
    let line = log
        .lines()
        .find(|l| l.contains("model provider answered an error"))
        .unwrap_or_else(|| panic!("no provider error logged: {log}"));
    assert!(line.contains(id), "{line}");
    assert!(
        line.contains("Incorrect API key provided: sk-***"),
        "{line}"
    );
    assert!(line.contains("org-***"), "{line}");
    assert!(
        !log.contains(key_tail) && !log.contains("Qm7X2pLk9WvR4t"),
        "{log}"
    );
}
