//! The real server in-process on 127.0.0.1:0, driven by the generated tonic client and reqwest.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use crate::support;

use crate::support::{observation, raw_view};

use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use lavira_server::config::{Settings, TenantConfig};
use lavira_server::server::RunningServer;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use tonic::Request;
use tonic::transport::Channel;

pub(crate) const KEY_A: &str = "key-of-tenant-a";
pub(crate) const KEY_B: &str = "key-of-tenant-b";

pub(crate) fn temp_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("lavira-api-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn settings(data_dir: &Path) -> Settings {
    let url = support::model_stub();
    let profiles: toml::Table = format!("[stub]\nbase_url = \"{url}\"\nmodel = \"stub\"\n")
        .parse()
        .unwrap();
    let stages: toml::Table = "language_action = \"stub\"\nvision_action = \"stub\"\n"
        .parse()
        .unwrap();
    let tenant = |id: &str, key: &str, max: u32| TenantConfig {
        id: id.into(),
        api_key_sha256: Some(hex::encode(Sha256::digest(key.as_bytes()))),
        api_key_env: None,
        max_open_episodes: Some(max),
        admin: false,
        daily_usd: None,
        daily_tokens: None,
        total_usd: None,
        total_tokens: None,
        requests_per_s: None,
        max_concurrent_decisions: None,
    };
    Settings {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: "127.0.0.1:0".parse().unwrap(),
        admin_addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: data_dir.to_path_buf(),
        tenants: vec![tenant("a", KEY_A, 100), tenant("b", KEY_B, 2)],
        shutdown_grace_s: 2.0,
        profiles,
        stages,
        ..Settings::default()
    }
}

pub(crate) struct Harness {
    pub(crate) server: RunningServer,
    pub(crate) grpc: NavigationClient<Channel>,
    pub(crate) http: reqwest::Client,
}

impl Harness {
    pub(crate) async fn start(dir: &Path) -> Self {
        let server = RunningServer::start(settings(dir)).await.unwrap();
        let grpc = NavigationClient::connect(format!("http://{}", server.grpc_addr))
            .await
            .unwrap()
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
        Self {
            server,
            grpc,
            http: reqwest::Client::new(),
        }
    }

    pub(crate) fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.server.http_addr)
    }

    /// An HTTP GET of `path` with tenant A's key.
    pub(crate) async fn get_as_a(&self, path: &str) -> reqwest::Response {
        self.http
            .get(self.url(path))
            .header("authorization", format!("Bearer {KEY_A}"))
            .send()
            .await
            .unwrap()
    }
}

pub(crate) fn authed<T>(msg: T, key: &str) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {key}").parse().unwrap());
    r
}

pub(crate) fn create_req(instruction: &str) -> pb::CreateEpisodeRequest {
    pb::CreateEpisodeRequest {
        instruction: instruction.into(),
        ..Default::default()
    }
}

#[tokio::test]
async fn episode_lifecycle_over_grpc() {
    let dir = temp_dir();
    let mut h = Harness::start(&dir).await;
    let ep = h
        .grpc
        .create_episode(authed(create_req("walk to the red armchair"), KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert!(!ep.id.is_empty());
    assert_eq!(ep.status, pb::EpisodeStatus::Active as i32);
    let cfg = ep.config.clone().unwrap();
    let views: Vec<_> = cfg.rig.unwrap().views.into_iter().map(|v| v.name).collect();
    assert_eq!(views, ["front", "left", "right", "back"]);
    assert_eq!(cfg.robot.unwrap().radius_m, Some(0.18));
    assert_eq!(cfg.command.unwrap().forward_step_m, Some(0.25));

    let got = h
        .grpc
        .get_episode(authed(
            pb::GetEpisodeRequest {
                episode_id: ep.id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.id, ep.id);

    for i in 0..3 {
        h.grpc
            .create_episode(authed(create_req(&format!("episode {i}")), KEY_A))
            .await
            .unwrap();
    }
    let page1 = h
        .grpc
        .list_episodes(authed(
            pb::ListEpisodesRequest {
                page_size: 3,
                page_token: String::new(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(page1.episodes.len(), 3);
    assert_eq!(
        page1.episodes[0].config.as_ref().unwrap().instruction,
        "episode 2"
    );
    let page2 = h
        .grpc
        .list_episodes(authed(
            pb::ListEpisodesRequest {
                page_size: 3,
                page_token: page1.next_page_token.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(page2.episodes.len(), 1);
    assert_eq!(page2.episodes[0].id, ep.id);
    assert!(page2.next_page_token.is_empty());

    let resp = h
        .grpc
        .observe(authed(observation(&ep.id, 0.0, None), KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert!(resp.command.is_some());

    let ended = h
        .grpc
        .end_episode(authed(
            pb::EndEpisodeRequest {
                episode_id: ep.id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ended.status, pb::EpisodeStatus::Ended as i32);
    let err = h
        .grpc
        .observe(authed(observation(&ep.id, 1.0, None), KEY_A))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition);
    h.server.shutdown().await;
}

#[tokio::test]
async fn episode_lifecycle_over_http() {
    let dir = temp_dir();
    let h = Harness::start(&dir).await;
    let auth = format!("Bearer {KEY_A}");
    let resp = h
        .http
        .post(h.url("/v1/episodes"))
        .header("authorization", &auth)
        .json(&serde_json::json!({
            "instruction": "go through the door on the left",
            "command": { "form": "COMMAND_FORM_VELOCITY" },
            "model_user": "http-run-1"
        }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let ep: serde_json::Value = resp.json().await.unwrap();
    let id = ep["id"].as_str().unwrap().to_string();
    assert_eq!(ep["config"]["command"]["form"], "COMMAND_FORM_VELOCITY");
    assert_eq!(ep["status"], "EPISODE_STATUS_ACTIVE");
    assert_eq!(ep["config"]["model_user"], "http-run-1");
    assert!(ep["created_at_unix_s"].as_f64().unwrap() > 1.6e9, "{ep}");

    let got: serde_json::Value = h
        .http
        .get(h.url(&format!("/v1/episodes/{id}")))
        .header("authorization", &auth)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(got["id"], id.as_str());

    let list: serde_json::Value = h
        .http
        .get(h.url("/v1/episodes?page_size=10"))
        .header("authorization", &auth)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(list["episodes"].as_array().unwrap().len(), 1);

    // An observation in proto3 JSON (bytes as base64), through the same core.
    let obs = serde_json::to_value(observation(&id, 0.5, Some(1))).unwrap();
    let resp = h
        .http
        .post(h.url(&format!("/v1/episodes/{id}/observations")))
        .header("authorization", &auth)
        .json(&obs)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let body: serde_json::Value = resp.json().await.unwrap();
    assert!(body["command"].is_object(), "{body}");
    assert_eq!(body["sequence"], "1");

    let trace = h
        .http
        .get(h.url(&format!("/v1/episodes/{id}/trace")))
        .header("authorization", &auth)
        .send()
        .await
        .unwrap();
    assert_eq!(trace.status(), 200);
    // Enums by name; a cache hit or a priced call has a cost, an unpriced one none.
    let trace: serde_json::Value = trace.json().await.unwrap();
    let d = &trace["decisions"][0];
    assert_eq!(d["action"], "DECISION_ACTION_NAVIGATE", "{trace}");
    assert!(d["time_unix_s"].as_f64().unwrap() > 1.6e9, "{trace}");
    assert_eq!(d["usage"][0]["stage"], "STAGE_LANGUAGE_ACTION", "{trace}");
    assert_eq!(d["usage"][1]["stage"], "STAGE_VISION_ACTION", "{trace}");

    let ended: serde_json::Value = h
        .http
        .post(h.url(&format!("/v1/episodes/{id}/end")))
        .header("authorization", &auth)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(ended["status"], "EPISODE_STATUS_ENDED");

    for path in ["/healthz", "/readyz", "/openapi.json"] {
        let r = h.http.get(h.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    // Every tenant's spend is on the metrics: the operator's listener only.
    let r = h.http.get(h.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), 404, "/metrics on the tenant listener");
    let admin = format!("http://{}", h.server.admin_addr);
    for path in ["/healthz", "/readyz", "/metrics"] {
        let r = h.http.get(format!("{admin}{path}")).send().await.unwrap();
        assert_eq!(r.status(), 200, "admin {path}");
    }
    let metrics = h
        .http
        .get(format!("{admin}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metrics.contains("lavira_requests_total"), "{metrics}");
    let doc: serde_json::Value = h
        .http
        .get(h.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(doc["paths"]["/v1/episodes/{id}/observations"]["post"].is_object());
    h.server.shutdown().await;
}

#[tokio::test]
async fn health_and_reflection() {
    let dir = temp_dir();
    let h = Harness::start(&dir).await;
    let channel = Channel::from_shared(format!("http://{}", h.server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    support::assert_navigation_serving(channel.clone()).await;

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut refl = ServerReflectionClient::new(channel);
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = refl
        .server_reflection_info(futures::stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected reflection answer");
    };
    let names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"lavira.v1.Navigation".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );

    // The same over v1alpha, the version Python's grpcio-reflection speaks.
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient as AlphaClient;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest as AlphaRequest;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse as AlphaResponse;
    let channel = Channel::from_shared(format!("http://{}", h.server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut alpha = AlphaClient::new(channel);
    let req = tonic_reflection::pb::v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(AlphaRequest::ListServices(String::new())),
    };
    let mut stream = alpha
        .server_reflection_info(futures::stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let msg = stream.message().await.unwrap().unwrap();
    let Some(AlphaResponse::ListServicesResponse(list)) = msg.message_response else {
        panic!("unexpected v1alpha reflection answer");
    };
    let names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"lavira.v1.Navigation".to_string()),
        "{names:?}"
    );
    h.server.shutdown().await;
}

#[tokio::test]
async fn authentication_and_tenant_isolation() {
    let dir = temp_dir();
    let mut h = Harness::start(&dir).await;
    let err = h
        .grpc
        .create_episode(Request::new(create_req("x")))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);
    let err = h
        .grpc
        .create_episode(authed(create_req("x"), "wrong"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);

    let ep = h
        .grpc
        .create_episode(authed(create_req("mine"), KEY_A))
        .await
        .unwrap()
        .into_inner();
    // Tenant b cannot see a's episode: NOT_FOUND, exactly like an unknown id.
    let err = h
        .grpc
        .get_episode(authed(
            pb::GetEpisodeRequest {
                episode_id: ep.id.clone(),
            },
            KEY_B,
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);
    let err = h
        .grpc
        .observe(authed(observation(&ep.id, 0.0, None), KEY_B))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);
    let listed = h
        .grpc
        .list_episodes(authed(pb::ListEpisodesRequest::default(), KEY_B))
        .await
        .unwrap()
        .into_inner();
    assert!(listed.episodes.is_empty());

    let r = h.http.get(h.url("/v1/episodes")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "UNAUTHENTICATED");
    let r = h
        .http
        .get(h.url(&format!("/v1/episodes/{}", ep.id)))
        .header("authorization", format!("Bearer {KEY_B}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);

    // Tenant b may hold two open episodes.
    for _ in 0..2 {
        h.grpc
            .create_episode(authed(create_req("b"), KEY_B))
            .await
            .unwrap();
    }
    let err = h
        .grpc
        .create_episode(authed(create_req("b"), KEY_B))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::ResourceExhausted);
    let r = h
        .http
        .post(h.url("/v1/episodes"))
        .header("authorization", format!("Bearer {KEY_B}"))
        .json(&serde_json::json!({ "instruction": "b" }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    h.server.shutdown().await;
}

/// The field a status's `google.rpc.BadRequest` names (the gRPC rich error model); there
/// is exactly one violation, and its field is also in the message.
fn field_of(status: &tonic::Status) -> String {
    use tonic_types::StatusExt;
    let Some(bad) = status.get_details_bad_request() else {
        return String::new();
    };
    assert_eq!(bad.field_violations.len(), 1, "{bad:?}");
    let field = bad.field_violations[0].field.clone();
    assert!(status.message().contains(&field), "{status:?}");
    assert!(status.metadata().get("lavira-field").is_none());
    field
}

#[tokio::test]
async fn bad_input_is_rejected_naming_the_field_and_leaves_the_episode_untouched() {
    let dir = temp_dir();
    let mut h = Harness::start(&dir).await;
    let auth = format!("Bearer {KEY_A}");

    // Creation errors.
    let err = h
        .grpc
        .create_episode(authed(create_req(""), KEY_A))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert_eq!(field_of(&err), "instruction");
    let mut bad_form = create_req("x");
    bad_form.command = Some(pb::CommandSpec {
        form: 17,
        ..Default::default()
    });
    let err = h
        .grpc
        .create_episode(authed(bad_form, KEY_A))
        .await
        .unwrap_err();
    assert_eq!(field_of(&err), "command.form");
    let r = h
        .http
        .post(h.url("/v1/episodes"))
        .header("authorization", &auth)
        .json(&serde_json::json!({ "instruction": "x", "command": { "form": "COMMAND_FORM_TELEPORT" } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["field"], "command.form", "{body}");
    let r = h
        .http
        .post(h.url("/v1/episodes"))
        .header("authorization", &auth)
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);

    let ep = h
        .grpc
        .create_episode(authed(create_req("go"), KEY_A))
        .await
        .unwrap()
        .into_inner();
    let good = observation(&ep.id, 0.0, None);

    let mut cases: Vec<(pb::ObserveRequest, &str)> = Vec::new();
    let mut r = good.clone();
    r.pose = Some(pb::Pose {
        x: f64::NAN,
        y: 0.0,
        yaw: 0.0,
    });
    cases.push((r, "pose.x"));
    let mut r = good.clone();
    r.pose = Some(pb::Pose {
        x: 0.0,
        y: 0.0,
        yaw: f64::INFINITY,
    });
    cases.push((r, "pose.yaw"));
    let mut r = good.clone();
    r.views[1].name = "up".into();
    cases.push((r, "views[1].name"));
    let mut r = good.clone();
    r.views[0] = raw_view("front", 320, 240, 1.0);
    cases.push((r, "views[0].rgb.width"));
    let mut r = good.clone();
    r.views[0].depth = raw_view("front", 320, 240, 1.0).depth;
    cases.push((r, "views[0].depth"));
    let mut r = good.clone();
    r.views[2].rgb.as_mut().unwrap().encoding = pb::ImageEncoding::Jpeg as i32;
    r.views[2].rgb.as_mut().unwrap().data = vec![0xff, 0xd8, 0xff, 0x00, 1, 2, 3];
    cases.push((r, "views[2].rgb.data"));
    let mut r = good.clone();
    r.views[3] = raw_view("back", 640, 480, -3.0);
    cases.push((r, "views[3].depth.data"));
    let mut r = good.clone();
    r.views[3] = raw_view("back", 640, 480, 2500.0);
    cases.push((r, "views[3].depth.data"));
    let mut r = good.clone();
    r.views[0].depth.as_mut().unwrap().data.truncate(100);
    cases.push((r, "views[0].depth.data"));
    let mut r = good.clone();
    r.pose = None;
    cases.push((r, "pose"));

    for (req, field) in cases {
        let err = h
            .grpc
            .observe(authed(req.clone(), KEY_A))
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument, "{field}: {err:?}");
        assert_eq!(field_of(&err), field, "{err:?}");
        assert!(err.message().contains(field), "{err:?}");
        // The same over HTTP.
        let r = h
            .http
            .post(h.url(&format!("/v1/episodes/{}/observations", ep.id)))
            .header("authorization", &auth)
            .body(json_of(&req))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400, "{field}");
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(body["error"]["code"], "INVALID_ARGUMENT");
        assert_eq!(body["error"]["field"], field, "{body}");
    }
    let after = h
        .grpc
        .get_episode(authed(
            pb::GetEpisodeRequest {
                episode_id: ep.id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        after.observations, 0,
        "rejected uploads must not touch the episode"
    );
    assert!(after.last_pose.is_none());
    // The good one still goes through.
    h.grpc.observe(authed(good, KEY_A)).await.unwrap();
    h.server.shutdown().await;
}

/// proto3 JSON cannot carry NaN as a number; serde_json writes it as null, which the
/// server rejects as a bad `pose` — encode non-finite values as strings, as proto3 JSON does.
fn json_of(req: &pb::ObserveRequest) -> String {
    let mut v = serde_json::to_value(req).unwrap();
    if let Some(p) = req.pose.as_ref() {
        for (k, x) in [("x", p.x), ("y", p.y), ("yaw", p.yaw)] {
            if !x.is_finite() {
                v["pose"][k] = serde_json::Value::String(if x.is_nan() {
                    "NaN".into()
                } else {
                    "Infinity".into()
                });
            }
        }
    }
    v.to_string()
}

#[tokio::test]
async fn oversized_message_is_refused() {
    let dir = temp_dir();
    let mut s = settings(&dir);
    s.max_message_bytes = 1 << 20;
    let server = RunningServer::start(s).await.unwrap();
    let mut grpc = NavigationClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap();
    let ep = grpc
        .create_episode(authed(create_req("go"), KEY_A))
        .await
        .unwrap()
        .into_inner();
    let err = grpc
        .observe(authed(observation(&ep.id, 0.0, None), KEY_A))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err}");
    // A Drive stream meets the same limit as an item of its inbound stream.
    let mut stream = grpc
        .drive(authed(
            futures::stream::iter([observation(&ep.id, 0.0, None)]),
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    let err = futures::StreamExt::next(&mut stream)
        .await
        .unwrap()
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err}");
    let r = reqwest::Client::new()
        .post(format!(
            "http://{}/v1/episodes/{}/observations",
            server.http_addr, ep.id
        ))
        .header("authorization", format!("Bearer {KEY_A}"))
        .body(json_of(&observation(&ep.id, 0.0, None)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "RESOURCE_EXHAUSTED");
    server.shutdown().await;
}

/// Sends `bytes` as the request message of `method`, whatever they hold.
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = ();
    type Encoder = RawCodec;
    type Decoder = RawCodec;
    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }
    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = ();
    type Error = tonic::Status;
    fn decode(
        &mut self,
        src: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<()>, tonic::Status> {
        let n = bytes::Buf::remaining(src);
        bytes::Buf::advance(src, n);
        Ok(Some(()))
    }
}

/// An old or misspelt query key is refused naming it, not ignored: `?since=` (the key
/// before `since_unix_s`) would otherwise report all time.
#[tokio::test]
async fn unknown_query_keys_are_refused_naming_the_key() {
    let dir = temp_dir();
    let h = Harness::start(&dir).await;
    for (path, key) in [
        ("/v1/usage?since=1700000000", "since"),
        ("/v1/usage?since_unix_s=0&until=1", "until"),
        ("/v1/episodes?page_size=10&page=2", "page"),
    ] {
        let r = h.get_as_a(path).await;
        assert_eq!(r.status(), 400, "{path}");
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(body["error"]["code"], "INVALID_ARGUMENT", "{body}");
        assert_eq!(body["error"]["field"], key, "{body}");
    }
    // A value that is not of its parameter's type names the parameter, and a number in
    // the message is written short.
    for (path, key) in [
        ("/v1/usage?since_unix_s=abc", "since_unix_s"),
        ("/v1/usage?until_unix_s=1e300", "until_unix_s"),
        ("/v1/usage?since_unix_s=1e300", "since_unix_s"),
        ("/v1/usage?since_unix_s=1&since_unix_s=2", "since_unix_s"),
        ("/v1/episodes?page_size=-3", "page_size"),
        ("/v1/episodes?page_size=lots", "page_size"),
    ] {
        let r = h.get_as_a(path).await;
        assert_eq!(r.status(), 400, "{path}");
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(body["error"]["field"], key, "{path}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.len() < 120, "{path}: {message}");
    }
    let r = h.get_as_a("/v1/usage?since_unix_s=1e300").await;
    let body: serde_json::Value = r.json().await.unwrap();
    assert!(
        body["error"]["message"].as_str().unwrap().contains("1e300"),
        "{body}"
    );
    for path in [
        "/v1/usage?since_unix_s=0&until_unix_s=0&episode_id=&tenant_id=",
        "/v1/episodes?page_size=10&page_token=",
    ] {
        let r = h.get_as_a(path).await;
        assert_eq!(r.status(), 200, "{path}: {}", r.text().await.unwrap());
    }
    h.server.shutdown().await;
}

#[tokio::test]
async fn malformed_requests_are_invalid_argument() {
    let dir = temp_dir();
    let h = Harness::start(&dir).await;
    let channel = Channel::from_shared(format!("http://{}", h.server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.unwrap();
    // A length-delimited field whose length runs past the end of the message.
    let err = grpc
        .unary::<_, (), _>(
            authed(vec![0x0a, 0xff, 0x01, b'x'], KEY_A),
            tonic::codegen::http::uri::PathAndQuery::from_static(
                "/lavira.v1.Navigation/GetEpisode",
            ),
            RawCodec,
        )
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err}");
    // With the BadRequest every INVALID_ARGUMENT carries, naming the request as a whole.
    {
        use tonic_types::StatusExt;
        let violations = err.get_details_bad_request().unwrap().field_violations;
        assert_eq!(violations.len(), 1, "{violations:?}");
        assert_eq!(violations[0].field, "request");
        assert!(
            violations[0].description.contains("decode"),
            "{violations:?}"
        );
    }
    let r = h
        .http
        .post(h.url("/v1/episodes"))
        .header("authorization", format!("Bearer {KEY_A}"))
        .body("{\"instruction\": ")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "INVALID_ARGUMENT");
    h.server.shutdown().await;
}

#[tokio::test]
async fn long_ids_are_refused_without_being_echoed() {
    let dir = temp_dir();
    let mut h = Harness::start(&dir).await;
    let id = "e".repeat(10 * 1024);
    let err = h
        .grpc
        .get_episode(authed(
            pb::GetEpisodeRequest {
                episode_id: id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument, "{err}");
    assert!(err.message().len() < 200, "{}", err.message());
    let err = h
        .grpc
        .observe(authed(observation(&id, 0.0, None), KEY_A))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert_eq!(field_of(&err), "episode_id");
    let r = h.get_as_a(&format!("/v1/episodes/{id}")).await;
    assert_eq!(r.status(), 400);
    assert!(r.text().await.unwrap().len() < 300);
    h.server.shutdown().await;
}

#[tokio::test]
async fn list_episodes_returns_bounded_summaries() {
    let dir = temp_dir();
    let mut h = Harness::start(&dir).await;
    let path: Vec<pb::Point2> = (0..10_000)
        .map(|i| pb::Point2 {
            x: f64::from(i) * 0.01,
            y: 1.0,
        })
        .collect();
    // Past the limit: refused, naming the field.
    let mut req = create_req("go");
    req.ground_truth = Some(pb::GroundTruth {
        goal: Some(pb::Point2 { x: 1.0, y: 1.0 }),
        reference_path: vec![pb::Point2::default(); 10_001],
        geodesic_start_distance_m: None,
    });
    let err = h.grpc.create_episode(authed(req, KEY_A)).await.unwrap_err();
    assert_eq!(field_of(&err), "ground_truth.reference_path");
    // Twenty episodes with the most labels allowed and a full path.
    let labels: std::collections::HashMap<String, String> = (0..64)
        .map(|i| (format!("{i:0>128}"), "v".repeat(1024)))
        .collect();
    for _ in 0..20 {
        let mut req = create_req("go");
        req.labels = labels.clone();
        req.ground_truth = Some(pb::GroundTruth {
            goal: Some(pb::Point2 { x: 1.0, y: 1.0 }),
            reference_path: path.clone(),
            geodesic_start_distance_m: None,
        });
        h.grpc.create_episode(authed(req, KEY_A)).await.unwrap();
    }
    let mut seen = 0;
    let mut pages = 0;
    let mut token = String::new();
    loop {
        let page = h
            .grpc
            .list_episodes(authed(
                pb::ListEpisodesRequest {
                    page_size: 500,
                    page_token: token.clone(),
                },
                KEY_A,
            ))
            .await
            .unwrap()
            .into_inner();
        assert!(prost::Message::encoded_len(&page) <= 1 << 20);
        for e in &page.episodes {
            let gt = e.config.as_ref().unwrap().ground_truth.as_ref().unwrap();
            assert!(gt.reference_path.is_empty(), "a summary");
            assert!(gt.goal.is_some());
        }
        seen += page.episodes.len();
        pages += 1;
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(seen, 20);
    assert!(pages > 1, "cut by size, not count");
    // The whole configuration stays on GetEpisode.
    let page = h
        .grpc
        .list_episodes(authed(pb::ListEpisodesRequest::default(), KEY_A))
        .await
        .unwrap()
        .into_inner();
    let full = h
        .grpc
        .get_episode(authed(
            pb::GetEpisodeRequest {
                episode_id: page.episodes[0].id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    let gt = full.config.unwrap().ground_truth.unwrap();
    assert_eq!(gt.reference_path.len(), 10_000);
    h.server.shutdown().await;
}

#[tokio::test]
async fn restart_keeps_episodes_and_observations() {
    let dir = temp_dir();
    let id = {
        let mut h = Harness::start(&dir).await;
        let ep = h
            .grpc
            .create_episode(authed(create_req("survive a restart"), KEY_A))
            .await
            .unwrap()
            .into_inner();
        for (i, x) in [0.0, 0.25, 0.5].iter().enumerate() {
            h.grpc
                .observe(authed(observation(&ep.id, *x, Some(i as u64)), KEY_A))
                .await
                .unwrap();
        }
        h.server.shutdown().await;
        ep.id
    };
    let mut h = Harness::start(&dir).await;
    let ep = h
        .grpc
        .get_episode(authed(
            pb::GetEpisodeRequest {
                episode_id: id.clone(),
            },
            KEY_A,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ep.observations, 3);
    assert!((ep.path_length_m - 0.5).abs() < 1e-9);
    assert_eq!(ep.last_pose.unwrap().x, 0.5);
    // A retried observation (same sequence) is answered from the store, not applied twice.
    let again = h
        .grpc
        .observe(authed(observation(&id, 0.5, Some(2)), KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.sequence, Some(2));
    // And the episode goes on.
    h.grpc
        .observe(authed(observation(&id, 0.75, Some(3)), KEY_A))
        .await
        .unwrap();
    let ep = h
        .grpc
        .get_episode(authed(pb::GetEpisodeRequest { episode_id: id }, KEY_A))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ep.observations, 4);
    h.server.shutdown().await;
}
