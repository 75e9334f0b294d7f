//! `lavira eval` accounts every episode: behind a provider that starts failing part-way, the
//! errored episodes' usage is read from the server and they are ended, so the report's
//! totals are the ledger's.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use lavira_client::NavClient;
use lavira_proto::v1 as pb;
use lavira_server::server::RunningServer;
use lavira_sim::EpisodeConfig;
use lavira_sim::eval::{self, EvalConfig};
use lavira_sim::oracle::{OracleNoise, OracleServer};

use crate::simulated_episodes::{settings, temp_dir};

/// The oracle behind a proxy that forwards its first `good` requests and refuses the rest
/// (HTTP 400: the decision fails at once, the episode's drive ends with an error).
async fn failing_after(oracle_url: String, good: usize) -> String {
    use axum::routing::post;
    let seen = Arc::new(AtomicUsize::new(0));
    let http = reqwest::Client::new();
    let app = axum::Router::new().route(
        "/v1/chat/completions",
        post(move |body: axum::body::Bytes| {
            let (seen, http, url) = (seen.clone(), http.clone(), oracle_url.clone());
            async move {
                if seen.fetch_add(1, Ordering::SeqCst) >= good {
                    return (
                        axum::http::StatusCode::BAD_REQUEST,
                        r#"{"error": {"message": "the model is gone"}}"#.to_owned(),
                    );
                }
                let r = http
                    .post(format!("{url}/chat/completions"))
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await
                    .unwrap();
                let status = axum::http::StatusCode::from_u16(r.status().as_u16()).unwrap();
                (status, r.text().await.unwrap())
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    format!("http://{addr}/v1")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn errored_episodes_are_accounted_and_ended() {
    let dir = temp_dir("accounting");
    let oracle = OracleServer::bind(
        SocketAddr::from(([127, 0, 0, 1], 0)),
        eval::oracle_config(&OracleNoise::default()),
    )
    .await
    .unwrap();
    // Enough for the first decisions of the episodes, not for the episodes.
    let proxy = failing_after(oracle.base_url(), 7).await;
    let server = RunningServer::start(settings(&dir, &proxy)).await.unwrap();
    let client = NavClient::connect(&format!("http://{}", server.grpc_addr), Some("dev-key"))
        .await
        .unwrap();
    let cfg = EvalConfig {
        episodes: 3,
        concurrency: 3,
        seed: 21,
        repeats: 1,
        width: 320,
        height: 240,
        episode: EpisodeConfig {
            min_geodesic_m: 4.0,
            max_geodesic_m: 8.0,
            ..EpisodeConfig::default()
        },
        ..EvalConfig::default()
    };
    let handle = oracle.handle();
    let report = eval::run_eval(&client, Some(&handle), &cfg, &|_, _, _| {}, None).await;
    let errored: Vec<_> = report
        .episodes
        .iter()
        .filter(|e| e.error.is_some())
        .collect();
    assert!(!errored.is_empty(), "the provider failed part-way");
    for e in &report.episodes {
        let got = client.get_episode(&e.episode_id).await.unwrap();
        assert_ne!(
            got.status,
            pb::EpisodeStatus::Active as i32,
            "{} left open ({:?})",
            e.episode_id,
            e.error
        );
    }
    assert!(
        errored.iter().any(|e| e.calls > 0),
        "an errored episode's calls are counted: {errored:?}",
        errored = errored
            .iter()
            .map(|e| (&e.episode_id, e.calls, &e.error))
            .collect::<Vec<_>>()
    );
    let ledger = client.usage(None).await.unwrap().totals.unwrap();
    let t = &report.aggregate.totals;
    eprintln!(
        "report: {} calls, {} + {} tokens, ${:.4}; ledger: {} calls, {} + {} tokens, ${:.4}",
        t.calls,
        t.input_tokens,
        t.output_tokens,
        t.cost_usd,
        ledger.calls,
        ledger.input_tokens,
        ledger.output_tokens,
        ledger.cost_usd
    );
    assert_eq!(t.calls, ledger.calls);
    assert_eq!(t.input_tokens, ledger.input_tokens);
    assert_eq!(t.output_tokens, ledger.output_tokens);
    assert!((t.cost_usd - ledger.cost_usd).abs() < 1e-9);
    server.shutdown().await;
    oracle.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);
}
