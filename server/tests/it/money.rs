//! Money at the edges, from outside: real server processes (one on SQLite, or two replicas
//! on PostgreSQL when `LAVIRA_TEST_DATABASE_URL` is set), real gRPC clients, and a provider
//! stub on 127.0.0.1:0 that reports realistic usage and logs who each call was for. Each
//! scenario prints a row of the budget table (limit, decisions admitted, spent, wasted on
//! refused decisions) before it asserts.
#![cfg(unix)]

use crate::sigkill::{Server, authed, connect, create_episode, observation, spawn_with};
use crate::support::{self, free_port};
use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use serde_json::{Value, json};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

type Client = NavigationClient<tonic::transport::Channel>;

/// What the provider stub reports per call: a planner or grounding call of a real
/// vision-language model is about this size (a decision: $0.0053 at GPT-4o prices).
pub const PROMPT_TOKENS: u64 = 1000;
pub const COMPLETION_TOKENS: u64 = 15;
pub const CALL_TOKENS: u64 = PROMPT_TOKENS + COMPLETION_TOKENS;

/// One request as the stub saw it.
#[derive(Clone, Debug)]
pub struct Seen {
    pub at: Instant,
    /// The request's `user`: the episode (or its `model_user`).
    pub user: String,
}

/// How the stub answers the `n`-th request.
pub struct Answer {
    pub status: u16,
    pub headers: Vec<(&'static str, String)>,
    pub body: String,
    pub delay: Duration,
}

/// The answer a navigation stage expects (navigate front; a box on the floor ahead),
/// reporting `prompt` and `completion` tokens.
pub fn stage_answer(request: &Value, prompt: u64, completion: u64) -> Answer {
    let content = if request["response_format"]["json_schema"]["name"] == "vision_action" {
        r#"{"bbox_2d": [450, 500, 550, 800], "description": "floor", "decision": "NAVIGATE"}"#
    } else {
        r#"{"progress": "", "reasoning": "", "action": "navigate", "direction": "front"}"#
    };
    Answer {
        status: 200,
        headers: vec![],
        body: json!({
            "choices": [{ "message": { "role": "assistant", "content": content }, "finish_reason": "stop" }],
            "usage": { "prompt_tokens": prompt, "completion_tokens": completion,
                       "total_tokens": prompt + completion }
        })
        .to_string(),
        delay: Duration::ZERO,
    }
}

/// A provider stub on its own runtime; `answer` decides each reply.
pub struct Provider {
    pub url: String,
    pub seen: Arc<Mutex<Vec<Seen>>>,
}

impl Provider {
    pub fn start(answer: impl Fn(usize, &Value) -> Answer + Send + Sync + 'static) -> Provider {
        use axum::routing::post;
        let seen: Arc<Mutex<Vec<Seen>>> = Arc::default();
        let answer = Arc::new(answer);
        let log = seen.clone();
        let app = axum::Router::new().route(
            "/v1/chat/completions",
            post(move |axum::Json(body): axum::Json<Value>| {
                let (log, answer) = (log.clone(), answer.clone());
                async move {
                    let n = {
                        let mut log = log.lock().unwrap();
                        log.push(Seen {
                            at: Instant::now(),
                            user: body["user"].as_str().unwrap_or_default().to_owned(),
                        });
                        log.len() - 1
                    };
                    let a = answer(n, &body);
                    if !a.delay.is_zero() {
                        tokio::time::sleep(a.delay).await;
                    }
                    let mut resp = axum::response::Response::new(axum::body::Body::from(a.body));
                    *resp.status_mut() = axum::http::StatusCode::from_u16(a.status).unwrap();
                    resp.headers_mut()
                        .insert("content-type", "application/json".parse().unwrap());
                    for (k, v) in a.headers {
                        resp.headers_mut().insert(k, v.parse().unwrap());
                    }
                    resp
                }
            }),
        );
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let addr = listener.local_addr().unwrap();
        support::on_own_runtime(move || async move {
            let listener = tokio::net::TcpListener::from_std(listener).unwrap();
            axum::serve(listener, app).await.unwrap();
        });
        Provider {
            url: format!("http://{addr}/v1"),
            seen,
        }
    }

    pub fn seen(&self) -> Vec<Seen> {
        self.seen.lock().unwrap().clone()
    }

    /// Requests per `user`.
    pub fn calls_by_user(&self) -> HashMap<String, u64> {
        let mut by = HashMap::new();
        for s in self.seen() {
            *by.entry(s.user).or_insert(0) += 1;
        }
        by
    }
}

/// `dir/config.toml`: both stages on `model_url` (priced like GPT-4o, answers not cached),
/// tenant `t` (key `dev-key`) with `tenant_budget` TOML lines, tenant `warm` (key
/// `warm-key`) without a budget, then `extra` TOML.
pub fn write_config(dir: &std::path::Path, model_url: &str, tenant_budget: &str, extra: &str) {
    use sha2::Digest;
    let key = |k: &str| hex::encode(sha2::Sha256::digest(k.as_bytes()));
    std::fs::write(
        dir.join("config.toml"),
        format!(
            "[profiles.stub]\nbase_url = \"{model_url}\"\nmodel = \"stub\"\ncache = \"off\"\n\
             prices = {{ input = 2.5, cached_input = 1.25, output = 10.0 }}\n\
             [stages]\nlanguage_action = \"stub\"\nvision_action = \"stub\"\n\
             [[tenants]]\nid = \"t\"\napi_key_sha256 = \"{}\"\n{tenant_budget}\n\
             [[tenants]]\nid = \"warm\"\napi_key_sha256 = \"{}\"\n{extra}",
            key("dev-key"),
            key("warm-key"),
        ),
    )
    .unwrap();
}

/// Where the scenario's servers keep their state.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Backend {
    Sqlite,
    /// Two replicas on one database.
    Postgres,
}

pub struct Replicas {
    pub servers: Vec<Server>,
    pub clients: Vec<Client>,
    pub url: Option<String>,
}

/// The servers of a scenario: one on SQLite in `dir`, or two on a fresh PostgreSQL database
/// (`None` when there is none to be had: the test then skips with the reason printed).
pub async fn start(dir: &std::path::Path, backend: Backend, test: &str) -> Option<Replicas> {
    let (url, names): (Option<String>, &[&str]) = match backend {
        Backend::Sqlite => (None, &["a"]),
        Backend::Postgres => (Some(support::fresh_database(test)?), &["a", "b"]),
    };
    let mut servers = Vec::new();
    let mut clients = Vec::new();
    for name in names {
        let (grpc, http) = (free_port(), free_port());
        let data = dir.join(name);
        let mut args = vec!["--data-dir".to_owned(), data.to_str().unwrap().to_owned()];
        if let Some(u) = &url {
            args.extend(["--database-url".to_owned(), u.clone()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        servers.push(spawn_with(dir, grpc, http, &args));
        clients.push(connect(grpc).await);
    }
    Some(Replicas {
        servers,
        clients,
        url,
    })
}

/// One row of the budget table.
#[derive(Debug)]
pub struct Row {
    pub decided: u64,
    pub refused: u64,
    /// Tokens the provider reported, for every call it answered.
    pub spent: u64,
    /// Of which for decisions that were then refused.
    pub wasted: u64,
    /// Refusals' messages.
    pub refusals: Vec<String>,
    pub refused_ids: Vec<String>,
}

/// `episodes` first decisions of tenant `t`, all at once over the replicas.
async fn concurrent_decisions(r: &Replicas, provider: &Provider, episodes: usize) -> Row {
    let mut ids = Vec::new();
    for i in 0..episodes {
        let mut c = r.clients[i % r.clients.len()].clone();
        ids.push(create_episode(&mut c).await.id);
    }
    let mut tasks = Vec::new();
    for (i, id) in ids.iter().enumerate() {
        let mut c = r.clients[i % r.clients.len()].clone();
        let id = id.clone();
        tasks.push(tokio::spawn(async move {
            let got = c.observe(authed(observation(&id, 0.0, 0))).await;
            (id, got)
        }));
    }
    let mut refused_ids = Vec::new();
    let mut row = Row {
        decided: 0,
        refused: 0,
        spent: 0,
        wasted: 0,
        refusals: Vec::new(),
        refused_ids: Vec::new(),
    };
    for t in tasks {
        let (id, got) = t.await.unwrap();
        match got {
            Ok(resp) => {
                assert!(resp.into_inner().decision.is_some());
                row.decided += 1;
            }
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
                row.refusals.push(e.message().to_owned());
                refused_ids.push(id);
                row.refused += 1;
            }
        }
    }
    // Answers read after the decision (abandoned attempts) land a little later.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let by_user = provider.calls_by_user();
    row.spent = by_user.values().sum::<u64>() * CALL_TOKENS;
    row.wasted = refused_ids
        .iter()
        .map(|id| by_user.get(id).copied().unwrap_or(0))
        .sum::<u64>()
        * CALL_TOKENS;
    row.refused_ids = refused_ids;
    row
}

/// The book's and the ledger's spend of tenant `t` on PostgreSQL, once every settlement
/// has landed.
async fn book_and_ledger(url: &str) -> (i64, i64) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let rows = support::query(
            url,
            "SELECT (SELECT spent_tokens FROM budget_accounts WHERE scope = 'total/t'),
                    (SELECT CAST(COALESCE(SUM(input_tokens + output_tokens), 0) AS BIGINT)
                     FROM model_calls WHERE tenant = 't'),
                    (SELECT COUNT(*) FROM budget_reservations)",
        );
        let pending: i64 = rows[0].get(2);
        let book: Option<i64> = rows[0].get(0);
        let ledger: i64 = rows[0].get(1);
        if pending == 0 && book == Some(ledger) {
            return (ledger, ledger);
        }
        if Instant::now() > deadline {
            return (book.unwrap_or(-1), ledger);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// 100 decisions at once against tenant token budgets of 20k and 100k tokens: every
/// admitted decision is whole (its planner and grounding calls both made), no call is
/// made for a refused one, and spend stays within the limit.
async fn whole_decisions_under_a_token_budget(backend: Backend) {
    const EPISODES: usize = 100;
    for limit in [20_000u64, 100_000] {
        let dir = tempfile::tempdir().unwrap();
        let provider =
            Provider::start(|_, req| stage_answer(req, PROMPT_TOKENS, COMPLETION_TOKENS));
        write_config(
            dir.path(),
            &provider.url,
            &format!("total_tokens = {limit}"),
            "",
        );
        let Some(r) = start(dir.path(), backend, &format!("money_tokens_{limit}")).await else {
            return;
        };
        let row = concurrent_decisions(&r, &provider, EPISODES).await;
        eprintln!(
            "BUDGET TABLE | {backend:?} | {limit} tokens | {EPISODES} at once | {} admitted | \
             {} refused | spent {} | wasted on refused {} ({:.0} %)",
            row.decided,
            row.refused,
            row.spent,
            row.wasted,
            100.0 * row.wasted as f64 / row.spent.max(1) as f64
        );
        eprintln!("refusals: {:?}", &row.refusals[..row.refusals.len().min(3)]);
        assert!(row.decided > 0, "{row:?}");
        assert_eq!(
            row.wasted, 0,
            "no call of a refused decision is made: {row:?}"
        );
        assert!(
            row.refusals
                .iter()
                .all(|m| m.contains("tenant \"t\" total token budget")),
            "refusals name the budget: {:?}",
            row.refusals
        );
        assert!(row.spent <= limit, "spent {} of {limit}", row.spent);
        // Every admitted decision made both its calls (and nothing was refused half-way).
        assert_eq!(row.spent, row.decided * 2 * CALL_TOKENS, "{row:?}");
        // Refused for a tenant budget, an episode stays active (the tenant may spend again).
        let mut c = r.clients[r.clients.len() - 1].clone();
        let id = row.refused_ids.first().unwrap().clone();
        let got = c
            .get_episode(authed(pb::GetEpisodeRequest { episode_id: id }))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(got.status, pb::EpisodeStatus::Active as i32);
        if let Some(url) = &r.url {
            let (book, ledger) = book_and_ledger(url).await;
            assert_eq!(book, ledger, "the book agrees with the ledger");
            assert_eq!(
                ledger as u64, row.spent,
                "the ledger agrees with the provider"
            );
        }
        drop(r.servers);
    }
}

#[tokio::test]
async fn whole_decisions_under_a_token_budget_on_sqlite() {
    whole_decisions_under_a_token_budget(Backend::Sqlite).await;
}

#[tokio::test]
async fn whole_decisions_under_a_token_budget_on_two_postgres_replicas() {
    whole_decisions_under_a_token_budget(Backend::Postgres).await;
}

/// Decisions one after another until the budget refuses one: the refused decision made no
/// call, and it was refused only when what is spent left no room for a whole decision.
async fn a_budget_that_fits_k_decisions_admits_k(backend: Backend) {
    const LIMIT: u64 = 12_000;
    let dir = tempfile::tempdir().unwrap();
    let provider = Provider::start(|_, req| stage_answer(req, PROMPT_TOKENS, COMPLETION_TOKENS));
    write_config(
        dir.path(),
        &provider.url,
        &format!("total_tokens = {LIMIT}"),
        "",
    );
    let Some(mut r) = start(dir.path(), backend, "money_k_decisions").await else {
        return;
    };
    let (mut decided, mut refusal) = (0u64, None);
    for i in 0..40 {
        let n = r.clients.len();
        let c = &mut r.clients[i % n];
        let id = create_episode(c).await.id;
        match c.observe(authed(observation(&id, 0.0, 0))).await {
            Ok(_) => decided += 1,
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
                let calls = provider.calls_by_user().get(&id).copied().unwrap_or(0);
                refusal = Some((e.message().to_owned(), calls));
                break;
            }
        }
    }
    let spent = provider.seen().len() as u64 * CALL_TOKENS;
    let (message, refused_calls) = refusal.expect("the budget refused a decision");
    eprintln!(
        "BUDGET TABLE | {backend:?} | {LIMIT} tokens | one at a time | {decided} admitted | \
         spent {spent} | wasted on the refused decision {} | {message}",
        refused_calls * CALL_TOKENS
    );
    assert_eq!(refused_calls, 0, "the refused decision made no call");
    assert_eq!(
        spent,
        decided * 2 * CALL_TOKENS,
        "admitted decisions are whole"
    );
    assert!(spent <= LIMIT);
    // "… this call needs N tokens": refused only once spend left less than that.
    let needed: u64 = message
        .rsplit("needs ")
        .next()
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no figure in {message:?}"));
    assert!(
        spent + needed > LIMIT,
        "refused with {spent} spent and {needed} needed of {LIMIT}"
    );
    drop(r.servers);
}

#[tokio::test]
async fn a_budget_that_fits_k_decisions_admits_k_on_sqlite() {
    a_budget_that_fits_k_decisions_admits_k(Backend::Sqlite).await;
}

#[tokio::test]
async fn a_budget_that_fits_k_decisions_admits_k_on_two_postgres_replicas() {
    a_budget_that_fits_k_decisions_admits_k(Backend::Postgres).await;
}

/// A $0.01 budget, when one decision costs $0.0053 (once the profile has seen a call):
/// one decision is admitted, not none.
#[tokio::test]
async fn a_small_usd_budget_admits_a_decision_it_can_pay_for() {
    let dir = tempfile::tempdir().unwrap();
    let provider = Provider::start(|_, req| stage_answer(req, PROMPT_TOKENS, COMPLETION_TOKENS));
    write_config(dir.path(), &provider.url, "total_usd = 0.01", "");
    let mut r = start(dir.path(), Backend::Sqlite, "money_usd")
        .await
        .unwrap();
    let c = &mut r.clients[0];
    // Another tenant's decision first: the profile's calls have been seen.
    let warm = c
        .create_episode(warm_authed(pb::CreateEpisodeRequest {
            instruction: "keep going".into(),
            rig: create_rig(),
            ..Default::default()
        }))
        .await
        .unwrap()
        .into_inner();
    c.observe(warm_authed(observation(&warm.id, 0.0, 0)))
        .await
        .unwrap();
    let mut admitted = 0;
    let mut refusal = String::new();
    for _ in 0..3 {
        let id = create_episode(c).await.id;
        match c.observe(authed(observation(&id, 0.0, 0))).await {
            Ok(_) => admitted += 1,
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e}");
                refusal = e.message().to_owned();
                break;
            }
        }
    }
    let cost_per_decision =
        2.0 * (PROMPT_TOKENS as f64 * 2.5 + COMPLETION_TOKENS as f64 * 10.0) / 1e6;
    eprintln!(
        "BUDGET TABLE | Sqlite | $0.01 | one at a time | {admitted} admitted | \
         ${cost_per_decision:.4} a decision | {refusal}"
    );
    assert_eq!(admitted, 1, "{refusal}");
    assert!(
        refusal.contains("tenant \"t\" total USD budget"),
        "{refusal}"
    );
    drop(r.servers);
}

fn warm_authed<T>(msg: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut()
        .insert("authorization", "Bearer warm-key".parse().unwrap());
    r
}

/// The rig of `sigkill::create_episode`: one 64×48 front camera.
fn create_rig() -> Option<pb::CameraRig> {
    Some(pb::CameraRig {
        views: vec![pb::CameraView {
            name: "front".into(),
            width: Some(64),
            height: Some(48),
            ..Default::default()
        }],
        can_rotate_in_place: Some(false),
        look_around: None,
        directions: vec![],
        look_around_return: None,
    })
}

/// With `decision_timeout_s = 2` and a provider failing (503) on every attempt, the
/// profile would retry for 30 s; the decision answers UNAVAILABLE at its deadline and no
/// request is sent after it (an attempt in flight then may run one attempt timeout more).
#[tokio::test]
async fn the_decision_deadline_bounds_every_retry() {
    let dir = tempfile::tempdir().unwrap();
    let provider = Provider::start(|_, _| Answer {
        status: 503,
        headers: vec![],
        body: r#"{"error": {"message": "overloaded"}}"#.into(),
        delay: Duration::from_millis(100),
    });
    write_config(dir.path(), &provider.url, "", "");
    // The profile retries for 30 s: 100 attempts, short backoff, a 1 s attempt timeout.
    let cfg = std::fs::read_to_string(dir.path().join("config.toml")).unwrap();
    let cfg = format!("decision_timeout_s = 2\n{cfg}");
    let cfg = cfg.replacen(
        "cache = \"off\"\n",
        "cache = \"off\"\ntimeout_s = 1.0\nbreaker = { failure_threshold = 1000, cooldown_s = 1.0 }\n\
         retry = { max_attempts = 100, initial_backoff_ms = 50, max_backoff_ms = 200, max_total_s = 30.0 }\n",
        1,
    );
    std::fs::write(dir.path().join("config.toml"), cfg).unwrap();
    let mut r = start(dir.path(), Backend::Sqlite, "money_deadline")
        .await
        .unwrap();
    let c = &mut r.clients[0];
    let id = create_episode(c).await.id;
    let sent = Instant::now();
    let err = c
        .observe(authed(observation(&id, 0.0, 0)))
        .await
        .expect_err("the decision fails");
    let answered = sent.elapsed();
    assert_eq!(err.code(), tonic::Code::Unavailable, "{err}");
    assert!(
        answered < Duration::from_secs(4),
        "answered after {answered:?}"
    );
    // Long enough for a retry loop that ignored the deadline to show itself.
    tokio::time::sleep(Duration::from_secs(4)).await;
    let seen = provider.seen();
    let last = seen.iter().map(|s| s.at).max().unwrap();
    let after = last.saturating_duration_since(sent);
    eprintln!(
        "deadline: {} requests, the last {after:?} after the observation, answered after {answered:?}",
        seen.len()
    );
    assert!(seen.len() > 2, "the provider was retried");
    assert!(
        after <= Duration::from_secs(3),
        "a request {after:?} after the observation, past 2 s + one attempt timeout"
    );
    drop(r.servers);
}

// The model layer on its own, against the same provider stub.

mod layer {
    use super::{Answer, Provider, stage_answer};
    use lavira_server::model::profile::{ModelProfile, Prices, Provider as Kind};
    use lavira_server::model::{
        BudgetLimits, CacheMode, CallContext, ChatRequest, ErrorKind, ImagePart, Message,
        ModelLayer, ModelsConfig, Part, ResponseFormat, Role, Stage, TenantBudget, UsageFilter,
    };
    use serde_json::json;
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    fn profile(provider: &Provider) -> ModelProfile {
        let mut p = ModelProfile::new(provider.url.clone(), "stub-model");
        p.provider = Kind::Vllm;
        p.prices = Prices {
            input: 2.50,
            cached_input: 1.25,
            output: 10.00,
        };
        p.cache = CacheMode::Off;
        p.max_tokens = Some(100);
        p.timeout_s = 5.0;
        p.retry.initial_backoff_ms = 10;
        p.retry.max_backoff_ms = 50;
        p
    }

    fn open(p: ModelProfile, dir: &std::path::Path) -> ModelLayer {
        let mut cfg = ModelsConfig::default();
        cfg.profiles.insert("stub".into(), p);
        cfg.stages.language_action = "stub".into();
        cfg.stages.vision_action = "stub".into();
        let mut reg = prometheus_client::registry::Registry::default();
        ModelLayer::open(cfg, dir, &mut reg).unwrap()
    }

    fn request() -> ChatRequest {
        ChatRequest {
            messages: vec![
                Message::text(Role::System, "You ground navigation targets."),
                Message {
                    role: Role::User,
                    parts: vec![
                        Part::Text("find the door".into()),
                        Part::Image(ImagePart {
                            bytes: bytes::Bytes::from_static(&[0xff, 0xd8, 0xff, 0xe0]),
                            mime: "image/jpeg".into(),
                            width: 640,
                            height: 480,
                            detail: None,
                        }),
                    ],
                },
            ],
            response_format: ResponseFormat::JsonSchema {
                name: "vision_action".into(),
                schema: json!({"type": "object"}),
                strict: true,
            },
            ..Default::default()
        }
    }

    fn ctx() -> CallContext {
        CallContext::new("t", "ep", Stage::VisionAction)
    }

    /// A provider hanging past the attempt timeout and answering later, four attempts, a
    /// budget of two calls: each attempt after an abandoned one reserves before it is sent,
    /// so the third is refused; what is spent stays within the limit, and the ledger, the
    /// book and the provider agree.
    #[tokio::test]
    async fn every_attempt_is_reserved_before_it_is_sent() {
        let dir = tempfile::tempdir().unwrap();
        // What the estimate will be, learnt from a layer that makes no call.
        let probe_provider = Provider::start(|_, r| stage_answer(r, 1, 1));
        let est = open(profile(&probe_provider), dir.path())
            .estimate(&ctx(), &request())
            .unwrap();
        let reservation = est.input_tokens + est.output_tokens;
        // An accurate provider: it reports what we estimated, 1.2 s after each request.
        let (input, output) = (est.input_tokens, est.output_tokens);
        let provider = Provider::start(move |_, r| Answer {
            delay: Duration::from_millis(1200),
            ..stage_answer(r, input, output)
        });
        let mut p = profile(&provider);
        p.timeout_s = 0.4;
        p.retry.max_attempts = 4;
        let dir = tempfile::tempdir().unwrap();
        let layer = open(p, dir.path());
        let limit = reservation * 5 / 2;
        layer.set_tenant_budget(
            "t",
            TenantBudget {
                total: BudgetLimits {
                    usd: None,
                    tokens: Some(limit),
                },
                ..Default::default()
            },
        );
        let err = layer.call(&ctx(), request()).await.unwrap_err();
        assert_eq!(err.kind(), ErrorKind::ResourceExhausted, "{err}");
        layer.flush().await;
        let sent = provider.seen().len() as u64;
        let reported = sent * reservation;
        let t = layer.usage(&UsageFilter::default()).unwrap().totals;
        let ledger = t.input_tokens + t.output_tokens;
        eprintln!(
            "attempts: {sent} sent, {ledger} tokens in the ledger, limit {limit}, one reservation {reservation}: {err}"
        );
        assert_eq!(sent, 2, "the third attempt did not fit and was not sent");
        assert_eq!(ledger, reported, "the ledger agrees with the provider");
        assert!(ledger <= limit + reservation);
        // The book: the next call is refused on exactly that spend, nothing reserved.
        let refused = layer.call(&ctx(), request()).await.unwrap_err().to_string();
        assert!(
            refused.contains(&format!("({ledger} spent, 0 reserved)")),
            "{refused}"
        );
    }

    /// Cancelling the call context: no attempt is sent after it, the call ends at once as
    /// UNAVAILABLE, and an attempt in flight is still billed when its answer comes.
    #[tokio::test]
    async fn cancelling_the_context_stops_the_calls_and_bills_the_attempt_in_flight() {
        let provider = Provider::start(|_, _| Answer {
            status: 503,
            headers: vec![],
            body: "{}".into(),
            delay: Duration::from_millis(50),
        });
        let mut p = profile(&provider);
        p.retry.max_attempts = 1000;
        p.retry.max_total_s = 60.0;
        p.breaker.failure_threshold = 1000;
        let dir = tempfile::tempdir().unwrap();
        let layer = open(p, dir.path());
        let ctx = ctx();
        let cancel = ctx.cancel.clone();
        let seen = provider.seen.clone();
        let cancelled_at = Arc::new(Mutex::new(None));
        let at = cancelled_at.clone();
        // Cancelled half a second into the retries (the tokenizer loads before the first).
        tokio::spawn(async move {
            while seen.lock().unwrap().is_empty() {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
            *at.lock().unwrap() = Some(Instant::now());
            cancel.cancel();
        });
        let err = layer.call(&ctx, request()).await.unwrap_err();
        let ended = cancelled_at.lock().unwrap().unwrap().elapsed();
        assert_eq!(err.kind(), ErrorKind::Unavailable, "{err}");
        assert!(err.to_string().contains("cancelled"), "{err}");
        assert!(
            ended < Duration::from_millis(100),
            "ended {ended:?} after the cancel"
        );
        let before = provider.seen().len();
        tokio::time::sleep(Duration::from_millis(500)).await;
        assert!(before > 2, "it was retrying: {before} requests, {err}");
        assert_eq!(
            provider.seen().len(),
            before,
            "nothing sent after the cancel"
        );

        // An answer on its way when the call is cancelled is read and billed.
        let provider = Provider::start(|_, r| Answer {
            delay: Duration::from_millis(800),
            ..stage_answer(r, 700, 30)
        });
        let dir = tempfile::tempdir().unwrap();
        let layer = open(profile(&provider), dir.path());
        let ctx = super::layer::ctx();
        let cancel = ctx.cancel.clone();
        let seen = provider.seen.clone();
        tokio::spawn(async move {
            while seen.lock().unwrap().is_empty() {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
            cancel.cancel();
        });
        let err = layer.call(&ctx, request()).await.unwrap_err();
        assert!(err.to_string().contains("cancelled"), "{err}");
        layer.flush().await;
        let entries = layer.ledger_entries(&UsageFilter::default()).unwrap();
        assert!(
            entries
                .iter()
                .any(|e| e.outcome == "abandoned" && e.usage.input_tokens == Some(700)),
            "{entries:?}"
        );
    }

    /// A log writer into a shared buffer.
    #[derive(Clone, Default)]
    struct Logs(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Logs {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    /// A 200 whose body is a gateway's HTML page is the provider failing: retried, and
    /// UNAVAILABLE when it lasts, logged under the request id the error names, the body's
    /// first bytes masked.
    #[tokio::test]
    async fn a_2xx_that_is_not_json_is_a_retryable_provider_fault() {
        let page = "<html><body>Bad gateway; key sk-proj-Zx81Secret9 rejected</body></html>";
        let provider = Provider::start(move |n, r| {
            if n < 2 {
                Answer {
                    status: 200,
                    headers: vec![("content-type", "text/html".into())],
                    body: page.into(),
                    delay: Duration::ZERO,
                }
            } else {
                stage_answer(r, 100, 10)
            }
        });
        let dir = tempfile::tempdir().unwrap();
        let layer = open(profile(&provider), dir.path());
        let out = layer.call(&ctx(), request()).await.unwrap();
        assert_eq!(out.attempts, 3, "two HTML pages, then the answer");

        let provider = Provider::start(move |_, _| Answer {
            status: 200,
            headers: vec![("content-type", "text/html".into())],
            body: page.into(),
            delay: Duration::ZERO,
        });
        let logs = Logs::default();
        let writer = logs.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .finish();
        let _guard = tracing::subscriber::set_default(subscriber);
        let dir = tempfile::tempdir().unwrap();
        let layer = open(profile(&provider), dir.path());
        let err = layer.call(&ctx(), request()).await.unwrap_err();
        assert_eq!(err.kind(), ErrorKind::Unavailable, "{err}");
        let message = err.to_string();
        assert!(!message.contains("Zx81Secret9"), "{message}");
        let id = message
            .split("request id ")
            .nth(1)
            .and_then(|s| s.split(|c: char| !c.is_ascii_alphanumeric()).next())
            .unwrap_or_else(|| panic!("no request id in {message}"));
        let log = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
        let line = log
            .lines()
            .find(|l| l.contains("not JSON") && l.contains(id))
            .unwrap_or_else(|| panic!("no log line for {id}: {log}"));
        assert!(line.contains("<html><body>Bad gateway"), "{line}");
        assert!(!log.contains("Zx81Secret9"), "{log}");
    }

    /// The gaps between the provider's requests when its first answers are `first`.
    async fn gaps_after(first: Answer, p: impl FnOnce(&mut ModelProfile)) -> Vec<Duration> {
        let first = Arc::new(Mutex::new(Some(first)));
        let provider = Provider::start(move |n, r| match first.lock().unwrap().as_ref() {
            Some(a) if n < 2 => Answer {
                status: a.status,
                headers: a.headers.clone(),
                body: a.body.clone(),
                delay: a.delay,
            },
            _ => stage_answer(r, 100, 10),
        });
        let mut prof = profile(&provider);
        p(&mut prof);
        let dir = tempfile::tempdir().unwrap();
        let layer = open(prof, dir.path());
        layer.call(&ctx(), request()).await.unwrap();
        let seen = provider.seen();
        seen.windows(2).map(|w| w[1].at - w[0].at).collect()
    }

    /// The waits gateways and providers ask for are kept: LiteLLM's
    /// `llm_provider-retry-after`, `retry-after-ms`, OpenAI's reset headers on a 429; a 429
    /// naming no wait backs off by the rate-limit schedule, not the 10 ms backoff.
    #[tokio::test]
    async fn the_service_waits_as_a_gateway_tells_it() {
        let limited = |headers: Vec<(&'static str, String)>| Answer {
            status: 429,
            headers,
            body: r#"{"error": {"message": "rate limited"}}"#.into(),
            delay: Duration::ZERO,
        };
        for (name, headers, at_least) in [
            (
                "llm_provider-retry-after",
                vec![("llm_provider-retry-after", "1".to_owned())],
                Duration::from_millis(1000),
            ),
            (
                "retry-after-ms",
                vec![("retry-after-ms", "700".to_owned())],
                Duration::from_millis(700),
            ),
            (
                "x-ratelimit-reset-requests",
                vec![("x-ratelimit-reset-requests", "0.6s".to_owned())],
                Duration::from_millis(600),
            ),
        ] {
            let gaps = gaps_after(limited(headers), |_| {}).await;
            eprintln!("{name}: gaps {gaps:?}");
            assert_eq!(gaps.len(), 2, "{name}");
            assert!(gaps.iter().all(|g| *g >= at_least), "{name}: {gaps:?}");
            assert!(gaps.iter().all(|g| *g < at_least * 3), "{name}: {gaps:?}");
        }
        let gaps = gaps_after(limited(vec![]), |p| p.retry.rate_limited_backoff_ms = 400).await;
        eprintln!("429 without a hint: gaps {gaps:?}");
        // Equal jitter: at least half of 400 ms, then of 800 ms.
        assert!(gaps[0] >= Duration::from_millis(200), "{gaps:?}");
        assert!(gaps[1] >= Duration::from_millis(400), "{gaps:?}");
    }
}

/// 32 episodes with budgets of their own take their first decisions at once on one
/// replica whose PostgreSQL pool holds 16 connections: every admission needs one
/// connection only, so all are answered, none after waiting out the pool's 10 s timeout.
#[tokio::test]
async fn budgeted_first_decisions_at_once_do_not_exhaust_the_pool() {
    let Some(url) = support::fresh_database("money_pool") else {
        return;
    };
    const EPISODES: usize = 32;
    let dir = tempfile::tempdir().unwrap();
    let provider = Provider::start(|_, req| stage_answer(req, PROMPT_TOKENS, COMPLETION_TOKENS));
    write_config(dir.path(), &provider.url, "daily_tokens = 10000000", "");
    let (grpc, http) = (free_port(), free_port());
    let data = dir.path().join("a");
    let server = spawn_with(
        dir.path(),
        grpc,
        http,
        &["--data-dir", data.to_str().unwrap(), "--database-url", &url],
    );
    let mut client = connect(grpc).await;
    let mut ids = Vec::new();
    for _ in 0..EPISODES {
        let ep = client
            .create_episode(authed(pb::CreateEpisodeRequest {
                instruction: "keep going".into(),
                rig: create_rig(),
                budget: Some(pb::Budget {
                    max_cost_usd: None,
                    max_tokens: Some(100_000),
                }),
                ..Default::default()
            }))
            .await
            .unwrap()
            .into_inner();
        ids.push(ep.id);
    }
    let started = Instant::now();
    let tasks: Vec<_> = ids
        .iter()
        .map(|id| {
            let (mut c, id) = (client.clone(), id.clone());
            tokio::spawn(async move {
                let t = Instant::now();
                let r = c.observe(authed(observation(&id, 0.0, 0))).await;
                (r.map(|_| ()), t.elapsed())
            })
        })
        .collect();
    let mut slowest = Duration::ZERO;
    for t in tasks {
        let (r, took) = t.await.unwrap();
        r.unwrap();
        slowest = slowest.max(took);
    }
    eprintln!(
        "pool: {EPISODES} budgeted first decisions in {:?}, the slowest {slowest:?}",
        started.elapsed()
    );
    assert!(slowest < Duration::from_secs(8), "waited {slowest:?}");
    drop(server);
}
