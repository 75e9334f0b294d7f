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
    pub stage: String,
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
    seen: Arc<Mutex<Vec<Seen>>>,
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
                            stage: body["response_format"]["json_schema"]["name"]
                                .as_str()
                                .unwrap_or_default()
                                .to_owned(),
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
        .err()
        .expect("the decision fails");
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
