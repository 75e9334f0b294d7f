//! The images each model stage was sent, kept with the decision and served over HTTP and
//! gRPC to the episode's tenant only; the viewer's files; the budgets and daily usage.
use crate::api::{Harness, KEY_A, KEY_B, authed, create_req, temp_dir};
use crate::support::observation;
use lavira_proto::v1 as pb;

fn view_req(episode: &str, index: u32, name: &str) -> pb::GetDecisionViewRequest {
    pb::GetDecisionViewRequest {
        episode_id: episode.into(),
        decision_index: index,
        name: name.into(),
    }
}

#[tokio::test]
async fn decision_images_are_kept_and_served_to_their_tenant_only() {
    let dir = temp_dir();
    let mut h = Harness::start(&dir).await;
    let ep = h
        .grpc
        .create_episode(authed(create_req("go to the kitchen"), KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        ep.config.unwrap().keep_decision_images,
        Some(true),
        "the default is stored"
    );
    let resp = h
        .grpc
        .observe(authed(observation(&ep.id, 0.0, Some(1)), KEY_A))
        .await
        .unwrap()
        .into_inner();
    let index = resp.decision.expect("the first observation decides").index;

    let trace = h
        .grpc
        .get_trace(authed(
            pb::GetTraceRequest {
                episode_id: ep.id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(trace.decisions.len(), 1);
    assert!(trace.kept_views.iter().all(|k| k.decision_index == index));
    let kept: Vec<(String, i32)> = trace
        .kept_views
        .iter()
        .map(|k| (k.name.clone(), k.stage))
        .collect();
    let la = pb::Stage::LanguageAction as i32;
    let va = pb::Stage::VisionAction as i32;
    assert_eq!(
        kept,
        [
            ("back".to_string(), la),
            ("front".to_string(), la),
            ("grounding".to_string(), va),
            ("left".to_string(), la),
            ("right".to_string(), la),
        ]
    );
    let front = &trace.kept_views[1];
    assert_eq!((front.width, front.height), (640, 480));

    // HTTP and gRPC serve the same JPEG.
    let path = format!("/v1/episodes/{}/decisions/{index}/views/front.jpg", ep.id);
    let r = h.get_as_a(&path).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/jpeg");
    assert!(
        r.headers()["cache-control"]
            .to_str()
            .unwrap()
            .contains("immutable")
    );
    let http_jpeg = r.bytes().await.unwrap();
    assert!(http_jpeg.starts_with(&[0xff, 0xd8]), "a JPEG");
    assert_eq!(http_jpeg.len() as u64, front.bytes);
    let grpc_view = h
        .grpc
        .get_decision_view(authed(view_req(&ep.id, index, "front"), KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(grpc_view.jpeg, http_jpeg.to_vec());
    assert_eq!(grpc_view.stage, la);
    assert_eq!((grpc_view.width, grpc_view.height), (640, 480));

    // Another tenant: not found, as for any other of A's episodes.
    let r = h
        .http
        .get(h.url(&path))
        .header("authorization", format!("Bearer {KEY_B}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let err = h
        .grpc
        .get_decision_view(authed(view_req(&ep.id, index, "front"), KEY_B))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);

    // What is missing is named; a bad index names the field.
    let r = h
        .get_as_a(&format!(
            "/v1/episodes/{}/decisions/{index}/views/up.jpg",
            ep.id
        ))
        .await;
    assert_eq!(r.status(), 404);
    let body: serde_json::Value = r.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("\"up\"") && message.contains("decision 0"),
        "{message}"
    );
    let r = h
        .get_as_a(&format!(
            "/v1/episodes/{}/decisions/x/views/front.jpg",
            ep.id
        ))
        .await;
    assert_eq!(r.status(), 400);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["field"], "decision_index");
    let r = h
        .get_as_a("/v1/episodes/nope/decisions/0/views/front.jpg")
        .await;
    assert_eq!(r.status(), 404);

    // An episode that keeps none.
    let mut req = create_req("go to the hall");
    req.keep_decision_images = Some(false);
    let quiet = h
        .grpc
        .create_episode(authed(req, KEY_A))
        .await
        .unwrap()
        .into_inner();
    h.grpc
        .observe(authed(observation(&quiet.id, 0.0, Some(1)), KEY_A))
        .await
        .unwrap();
    let trace = h
        .grpc
        .get_trace(authed(
            pb::GetTraceRequest {
                episode_id: quiet.id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(trace.decisions.len(), 1);
    assert!(trace.kept_views.is_empty());
    let r = h
        .get_as_a(&format!(
            "/v1/episodes/{}/decisions/0/views/front.jpg",
            quiet.id
        ))
        .await;
    assert_eq!(r.status(), 404);

    // Usage by UTC day, and the (unconfigured) budgets.
    let usage: serde_json::Value = h.get_as_a("/v1/usage").await.json().await.unwrap();
    let today = time_day(std::time::SystemTime::now());
    let day = usage["groups"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["key"] == format!("day={today}"))
        .unwrap_or_else(|| panic!("no group day={today}: {usage}"));
    assert_eq!(day["totals"]["calls"], usage["totals"]["calls"]);
    let budgets = h
        .grpc
        .get_budgets(authed(pb::GetBudgetsRequest {}, KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(budgets.tenant_id, "a");
    assert!(budgets.budgets.is_empty(), "tenant a has no budgets");
    h.server.shutdown().await;
}

/// `YYYY-MM-DD` of a time, UTC (civil-from-days, as the ledger's SQLite `strftime` has it).
fn time_day(t: std::time::SystemTime) -> String {
    let days = t.duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() as i64 / 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

#[tokio::test]
async fn the_viewer_is_served_with_a_strict_policy() {
    let dir = temp_dir();
    let h = Harness::start(&dir).await;
    for (path, kind) in [
        ("/ui", "text/html"),
        ("/ui/", "text/html"),
        ("/ui/app.js", "text/javascript"),
        ("/ui/style.css", "text/css"),
    ] {
        let r = h.http.get(h.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        let headers = r.headers();
        assert!(
            headers["content-type"].to_str().unwrap().starts_with(kind),
            "{path}"
        );
        let csp = headers["content-security-policy"].to_str().unwrap();
        assert!(
            csp.contains("script-src 'self'") && !csp.contains("unsafe"),
            "{csp}"
        );
        assert_eq!(headers["x-content-type-options"], "nosniff");
    }
    let html = h
        .http
        .get(h.url("/ui"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        html.contains("/ui/app.js") && !html.contains("<script>"),
        "no inline script"
    );
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "nothing from elsewhere"
    );
    let r = h.http.get(h.url("/ui/missing.js")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    h.server.shutdown().await;
}
