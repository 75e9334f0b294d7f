//! `decision/navigate_4x640x480`: one observation that triggers a whole navigate decision
//! (Language Action + Vision Action against a local zero-latency model server, projection,
//! planning, persistence), four 640×480 raw RGB-D views. The trace's own figure for server
//! time without the model calls is printed as a median after the run.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use criterion::{Criterion, criterion_group, criterion_main};
use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use lavira_server::config::Settings;
use lavira_server::server::RunningServer;
use std::time::{Duration, Instant};

const W: u32 = 640;
const H: u32 = 480;

async fn model_server() -> String {
    use axum::routing::post;
    let app = axum::Router::new().route(
        "/v1/chat/completions",
        post(|axum::Json(body): axum::Json<serde_json::Value>| async move {
            let content = if body["response_format"]["json_schema"]["name"] == "vision_action" {
                r#"{"bbox_2d": [450, 500, 550, 800], "description": "door", "decision": "NAVIGATE"}"#
            } else {
                r#"{"progress": "", "reasoning": "", "action": "navigate", "direction": "front"}"#
            };
            axum::Json(serde_json::json!({
                "choices": [{ "message": { "role": "assistant", "content": content } }],
                "usage": { "prompt_tokens": 1000, "completion_tokens": 50 }
            }))
        }),
    )
    // Four 640x480 JPEGs in base64 exceed axum's 2 MB default.
    .layer(axum::extract::DefaultBodyLimit::max(64 << 20));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    format!("http://{addr}/v1")
}

fn observation(id: &str) -> pb::ObserveRequest {
    let f = f64::from(W) / 2.0;
    let depth: Vec<u8> = (0..W * H)
        .flat_map(|i| {
            let v = (f64::from(i / W) + 0.5 - f64::from(H) / 2.0) / f;
            let d = if v > 0.0 { 0.88 / v } else { 0.0 };
            (if d <= 5.0 { d as f32 } else { 0.0 }).to_le_bytes()
        })
        .collect();
    // A textured image, so the JPEG encoder has real work.
    let rgb: Vec<u8> = (0..W * H * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    pb::ObserveRequest {
        episode_id: id.into(),
        pose: Some(pb::Pose {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        }),
        timestamp_s: 0.0,
        views: ["front", "left", "right", "back"]
            .iter()
            .map(|n| pb::ViewImages {
                name: (*n).into(),
                rgb: Some(pb::Image {
                    encoding: pb::ImageEncoding::Rgb8 as i32,
                    width: W,
                    height: H,
                    data: rgb.clone(),
                }),
                depth: Some(pb::Image {
                    encoding: pb::ImageEncoding::DepthF32 as i32,
                    width: W,
                    height: H,
                    data: depth.clone(),
                }),
            })
            .collect(),
        sequence: None,
    }
}

fn authed<T>(msg: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut()
        .insert("authorization", "Bearer dev-key".parse().unwrap());
    r
}

fn bench(c: &mut Criterion) {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = std::env::temp_dir().join(format!("lavira-bench-{}", std::process::id()));
    let (server, mut grpc) = rt.block_on(async {
        let url = model_server().await;
        let profiles: toml::Table =
            format!("[stub]\nbase_url = \"{url}\"\nmodel = \"stub\"\ncache = \"off\"\n")
                .parse()
                .unwrap();
        let stages: toml::Table = "language_action = \"stub\"\nvision_action = \"stub\"\n"
            .parse()
            .unwrap();
        let settings = Settings {
            grpc_addr: "127.0.0.1:0".parse().unwrap(),
            http_addr: "127.0.0.1:0".parse().unwrap(),
            data_dir: dir.clone(),
            profiles,
            stages,
            max_open_episodes_per_tenant: 100_000,
            ..Settings::default()
        };
        let server = RunningServer::start(settings).await.unwrap();
        let grpc = NavigationClient::connect(format!("http://{}", server.grpc_addr))
            .await
            .unwrap()
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        (server, grpc)
    });
    let mut server_ms = Vec::new();
    let mut group = c.benchmark_group("decision");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(20));
    group.bench_function("navigate_4x640x480", |b| {
        b.iter_custom(|iters| {
            rt.block_on(async {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    let ep = grpc
                        .create_episode(authed(pb::CreateEpisodeRequest {
                            instruction: "bench".into(),
                            ..Default::default()
                        }))
                        .await
                        .unwrap()
                        .into_inner();
                    let req = observation(&ep.id);
                    let t = Instant::now();
                    let r = grpc.observe(authed(req)).await.unwrap().into_inner();
                    total += t.elapsed();
                    let d = r.decision.expect("a decision");
                    assert_eq!(d.usage.len(), 2);
                    let details: serde_json::Value = serde_json::from_str(&d.details_json).unwrap();
                    server_ms.push(details["server_ms_excluding_models"].as_f64().unwrap());
                    grpc.end_episode(authed(pb::EndEpisodeRequest { id: ep.id }))
                        .await
                        .unwrap();
                }
                total
            })
        })
    });
    group.finish();
    server_ms.sort_by(f64::total_cmp);
    if !server_ms.is_empty() {
        println!(
            "decision server time excluding model calls: median {:.2} ms, p90 {:.2} ms over {} decisions",
            server_ms[server_ms.len() / 2],
            server_ms[server_ms.len() * 9 / 10],
            server_ms.len()
        );
    }
    rt.block_on(server.shutdown());
}

criterion_group!(benches, bench);
criterion_main!(benches);
