//! Helpers shared by the server's integration tests (and, by path, its core's unit tests).
#![allow(clippy::unwrap_used, dead_code)]

use lavira_proto::v1 as pb;
use lavira_server::store::sqlite::SqliteStore;
use lavira_server::store::{
    DecisionRecord, EntryChanges, EntryRow, EpisodeRecord, EpisodeStore, ObservationRecord, Page,
    StoreError, ViewListing, ViewRecord,
};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

/// The SQLite store, counting the reads of whole decision rows and of thumbnails, and
/// sleeping `write_delay` in every write (a slow disk or a remote database).
pub struct HookedStore {
    pub inner: SqliteStore,
    pub write_delay: Duration,
    pub decision_reads: AtomicUsize,
    pub episode_reads: AtomicUsize,
    pub thumbnail_reads: AtomicUsize,
}

impl HookedStore {
    pub fn new(inner: SqliteStore) -> Self {
        Self {
            inner,
            write_delay: Duration::ZERO,
            decision_reads: AtomicUsize::new(0),
            episode_reads: AtomicUsize::new(0),
            thumbnail_reads: AtomicUsize::new(0),
        }
    }

    fn write(&self) {
        if !self.write_delay.is_zero() {
            std::thread::sleep(self.write_delay);
        }
    }
}

impl EpisodeStore for HookedStore {
    fn create_episode(&self, r: &EpisodeRecord, max_open: u32) -> Result<(), StoreError> {
        self.write();
        self.inner.create_episode(r, max_open)
    }
    fn get_episode(&self, tenant: &str, id: &str) -> Result<Option<EpisodeRecord>, StoreError> {
        self.episode_reads.fetch_add(1, Ordering::SeqCst);
        self.inner.get_episode(tenant, id)
    }
    fn list_episodes(
        &self,
        tenant: &str,
        limit: u32,
        cursor: Option<i64>,
    ) -> Result<Page, StoreError> {
        self.inner.list_episodes(tenant, limit, cursor)
    }
    fn update_episode(&self, r: &EpisodeRecord) -> Result<(), StoreError> {
        self.write();
        self.inner.update_episode(r)
    }
    fn commit_observation(
        &self,
        r: &EpisodeRecord,
        o: &ObservationRecord,
        d: Option<&DecisionRecord>,
        entries: &EntryChanges,
        keep_lease: bool,
    ) -> Result<(), StoreError> {
        self.write();
        self.inner.commit_observation(r, o, d, entries, keep_lease)
    }
    fn entries(&self, episode: &str) -> Result<Vec<EntryRow>, StoreError> {
        self.inner.entries(episode)
    }
    fn poses(&self, episode: &str) -> Result<Vec<[f64; 3]>, StoreError> {
        self.inner.poses(episode)
    }
    fn observation_by_sequence(
        &self,
        episode: &str,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        self.inner.observation_by_sequence(episode, sequence)
    }
    fn observations(&self, episode: &str) -> Result<Vec<ObservationRecord>, StoreError> {
        self.inner.observations(episode)
    }
    fn decisions(&self, episode: &str) -> Result<Vec<DecisionRecord>, StoreError> {
        self.decision_reads.fetch_add(1, Ordering::SeqCst);
        self.inner.decisions(episode)
    }
    fn thumbnails(&self, episode: &str) -> Result<Vec<(u32, Vec<u8>)>, StoreError> {
        self.thumbnail_reads.fetch_add(1, Ordering::SeqCst);
        self.inner.thumbnails(episode)
    }
    fn put_views(
        &self,
        episode: &str,
        decision: u32,
        views: &[ViewRecord],
        at: f64,
        max_episode_bytes: u64,
    ) -> Result<(), StoreError> {
        self.write();
        self.inner
            .put_views(episode, decision, views, at, max_episode_bytes)
    }
    fn view(
        &self,
        episode: &str,
        decision: u32,
        name: &str,
    ) -> Result<Option<ViewRecord>, StoreError> {
        self.inner.view(episode, decision, name)
    }
    fn view_listing(&self, episode: &str) -> Result<Vec<ViewListing>, StoreError> {
        self.inner.view_listing(episode)
    }
    fn prune_views(&self, before: f64) -> Result<u64, StoreError> {
        self.inner.prune_views(before)
    }
}

/// A stand-in model provider: the planner always navigates front, the grounder points at the
/// lower middle of the image. Real HTTP on 127.0.0.1:0.
pub fn model_stub() -> String {
    model_stub_calling(|| {})
}

/// As [`model_stub`], running `on_call` as each request arrives (while the caller waits).
pub fn model_stub_calling(on_call: impl Fn() + Clone + Send + Sync + 'static) -> String {
    model_stub_delayed(move || {
        on_call();
        std::time::Duration::ZERO
    })
}

/// As [`model_stub`], answering each request after the delay `delay()` returns for it
/// (an asynchronous wait: slow answers overlap as a real provider's do).
pub fn model_stub_delayed(
    delay: impl Fn() -> std::time::Duration + Clone + Send + Sync + 'static,
) -> String {
    model_stub_answering(move |_| StubAnswer {
        delay: delay(),
        status: 200,
    })
}

/// How the stub answers one request: after `delay`, with `status` (200: the stub's answer;
/// anything else: that status and an error body).
#[derive(Debug, Clone, Copy)]
pub struct StubAnswer {
    pub delay: std::time::Duration,
    pub status: u16,
}

/// Which stage a request to the stub is for.
pub fn is_grounding(body: &serde_json::Value) -> bool {
    body["response_format"]["json_schema"]["name"] == "vision_action"
}

/// As [`model_stub`], answering each request (its JSON body) as `answer` says.
pub fn model_stub_answering(
    answer: impl Fn(&serde_json::Value) -> StubAnswer + Clone + Send + Sync + 'static,
) -> String {
    use axum::response::IntoResponse;
    use axum::routing::post;
    let app = axum::Router::new().route(
        "/v1/chat/completions",
        post(move |axum::Json(body): axum::Json<serde_json::Value>| async move {
            let how = answer(&body);
            if !how.delay.is_zero() {
                tokio::time::sleep(how.delay).await;
            }
            if how.status != 200 {
                let status = axum::http::StatusCode::from_u16(how.status)
                    .unwrap_or(axum::http::StatusCode::INTERNAL_SERVER_ERROR);
                let error = serde_json::json!({ "error": { "message": "stub failure" } });
                return (status, axum::Json(error)).into_response();
            }
            let content = if is_grounding(&body) {
                r#"{"bbox_2d": [450, 500, 550, 800], "description": "floor", "decision": "NAVIGATE"}"#
            } else {
                r#"{"progress": "", "reasoning": "", "action": "navigate", "direction": "front"}"#
            };
            axum::Json(serde_json::json!({
                "choices": [{ "message": { "role": "assistant", "content": content } }],
                "usage": { "prompt_tokens": 10, "completion_tokens": 5 }
            }))
            .into_response()
        }),
    );
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let addr = listener.local_addr().unwrap();
    on_own_runtime(move || async move {
        let listener = tokio::net::TcpListener::from_std(listener).unwrap();
        axum::serve(listener, app).await.unwrap();
    });
    format!("http://{addr}/v1")
}

/// Raw RGB (grey) and depth (`depth_m` everywhere) images of one view.
pub fn raw_view(name: &str, w: u32, h: u32, depth_m: f32) -> pb::ViewImages {
    pb::ViewImages {
        name: name.into(),
        rgb: Some(pb::Image {
            encoding: pb::ImageEncoding::Rgb8 as i32,
            width: w,
            height: h,
            data: vec![128; (w * h * 3) as usize],
        }),
        depth: Some(pb::Image {
            encoding: pb::ImageEncoding::DepthF32 as i32,
            width: w,
            height: h,
            data: std::iter::repeat_n(depth_m.to_le_bytes(), (w * h) as usize)
                .flatten()
                .collect(),
        }),
    }
}

/// Four 640×480 views, 2 m of depth everywhere, at (`x`, 0) facing +x.
pub fn observation(episode: &str, x: f64, seq: Option<u64>) -> pb::ObserveRequest {
    pb::ObserveRequest {
        episode_id: episode.into(),
        pose: Some(pb::Pose {
            x,
            y: 0.0,
            yaw: 0.0,
        }),
        // One sensor time for all: the tests' concurrent clients send in no fixed order, and
        // the server refuses a time earlier than the episode's last.
        timestamp_s: 0.0,
        views: ["front", "left", "right", "back"]
            .iter()
            .map(|n| raw_view(n, 640, 480, 2.0))
            .collect(),
        sequence: seq,
    }
}

/// A database of its own on the test PostgreSQL (`LAVIRA_TEST_DATABASE_URL`, which `.ci/run`
/// sets from `.ci/postgres-start`), so tests run in parallel without meeting. `None`, with
/// the reason printed, when no server is given; with `LAVIRA_REQUIRE_POSTGRES=1` (CI) that
/// is a failure instead.
pub fn fresh_database(test: &str) -> Option<String> {
    let Ok(base) = std::env::var("LAVIRA_TEST_DATABASE_URL") else {
        assert!(
            std::env::var("LAVIRA_REQUIRE_POSTGRES").as_deref() != Ok("1"),
            "{test}: LAVIRA_REQUIRE_POSTGRES=1 but LAVIRA_TEST_DATABASE_URL is unset"
        );
        // Written to stderr itself, not through `eprintln!`, which the test harness
        // captures: the skip shows in every run's output.
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED {test}: needs PostgreSQL; set LAVIRA_TEST_DATABASE_URL \
             (eval \"$(.ci/postgres-start)\" starts one)"
        );
        return None;
    };
    let name = format!("lavira_t_{}", uuid::Uuid::new_v4().simple());
    let create = format!("CREATE DATABASE {name}");
    with_client(&base, |client| async move {
        client.batch_execute(&create).await.unwrap();
    });
    let (prefix, _) = base.rsplit_once('/').unwrap();
    Some(format!("{prefix}/{name}"))
}

/// Runs one SQL query on `url` and returns the rows (for checks of what replicas stored).
pub fn query(url: &str, sql: &str) -> Vec<tokio_postgres::Row> {
    let sql = sql.to_owned();
    with_client(url, |client| async move {
        client.query(&sql, &[]).await.unwrap()
    })
}

/// Runs `f` with a connection to `url` on a thread and runtime of its own, so sync and
/// async tests alike can call it.
fn with_client<T, F>(url: &str, f: impl FnOnce(tokio_postgres::Client) -> F + Send + 'static) -> T
where
    T: Send + 'static,
    F: std::future::Future<Output = T>,
{
    let url = url.to_owned();
    on_own_runtime(move || async move {
        let (client, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls)
            .await
            .unwrap();
        tokio::spawn(conn);
        f(client).await
    })
    .join()
    .unwrap()
}

/// Runs the future `make` returns on a new thread with a current-thread runtime of its own,
/// independent of the calling test's runtime (if any).
pub fn on_own_runtime<T, F>(make: impl FnOnce() -> F + Send + 'static) -> std::thread::JoinHandle<T>
where
    T: Send + 'static,
    F: std::future::Future<Output = T>,
{
    std::thread::spawn(move || {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
            .block_on(make())
    })
}

/// `msg` with the development tenant's key (the tenant of a server without `[[tenants]]`).
pub fn dev_authed<T>(msg: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut()
        .insert("authorization", "Bearer dev-key".parse().unwrap());
    r
}

/// A free loopback port, for a program that binds by number (a child process, nginx).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Settings of a server on 127.0.0.1:0 (all three listeners) whose two stages call the model
/// provider at `model_url` (profile `stub`, model `stub-model`, priced so spend is counted).
pub fn stub_settings(
    data_dir: &std::path::Path,
    model_url: &str,
) -> lavira_server::config::Settings {
    lavira_server::config::Settings {
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: "127.0.0.1:0".parse().unwrap(),
        admin_addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: data_dir.to_path_buf(),
        profiles: format!(
            "[stub]\nbase_url = \"{model_url}\"\nmodel = \"stub-model\"\n\
             [stub.prices]\ninput = 2.5\ncached_input = 1.25\noutput = 10.0\n"
        )
        .parse()
        .unwrap(),
        stages: "language_action = \"stub\"\nvision_action = \"stub\"\n"
            .parse()
            .unwrap(),
        ..Default::default()
    }
}

pub type DevClient =
    lavira_proto::v1::navigation_client::NavigationClient<tonic::transport::Channel>;

/// Creates an episode of the development tenant.
pub async fn create_dev_episode(c: &mut DevClient) -> pb::Episode {
    c.create_episode(dev_authed(pb::CreateEpisodeRequest {
        instruction: "walk to the armchair".into(),
        ..Default::default()
    }))
    .await
    .unwrap()
    .into_inner()
}

/// Creates an episode and sends its first observation, which takes a decision.
pub async fn episode_with_one_decision(c: &mut DevClient) -> pb::Episode {
    let ep = create_dev_episode(c).await;
    let r = c
        .observe(dev_authed(observation(&ep.id, 0.0, Some(0))))
        .await
        .unwrap()
        .into_inner();
    assert!(r.decision.is_some());
    ep
}

/// Asserts that gRPC health reports `lavira.v1.Navigation` serving over `channel`.
pub async fn assert_navigation_serving(channel: tonic::transport::Channel) {
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "lavira.v1.Navigation".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        status.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
}

/// A client of the server at `addr`, allowed to send four raw views in one message.
pub async fn dev_client(addr: std::net::SocketAddr) -> DevClient {
    DevClient::connect(format!("http://{addr}"))
        .await
        .unwrap()
        .max_encoding_message_size(64 << 20)
}
