//! `episode_writes`: what one observation's commit writes at step 10 and at step 5,000 of an
//! episode, on SQLite and (with `LAVIRA_TEST_DATABASE_URL`) on PostgreSQL.
//!
//! The episode is built as the service builds it: four 640×480 depth views of the benches'
//! room through Robot Action, a trajectory point per observation, a decision (waypoint and
//! history entry, its outcome set later) every 20 observations, and every observation
//! committed through the store with `Runtime::to_write`. Printed per step: the snapshot's
//! bytes, the entry rows' bytes, the observation row's, and on PostgreSQL the WAL the
//! commit generated (`pg_current_wal_insert_lsn` before and after: what the database really
//! wrote, TOAST included); beside them, what a format-2 snapshot (the collections inline)
//! would have been. Criterion times `Runtime::to_write` at both steps.
// A benchmark whose setup fails has nothing to measure: it stops with the reason.
#![allow(clippy::panic)]
use criterion::{Criterion, criterion_group, criterion_main};
use lavira_proto::v1 as pb;
use lavira_server::decision::{HistoryRecord, Runtime};
use lavira_server::language_action::Waypoint;
use lavira_server::robot_action::TargetOutcome;
use lavira_server::robot_action::geometry::{CameraModel, DepthImage, Pose2};
use lavira_server::store::{EpisodeRecord, EpisodeStore, ObservationRecord};
use std::sync::Arc;
use std::time::Duration;

#[path = "support/scene.rs"]
mod scene;

const STEPS: [u32; 2] = [10, 5000];
/// Observations averaged around each step.
const WINDOW: u32 = 10;

fn config() -> lavira_server::episode_config::EpisodeConfig {
    let resolved = lavira_server::episode_config::resolve(
        pb::CreateEpisodeRequest {
            instruction: "walk around the box".into(),
            ..Default::default()
        },
        &lavira_server::config::EpisodeDefaults::default(),
    );
    match resolved {
        Ok((_, c)) => c,
        Err(e) => panic!("episode config: {e}"),
    }
}

/// Depth of the four views at a few poses around the room, rendered once.
struct Views {
    cams: Vec<CameraModel>,
    poses: Vec<Pose2>,
    images: Vec<Vec<DepthImage>>,
}

impl Views {
    fn new() -> Self {
        let cams = scene::cameras();
        let poses: Vec<Pose2> = (0..8)
            .map(|i| {
                let a = f64::from(i) * std::f64::consts::FRAC_PI_4;
                Pose2::new(0.8 * a.cos(), 1.0 + 1.5 * a.sin(), a)
            })
            .collect();
        let images = poses
            .iter()
            .map(|p| cams.iter().map(|c| scene::render(c, p)).collect())
            .collect();
        Self {
            cams,
            poses,
            images,
        }
    }
}

/// One observation of the episode at `step`: the map update, a trajectory point, and every
/// 20th a decision whose outcome the next one sets.
fn advance(rt: &mut Runtime, views: &Views, step: u32) -> [f64; 3] {
    let k = (step as usize) % views.poses.len();
    let pose = views.poses[k];
    let v: Vec<(CameraModel, &DepthImage)> = views
        .cams
        .iter()
        .copied()
        .zip(views.images[k].iter())
        .collect();
    let _ = rt.robot.observe(&pose, &v);
    let (x, y, yaw) = (pose.x, pose.y, pose.yaw);
    rt.trajectory.push([x as f32, y as f32]);
    if step.is_multiple_of(20) {
        if let Some(last) = rt.history.last_mut() {
            last.outcome = Some(TargetOutcome::Reached);
        }
        let index = step / 20;
        rt.waypoints.push(Waypoint {
            id: index,
            x,
            y,
            description: format!("decision {index} position"),
        });
        rt.history.push(HistoryRecord {
            index,
            step,
            pose: [x, y, yaw],
            action: "navigate left -> the doorway beside the shelf".into(),
            target_description: format!("doorway {index}"),
            thumbnail_jpeg: None,
            outcome: None,
            waypoint: Some(index),
        });
        rt.visited_targets.push(format!("doorway {index}"));
    }
    [x, y, yaw]
}

/// What one commit wrote.
#[derive(Default, Clone, Copy)]
struct Written {
    state: usize,
    entries: usize,
    observation: usize,
    wal: Option<i64>,
    /// The snapshot as format 2 wrote it: this one plus the collections inline.
    format2_state: usize,
}

/// The size of the collections a format-2 snapshot carried inline.
fn inline_collections(rt: &Runtime) -> usize {
    let len = |v: serde_json::Result<Vec<u8>>| v.map(|b| b.len()).unwrap_or(0);
    len(serde_json::to_vec(&rt.history))
        + len(serde_json::to_vec(&rt.waypoints))
        + len(serde_json::to_vec(&rt.visited_targets))
        + len(serde_json::to_vec(&rt.trajectory))
        + len(serde_json::to_vec(&rt.no_progress))
}

/// Runs an episode of `STEPS[1] + WINDOW` observations into `store`, committing each;
/// returns the mean of what the commits around each of `STEPS` wrote.
fn episode(store: &dyn EpisodeStore, wal: &dyn Fn() -> Option<i64>, id: &str) -> Vec<Written> {
    let config = config();
    let views = Views::new();
    let mut rt = Runtime::new(&config);
    let mut record = EpisodeRecord {
        id: id.into(),
        tenant: "bench".into(),
        status: 1,
        end_reason: String::new(),
        config: Vec::new(),
        created_at: 0.0,
        updated_at: 0.0,
        steps: 0,
        decisions: 0,
        observations: 0,
        last_pose: None,
        path_length_m: 0.0,
        state: Vec::new(),
        last_timestamp_s: None,
        version: 0,
    };
    if let Err(e) = store.create_episode(&record, 1000) {
        panic!("create: {e}");
    }
    let response = pb::ObserveResponse {
        command: Some(pb::Command {
            kind: pb::CommandKind::Move as i32,
            reason: "follow path".into(),
            ..Default::default()
        }),
        step: 1,
        ..Default::default()
    };
    let response = prost::Message::encode_to_vec(&response);
    let mut sums = vec![(Written::default(), 0usize); STEPS.len()];
    for step in 0..STEPS[1] + WINDOW {
        let pose = advance(&mut rt, &views, step);
        let write = match rt.to_write() {
            Ok(w) => w,
            Err(e) => panic!("snapshot: {e}"),
        };
        record.state = write.state;
        record.observations = step + 1;
        record.steps = step + 1;
        let obs = ObservationRecord {
            index: step,
            sequence: Some(u64::from(step)),
            timestamp_s: f64::from(step),
            pose,
            response: response.clone(),
        };
        if store.shared() {
            let _ = store.take_lease("bench", id, Duration::from_secs(60));
        }
        let before = wal();
        if let Err(e) = store.commit_observation(&record, &obs, None, &write.entries, false) {
            panic!("commit at step {step}: {e}");
        }
        let after = wal();
        record.version += i64::from(store.shared());
        for (slot, at) in sums.iter_mut().zip(STEPS) {
            if step >= at && step < at + WINDOW {
                slot.0.state += record.state.len();
                slot.0.entries += write
                    .entries
                    .upserts
                    .iter()
                    .map(|e| e.body.len() + 8)
                    .sum::<usize>();
                slot.0.observation += obs.response.len() + 48;
                slot.0.format2_state += record.state.len() + inline_collections(&rt);
                if let (Some(b), Some(a)) = (before, after) {
                    *slot.0.wal.get_or_insert(0) += a - b;
                }
                slot.1 += 1;
            }
        }
    }
    sums.into_iter()
        .map(|(w, n)| Written {
            state: w.state / n,
            entries: w.entries / n,
            observation: w.observation / n,
            wal: w.wal.map(|b| b / n as i64),
            format2_state: w.format2_state / n,
        })
        .collect()
}

fn report(backend: &str, written: &[Written]) {
    println!("episode_writes/{backend}: bytes per observation commit (mean of {WINDOW})");
    println!(
        "  step | snapshot | entry rows | observation row | total | PostgreSQL WAL | format-2 snapshot"
    );
    for (step, w) in STEPS.iter().zip(written) {
        println!(
            "  {step:>4} | {:>8} | {:>10} | {:>15} | {:>5} | {:>14} | {:>8}",
            w.state,
            w.entries,
            w.observation,
            w.state + w.entries + w.observation,
            w.wal.map_or("-".to_string(), |b| b.to_string()),
            w.format2_state
        );
    }
    if let [a, b] = written {
        let total = |w: &Written| (w.state + w.entries + w.observation) as f64;
        println!(
            "  ratio step {} / step {}: {:.2}",
            STEPS[1],
            STEPS[0],
            total(b) / total(a)
        );
        if let (Some(x), Some(y)) = (a.wal, b.wal) {
            println!("  WAL ratio: {:.2}", y as f64 / x as f64);
        }
    }
}

fn bench(c: &mut Criterion) {
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => panic!("tempdir: {e}"),
    };
    let sqlite =
        match lavira_server::store::sqlite::SqliteStore::open(&dir.path().join("episodes.sqlite3"))
        {
            Ok(s) => s,
            Err(e) => panic!("sqlite: {e}"),
        };
    report("sqlite", &episode(&sqlite, &|| None, "e-sqlite"));
    if let Ok(url) = std::env::var("LAVIRA_TEST_DATABASE_URL") {
        postgres(&url);
    } else {
        println!("episode_writes/postgres: skipped (set LAVIRA_TEST_DATABASE_URL)");
    }

    // The CPU side: the snapshot and the rows' diff at both steps.
    let config = config();
    let views = Views::new();
    let mut group = c.benchmark_group("episode_writes");
    for at in STEPS {
        let mut rt = Runtime::new(&config);
        for step in 0..at {
            advance(&mut rt, &views, step);
            let _ = rt.to_write();
        }
        group.bench_function(format!("to_write_at_step_{at}"), |b| {
            b.iter(|| std::hint::black_box(rt.to_write().map(|w| w.state.len())))
        });
    }
    group.finish();
}

fn postgres(url: &str) {
    use lavira_server::store::postgres::{PgDatabase, PgStore};
    let db = match PgDatabase::connect_blocking(url) {
        Ok(db) => db,
        Err(e) => panic!("postgres: {e}"),
    };
    let store = PgStore::new(db.clone());
    let lsn = {
        let db: Arc<PgDatabase> = db.clone();
        move || -> Option<i64> {
            db.block(async {
                let client = db.pool().get().await?;
                let row = client
                    .query_one(
                        "SELECT pg_wal_lsn_diff(pg_current_wal_insert_lsn(), '0/0')::bigint",
                        &[],
                    )
                    .await?;
                Ok(row.get::<_, i64>(0))
            })
            .ok()
        }
    };
    let id = format!("e-pg-{}", std::process::id());
    report("postgres", &episode(&store, &lsn, &id));
}

criterion_group!(benches, bench);
criterion_main!(benches);
