//! Several replicas on one PostgreSQL database (`database_url`): real server processes, real
//! gRPC clients, a fresh database each (skipped with a message when
//! `LAVIRA_TEST_DATABASE_URL` is unset). Any replica serves any episode: observations
//! alternating between replicas, arriving at both at once, and a replica killed mid-episode.
#![cfg(unix)]

use crate::sigkill::{
    Server, authed, connect, create_episode, observation, spawn_with, write_config,
};
use crate::support::{self, free_port};
use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

type Client = NavigationClient<tonic::transport::Channel>;

struct Replica {
    server: Server,
    client: Client,
}

async fn replica(dir: &std::path::Path, name: &str, url: &str) -> Replica {
    let (grpc, http) = (free_port(), free_port());
    let data = dir.join(name);
    let server = spawn_with(
        dir,
        grpc,
        http,
        &["--database-url", url, "--data-dir", data.to_str().unwrap()],
    );
    let client = connect(grpc).await;
    Replica { server, client }
}

/// `dir/config.toml` with both stages on the stub at `model_url`, its answers not cached
/// (episodes with identical requests each ask the model), then `extra` TOML.
fn write_uncached_config(dir: &std::path::Path, model_url: &str, extra: &str) {
    std::fs::write(
        dir.join("config.toml"),
        format!(
            "[profiles.stub]\nbase_url = \"{model_url}\"\nmodel = \"stub\"\ncache = \"off\"\n\
             [stages]\nlanguage_action = \"stub\"\nvision_action = \"stub\"\n{extra}"
        ),
    )
    .unwrap();
}

async fn get(client: &mut Client, id: &str) -> pb::Episode {
    client
        .get_episode(authed(pb::GetEpisodeRequest {
            episode_id: id.into(),
        }))
        .await
        .unwrap()
        .into_inner()
}

/// The observation indices the database holds for `episode`, in order.
fn stored_indices(url: &str, episode: &str) -> Vec<i64> {
    support::query(
        url,
        &format!("SELECT idx FROM observations WHERE episode_id = '{episode}' ORDER BY idx"),
    )
    .iter()
    .map(|r| r.get(0))
    .collect()
}

#[tokio::test]
async fn observations_alternating_and_simultaneous_across_two_replicas_serialise() {
    let Some(url) = support::fresh_database("replicas_alternate") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    write_config(dir.path(), &support::model_stub(), "");
    let mut a = replica(dir.path(), "a", &url).await;
    let mut b = replica(dir.path(), "b", &url).await;
    let ep = create_episode(&mut a.client).await;

    // One client, alternating per observation.
    let mut answers = Vec::new();
    for seq in 0..10u64 {
        let client = if seq % 2 == 0 {
            &mut a.client
        } else {
            &mut b.client
        };
        let answer = client
            .observe(authed(observation(&ep.id, seq as f64 * 0.25, seq)))
            .await
            .unwrap_or_else(|e| panic!("observation {seq}: {e}"))
            .into_inner();
        assert_eq!(answer.status, pb::EpisodeStatus::Active as i32);
        answers.push(answer);
    }
    // The same observations on one replica (SQLite) give the same episode: the replicas
    // served one runtime, moved on in order.
    let grpc = free_port();
    let single_dir = dir.path().join("single");
    let single = spawn_with(
        dir.path(),
        grpc,
        free_port(),
        &["--data-dir", single_dir.to_str().unwrap()],
    );
    let mut one = connect(grpc).await;
    let reference = create_episode(&mut one).await;
    for (seq, answer) in answers.iter().enumerate() {
        let expected = one
            .observe(authed(observation(
                &reference.id,
                seq as f64 * 0.25,
                seq as u64,
            )))
            .await
            .unwrap()
            .into_inner();
        let what =
            |r: &pb::ObserveResponse| (r.command.clone(), r.step, r.status, r.decision.is_some());
        assert_eq!(what(answer), what(&expected), "observation {seq}");
    }
    drop(single);
    let decided = answers.iter().filter(|a| a.decision.is_some()).count() as u32;
    assert!(
        answers[0].decision.is_some(),
        "the first observation decides"
    );
    for client in [&mut a.client, &mut b.client] {
        let got = get(client, &ep.id).await;
        assert_eq!((got.observations, got.decisions), (10, decided));
        assert!((got.path_length_m - 2.25).abs() < 1e-9, "{got:?}");
    }
    // A retry answered by B was sent to A first: replayed from the store across replicas.
    let replay = a
        .client
        .observe(authed(observation(&ep.id, 0.75, 3)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(replay, answers[3]);

    // Observations arriving at both replicas at once take turns: every one answered is
    // stored under an index of its own, none lost, none twice.
    let mut answered = 0;
    for k in 0..6u64 {
        let (seq_a, seq_b) = (10 + 2 * k, 11 + 2 * k);
        let mut obs_a = observation(&ep.id, 2.5, seq_a);
        let mut obs_b = observation(&ep.id, 2.5, seq_b);
        obs_a.timestamp_s = 100.0 + k as f64;
        obs_b.timestamp_s = 100.0 + k as f64;
        let (mut ca, mut cb) = (a.client.clone(), b.client.clone());
        let (ra, rb) = tokio::join!(ca.observe(authed(obs_a)), cb.observe(authed(obs_b)));
        for r in [ra, rb] {
            match r {
                Ok(_) => answered += 1,
                // Only a retryable refusal (the other replica held the lease too long).
                Err(e) => assert_eq!(e.code(), tonic::Code::Unavailable, "{e}"),
            }
        }
    }
    assert!(
        answered >= 10,
        "only {answered} of 12 simultaneous observations answered"
    );
    let n = 10 + answered;
    assert_eq!(
        stored_indices(&url, &ep.id),
        (0..n as i64).collect::<Vec<_>>()
    );
    assert_eq!(get(&mut b.client, &ep.id).await.observations, n as u32);
    drop((a.server, b.server));
}

#[tokio::test]
async fn a_replica_killed_mid_episode_leaves_the_episode_to_the_other() {
    let Some(url) = support::fresh_database("replicas_sigkill") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let delay_ms = Arc::new(AtomicU64::new(0));
    let d = delay_ms.clone();
    let stub = support::model_stub_delayed(move || Duration::from_millis(d.load(Ordering::SeqCst)));
    // Uncached: the second episode's decision must ask the (slow) model.
    write_uncached_config(dir.path(), &stub, "");
    let mut a = replica(dir.path(), "a", &url).await;
    let mut b = replica(dir.path(), "b", &url).await;

    // Killed between observations: the other replica goes on from every acknowledged one.
    let ep = create_episode(&mut a.client).await;
    for seq in 0..6u64 {
        let client = if seq % 2 == 0 {
            &mut a.client
        } else {
            &mut b.client
        };
        client
            .observe(authed(observation(&ep.id, seq as f64 * 0.25, seq)))
            .await
            .unwrap();
    }
    a.server.0.kill().unwrap();
    a.server.0.wait().unwrap();
    for seq in 6..9u64 {
        let next = b
            .client
            .observe(authed(observation(&ep.id, seq as f64 * 0.25, seq)))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(next.status, pb::EpisodeStatus::Active as i32);
    }
    assert_eq!(get(&mut b.client, &ep.id).await.observations, 9);
    assert_eq!(stored_indices(&url, &ep.id), (0..9).collect::<Vec<_>>());

    // Killed during a decision, holding the episode's lease: the other replica waits for
    // the lease to run out, then serves the observation again from the committed state.
    let ep2 = create_episode(&mut b.client).await;
    let mut a2 = replica(dir.path(), "a2", &url).await;
    delay_ms.store(3000, Ordering::SeqCst);
    let mut in_flight = a2.client.clone();
    let id = ep2.id.clone();
    let lost =
        tokio::spawn(async move { in_flight.observe(authed(observation(&id, 0.0, 0))).await });
    tokio::time::sleep(Duration::from_millis(800)).await;
    a2.server.0.kill().unwrap();
    a2.server.0.wait().unwrap();
    assert!(lost.await.unwrap().is_err(), "never acknowledged");
    delay_ms.store(0, Ordering::SeqCst);
    let started = Instant::now();
    let answer = b
        .client
        .observe(authed(observation(&ep2.id, 0.0, 0)))
        .await
        .unwrap()
        .into_inner();
    assert!(answer.decision.is_some());
    assert!(
        started.elapsed() < Duration::from_secs(15),
        "waited {:?}",
        started.elapsed()
    );
    let got = get(&mut b.client, &ep2.id).await;
    assert_eq!((got.observations, got.decisions), (1, 1));
    drop(b.server);
}

/// A model answer one replica paid for is a hit on the other: the second replica's memory
/// misses, the shared table has it.
#[tokio::test]
async fn a_model_answer_cached_by_one_replica_is_a_hit_on_the_other() {
    let Some(url) = support::fresh_database("replicas_cache") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let calls = Arc::new(AtomicU64::new(0));
    let c = calls.clone();
    write_config(
        dir.path(),
        &support::model_stub_calling(move || {
            c.fetch_add(1, Ordering::SeqCst);
        }),
        "",
    );
    let mut a = replica(dir.path(), "a", &url).await;
    let mut b = replica(dir.path(), "b", &url).await;
    let first = create_episode(&mut a.client).await;
    let paid = a
        .client
        .observe(authed(observation(&first.id, 0.0, 0)))
        .await
        .unwrap()
        .into_inner();
    let paid_calls = calls.load(Ordering::SeqCst);
    assert_eq!(paid_calls, 2, "planner and grounding");
    assert!(paid.decision.unwrap().usage.iter().all(|u| !u.cache_hit));
    // A's cache rows are written without the call waiting for them.
    let deadline = Instant::now() + Duration::from_secs(10);
    while support::query(&url, "SELECT key FROM model_cache").len() < 2 {
        assert!(
            Instant::now() < deadline,
            "A's answers never reached the table"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The same requests from another episode, on B.
    let second = create_episode(&mut b.client).await;
    let hit = b
        .client
        .observe(authed(observation(&second.id, 0.0, 0)))
        .await
        .unwrap()
        .into_inner();
    let usage = hit.decision.unwrap().usage;
    assert_eq!(usage.len(), 2);
    assert!(usage.iter().all(|u| u.cache_hit), "{usage:?}");
    assert_eq!(calls.load(Ordering::SeqCst), paid_calls, "B asked nobody");
    drop((a.server, b.server));
}

// The tenant budget across two replicas: `money::whole_decisions_under_a_token_budget_on_two_postgres_replicas`.
