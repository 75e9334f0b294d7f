//! The server's guards against hostile or unlucky clients, through the real listeners on
//! 127.0.0.1:0: half-sent HTTP requests (slowloris), failed-auth throttling, load shedding
//! at the in-flight cap, and per-tenant request rates and concurrent decisions.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use crate::support;

use futures::StreamExt;
use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use lavira_server::config::{Settings, TenantConfig};
use lavira_server::server::RunningServer;
use sha2::{Digest, Sha256};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Request;
use tonic::transport::Channel;

const KEY_A: &str = "key-of-tenant-a";
const KEY_B: &str = "key-of-tenant-b";

fn temp_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("lavira-abuse-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tenant(id: &str, key: &str) -> TenantConfig {
    TenantConfig {
        id: id.into(),
        api_key_sha256: Some(hex::encode(Sha256::digest(key.as_bytes()))),
        api_key_env: None,
        max_open_episodes: Some(100),
        admin: false,
        daily_usd: None,
        daily_tokens: None,
        total_usd: None,
        total_tokens: None,
        requests_per_s: None,
        max_concurrent_decisions: None,
    }
}

/// Tenants `a` and `b`; model calls take `model_delay`.
fn settings(model_delay: Duration) -> Settings {
    let url = support::model_stub_delayed(move || model_delay);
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
        admin_addr: "127.0.0.1:0".parse().unwrap(),
        data_dir: temp_dir(),
        tenants: vec![tenant("a", KEY_A), tenant("b", KEY_B)],
        shutdown_grace_s: 5.0,
        profiles,
        stages,
        ..Settings::default()
    }
}

async fn grpc(server: &RunningServer) -> NavigationClient<Channel> {
    NavigationClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

fn authed<T>(key: &str, msg: T) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {key}").parse().unwrap());
    r
}

async fn create(c: &mut NavigationClient<Channel>, key: &str) -> String {
    c.create_episode(authed(
        key,
        pb::CreateEpisodeRequest {
            instruction: "walk to the armchair".into(),
            ..Default::default()
        },
    ))
    .await
    .unwrap()
    .into_inner()
    .id
}

/// 300 HTTP requests sent up to the middle of their headers and left there: other clients
/// are served at once beside them (HTTP and gRPC), and the server closes every one of them
/// once the header-read timeout (1 s here) is over. A keep-alive connection left idle
/// after a request is closed too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_sent_requests_are_closed_after_the_header_timeout_and_block_nobody() {
    const SLOW: usize = 300;
    let mut s = settings(Duration::ZERO);
    s.limits.header_read_timeout_s = 1.0;
    let server = RunningServer::start(s).await.unwrap();
    let addr = server.http_addr;
    let opened = Instant::now();
    let mut slow = Vec::with_capacity(SLOW);
    for _ in 0..SLOW {
        let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
        tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: lavira\r\nX-Slow: ")
            .await
            .unwrap();
        slow.push(tcp);
    }
    // An idle keep-alive connection: one full request answered, then nothing.
    let mut idle = tokio::net::TcpStream::connect(addr).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: lavira\r\n\r\n")
        .await
        .unwrap();
    let mut buf = [0u8; 1024];
    let n = idle.read(&mut buf).await.unwrap();
    assert!(buf[..n].starts_with(b"HTTP/1.1 200"), "{:?}", &buf[..n]);

    // Others are served beside them.
    let http = reqwest::Client::new();
    let t = Instant::now();
    let r = http
        .get(format!("http://{addr}/healthz"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let http_beside = t.elapsed();
    let t = Instant::now();
    let mut c = grpc(&server).await;
    create(&mut c, KEY_A).await;
    let grpc_beside = t.elapsed();
    assert!(http_beside < Duration::from_millis(500), "{http_beside:?}");
    assert!(grpc_beside < Duration::from_millis(500), "{grpc_beside:?}");

    // Every half-sent request is closed by the server (EOF or reset) soon after 1 s.
    let mut last_closed = Duration::ZERO;
    for mut tcp in slow {
        let read = tokio::time::timeout(Duration::from_secs(5), tcp.read(&mut buf)).await;
        match read {
            Ok(Ok(_)) | Ok(Err(_)) => last_closed = last_closed.max(opened.elapsed()),
            Err(_) => panic!("a half-sent request was still open after 5 s"),
        }
    }
    let idle_read = tokio::time::timeout(Duration::from_secs(5), idle.read(&mut buf)).await;
    assert!(
        matches!(idle_read, Ok(Ok(0)) | Ok(Err(_))),
        "the idle keep-alive connection was not closed: {idle_read:?}"
    );
    eprintln!(
        "{SLOW} half-sent requests: HTTP beside them {http_beside:?}, gRPC {grpc_beside:?}, \
         the last closed {last_closed:?} after they were opened"
    );
    assert!(last_closed < Duration::from_secs(4), "{last_closed:?}");
    server.shutdown().await;
}

/// Past `auth_failures_per_minute` wrong keys from one address, that address's wrong
/// keys are answered RESOURCE_EXHAUSTED with the wait (gRPC `RetryInfo`, HTTP
/// `Retry-After`) instead of UNAUTHENTICATED; a right key from it is still served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failed_authentications_are_throttled_per_address() {
    use tonic_types::StatusExt;
    let mut s = settings(Duration::ZERO);
    s.limits.auth_failures_per_minute = 5;
    let server = RunningServer::start(s).await.unwrap();
    let mut c = grpc(&server).await;
    let list = || pb::ListEpisodesRequest::default();
    for _ in 0..5 {
        let e = c.list_episodes(authed("wrong", list())).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
    }
    let e = c.list_episodes(authed("wrong", list())).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("failed authentications"), "{e:?}");
    let wait = e
        .get_details_retry_info()
        .and_then(|r| r.retry_delay)
        .unwrap();
    assert!(wait > Duration::from_secs(50), "{wait:?}");
    // The right key is admitted: failures never refuse it.
    c.list_episodes(authed(KEY_A, list())).await.unwrap();
    let http = reqwest::Client::new();
    let get = |key: &'static str| {
        http.get(format!("http://{}/v1/episodes", server.http_addr))
            .header("authorization", format!("Bearer {key}"))
            .send()
    };
    let r = get("wrong").await.unwrap();
    assert_eq!(r.status(), 429);
    let secs: u64 = r.headers()["retry-after"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!((50..=60).contains(&secs), "{secs}");
    assert_eq!(get(KEY_A).await.unwrap().status(), 200);
    server.shutdown().await;
}

/// A raw HTTP/2 connection to the gRPC listener, for requests whose body is trickled.
async fn h2_connection(
    addr: std::net::SocketAddr,
) -> hyper::client::conn::http2::SendRequest<
    http_body_util::StreamBody<
        std::pin::Pin<
            Box<
                dyn futures::Stream<
                        Item = Result<hyper::body::Frame<bytes::Bytes>, std::convert::Infallible>,
                    > + Send,
            >,
        >,
    >,
> {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (send, conn) = hyper::client::conn::http2::handshake(
        hyper_util::rt::TokioExecutor::new(),
        hyper_util::rt::TokioIo::new(tcp),
    )
    .await
    .unwrap();
    tokio::spawn(conn);
    send
}

/// An `Observe` whose message declares `declared` bytes and then arrives `chunk` bytes
/// every `gap`, `chunks` times at most: the gRPC status (or the connection's error) and
/// when it came.
async fn trickled_observe(
    addr: std::net::SocketAddr,
    key: Option<&str>,
    declared: u32,
    chunks: usize,
    gap: Duration,
) -> (String, Duration) {
    let mut send = h2_connection(addr).await;
    let mut prefix = vec![0u8];
    prefix.extend_from_slice(&declared.to_be_bytes());
    let first =
        futures::stream::once(
            async move { Ok(hyper::body::Frame::data(bytes::Bytes::from(prefix))) },
        );
    let rest = futures::stream::iter(0..chunks).then(move |_| async move {
        tokio::time::sleep(gap).await;
        Ok(hyper::body::Frame::data(bytes::Bytes::from_static(
            &[0x0a; 16],
        )))
    });
    let body: std::pin::Pin<Box<dyn futures::Stream<Item = _> + Send>> =
        Box::pin(first.chain(rest));
    let mut req = hyper::Request::post(format!("http://{addr}/lavira.v1.Navigation/Observe"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    if let Some(k) = key {
        req = req.header("authorization", format!("Bearer {k}"));
    }
    let started = Instant::now();
    let response = send
        .send_request(req.body(http_body_util::StreamBody::new(body)).unwrap())
        .await;
    let status = match response {
        Err(e) => format!("error: {e}"),
        Ok(r) => match r.headers().get("grpc-status") {
            Some(s) => s.to_str().unwrap().to_string(),
            None => {
                // The status comes in the trailers once the server gave up on the body.
                use http_body_util::BodyExt;
                match r.into_body().collect().await {
                    Ok(b) => b
                        .trailers()
                        .and_then(|t| t.get("grpc-status"))
                        .map(|s| s.to_str().unwrap().to_string())
                        .unwrap_or_default(),
                    Err(e) => format!("error: {e}"),
                }
            }
        },
    };
    (status, started.elapsed())
}

/// An HTTP/1 `POST` of an observation declaring `declared` bytes of body, then sent
/// `chunk` bytes every `gap` (`chunks` times at most) until the server answers: the status
/// line it answered (empty when it only closed) and when.
async fn trickled_post(
    addr: std::net::SocketAddr,
    key: Option<&str>,
    declared: usize,
    chunks: usize,
    gap: Duration,
) -> (String, Duration) {
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = key.map_or(String::new(), |k| format!("Authorization: Bearer {k}\r\n"));
    let head = format!(
        "POST /v1/episodes/0123456789abcdef0123456789abcdef/observations HTTP/1.1\r\n\
         Host: lavira\r\nContent-Type: application/json\r\n{auth}\
         Content-Length: {declared}\r\n\r\n{{"
    );
    let started = Instant::now();
    tcp.write_all(head.as_bytes()).await.unwrap();
    let mut buf = vec![0u8; 4096];
    for _ in 0..chunks {
        tokio::select! {
            read = tcp.read(&mut buf) => {
                let n = read.unwrap_or(0);
                let text = String::from_utf8_lossy(&buf[..n]);
                return (text.lines().next().unwrap_or_default().to_string(), started.elapsed());
            }
            () = tokio::time::sleep(gap) => {
                if tcp.write_all(b"\"aaaaaaaaaaaaaa").await.is_err() {
                    break;
                }
            }
        }
    }
    let n = tokio::time::timeout(Duration::from_secs(5), tcp.read(&mut buf))
        .await
        .map_or(0, |r| r.unwrap_or(0));
    let text = String::from_utf8_lossy(&buf[..n]);
    (
        text.lines().next().unwrap_or_default().to_string(),
        started.elapsed(),
    )
}

/// 512 connections per listener send an observation's headers without a (right) key and
/// then trickle its body, declared 64 MiB: each is answered at once, its body unread, and
/// holds nothing. An authenticated observation beside them answers within 100 ms (the
/// assertion allows for a loaded machine; the figure is printed) and the server's RSS
/// grows less than 64 MiB. Loopback only; every loop is bounded (200 chunks at most).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unauthenticated_slow_bodies_are_answered_unread_and_hold_nothing() {
    const SLOW: usize = 512;
    let server = RunningServer::start(settings(Duration::ZERO))
        .await
        .unwrap();
    let mut c = grpc(&server).await;
    let (e_http, e_grpc) = (create(&mut c, KEY_A).await, create(&mut c, KEY_A).await);
    let http = reqwest::Client::new();
    let observe_http = |id: &str, x: f64, seq: u64| {
        let body = serde_json::to_vec(&support::observation(id, x, Some(seq))).unwrap();
        http.post(format!(
            "http://{}/v1/episodes/{id}/observations",
            server.http_addr
        ))
        .header("authorization", format!("Bearer {KEY_A}"))
        .header("content-type", "application/json")
        .body(body)
        .send()
    };
    // One of each first, so the baseline holds an episode's state and the first decision.
    assert_eq!(observe_http(&e_http, 0.0, 0).await.unwrap().status(), 200);
    c.observe(authed(KEY_A, support::observation(&e_grpc, 0.0, Some(0))))
        .await
        .unwrap();
    let rss = lavira_server::service::metrics::resident_bytes;
    let before = rss().unwrap_or(0);

    let gap = Duration::from_millis(50);
    let mut slow = Vec::with_capacity(2 * SLOW);
    for i in 0..SLOW {
        let key = (i % 2 == 0).then_some("wrong");
        let (h, g) = (server.http_addr, server.grpc_addr);
        slow.push(tokio::spawn(async move {
            ("http", trickled_post(h, key, 64 << 20, 200, gap).await)
        }));
        slow.push(tokio::spawn(async move {
            ("grpc", trickled_observe(g, key, 64 << 20, 200, gap).await)
        }));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t = Instant::now();
    assert_eq!(observe_http(&e_http, 0.1, 1).await.unwrap().status(), 200);
    let http_beside = t.elapsed();
    let t = Instant::now();
    c.observe(authed(KEY_A, support::observation(&e_grpc, 0.1, Some(1))))
        .await
        .unwrap();
    let grpc_beside = t.elapsed();
    let after = rss().unwrap_or(0);

    let mut answers: std::collections::BTreeMap<(String, String), usize> = Default::default();
    let mut slowest = Duration::ZERO;
    for task in slow {
        let (listener, (answer, took)) = task.await.unwrap();
        slowest = slowest.max(took);
        *answers.entry((listener.to_string(), answer)).or_default() += 1;
    }
    let grown = after.saturating_sub(before);
    eprintln!(
        "{SLOW} slow unauthenticated bodies per listener: answers {answers:?}, the slowest \
         after {slowest:?}; an observation beside them: HTTP {http_beside:?}, gRPC \
         {grpc_beside:?}; RSS {} -> {} MiB (+{} MiB)",
        before >> 20,
        after >> 20,
        grown >> 20
    );
    // Wrong key or none: UNAUTHENTICATED (HTTP 401, gRPC 16), or past the failures the
    // address may make (all come from 127.0.0.1 here) RESOURCE_EXHAUSTED (429, 8). A client
    // still writing when the server answers and closes may lose the answer to the reset
    // (HTTP: nothing read; gRPC: a connection error); that too is the server letting go.
    // No connection was kept open to trickle on: each would have taken 10 s.
    let count = |listener: &str, outcomes: &[&str]| {
        answers
            .iter()
            .filter(|((l, a), _)| l == listener && outcomes.iter().any(|o| a.starts_with(o)))
            .map(|(_, n)| n)
            .sum::<usize>()
    };
    for (listener, refused, closed) in [
        ("http", ["HTTP/1.1 401", "HTTP/1.1 429"], ""),
        ("grpc", ["16", "8"], "error: "),
    ] {
        let refused = count(listener, &refused);
        let lost = answers
            .iter()
            .filter(|((l, a), _)| {
                l == listener
                    && (a.as_str() == closed || (!closed.is_empty() && a.starts_with(closed)))
            })
            .map(|(_, n)| n)
            .sum::<usize>();
        assert_eq!(refused + lost, SLOW, "{listener}: {answers:?}");
        assert!(refused >= SLOW * 9 / 10, "{listener}: {answers:?}");
    }
    assert!(slowest < Duration::from_secs(5), "{slowest:?}");
    assert!(grown < 64 << 20, "RSS grew {grown} bytes");
    assert!(http_beside < Duration::from_millis(500), "{http_beside:?}");
    assert!(grpc_beside < Duration::from_millis(500), "{grpc_beside:?}");
    server.shutdown().await;
}

/// With a key, a body (HTTP) or a message (gRPC) must still arrive within
/// `limits.body_read_timeout_s` once begun: one trickled slower is refused
/// INVALID_ARGUMENT naming `body`, soon after the deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_authenticated_body_past_its_read_deadline_is_refused() {
    let mut s = settings(Duration::ZERO);
    s.limits.body_read_timeout_s = 1.0;
    let server = RunningServer::start(s).await.unwrap();
    let gap = Duration::from_millis(100);
    let (line, took) = trickled_post(server.http_addr, Some(KEY_A), 100_000, 60, gap).await;
    assert!(line.starts_with("HTTP/1.1 400"), "{line}");
    assert!(took < Duration::from_secs(3), "{took:?}");
    let (status, took) = trickled_observe(server.grpc_addr, Some(KEY_A), 100_000, 60, gap).await;
    assert_eq!(status, "3", "INVALID_ARGUMENT");
    assert!(took < Duration::from_secs(3), "{took:?}");
    // And a body that is merely large, sent at once with a wrong key, is answered 401.
    let r = reqwest::Client::new()
        .post(format!(
            "http://{}/v1/episodes/0123456789abcdef0123456789abcdef/observations",
            server.http_addr
        ))
        .header("authorization", "Bearer wrong")
        .body(vec![b' '; 1 << 20])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    server.shutdown().await;
}

/// At `max_requests_in_flight` (two slow decisions), a third request is refused at once:
/// HTTP 503 with `Retry-After`, gRPC RESOURCE_EXHAUSTED. Once they answer, it is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_past_the_in_flight_cap_are_shed() {
    let mut s = settings(Duration::from_millis(1500));
    s.limits.max_requests_in_flight = 2;
    let server = RunningServer::start(s).await.unwrap();
    let mut c = grpc(&server).await;
    let (e1, e2) = (create(&mut c, KEY_A).await, create(&mut c, KEY_A).await);
    let http = reqwest::Client::new();
    let observe_http = |id: String| {
        let http = http.clone();
        let url = format!("http://{}/v1/episodes/{id}/observations", server.http_addr);
        let body = serde_json::to_vec(&support::observation(&id, 0.0, Some(0))).unwrap();
        tokio::spawn(async move {
            http.post(url)
                .header("authorization", format!("Bearer {KEY_A}"))
                .header("content-type", "application/json")
                .body(body)
                .send()
                .await
                .unwrap()
                .status()
        })
    };
    let (d1, d2) = (observe_http(e1), observe_http(e2));
    tokio::time::sleep(Duration::from_millis(500)).await;
    let t = Instant::now();
    let r = http
        .get(format!("http://{}/v1/episodes", server.http_addr))
        .header("authorization", format!("Bearer {KEY_A}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "RESOURCE_EXHAUSTED", "{body}");
    assert!(
        t.elapsed() < Duration::from_millis(300),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(d1.await.unwrap(), 200);
    assert_eq!(d2.await.unwrap(), 200);
    let r = http
        .get(format!("http://{}/v1/episodes", server.http_addr))
        .header("authorization", format!("Bearer {KEY_A}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);

    // gRPC: the same with two slow observations on the gRPC listener.
    let (g1, g2) = (create(&mut c, KEY_A).await, create(&mut c, KEY_A).await);
    let observe_grpc = |id: String| {
        let mut c = c.clone();
        tokio::spawn(async move {
            c.observe(authed(KEY_A, support::observation(&id, 0.0, Some(0))))
                .await
                .map(|_| ())
        })
    };
    let (o1, o2) = (observe_grpc(g1), observe_grpc(g2));
    tokio::time::sleep(Duration::from_millis(500)).await;
    let e = c
        .list_episodes(authed(KEY_A, pb::ListEpisodesRequest::default()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    o1.await.unwrap().unwrap();
    o2.await.unwrap().unwrap();
    server.shutdown().await;
}

/// A tenant's `requests_per_s` and `max_concurrent_decisions` refuse it RESOURCE_EXHAUSTED
/// past them; the other tenant is unaffected, and a refused decision leaves its episode
/// to be observed again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenant_rate_and_decision_limits() {
    let mut s = settings(Duration::from_millis(1000));
    s.tenants[0].requests_per_s = Some(4.0);
    s.tenants[1].max_concurrent_decisions = Some(1);
    let server = RunningServer::start(s).await.unwrap();
    let mut c = grpc(&server).await;
    let list = || pb::ListEpisodesRequest::default();
    let mut refused = 0;
    for _ in 0..8 {
        match c.list_episodes(authed(KEY_A, list())).await {
            Ok(_) => {}
            Err(e) => {
                use tonic_types::StatusExt;
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
                assert!(e.message().contains("requests/s"), "{e:?}");
                let wait = e.get_details_retry_info().and_then(|r| r.retry_delay);
                assert!(
                    wait.is_some_and(|w| w <= Duration::from_millis(250)),
                    "{e:?}"
                );
                refused += 1;
            }
        }
    }
    assert!(refused >= 3, "{refused} of 8 refused at 4 requests/s");
    for _ in 0..8 {
        c.list_episodes(authed(KEY_B, list())).await.unwrap();
    }

    let (b1, b2) = (create(&mut c, KEY_B).await, create(&mut c, KEY_B).await);
    let first = {
        let mut c = c.clone();
        tokio::spawn(async move {
            c.observe(authed(KEY_B, support::observation(&b1, 0.0, Some(0))))
                .await
        })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    let e = c
        .observe(authed(KEY_B, support::observation(&b2, 0.0, Some(0))))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("decisions at once"), "{e:?}");
    assert!(
        first
            .await
            .unwrap()
            .unwrap()
            .into_inner()
            .decision
            .is_some()
    );
    // The refused observation goes through once the first decision has answered.
    let again = c
        .observe(authed(KEY_B, support::observation(&b2, 0.0, Some(0))))
        .await
        .unwrap()
        .into_inner();
    assert!(again.decision.is_some(), "{again:?}");
    server.shutdown().await;
}
