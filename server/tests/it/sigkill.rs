//! Kill the real binary with SIGKILL mid-episode and start it again on the same data dir:
//! every acknowledged observation is still there and the episode goes on.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
#![cfg(unix)]

use crate::support;
use crate::support::free_port;

use lavira_proto::v1 as pb;
use lavira_proto::v1::navigation_client::NavigationClient;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tonic::Request;

/// Kills the server if the test fails half-way, so no process outlives it.
pub struct Server(pub Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(dir: &std::path::Path, grpc: u16, http: u16) -> Server {
    spawn_with(
        dir,
        grpc,
        http,
        &["--data-dir", dir.join("data").to_str().unwrap()],
    )
}

/// The server binary on `dir/config.toml` and the given ports, with `extra` flags; its
/// log goes to `dir/server-<grpc>.log`.
pub fn spawn_with(dir: &std::path::Path, grpc: u16, http: u16, extra: &[&str]) -> Server {
    spawn_on(dir, [grpc, http, 0], extra)
}

/// As [`spawn_with`], the admin listener on a port of the caller's too (0: any).
pub fn spawn_on(dir: &std::path::Path, [grpc, http, admin]: [u16; 3], extra: &[&str]) -> Server {
    let log = std::fs::File::create(dir.join(format!("server-{grpc}.log"))).unwrap();
    Server(
        Command::new(env!("CARGO_BIN_EXE_lavira-server"))
            .args([
                "--config",
                dir.join("config.toml").to_str().unwrap(),
                "--grpc-addr",
                &format!("127.0.0.1:{grpc}"),
                "--http-addr",
                &format!("127.0.0.1:{http}"),
                "--admin-addr",
                &format!("127.0.0.1:{admin}"),
            ])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::from(log))
            .spawn()
            .unwrap(),
    )
}

pub async fn connect(grpc: u16) -> NavigationClient<tonic::transport::Channel> {
    for _ in 0..200 {
        if let Ok(c) = NavigationClient::connect(format!("http://127.0.0.1:{grpc}")).await {
            return c;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("server did not come up");
}

pub fn authed<T>(msg: T) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", "Bearer dev-key".parse().unwrap());
    r
}

pub fn observation(id: &str, x: f64, seq: u64) -> pb::ObserveRequest {
    let (w, h) = (64u32, 48u32);
    let depth: Vec<u8> = (0..w * h)
        .flat_map(|i| {
            let v = f64::from(i / w) + 0.5 - f64::from(h) / 2.0;
            let d = if v > 0.0 { 0.88 * 32.0 / v } else { 0.0 };
            (if d <= 5.0 { d as f32 } else { 0.0 }).to_le_bytes()
        })
        .collect();
    let mut front = support::raw_view("front", w, h, 0.0);
    if let Some(d) = front.depth.as_mut() {
        d.data = depth;
    }
    pb::ObserveRequest {
        episode_id: id.into(),
        pose: Some(pb::Pose {
            x,
            y: 0.0,
            yaw: 0.0,
        }),
        timestamp_s: seq as f64,
        views: vec![front],
        sequence: Some(seq),
    }
}

/// `dir/config.toml` with both stages on the stub model at `model_url`, then `extra` TOML.
pub fn write_config(dir: &std::path::Path, model_url: &str, extra: &str) {
    std::fs::write(
        dir.join("config.toml"),
        format!(
            "[profiles.stub]\nbase_url = \"{model_url}\"\nmodel = \"stub\"\n\
             [stages]\nlanguage_action = \"stub\"\nvision_action = \"stub\"\n{extra}"
        ),
    )
    .unwrap();
}

/// An episode with one 64×48 front camera that cannot turn in place: one decision at the
/// first observation, then the path is followed.
pub async fn create_episode(
    client: &mut NavigationClient<tonic::transport::Channel>,
) -> pb::Episode {
    client
        .create_episode(authed(episode_request()))
        .await
        .unwrap()
        .into_inner()
}

/// The request of [`create_episode`].
pub fn episode_request() -> pb::CreateEpisodeRequest {
    let rig = pb::CameraRig {
        views: vec![pb::CameraView {
            name: "front".into(),
            width: Some(64),
            height: Some(48),
            ..Default::default()
        }],
        can_rotate_in_place: Some(false),
        look_around: None,
        directions: vec![],
        look_around_return: None,
    };
    pb::CreateEpisodeRequest {
        instruction: "keep going".into(),
        rig: Some(rig),
        ..Default::default()
    }
}

#[tokio::test]
async fn sigkill_loses_no_acknowledged_observation() {
    let dir = std::env::temp_dir().join(format!("lavira-kill-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&dir).unwrap();
    write_config(&dir, &support::model_stub(), "");
    let (grpc, http) = (free_port(), free_port());
    let mut child = spawn(&dir, grpc, http);
    let mut client = connect(grpc).await;
    let ep = create_episode(&mut client).await;
    for seq in 0..5u64 {
        client
            .observe(authed(observation(&ep.id, seq as f64 * 0.25, seq)))
            .await
            .unwrap();
    }
    // No shutdown: SIGKILL, the process dies at once.
    child.0.kill().unwrap();
    child.0.wait().unwrap();

    let child = spawn(&dir, grpc, http);
    let mut client = connect(grpc).await;
    let got = client
        .get_episode(authed(pb::GetEpisodeRequest {
            episode_id: ep.id.clone(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.observations, 5);
    assert_eq!(got.decisions, 1);
    assert!((got.path_length_m - 1.0).abs() < 1e-9);
    let trace = client
        .get_trace(authed(pb::GetTraceRequest {
            episode_id: ep.id.clone(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(trace.decisions.len(), 1);
    // A retried observation is answered from the store; a new one continues the episode.
    let again = client
        .observe(authed(observation(&ep.id, 1.0, 4)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.sequence, Some(4));
    let next = client
        .observe(authed(observation(&ep.id, 1.25, 5)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(next.status, pb::EpisodeStatus::Active as i32);
    let got = client
        .get_episode(authed(pb::GetEpisodeRequest { episode_id: ep.id }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.observations, 6);
    drop(child);
}
