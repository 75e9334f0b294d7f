//! The oracle over HTTP, as the service calls it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::net::SocketAddr;
use std::sync::Arc;

use base64::Engine;
use lavira_sim::geodesic::resample;
use lavira_sim::oracle::{OracleConfig, OracleEpisode, OracleNoise, OracleServer, OracleUsage};
use lavira_sim::render::Renderer;
use lavira_sim::scene::{SceneConfig, ScenePlan};
use lavira_sim::{Frame, Point2, Pose, Rig, Scene};
use serde_json::{Value, json};

fn scene() -> Arc<Scene> {
    Arc::new(ScenePlan::empty_room("office", 10.0, 4.0).build(0, &SceneConfig::default()))
}

fn episode(scene: &Arc<Scene>, pose: Pose) -> OracleEpisode {
    let goal = Point2::new(8.5, 2.0);
    let path = resample(&[Point2::new(1.5, 2.0), goal], 0.25);
    OracleEpisode::new(scene.clone(), goal, path, pose, Rig::four_views(), 7).unwrap()
}

fn png_url(frame: &Frame) -> String {
    let img = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone()).unwrap();
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png).unwrap();
    format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes.into_inner())
    )
}

fn views(scene: &Scene, pose: Pose) -> Vec<(String, String)> {
    let mut r = Renderer::new();
    Rig::four_views()
        .views
        .iter()
        .map(|c| (c.name.clone(), png_url(&r.render(scene, pose, c))))
        .collect()
}

const SYSTEM_LA: &str = "Stage: language_action\nYou are a navigation planner.";
const SYSTEM_VA: &str = "Stage: vision_action\nYou ground the plan in the image.";

fn la_body(user: &str, images: &[(String, String)], waypoints: &str, schema: bool) -> Value {
    let names: Vec<&str> = images.iter().map(|(n, _)| n.as_str()).collect();
    let mut content = vec![json!({"type": "text", "text": format!(
        "Instruction: walk to the end of the office.\nDirections: {}\nVisited waypoints:\n{waypoints}",
        names.join(", ")
    )})];
    for (name, url) in images {
        content.push(json!({"type": "text", "text": format!("View {name}:")}));
        content.push(json!({"type": "image_url", "image_url": {"url": url}}));
    }
    let mut body = json!({
        "model": "oracle",
        "user": user,
        "messages": [
            {"role": "system", "content": SYSTEM_LA},
            {"role": "user", "content": content},
        ],
    });
    if schema {
        body["response_format"] = json!({"type": "json_schema", "json_schema": {"name": "language_action", "schema": {}}});
    }
    body
}

fn va_body(user: &str, direction: &str, url: &str) -> Value {
    json!({
        "model": "oracle",
        "user": user,
        "messages": [
            {"role": "system", "content": SYSTEM_VA},
            {"role": "user", "content": [
                {"type": "text", "text": format!("Instruction: walk to the end of the office.\nDirection: {direction}\nImage size: 640x480")},
                {"type": "image_url", "image_url": {"url": url}},
            ]},
        ],
        "response_format": {"type": "json_schema", "json_schema": {"name": "vision_action", "schema": {}}},
    })
}

/// Characters of every text part, as the oracle counts them.
fn text_chars(body: &Value) -> u64 {
    let mut n = 0;
    for m in body["messages"].as_array().unwrap() {
        match &m["content"] {
            Value::String(s) => n += s.chars().count() as u64,
            Value::Array(parts) => {
                for p in parts {
                    if let Some(t) = p["text"].as_str() {
                        n += t.chars().count() as u64;
                    }
                }
            }
            _ => {}
        }
    }
    n
}

async fn start(noise: OracleNoise) -> OracleServer {
    let addr: SocketAddr = "127.0.0.1:0".parse().unwrap();
    OracleServer::bind(
        addr,
        OracleConfig {
            noise,
            ..OracleConfig::default()
        },
    )
    .await
    .unwrap()
}

async fn post(server: &OracleServer, body: &Value) -> reqwest::Response {
    reqwest::Client::new()
        .post(format!("{}/chat/completions", server.base_url()))
        .json(body)
        .send()
        .await
        .unwrap()
}

async fn answer(server: &OracleServer, body: &Value) -> (Value, Value) {
    let resp = post(server, body).await;
    assert_eq!(resp.status(), 200);
    let v: Value = resp.json().await.unwrap();
    let content = v["choices"][0]["message"]["content"]
        .as_str()
        .unwrap()
        .to_string();
    let parsed = serde_json::from_str(&content).unwrap_or(Value::Null);
    (parsed, v["usage"].clone())
}

#[tokio::test]
async fn language_action_points_along_the_route() {
    let scene = scene();
    let server = start(OracleNoise::default()).await;
    assert_ne!(server.local_addr().port(), 0);
    let h = server.handle();
    for (yaw, expected) in [
        (0.0, "front"),
        (std::f64::consts::FRAC_PI_2, "right"),
        (-std::f64::consts::FRAC_PI_2, "left"),
        (std::f64::consts::PI, "back"),
    ] {
        let pose = Pose::new(1.5, 2.0, yaw);
        h.register("ep-1", episode(&scene, pose));
        let imgs = views(&scene, pose);
        let (a, _) = answer(&server, &la_body("ep-1", &imgs, "- none", true)).await;
        assert_eq!(
            a["action"],
            format!("navigate {expected}"),
            "yaw {yaw}: {a}"
        );
        assert!(a["progress"].as_str().is_some() && a["reasoning"].as_str().is_some());
    }
    // Near the goal: stop.
    h.set_pose("ep-1", Pose::new(8.0, 2.0, 0.0));
    let imgs = views(&scene, Pose::new(8.0, 2.0, 0.0));
    let (a, _) = answer(&server, &la_body("ep-1", &imgs, "- none", true)).await;
    assert_eq!(a["action"], "stop", "{a}");
    // Without stop in the schema (the paper preset) it heads on and the grounding stops.
    let mut no_stop = la_body("ep-1", &imgs, "- none", true);
    no_stop["response_format"]["json_schema"]["schema"] = json!({
        "type": "object",
        "properties": {"action": {"type": "string", "enum": ["navigate front", "navigate left", "navigate right", "navigate back"]}}
    });
    let (a, _) = answer(&server, &no_stop).await;
    assert!(
        a["action"].as_str().unwrap().starts_with("navigate "),
        "{a}"
    );
    let mut reasoned = va_body("ep-1", "front", &imgs[0].1);
    reasoned["response_format"]["json_schema"]["schema"] = json!({"type": "object", "properties": {"progress": {}, "reasoning": {}, "action": {}, "bbox_2d": {}, "target": {}}});
    let (v, _) = answer(&server, &reasoned).await;
    assert_eq!(v["action"], "STOP", "{v}");
    let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(
        keys,
        ["progress", "reasoning", "action", "bbox_2d", "target"]
    );
    // No schema name, no stage: the prompts carry no test marker to fall back on.
    let resp = post(&server, &la_body("ep-1", &imgs, "- none", false)).await;
    assert_eq!(resp.status(), 400);
    let err: Value = resp.json().await.unwrap();
    assert_eq!(err["error"]["param"], "response_format", "{err}");
    server.shutdown().await;
}

#[tokio::test]
async fn language_action_backtracks_when_far_off_the_route() {
    // An L-shaped route: along y = 1 to x = 8, then up; the robot strayed to (2, 3.4).
    let scene =
        Arc::new(ScenePlan::empty_room("office", 10.0, 8.0).build(0, &SceneConfig::default()));
    let goal = Point2::new(8.0, 6.5);
    let path = resample(&[Point2::new(1.0, 1.0), Point2::new(8.0, 1.0), goal], 0.25);
    let pose = Pose::new(2.0, 4.5, 0.0);
    let ep = OracleEpisode::new(scene.clone(), goal, path, pose, Rig::four_views(), 1).unwrap();
    let server = start(OracleNoise::default()).await;
    server.handle().register("ep-b", ep);
    let imgs = views(&scene, pose);
    let wps = "- W0 at (x=1.00, y=1.00) step 0\n- W1 at (x=3.00, y=1.10) step 4\n- W2 at (x=2.00, y=4.50) step 9";
    let (a, _) = answer(&server, &la_body("ep-b", &imgs, wps, true)).await;
    assert_eq!(a["action"], "backtrack W1", "{a}");
    server.shutdown().await;
}

#[tokio::test]
async fn vision_action_box_bottom_centre_unprojects_onto_the_route() {
    let scene = scene();
    let server = start(OracleNoise::default()).await;
    let pose = Pose::new(1.5, 2.0, 0.2);
    server.handle().register("ep-2", episode(&scene, pose));
    let cam = Rig::four_views().views[0].clone();
    let frame = Renderer::new().render(&scene, pose, &cam);
    let (a, usage) = answer(&server, &va_body("ep-2", "front", &png_url(&frame))).await;
    assert_eq!(a["decision"], "NAVIGATE", "{a}");
    let b: Vec<f64> = a["bbox_2d"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(b[0] < b[2] && b[1] < b[3] && b.iter().all(|v| (0.0..=1000.0).contains(v)));
    // The service's step: bottom-centre pixel, its depth, unprojection.
    let u = (b[0] + b[2]) / 2.0 / 1000.0 * 640.0;
    let v = b[3] / 1000.0 * 480.0;
    let d = frame.depth_at(u.round() as u32, v.round() as u32).unwrap() as f64;
    let (x, y, z) = cam.unproject(pose, u.round(), v.round(), d);
    assert!(z.abs() < 1e-3);
    // On the route (y = 2), about 3 m ahead of the robot's closest route point.
    assert!((y - 2.0).abs() < 0.1, "({x}, {y})");
    assert!((x - 4.5).abs() < 0.5, "({x}, {y})");
    assert_eq!(usage["prompt_tokens_details"]["cached_tokens"], 0);

    // Close to the goal, the goal itself is the target: STOP.
    let near = Pose::new(6.0, 2.0, 0.0);
    server.handle().set_pose("ep-2", near);
    let frame = Renderer::new().render(&scene, near, &cam);
    let (a, _) = answer(&server, &va_body("ep-2", "front", &png_url(&frame))).await;
    assert_eq!(a["decision"], "STOP", "{a}");
    let b: Vec<f64> = a["bbox_2d"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let (u, v) = ((b[0] + b[2]) / 2.0 / 1000.0 * 640.0, b[3] / 1000.0 * 480.0);
    let d = frame.depth_at(u.round() as u32, v.round() as u32).unwrap() as f64;
    let (x, y, _) = cam.unproject(near, u.round(), v.round(), d);
    assert!(
        Point2::new(x, y).distance(Point2::new(8.5, 2.0)) < 0.15,
        "({x}, {y})"
    );
    server.shutdown().await;
}

#[tokio::test]
async fn usage_is_realistic_and_totals_add_up() {
    let scene = scene();
    let server = start(OracleNoise::default()).await;
    let pose = Pose::new(1.5, 2.0, 0.0);
    server.handle().register("ep-3", episode(&scene, pose));
    let imgs = views(&scene, pose);
    let mut sum_prompt = 0;
    let mut sum_completion = 0;
    for k in 0..3 {
        let body = la_body("ep-3", &imgs, "- none", true);
        let resp = post(&server, &body).await;
        let v: Value = resp.json().await.unwrap();
        let usage = &v["usage"];
        let prompt = usage["prompt_tokens"].as_u64().unwrap();
        // ⌈chars/4⌉ + 4 images × 425 (GPT-4o high detail, 640×480 = 2 tiles).
        assert_eq!(prompt, text_chars(&body).div_ceil(4) + 4 * 425, "call {k}");
        let content = v["choices"][0]["message"]["content"].as_str().unwrap();
        let completion = usage["completion_tokens"].as_u64().unwrap();
        assert_eq!(completion, (content.chars().count() as u64).div_ceil(4));
        assert_eq!(usage["total_tokens"].as_u64().unwrap(), prompt + completion);
        sum_prompt += prompt;
        sum_completion += completion;
    }
    let body = va_body("ep-3", "front", &imgs[0].1);
    let v: Value = post(&server, &body).await.json().await.unwrap();
    sum_prompt += v["usage"]["prompt_tokens"].as_u64().unwrap();
    sum_completion += v["usage"]["completion_tokens"].as_u64().unwrap();
    assert_eq!(
        v["usage"]["prompt_tokens"].as_u64().unwrap(),
        text_chars(&body).div_ceil(4) + 425
    );

    let via_http: OracleUsage =
        reqwest::get(format!("http://{}/v1/oracle/usage", server.local_addr()))
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
    assert_eq!(via_http, server.handle().usage());
    assert_eq!(via_http.language_action.calls, 3);
    assert_eq!(via_http.vision_action.calls, 1);
    assert_eq!(via_http.total.calls, 4);
    assert_eq!(via_http.total.images, 13);
    assert_eq!(via_http.total.prompt_tokens, sum_prompt);
    assert_eq!(via_http.total.completion_tokens, sum_completion);
    assert_eq!(
        via_http.language_action.prompt_tokens + via_http.vision_action.prompt_tokens,
        sum_prompt
    );
    assert_eq!(via_http.total.cached_tokens, 0);
    assert_eq!(server.handle().episode_calls("ep-3"), (3, 1));
    server.shutdown().await;
}

#[tokio::test]
async fn noise_knobs_change_the_answers() {
    let scene = scene();
    let pose = Pose::new(1.5, 2.0, 0.0);
    let imgs = views(&scene, pose);

    // Wrong direction every time: never the route's direction, still a valid one.
    let server = start(OracleNoise {
        wrong_direction: 1.0,
        ..OracleNoise::default()
    })
    .await;
    server.handle().register("ep", episode(&scene, pose));
    for _ in 0..6 {
        let (a, _) = answer(&server, &la_body("ep", &imgs, "- none", true)).await;
        let d = direction_of(&a);
        assert!(["left", "right", "back"].contains(&d), "{a}");
    }
    assert_eq!(server.handle().usage().wrong_directions, 6);
    server.shutdown().await;

    // Near box every time: the floor at the robot's feet, whatever the view shows.
    let server = start(OracleNoise {
        near_box: 1.0,
        ..OracleNoise::default()
    })
    .await;
    server.handle().register("ep", episode(&scene, pose));
    let (a, _) = answer(&server, &va_body("ep", "front", &imgs[0].1)).await;
    assert_eq!(
        a["bbox_2d"],
        serde_json::json!([453, 915, 548, 1000]),
        "{a}"
    );
    assert_eq!(a["decision"], "NAVIGATE");
    server.shutdown().await;

    // Malformed: prose and truncated JSON, still billed.
    let server = start(OracleNoise {
        malformed: 1.0,
        ..OracleNoise::default()
    })
    .await;
    server.handle().register("ep", episode(&scene, pose));
    let v: Value = post(&server, &la_body("ep", &imgs, "- none", true))
        .await
        .json()
        .await
        .unwrap();
    let content = v["choices"][0]["message"]["content"].as_str().unwrap();
    assert!(serde_json::from_str::<Value>(content).is_err(), "{content}");
    assert!(content.contains("{\"") && content.starts_with("Sure"));
    assert_eq!(server.handle().usage().malformed_answers, 1);
    assert_eq!(server.handle().usage().total.calls, 1);
    server.shutdown().await;

    // Errors: 429 with Retry-After: 0, or 500, no usage counted.
    let server = start(OracleNoise {
        error_rate: 1.0,
        ..OracleNoise::default()
    })
    .await;
    server.handle().register("ep", episode(&scene, pose));
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..16 {
        let resp = post(&server, &la_body("ep", &imgs[..1], "- none", true)).await;
        let status = resp.status().as_u16();
        if status == 429 {
            assert_eq!(resp.headers()["retry-after"], "0");
        }
        let v: Value = resp.json().await.unwrap();
        assert!(v["error"]["message"].as_str().is_some());
        seen.insert(status);
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![429, 500]);
    let u = server.handle().usage();
    assert_eq!((u.total.calls, u.injected_429 + u.injected_500), (0, 16));
    server.shutdown().await;

    // Box jitter moves the box by at most the jitter, and differently per call.
    let frame_url = imgs[0].1.clone();
    let clean = start(OracleNoise::default()).await;
    clean.handle().register("ep", episode(&scene, pose));
    let (a0, _) = answer(&clean, &va_body("ep", "front", &frame_url)).await;
    let jit = start(OracleNoise {
        box_jitter_px: 20.0,
        ..OracleNoise::default()
    })
    .await;
    jit.handle().register("ep", episode(&scene, pose));
    let mut boxes = vec![];
    for _ in 0..4 {
        let (a, _) = answer(&jit, &va_body("ep", "front", &frame_url)).await;
        for k in 0..4 {
            let scale = if k % 2 == 0 { 640.0 } else { 480.0 };
            let delta = (a["bbox_2d"][k].as_f64().unwrap() - a0["bbox_2d"][k].as_f64().unwrap())
                / 1000.0
                * scale;
            assert!(delta.abs() <= 20.0 + 2.0, "{a} vs {a0}");
        }
        boxes.push(a["bbox_2d"].clone());
    }
    assert!(boxes.iter().any(|b| *b != a0["bbox_2d"]));
    assert!(boxes.windows(2).any(|w| w[0] != w[1]));
    clean.shutdown().await;
    jit.shutdown().await;
}

#[tokio::test]
async fn noise_is_deterministic_given_the_seed() {
    let scene = scene();
    let pose = Pose::new(1.5, 2.0, 0.0);
    let imgs = views(&scene, pose);
    let noise = |seed| OracleNoise {
        wrong_direction: 0.5,
        seed,
        ..OracleNoise::default()
    };
    let mut runs = vec![];
    for seed in [1, 1, 2] {
        let server = start(noise(seed)).await;
        server.handle().register("ep", episode(&scene, pose));
        let mut dirs = vec![];
        for _ in 0..12 {
            let (a, _) = answer(&server, &la_body("ep", &imgs, "- none", true)).await;
            dirs.push(direction_of(&a).to_string());
        }
        runs.push(dirs);
        server.shutdown().await;
    }
    assert_eq!(runs[0], runs[1]);
    assert_ne!(runs[0], runs[2]);
    assert!(runs[0].iter().any(|d| d == "front") && runs[0].iter().any(|d| d != "front"));
}

#[tokio::test]
async fn bad_requests_are_refused_with_the_field() {
    let scene = scene();
    let server = start(OracleNoise::default()).await;
    let pose = Pose::new(1.5, 2.0, 0.0);
    server.handle().register("ep", episode(&scene, pose));
    let imgs = views(&scene, pose);
    // Unknown episode.
    let resp = post(&server, &la_body("nobody", &imgs, "- none", true)).await;
    assert_eq!(resp.status(), 400);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["error"]["param"], "user");
    // Missing user.
    let mut body = la_body("ep", &imgs, "- none", true);
    body.as_object_mut().unwrap().remove("user");
    let resp = post(&server, &body).await;
    assert_eq!(resp.status(), 400);
    // An image that is not an image.
    let bad = vec![(
        "front".to_string(),
        "data:image/png;base64,aGVsbG8=".to_string(),
    )];
    let resp = post(&server, &la_body("ep", &bad, "- none", true)).await;
    assert_eq!(resp.status(), 400);
    let v: Value = resp.json().await.unwrap();
    assert_eq!(v["error"]["param"], "messages");
    // No stage anywhere.
    let mut body = la_body("ep", &imgs, "- none", false);
    body["messages"][0]["content"] = json!("You are a planner.");
    assert_eq!(post(&server, &body).await.status(), 400);
    assert_eq!(server.handle().usage().rejected, 4);
    assert_eq!(server.handle().usage().total.calls, 0);
    server.shutdown().await;
}

/// The direction of a `navigate <direction>` answer.
fn direction_of(a: &Value) -> &str {
    a["action"]
        .as_str()
        .and_then(|s| s.strip_prefix("navigate "))
        .unwrap_or_else(|| panic!("not a navigate answer: {a}"))
}
