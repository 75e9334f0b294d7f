//! The observation path under real traffic, through the real server and tonic clients:
//! observations overlapping a slow decision, retries of an in-flight sequence, a restart
//! after both, a decision past its deadline, and many clients on one episode.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use crate::support;

use crate::support::observation;
use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use lavira_server::config::Settings;
use lavira_server::server::RunningServer;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tonic::Request;
use tonic::transport::Channel;

type Client = NavigationClient<Channel>;

fn temp_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("lavira-engine-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Model calls take `delay_ms` (changeable while the test runs).
fn settings(dir: &Path, delay_ms: Arc<AtomicU64>) -> Settings {
    let url =
        support::model_stub_delayed(move || Duration::from_millis(delay_ms.load(Ordering::SeqCst)));
    settings_for(dir, &url)
}

fn settings_for(dir: &Path, url: &str) -> Settings {
    let profiles: toml::Table = format!(
        "[stub]\nbase_url = \"{url}\"\nmodel = \"stub\"\ntimeout_s = 30\ncache = \"off\"\n"
    )
    .parse()
    .unwrap();
    let stages: toml::Table = "language_action = \"stub\"\nvision_action = \"stub\"\n"
        .parse()
        .unwrap();
    Settings {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: "127.0.0.1:0".parse().unwrap(),
        admin_addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.to_path_buf(),
        shutdown_grace_s: 5.0,
        profiles,
        stages,
        ..Settings::default()
    }
}

async fn connect(server: &RunningServer) -> Client {
    NavigationClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

fn authed<T>(msg: T) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", "Bearer dev-key".parse().unwrap());
    r
}

async fn create(c: &mut Client) -> String {
    c.create_episode(authed(pb::CreateEpisodeRequest {
        instruction: "walk to the armchair".into(),
        ..Default::default()
    }))
    .await
    .unwrap()
    .into_inner()
    .id
}

async fn observe(
    c: &mut Client,
    id: &str,
    x: f64,
    seq: u64,
) -> Result<pb::ObserveResponse, tonic::Status> {
    c.observe(authed(observation(id, x, Some(seq))))
        .await
        .map(|r| r.into_inner())
}

async fn episode(c: &mut Client, id: &str) -> pb::Episode {
    c.get_episode(authed(pb::GetEpisodeRequest {
        episode_id: id.into(),
    }))
    .await
    .unwrap()
    .into_inner()
}

async fn trace(c: &mut Client, id: &str) -> pb::Trace {
    c.get_trace(authed(pb::GetTraceRequest {
        episode_id: id.into(),
    }))
    .await
    .unwrap()
    .into_inner()
}

fn kind(r: &pb::ObserveResponse) -> pb::CommandKind {
    r.command.as_ref().unwrap().kind()
}

/// An observation arriving during a slow decision is answered HOLD under its own index;
/// the decision is kept; a retry of the deciding sequence waits for the decision's answer;
/// after a restart every sequence replays as answered and the episode goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn observations_and_retries_during_a_slow_decision_lose_nothing() {
    let dir = temp_dir();
    let delay = Arc::new(AtomicU64::new(1000));
    let server = RunningServer::start(settings(&dir, delay.clone()))
        .await
        .unwrap();
    let mut c = connect(&server).await;
    let id = create(&mut c).await;

    let (mut c1, mut c2, mut c3) = (c.clone(), c.clone(), c.clone());
    let (i1, i2, i3) = (id.clone(), id.clone(), id.clone());
    let first = tokio::spawn(async move { observe(&mut c1, &i1, 0.0, 0).await });
    tokio::time::sleep(Duration::from_millis(400)).await;
    let retry = tokio::spawn(async move { observe(&mut c2, &i2, 0.0, 0).await });
    let other = tokio::spawn(async move { observe(&mut c3, &i3, 0.0, 1).await });

    let other = other.await.unwrap().unwrap();
    assert_eq!(kind(&other), pb::CommandKind::Hold, "{other:?}");
    assert!(other.decision.is_none());
    let first = first.await.unwrap().unwrap();
    let retry = retry.await.unwrap().unwrap();
    let decision = first
        .decision
        .clone()
        .expect("the first observation decided");
    assert_eq!(decision.index, 0);
    assert_eq!(
        retry, first,
        "the retry got the decision's answer, not HOLD"
    );

    // The stored answers are the ones given.
    assert_eq!(observe(&mut c, &id, 9.0, 0).await.unwrap(), first);
    assert_eq!(observe(&mut c, &id, 9.0, 1).await.unwrap(), other);
    let ep = episode(&mut c, &id).await;
    assert_eq!((ep.observations, ep.decisions), (2, 1));
    assert_eq!(trace(&mut c, &id).await.decisions, vec![decision.clone()]);

    // A restart over the same data dir: the same answers, and the episode goes on.
    server.shutdown().await;
    delay.store(0, Ordering::SeqCst);
    let server = RunningServer::start(settings(&dir, delay.clone()))
        .await
        .unwrap();
    let mut c = connect(&server).await;
    assert_eq!(observe(&mut c, &id, 9.0, 0).await.unwrap(), first);
    assert_eq!(observe(&mut c, &id, 9.0, 1).await.unwrap(), other);
    let next = observe(&mut c, &id, 0.05, 2).await.unwrap();
    assert_eq!(kind(&next), pb::CommandKind::Move, "{next:?}");
    let ep = episode(&mut c, &id).await;
    assert_eq!((ep.observations, ep.decisions), (3, 1));
    assert_eq!(trace(&mut c, &id).await.decisions.len(), 1);
    server.shutdown().await;
}

/// A decision past `decision_timeout_s` fails cleanly: a retryable error, nothing of it in
/// the episode (no target: the next observation decides anew), and the retry succeeds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_decision_past_its_deadline_leaves_the_episode_as_before() {
    let dir = temp_dir();
    let delay = Arc::new(AtomicU64::new(3000));
    let mut s = settings(&dir, delay.clone());
    s.decision_timeout_s = 0.5;
    let server = RunningServer::start(s).await.unwrap();
    let mut c = connect(&server).await;
    let id = create(&mut c).await;

    let started = Instant::now();
    let err = observe(&mut c, &id, 0.0, 0).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unavailable, "{err:?}");
    assert!(err.message().contains("decision_timeout_s"), "{err:?}");
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "failed at the deadline"
    );
    let ep = episode(&mut c, &id).await;
    assert_eq!(ep.decisions, 0);
    assert!(trace(&mut c, &id).await.decisions.is_empty());

    // The same observation again, with the models fast now: it decides.
    delay.store(0, Ordering::SeqCst);
    let r = observe(&mut c, &id, 0.0, 0).await.unwrap();
    assert_eq!(r.decision.as_ref().map(|d| d.index), Some(0), "{r:?}");
    assert_eq!(episode(&mut c, &id).await.decisions, 1);
    server.shutdown().await;
}

/// Eight clients send overlapping observations of one episode for a while: every call
/// is answered, the stored rows replay exactly the answers given, and the decision count
/// equals the trace.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_clients_on_one_episode_stay_consistent() {
    let dir = temp_dir();
    let delay = Arc::new(AtomicU64::new(60));
    let mut s = settings(&dir, delay);
    s.episode_defaults.max_decisions = 10_000;
    s.episode_defaults.max_steps = 100_000;
    // Eight at once on one episode, on purpose: past the default of four in flight.
    s.limits.max_observations_in_flight_per_episode = 8;
    let server = RunningServer::start(s).await.unwrap();
    let mut c = connect(&server).await;
    let id = create(&mut c).await;
    let until = Instant::now() + Duration::from_secs(10);
    let mut tasks = Vec::new();
    for k in 0..8u64 {
        let (mut c, id) = (c.clone(), id.clone());
        tasks.push(tokio::spawn(async move {
            let mut answers = Vec::new();
            let mut i = 0u64;
            while Instant::now() < until {
                let seq = k * 1_000_000 + i;
                // Small moves around the start so the episode keeps deciding and moving.
                let x = ((k + i) % 5) as f64 * 0.05;
                let r = observe(&mut c, &id, x, seq).await;
                answers.push((seq, r));
                i += 1;
            }
            answers
        }));
    }
    let mut answered: HashMap<u64, pb::ObserveResponse> = HashMap::new();
    for t in tasks {
        for (seq, r) in t.await.unwrap() {
            let r = r.unwrap_or_else(|e| panic!("sequence {seq}: {e:?}"));
            answered.insert(seq, r);
        }
    }
    assert!(answered.len() >= 16, "only {} answers", answered.len());
    let decided = answered.values().filter(|r| r.decision.is_some()).count();
    assert!(decided >= 1, "no decision in {} answers", answered.len());
    let ep = episode(&mut c, &id).await;
    let t = trace(&mut c, &id).await;
    assert_eq!(ep.decisions as usize, t.decisions.len());
    assert_eq!(ep.decisions as usize, decided);
    assert_eq!(ep.observations as usize, answered.len());
    for (i, d) in t.decisions.iter().enumerate() {
        assert_eq!(d.index as usize, i, "decision indices in order");
    }
    // Every stored row replays the answer that was given for its sequence.
    for (seq, r) in &answered {
        assert_eq!(
            &observe(&mut c, &id, 0.0, *seq).await.unwrap(),
            r,
            "sequence {seq}"
        );
    }
    server.shutdown().await;
}

/// Shutdown in phases: not ready and NOT_SERVING first, new observations and open Drive
/// streams answered UNAVAILABLE, while the decision in flight finishes and is kept.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_before_it_stops() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = temp_dir();
    let delay = Arc::new(AtomicU64::new(1500));
    let mut s = settings(&dir, delay.clone());
    s.shutdown_drain_s = 1.0;
    let server = RunningServer::start(s).await.unwrap();
    let http = format!("http://{}", server.http_addr);
    let channel = Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut c = connect(&server).await;
    let id = create(&mut c).await;
    let idle = create(&mut c).await;

    // A Drive stream on the idle episode, one observation answered.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut drive = c
        .drive(authed(tokio_stream::wrappers::ReceiverStream::new(rx)))
        .await
        .unwrap()
        .into_inner();
    delay.store(0, Ordering::SeqCst);
    tx.send(observation(&idle, 0.0, Some(0))).await.unwrap();
    drive.message().await.unwrap().unwrap();
    delay.store(1500, Ordering::SeqCst);

    let mut c1 = c.clone();
    let i1 = id.clone();
    let in_flight = tokio::spawn(async move { observe(&mut c1, &i1, 0.0, 0).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stopping = tokio::spawn(server.shutdown());
    tokio::time::sleep(Duration::from_millis(200)).await;

    let ready = reqwest::get(format!("{http}/readyz")).await.unwrap();
    assert_eq!(ready.status(), 503);
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(status, ServingStatus::NotServing as i32);
    let refused = observe(&mut c, &idle, 0.1, 1).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused:?}");
    let ended = drive.message().await.unwrap_err();
    assert_eq!(ended.code(), tonic::Code::Unavailable, "{ended:?}");

    let decided = in_flight.await.unwrap().unwrap();
    assert!(decided.decision.is_some(), "{decided:?}");
    stopping.await.unwrap();

    // The decision was committed before the server went.
    delay.store(0, Ordering::SeqCst);
    let server = RunningServer::start(settings(&dir, delay)).await.unwrap();
    let mut c = connect(&server).await;
    assert_eq!(episode(&mut c, &id).await.decisions, 1);
    assert_eq!(observe(&mut c, &id, 9.0, 0).await.unwrap(), decided);
    server.shutdown().await;
}

/// An ended episode leaves memory at once; an idle one after `episode_idle_s`, and comes
/// back from the store on its next call as it was.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ended_and_idle_episodes_leave_memory_and_come_back() {
    let dir = temp_dir();
    let mut s = settings(&dir, Arc::new(AtomicU64::new(0)));
    s.episode_idle_s = 1.0;
    let server = RunningServer::start(s).await.unwrap();
    let mut c = connect(&server).await;
    // With budgets of their own, so the model layer keeps an account per episode.
    let create = || {
        let mut c = c.clone();
        async move {
            c.create_episode(authed(pb::CreateEpisodeRequest {
                instruction: "walk to the armchair".into(),
                budget: Some(pb::Budget {
                    max_tokens: Some(1_000_000),
                    ..Default::default()
                }),
                ..Default::default()
            }))
            .await
            .unwrap()
            .into_inner()
            .id
        }
    };
    let a = create().await;
    let b = create().await;
    assert_eq!(server.core.live_episodes(), 2);
    observe(&mut c, &a, 0.0, 0).await.unwrap();
    let first_b = observe(&mut c, &b, 0.0, 0).await.unwrap();
    c.end_episode(authed(pb::EndEpisodeRequest {
        episode_id: a.clone(),
    }))
    .await
    .unwrap();
    assert_eq!(
        server.core.live_episodes(),
        1,
        "the ended episode left at once"
    );
    assert_eq!(
        episode(&mut c, &a).await.status,
        pb::EpisodeStatus::Ended as i32
    );
    assert_eq!(
        server.core.live_episodes(),
        1,
        "reading it does not load it"
    );

    let deadline = Instant::now() + Duration::from_secs(10);
    while server.core.live_episodes() > 0 {
        assert!(
            Instant::now() < deadline,
            "the idle episode was not evicted"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(server.core.models.budget_accounts(), 0);
    // Back on its next observation, with its decision and target.
    let next = observe(&mut c, &b, 0.05, 1).await.unwrap();
    assert_eq!(kind(&next), pb::CommandKind::Move, "{next:?}");
    assert!(next.decision.is_none(), "the target survived the eviction");
    assert_eq!(server.core.live_episodes(), 1);
    assert_eq!(observe(&mut c, &b, 0.0, 0).await.unwrap(), first_b);
    let ep = episode(&mut c, &b).await;
    assert_eq!((ep.observations, ep.decisions), (2, 1));
    server.shutdown().await;
}

/// Out-of-range usage windows are refused with the field named, on both transports (they
/// overflowed the time arithmetic and killed the connection).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn usage_windows_out_of_range_are_invalid_arguments() {
    let dir = temp_dir();
    let server = RunningServer::start(settings(&dir, Arc::new(AtomicU64::new(0))))
        .await
        .unwrap();
    let mut c = connect(&server).await;
    for (since_unix_s, until_unix_s, field) in [
        (1e19, 0.0, "since_unix_s"),
        (0.0, 1e19, "until_unix_s"),
        (-1.0, 0.0, "since_unix_s"),
    ] {
        let err = c
            .get_usage(authed(pb::GetUsageRequest {
                since_unix_s,
                until_unix_s,
                ..Default::default()
            }))
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err:?}");
        assert!(err.message().starts_with(field), "{err:?}");
    }
    let resp = reqwest::Client::new()
        .get(format!(
            "http://{}/v1/usage?since_unix_s=1e19",
            server.http_addr
        ))
        .header("authorization", "Bearer dev-key")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 400);
    let body: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["field"], "since_unix_s", "{body}");
    // The server is still there.
    assert!(
        c.get_usage(authed(pb::GetUsageRequest::default()))
            .await
            .is_ok()
    );
    server.shutdown().await;
}

/// A core (no listeners) over a store taking `write_delay` per write, with `settings`.
fn core_with_slow_store(
    dir: &Path,
    settings: Settings,
    write_delay: Duration,
) -> (
    Arc<lavira_server::service::Core>,
    prometheus_client::registry::Registry,
) {
    use lavira_server::store::sqlite::SqliteStore;
    let settings = Arc::new(settings);
    let mut store =
        support::HookedStore::new(SqliteStore::open(&dir.join("episodes.sqlite3")).unwrap());
    store.write_delay = write_delay;
    let mut registry = prometheus_client::registry::Registry::default();
    let metrics = Arc::new(lavira_server::service::ServiceMetrics::register(
        &mut registry,
    ));
    let mut models_table = toml::Table::new();
    models_table.insert(
        "profiles".into(),
        toml::Value::Table(settings.profiles.clone()),
    );
    models_table.insert("stages".into(), toml::Value::Table(settings.stages.clone()));
    let models = lavira_server::model::ModelLayer::open(
        lavira_server::model::ModelsConfig::from_toml_table(&models_table).unwrap(),
        dir,
        &mut registry,
    )
    .unwrap();
    let tenants =
        lavira_server::tenants::TenantRegistry::from_settings(&settings, &|_| None).unwrap();
    let core = Arc::new(lavira_server::service::Core::new(
        settings.clone(),
        Arc::new(tenants),
        Arc::new(store),
        metrics,
        models,
        Arc::new(lavira_server::prompts::Prompts::load(None).unwrap()),
    ));
    (core, registry)
}

/// A store that takes 200 ms per write holds up neither `/healthz` nor another episode's
/// observations beyond 50 ms, on a two-worker runtime.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_store_blocks_no_async_worker() {
    let dir = temp_dir();
    let url = support::model_stub();
    let mut settings = settings_for(&dir, &url);
    // Six overlapping observations of one episode, on purpose.
    settings.limits.max_observations_in_flight_per_episode = 8;
    let (core, registry) = core_with_slow_store(&dir, settings, Duration::from_millis(200));
    let router = lavira_server::transport::http::router(
        lavira_server::transport::http::HttpState {
            core: core.clone(),
            registry: Arc::new(registry),
        },
        64 << 20,
        512,
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, router).await });
    let tenant = core.authenticate(Some("Bearer dev-key"), None).unwrap();
    let create = || pb::CreateEpisodeRequest {
        instruction: "walk to the armchair".into(),
        ..Default::default()
    };
    let a = core.create_episode(&tenant, create()).await.unwrap().id;
    let b = core.create_episode(&tenant, create()).await.unwrap().id;
    core.observe(&tenant, observation(&b, 0.0, Some(0)))
        .await
        .unwrap();
    // B alone: one follow-path observation (one 200 ms write).
    let t = Instant::now();
    core.observe(&tenant, observation(&b, 0.02, Some(1)))
        .await
        .unwrap();
    let alone = t.elapsed();

    // A busy: six overlapping observations, each with its 200 ms write.
    let busy: Vec<_> = (0..6u64)
        .map(|i| {
            let (core, tenant, a) = (core.clone(), tenant.clone(), a.clone());
            tokio::spawn(async move {
                core.observe(&tenant, observation(&a, 0.01 * i as f64, Some(i)))
                    .await
                    .unwrap()
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let http = reqwest::Client::new();
    let mut worst_health = Duration::ZERO;
    for _ in 0..20 {
        let t = Instant::now();
        let r = http
            .get(format!("http://{addr}/healthz"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        worst_health = worst_health.max(t.elapsed());
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let t = Instant::now();
    core.observe(&tenant, observation(&b, 0.04, Some(2)))
        .await
        .unwrap();
    let beside = t.elapsed();
    for t in busy {
        t.await.unwrap();
    }
    assert!(
        worst_health < Duration::from_millis(50),
        "/healthz took {worst_health:?} beside the slow writes"
    );
    assert!(
        beside < alone + Duration::from_millis(50),
        "B's observation took {beside:?} beside A, {alone:?} alone"
    );
}

/// A tenant budget that a decision's reservation does not fit refuses the observation
/// RESOURCE_EXHAUSTED and leaves the episode ACTIVE (the same observation goes through
/// once the budget allows); the episode's own budget running out ends the episode FAILED.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_episodes_own_budget_fails_the_episode() {
    use lavira_server::model::{BudgetLimits, TenantBudget};
    let dir = temp_dir();
    let server = RunningServer::start(settings(&dir, Arc::new(AtomicU64::new(0))))
        .await
        .unwrap();
    let mut c = connect(&server).await;
    let tight = |tokens| TenantBudget {
        total: BudgetLimits {
            usd: None,
            tokens: Some(tokens),
        },
        ..Default::default()
    };
    server.core.models.set_tenant_budget("dev", tight(10));
    let id = create(&mut c).await;
    let err = observe(&mut c, &id, 0.0, 0).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("tenant \"dev\""), "{err:?}");
    assert_eq!(
        episode(&mut c, &id).await.status,
        pb::EpisodeStatus::Active as i32
    );
    server
        .core
        .models
        .set_tenant_budget("dev", tight(10_000_000));
    let ok = observe(&mut c, &id, 0.0, 0).await.unwrap();
    assert!(ok.decision.is_some(), "{ok:?}");

    let own = c
        .create_episode(authed(pb::CreateEpisodeRequest {
            instruction: "walk to the armchair".into(),
            budget: Some(pb::Budget {
                max_tokens: Some(10),
                ..Default::default()
            }),
            ..Default::default()
        }))
        .await
        .unwrap()
        .into_inner()
        .id;
    let err = observe(&mut c, &own, 0.0, 0).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("episode"), "{err:?}");
    assert_eq!(
        episode(&mut c, &own).await.status,
        pb::EpisodeStatus::Failed as i32
    );
    server.shutdown().await;
}

/// While one observation's decision is in flight (a slow model) and each commit takes
/// 400 ms under the episode's lock (a slow store), ten more observations of the episode
/// sent at once: `max_observations_in_flight_per_episode` (four, the deciding one
/// included) are taken, the other seven are refused RESOURCE_EXHAUSTED at once instead of
/// waiting with their bodies; another episode is unaffected.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn observations_past_the_per_episode_bound_are_refused() {
    let dir = temp_dir();
    let url = support::model_stub_delayed(|| Duration::from_millis(3000));
    // A refusal that waited behind even one commit would take this long; one that did not
    // is far quicker, however loaded the machine.
    let commit = Duration::from_millis(400);
    let (core, _registry) = core_with_slow_store(&dir, settings_for(&dir, &url), commit);
    let tenant = core.authenticate(Some("Bearer dev-key"), None).unwrap();
    let create = || pb::CreateEpisodeRequest {
        instruction: "walk to the armchair".into(),
        ..Default::default()
    };
    let id = core.create_episode(&tenant, create()).await.unwrap().id;
    let other = core.create_episode(&tenant, create()).await.unwrap().id;
    let deciding = {
        let (core, tenant, id) = (core.clone(), tenant.clone(), id.clone());
        tokio::spawn(async move { core.observe(&tenant, observation(&id, 0.0, Some(0))).await })
    };
    tokio::time::sleep(commit + Duration::from_millis(150)).await;
    let started = Instant::now();
    let burst: Vec<_> = (1..=10u64)
        .map(|seq| {
            let (core, tenant, id) = (core.clone(), tenant.clone(), id.clone());
            tokio::spawn(async move {
                let r = core
                    .observe(&tenant, observation(&id, 0.0, Some(seq)))
                    .await;
                (r, started.elapsed())
            })
        })
        .collect();
    let (mut answered, mut refused) = (0, 0);
    let mut slowest_refusal = Duration::ZERO;
    for t in burst {
        match t.await.unwrap() {
            (Ok(r), _) => {
                assert_eq!(kind(&r), pb::CommandKind::Hold, "{r:?}");
                answered += 1;
            }
            (Err(e), took) => {
                assert!(
                    matches!(e, lavira_server::error::ServiceError::ResourceExhausted(_)),
                    "{e:?}"
                );
                assert!(e.to_string().contains("in flight"), "{e}");
                slowest_refusal = slowest_refusal.max(took);
                refused += 1;
            }
        }
    }
    eprintln!(
        "burst of 10 beside a decision: {answered} answered HOLD, {refused} refused, \
         the slowest refusal after {slowest_refusal:?}"
    );
    assert_eq!((answered, refused), (3, 7));
    assert!(slowest_refusal < commit, "{slowest_refusal:?}");
    // The decision answers; the episode and its neighbour go on.
    let decided = deciding.await.unwrap().unwrap();
    assert!(decided.decision.is_some(), "{decided:?}");
    core.observe(&tenant, observation(&other, 0.0, Some(0)))
        .await
        .unwrap();
    core.observe(&tenant, observation(&id, 0.0, Some(11)))
        .await
        .unwrap();
}
