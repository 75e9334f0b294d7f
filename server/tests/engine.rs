//! The observation path under real traffic, through the real server and tonic clients:
//! observations overlapping a slow decision, retries of an in-flight sequence, a restart
//! after both, a decision past its deadline, and many clients on one episode.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use lavira_server::config::Settings;
use lavira_server::server::RunningServer;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use support::observation;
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

async fn observe(c: &mut Client, id: &str, x: f64, seq: u64) -> Result<pb::ObserveResponse, tonic::Status> {
    c.observe(authed(observation(id, x, Some(seq))))
        .await
        .map(|r| r.into_inner())
}

async fn episode(c: &mut Client, id: &str) -> pb::Episode {
    c.get_episode(authed(pb::GetEpisodeRequest { id: id.into() }))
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
    let server = RunningServer::start(settings(&dir, delay.clone())).await.unwrap();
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
    let decision = first.decision.clone().expect("the first observation decided");
    assert_eq!(decision.index, 0);
    assert_eq!(retry, first, "the retry got the decision's answer, not HOLD");

    // The stored answers are the ones given.
    assert_eq!(observe(&mut c, &id, 9.0, 0).await.unwrap(), first);
    assert_eq!(observe(&mut c, &id, 9.0, 1).await.unwrap(), other);
    let ep = episode(&mut c, &id).await;
    assert_eq!((ep.observations, ep.decisions), (2, 1));
    assert_eq!(trace(&mut c, &id).await.decisions, vec![decision.clone()]);

    // A restart over the same data dir: the same answers, and the episode goes on.
    server.shutdown().await;
    delay.store(0, Ordering::SeqCst);
    let server = RunningServer::start(settings(&dir, delay.clone())).await.unwrap();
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
    assert!(started.elapsed() < Duration::from_secs(3), "failed at the deadline");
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
        assert_eq!(&observe(&mut c, &id, 0.0, *seq).await.unwrap(), r, "sequence {seq}");
    }
    server.shutdown().await;
}
