//! The simulated robot of the Cyclone DDS interop test (`tests/interop/`): one generated
//! episode of the built-in simulator and the oracle model, driven over stdin/stdout by the
//! Python test, which does all the DDS. Also runs the same episode straight over gRPC, the
//! baseline the ROS 2 run is compared with, and reads the service's map for the checks.
//!
//! `sim_robot --seed S --index I --width W --height H` prints one JSON line describing the
//! episode (the oracle's URL, the instruction, the cameras, the `model_user` to configure
//! the bridge with), then answers one JSON request per input line:
//! - `{"cmd": "reset", "user": u}`: the robot back at the start, the oracle guiding the
//!   episode whose model calls carry `user` (the service's default: the episode id);
//! - `{"cmd": "render"}`: the views at the robot's pose (and the oracle told that pose): a
//!   JSON line with the pose and sizes, then per view the rgb8 bytes and the uint16
//!   millimetre depth bytes;
//! - `{"cmd": "velocity", "linear": v, "angular": w, "duration": t}`: the robot moves;
//! - `{"cmd": "stop"}`, then `{"cmd": "metrics"}`: VLN-CE metrics of the run so far;
//! - `{"cmd": "baseline", "server": url}`: the same episode over gRPC (velocity form),
//!   its metrics and steps;
//! - `{"cmd": "map", "server": url, "episode_id": id}`: the episode's grid, path, waypoints,
//!   a JSON line and then the grid's cells;
//! - `{"cmd": "episode", "server": url, "episode_id": id}`: its status and counts.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::collections::HashMap;
use std::sync::Arc;

use lavira_client::api::{self, NavClient};
use lavira_proto::v1 as pb;
use lavira_sim::eval::{EvalConfig, RigChoice, oracle_config};
use lavira_sim::motion::Motion;
use lavira_sim::oracle::{OracleEpisode, OracleNoise, OracleServer};
use lavira_sim::{MotionConfig, Rig, SimRun, wire};
use serde_json::{Value, json};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
        .unwrap_or_else(|| default.to_string())
}

/// The velocity form with the limits both runs share.
fn command_spec(control_period_s: f64) -> pb::CommandSpec {
    pb::CommandSpec {
        form: pb::CommandForm::Velocity as i32,
        control_period_s: Some(control_period_s),
        ..Default::default()
    }
}

fn metrics_json(run: &SimRun) -> Value {
    let m = run.metrics();
    json!({
        "success": m.as_ref().is_some_and(|m| m.success),
        "ne": m.as_ref().and_then(|m| m.ne),
        "spl": m.as_ref().map_or(0.0, |m| m.spl),
        "steps": run.steps,
        "stopped": run.stopped,
        "pose": {"x": run.pose.x, "y": run.pose.y, "yaw": run.pose.yaw},
    })
}

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = arg(&args, "--seed", "3").parse().unwrap();
    let index: usize = arg(&args, "--index", "0").parse().unwrap();
    let width: u32 = arg(&args, "--width", "160").parse().unwrap();
    let height: u32 = arg(&args, "--height", "120").parse().unwrap();
    let control_period_s = 0.2;

    let cfg = EvalConfig {
        episodes: index + 1,
        seed,
        ..EvalConfig::default()
    };
    let ep = lavira_sim::eval::episodes(&cfg).swap_remove(index);
    let rig: Rig = RigChoice::Four.rig(width, height);
    let oracle = OracleServer::bind(
        "127.0.0.1:0".parse().unwrap(),
        oracle_config(&OracleNoise::default()),
    )
    .await
    .unwrap();
    let handle = oracle.handle();
    let mut ros_user = format!("ros2-interop-s{seed}-e{index}");
    let grpc_user = format!("{ros_user}-grpc");
    let register = |user: &str| {
        let oe = OracleEpisode::from_episode(ep.scene.clone(), &ep.episode, rig.clone(), 1)
            .expect("the oracle can guide this episode");
        handle.register(user, oe);
    };
    register(&ros_user);
    let mut run = SimRun::new(
        ep.scene.clone(),
        ep.episode.clone(),
        rig.clone(),
        MotionConfig::default(),
    );

    let mut out = tokio::io::stdout();
    let views: Vec<Value> = wire::rig_to_proto(&rig)
        .views
        .iter()
        .map(|v| {
            json!({"name": v.name, "width": v.width, "height": v.height,
                   "hfov_deg": v.hfov_deg, "yaw_offset_rad": v.yaw_offset_rad,
                   "mount_height_m": v.mount_height_m})
        })
        .collect();
    let hello = json!({
        "oracle_url": oracle.base_url(),
        "instruction": ep.episode.instruction,
        "model_user": ros_user,
        "robot_radius_m": cfg.scene.robot_radius,
        "control_period_s": control_period_s,
        "views": views,
        "start": {"x": run.pose.x, "y": run.pose.y, "yaw": run.pose.yaw},
        "geodesic_start_m": ep.episode.geodesic_start_m,
    });
    write_line(&mut out, &hello).await;

    let mut lines = BufReader::new(tokio::io::stdin()).lines();
    while let Ok(Some(line)) = lines.next_line().await {
        let req: Value = serde_json::from_str(&line).unwrap();
        match req["cmd"].as_str().unwrap_or("") {
            "reset" => {
                ros_user = req["user"].as_str().unwrap().to_string();
                register(&ros_user);
                run = SimRun::new(
                    ep.scene.clone(),
                    ep.episode.clone(),
                    rig.clone(),
                    MotionConfig::default(),
                );
                write_line(&mut out, &metrics_json(&run)).await;
            }
            "render" => {
                handle.set_pose(&ros_user, run.pose);
                let frames = run.observe();
                let sizes: Vec<Value> = frames
                    .iter()
                    .map(|(name, f)| json!({"name": name, "width": f.width, "height": f.height}))
                    .collect();
                write_line(
                    &mut out,
                    &json!({"pose": {"x": run.pose.x, "y": run.pose.y, "yaw": run.pose.yaw}, "views": sizes}),
                )
                .await;
                for (_, f) in &frames {
                    out.write_all(&f.rgb).await.unwrap();
                    out.write_all(&f.depth_mm_le_bytes()).await.unwrap();
                }
                out.flush().await.unwrap();
            }
            "velocity" => {
                let m = Motion::Velocity {
                    linear_mps: req["linear"].as_f64().unwrap_or(0.0),
                    angular_radps: req["angular"].as_f64().unwrap_or(0.0),
                    valid_for_s: req["duration"].as_f64().unwrap_or(control_period_s),
                };
                let o = run.apply(&m);
                write_line(&mut out, &json!({"pose": {"x": run.pose.x, "y": run.pose.y, "yaw": run.pose.yaw}, "collided": o.collided})).await;
            }
            "stop" => {
                run.apply(&Motion::Discrete(lavira_sim::DiscreteAction::Stop));
                write_line(&mut out, &metrics_json(&run)).await;
            }
            "metrics" => write_line(&mut out, &metrics_json(&run)).await,
            "baseline" => {
                register(&grpc_user);
                let client = NavClient::connect(req["server"].as_str().unwrap(), Some("dev-key"))
                    .await
                    .unwrap();
                let r = baseline(
                    &client,
                    &ep,
                    &rig,
                    &grpc_user,
                    &handle,
                    control_period_s,
                    cfg.scene.robot_radius,
                )
                .await;
                write_line(&mut out, &r).await;
            }
            "map" => {
                let client = NavClient::connect(req["server"].as_str().unwrap(), Some("dev-key"))
                    .await
                    .unwrap();
                let map = client
                    .map_with_grid(req["episode_id"].as_str().unwrap())
                    .await
                    .unwrap();
                let grid = map.grid.unwrap_or_default();
                let origin = grid.origin.unwrap_or_default();
                let pts =
                    |p: &[pb::Point2]| p.iter().map(|p| json!([p.x, p.y])).collect::<Vec<_>>();
                write_line(
                    &mut out,
                    &json!({"origin": [origin.x, origin.y], "resolution": grid.resolution_m,
                            "width": grid.width, "height": grid.height, "cells": grid.cells.len(),
                            "path": pts(&map.path),
                            "waypoints": map.waypoints.iter().map(|w| w.id).collect::<Vec<_>>()}),
                )
                .await;
                out.write_all(&grid.cells).await.unwrap();
                out.flush().await.unwrap();
            }
            "episode" => {
                let client = NavClient::connect(req["server"].as_str().unwrap(), Some("dev-key"))
                    .await
                    .unwrap();
                let e = client
                    .get_episode(req["episode_id"].as_str().unwrap())
                    .await
                    .unwrap();
                write_line(
                    &mut out,
                    &json!({"status": e.status, "steps": e.steps, "observations": e.observations,
                            "decisions": e.decisions, "end_reason": e.end_reason,
                            "model_user": e.config.and_then(|c| c.model_user)}),
                )
                .await;
            }
            other => panic!("unknown command {other:?}"),
        }
    }
    oracle.shutdown().await;
}

async fn write_line(out: &mut tokio::io::Stdout, v: &Value) {
    out.write_all(format!("{v}\n").as_bytes()).await.unwrap();
    out.flush().await.unwrap();
}

/// The episode over gRPC as `lavira eval` drives it, in the velocity form the bridge uses.
async fn baseline(
    client: &NavClient,
    ep: &lavira_sim::eval::EvalEpisode,
    rig: &Rig,
    user: &str,
    handle: &lavira_sim::oracle::OracleHandle,
    control_period_s: f64,
    radius: f64,
) -> Value {
    let created = client
        .create_episode(pb::CreateEpisodeRequest {
            instruction: ep.episode.instruction.clone(),
            rig: Some(wire::rig_to_proto(rig)),
            robot: Some(pb::RobotBody {
                radius_m: Some(radius),
                camera_height_m: None,
            }),
            command: Some(command_spec(control_period_s)),
            model_user: Some(user.to_string()),
            labels: HashMap::from([("run".to_string(), "grpc-baseline".to_string())]),
            ..Default::default()
        })
        .await
        .unwrap();
    let mut run = SimRun::new(
        Arc::clone(&ep.scene),
        ep.episode.clone(),
        rig.clone(),
        MotionConfig::default(),
    );
    let mut drive = client.drive();
    let mut renderer = lavira_sim::render::RigRenderer::default();
    let mut last = pb::ObserveResponse::default();
    for seq in 0..2000u64 {
        handle.set_pose(user, run.pose);
        let req = lavira_sim::eval::observation(
            &ep.scene,
            rig,
            &mut renderer,
            &created.id,
            run.pose,
            seq,
        );
        last = drive.step(req).await.unwrap();
        let cmd = last.command.clone().unwrap_or_default();
        if api::command_kind(&cmd) == pb::CommandKind::Stop
            || api::episode_status(last.status) != pb::EpisodeStatus::Active
        {
            run.apply(&Motion::Discrete(lavira_sim::DiscreteAction::Stop));
            break;
        }
        if let Some(m) = wire::command_motion(&cmd) {
            run.apply(&m);
        }
    }
    let mut v = metrics_json(&run);
    v["episode_id"] = json!(created.id);
    v["service_steps"] = json!(last.step);
    v["end_reason"] = json!(last.end_reason);
    v
}
