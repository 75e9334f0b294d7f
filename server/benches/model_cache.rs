//! `model/cache_hit_4_images`: a cache hit for a request with four 640×480 JPEG images
//! (target ≤ 1 ms), and its main cost, the SHA-256 cache key, on its own.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::hint::black_box;

use axum::Router;
use axum::routing::post;
use bytes::Bytes;
use criterion::{Criterion, criterion_group, criterion_main};
use image::codecs::jpeg::JpegEncoder;
use image::{ImageEncoder, Rgb, RgbImage};
use lavira_server::model::cache::cache_key;
use lavira_server::model::profile::ModelProfile;
use lavira_server::model::{
    CallContext, ChatRequest, ImagePart, Message, ModelLayer, ModelsConfig, Part, ResponseFormat,
    Role, Stage,
};
use prometheus_client::registry::Registry;
use serde_json::json;

/// A camera-like 640×480 frame: smooth shading plus sensor noise, so the JPEG is of
/// realistic size (~50–100 KB), not a tiny flat image.
fn frame(seed: u32) -> Vec<u8> {
    let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    let img = RgbImage::from_fn(640, 480, |x, y| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let noise = (state % 24) as i32 - 12;
        let base = |v: u32| ((v % 256) as i32 + noise).clamp(0, 255) as u8;
        Rgb([
            base(x / 3 + y / 5 + seed * 40),
            base((x * y) / 1500 + 60),
            base(255 - y / 2),
        ])
    });
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, 85)
        .write_image(img.as_raw(), 640, 480, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

fn request(images: &[Vec<u8>]) -> ChatRequest {
    let mut parts = vec![Part::Text(
        "Instruction: walk past the sofa, go through the door on the left, stop by the fridge. \
         Views: front, left, right, back."
            .into(),
    )];
    for img in images {
        parts.push(Part::Image(ImagePart {
            bytes: Bytes::from(img.clone()),
            mime: "image/jpeg".into(),
            width: 640,
            height: 480,
            detail: None,
        }));
    }
    ChatRequest {
        messages: vec![
            Message::text(Role::System, "You are a navigation planner."),
            Message {
                role: Role::User,
                parts,
            },
        ],
        response_format: ResponseFormat::JsonSchema {
            name: "language_action".into(),
            schema: json!({"type": "object", "required": ["action"]}),
            strict: true,
        },
        prompt_version: "language_action@1".into(),
        ..Default::default()
    }
}

fn bench(c: &mut Criterion) {
    let images: Vec<Vec<u8>> = (0..4).map(frame).collect();
    let sizes: Vec<usize> = images.iter().map(Vec::len).collect();
    eprintln!("JPEG sizes: {sizes:?} bytes");
    let req = request(&images);

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let addr = rt.block_on(async {
        let app = Router::new().route(
            "/v1/chat/completions",
            post(|| async {
                axum::Json(json!({
                    "model": "stub",
                    "choices": [{"message": {"role": "assistant", "content": "{\"action\": \"stop\"}"}}],
                    "usage": {"prompt_tokens": 1800, "completion_tokens": 40}
                }))
            }),
        );
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
        addr
    });
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = ModelsConfig::default();
    let profile = ModelProfile::new(format!("http://{addr}/v1"), "stub");
    cfg.profiles.insert("stub".into(), profile.clone());
    cfg.stages.language_action = "stub".into();
    let mut reg = Registry::default();
    let layer = ModelLayer::open(cfg, dir.path(), &mut reg).unwrap();
    let ctx = CallContext::new("bench", "ep", Stage::LanguageAction);
    let first = rt.block_on(layer.call(&ctx, req.clone())).unwrap();
    assert!(!first.cache_hit);

    let mut g = c.benchmark_group("model");
    g.bench_function("cache_hit_4_images", |b| {
        b.iter(|| {
            let out = rt
                .block_on(layer.call(&ctx, black_box(req.clone())))
                .unwrap();
            assert!(out.cache_hit);
            out
        })
    });
    let resolved = req.clone().resolve(&profile);
    g.bench_function("cache_key_4_images", |b| {
        b.iter(|| cache_key(black_box(&profile), black_box(&resolved), Some("t1")))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
