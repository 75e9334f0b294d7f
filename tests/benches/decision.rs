//! `decision/navigate_4x640x480`: one observation that triggers a whole navigate decision
//! (Language Action + Vision Action against a local zero-latency model server, projection,
//! planning, persistence), four 640×480 raw RGB-D views rendered by the built-in simulator.
//! `decision/navigate_4x640x480_jpeg`: the same with the RGB uploaded as JPEG (depth raw).
//!
//! The trace's own figure for server time without the model calls is printed as a median
//! after the run: the decision's wall time minus the time spent waiting on the provider's
//! HTTP answers. Building and encoding the request bodies is our work and counts.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use criterion::{Criterion, criterion_group, criterion_main};
use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use lavira_server::config::Settings;
use lavira_server::server::RunningServer;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// The largest request body the stand-in model received.
static BODY_BYTES: AtomicUsize = AtomicUsize::new(0);

const W: u32 = 640;
const H: u32 = 480;

async fn model_server() -> String {
    use axum::routing::post;
    let app = axum::Router::new().route(
        "/v1/chat/completions",
        post(|raw: axum::body::Bytes| async move {
            let body: serde_json::Value = serde_json::from_slice(&raw).unwrap();
            BODY_BYTES.fetch_max(raw.len(), Ordering::Relaxed);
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

/// Four views rendered by the built-in simulator at an episode's start, with a little
/// per-pixel sensor noise (±4 levels) so the JPEG encoder sees camera-like texture rather
/// than flat shading (noise alone is JPEG's worst case and no camera's output).
fn rendered_views() -> (pb::Pose, Vec<pb::ViewImages>) {
    use lavira_sim::{self as sim, Rig, Scene, SceneConfig};
    let scene = Scene::generate(7, &SceneConfig::default());
    let episode = sim::generate_episode(&scene, 7, &sim::EpisodeConfig::default())
        .expect("an episode in scene 7");
    let start = episode.start;
    // `LAVIRA_BENCH_NOISE=1`: the earlier pseudo-noise texture instead (JPEG's worst case).
    let noise = std::env::var_os("LAVIRA_BENCH_NOISE").is_some();
    let mut state: u32 = 0x9e37_79b9;
    let views = sim::render::render_rig(&scene, start, &Rig::four_views())
        .into_iter()
        .map(|(name, frame)| {
            assert_eq!((frame.width, frame.height), (W, H));
            let rgb: Vec<u8> = if noise {
                (0..W * H * 3).map(|i| ((i * 7919) % 251) as u8).collect()
            } else {
                frame
                    .rgb
                    .iter()
                    .map(|&c| {
                        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                        let n = i32::from((state >> 24) as u8 % 9) - 4;
                        (i32::from(c) + n).clamp(0, 255) as u8
                    })
                    .collect()
            };
            pb::ViewImages {
                name,
                rgb: Some(pb::Image {
                    encoding: pb::ImageEncoding::Rgb8 as i32,
                    width: W,
                    height: H,
                    data: rgb,
                }),
                depth: Some(pb::Image {
                    encoding: pb::ImageEncoding::DepthU16 as i32,
                    width: W,
                    height: H,
                    data: frame.depth_mm_le_bytes(),
                }),
            }
        })
        .collect();
    (
        pb::Pose {
            x: start.x,
            y: start.y,
            yaw: start.yaw,
        },
        views,
    )
}

fn observation(id: &str, pose: pb::Pose, views: &[pb::ViewImages]) -> pb::ObserveRequest {
    pb::ObserveRequest {
        episode_id: id.into(),
        pose: Some(pose),
        timestamp_s: 0.0,
        views: views.to_vec(),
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
            admin_addr: "127.0.0.1:0".parse().unwrap(),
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
    let (pose, raw_views) = rendered_views();
    // The same frames as a robot's compressed camera topic would send them (JPEG RGB, raw
    // depth): the server passes JPEG through to the model without re-encoding.
    let jpeg_views: Vec<pb::ViewImages> = raw_views
        .iter()
        .map(|v| {
            let mut v = v.clone();
            if let Some(rgb) = v.rgb.as_mut() {
                let mut jpeg = Vec::new();
                jpeg_encoder::Encoder::new(&mut jpeg, 85)
                    .encode(&rgb.data, W as u16, H as u16, jpeg_encoder::ColorType::Rgb)
                    .unwrap();
                rgb.encoding = pb::ImageEncoding::Jpeg as i32;
                rgb.data = jpeg;
            }
            v
        })
        .collect();
    let mut group = c.benchmark_group("decision");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(20));
    let mut report = Vec::new();
    for (name, views) in [
        ("navigate_4x640x480", &raw_views),
        ("navigate_4x640x480_jpeg", &jpeg_views),
    ] {
        let mut server_ms = Vec::new();
        let mut encode_ms = Vec::new();
        let mut robot_ms = Vec::new();
        group.bench_function(name, |b| {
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
                        let req = observation(&ep.id, pose, views);
                        let t = Instant::now();
                        let r = grpc.observe(authed(req)).await.unwrap().into_inner();
                        total += t.elapsed();
                        let d = r.decision.expect("a decision");
                        assert_eq!(d.usage.len(), 2);
                        let details: serde_json::Value =
                            serde_json::from_str(&d.details_json).unwrap();
                        server_ms.push(details["server_ms_excluding_models"].as_f64().unwrap());
                        encode_ms.push(details["image_encoding_ms"].as_f64().unwrap());
                        robot_ms.push(d.robot_ms);
                        grpc.end_episode(authed(pb::EndEpisodeRequest { episode_id: ep.id }))
                            .await
                            .unwrap();
                    }
                    total
                })
            })
        });
        report.push((name, server_ms, encode_ms, robot_ms));
    }
    group.finish();
    for (name, mut server_ms, mut encode_ms, mut robot_ms) in report {
        println!("{name}:");
        for (what, v) in [
            ("decision server time excluding model calls", &mut server_ms),
            (
                "  of which image encoding (views + thumbnail)",
                &mut encode_ms,
            ),
            (
                "  of which Robot Action (projection, replanning)",
                &mut robot_ms,
            ),
        ] {
            v.sort_by(f64::total_cmp);
            if !v.is_empty() {
                println!(
                    "  {what}: median {:.2} ms, p90 {:.2} ms over {} decisions",
                    v[v.len() / 2],
                    v[v.len() * 9 / 10],
                    v.len()
                );
            }
        }
    }
    println!(
        "largest model request body: {} KiB",
        BODY_BYTES.load(Ordering::Relaxed) / 1024
    );
    rt.block_on(server.shutdown());
}

criterion_group!(benches, bench);
criterion_main!(benches);
