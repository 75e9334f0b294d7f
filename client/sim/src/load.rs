//! `lavira load`: memory under many episodes, read from the server itself.
//!
//! Two phases against a running server, with the oracle model answering the decisions,
//! after `warmup` create/observe/end cycles (the server's one-time tables, such as the
//! tokenizers loaded at the first model call, are then in the baseline):
//! 1. `episodes` generated episodes are created and sent `observations` observations each
//!    (rendered at the start pose), `concurrency` at a time, all left active; then all are
//!    ended. The server's resident memory (`lavira_process_resident_bytes` on `/metrics`,
//!    served on the server's admin listener) is read before, with all active, and after the ends.
//! 2. `cycles` × (create, one observation, end), RSS read every `sample_every` cycles.
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt;
use lavira_proto::v1 as pb;
use serde::Serialize;

use crate::eval::{self, EvalConfig, EvalEpisode, RigChoice};
use crate::oracle::{OracleEpisode, OracleHandle};
use crate::render::RigRenderer;
use crate::wire;
use lavira_client::api::{ClientError, NavClient};

#[derive(Debug, Clone)]
pub struct LoadConfig {
    pub episodes: usize,
    pub observations: u32,
    pub warmup: usize,
    pub cycles: usize,
    pub sample_every: usize,
    pub concurrency: usize,
    pub rig: RigChoice,
    pub width: u32,
    pub height: u32,
    pub seed: u64,
    /// The server's admin base URL (its `admin_addr`), for `/metrics`.
    pub metrics_url: String,
    pub profile: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RssSample {
    pub after: String,
    pub rss_bytes: u64,
    pub live_episodes: Option<u64>,
    pub elapsed_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub episodes: usize,
    pub observations_per_episode: u32,
    pub rig: String,
    pub width: u32,
    pub height: u32,
    pub samples: Vec<RssSample>,
    pub rss_before_bytes: u64,
    pub rss_active_bytes: u64,
    pub rss_ended_bytes: u64,
    /// RSS after the ends over RSS before the creates.
    pub ended_over_before: f64,
    pub cycles: usize,
    /// Cycle-phase RSS: first sample, last sample, largest; last over first.
    pub cycle_rss_first_bytes: Option<u64>,
    pub cycle_rss_last_bytes: Option<u64>,
    pub cycle_rss_max_bytes: Option<u64>,
    pub cycle_last_over_first: Option<f64>,
    pub errors: Vec<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("reading {url}: {reason}")]
    Metrics { url: String, reason: String },
    #[error(transparent)]
    Client(#[from] ClientError),
}

/// The value of an unlabelled gauge in Prometheus/OpenMetrics text.
pub fn gauge(text: &str, name: &str) -> Option<u64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find_map(|l| {
            let (metric, value) = l.split_once(' ')?;
            (metric == name).then(|| value.trim().parse::<f64>().ok())?
        })
        .map(|v| v as u64)
}

async fn sample(
    http: &reqwest::Client,
    cfg: &LoadConfig,
    after: &str,
    started: Instant,
) -> Result<RssSample, LoadError> {
    let url = format!("{}/metrics", cfg.metrics_url.trim_end_matches('/'));
    let err = |reason: String| LoadError::Metrics {
        url: url.clone(),
        reason,
    };
    let text = http
        .get(&url)
        .send()
        .await
        .map_err(|e| err(e.to_string()))?
        .error_for_status()
        .map_err(|e| err(e.to_string()))?
        .text()
        .await
        .map_err(|e| err(e.to_string()))?;
    let rss = gauge(&text, "lavira_process_resident_bytes")
        .ok_or_else(|| err("no lavira_process_resident_bytes gauge".into()))?;
    Ok(RssSample {
        after: after.to_string(),
        rss_bytes: rss,
        live_episodes: gauge(&text, "lavira_live_episodes"),
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}

/// Creates one episode and sends it `observations` observations at its start pose.
async fn open_episode(
    client: &NavClient,
    oracle: Option<&OracleHandle>,
    cfg: &LoadConfig,
    ep: &EvalEpisode,
    tag: &str,
) -> Result<String, ClientError> {
    let rig = cfg.rig.rig(cfg.width, cfg.height);
    let model_user = format!("load-{tag}-{}", ep.index);
    let mut labels = std::collections::HashMap::new();
    labels.insert("dataset".to_string(), "lavira-load".to_string());
    if let Some(o) = oracle
        && let Some(oe) = OracleEpisode::from_episode(ep.scene.clone(), &ep.episode, rig.clone(), 0)
    {
        o.register(&model_user, oe);
        o.set_pose(&model_user, ep.episode.start);
    }
    let created = client
        .create_episode(pb::CreateEpisodeRequest {
            instruction: ep.episode.instruction.clone(),
            rig: Some(wire::rig_to_proto(&rig)),
            profiles: wire::stage_profiles(cfg.profile.as_deref()),
            labels,
            model_user: Some(model_user.clone()),
            ..Default::default()
        })
        .await?;
    let scene = ep.scene.clone();
    let (id, pose, n) = (created.id.clone(), ep.episode.start, cfg.observations);
    let requests = tokio::task::spawn_blocking(move || {
        let mut renderer = RigRenderer::default();
        (0..u64::from(n))
            .map(|seq| eval::observation(&scene, &rig, &mut renderer, &id, pose, seq))
            .collect::<Vec<_>>()
    })
    .await
    .map_err(|e| ClientError::Io(std::io::Error::other(e)))?;
    for req in requests {
        client.observe(req).await?;
    }
    if let Some(o) = oracle {
        o.remove(&model_user);
    }
    Ok(created.id)
}

// Long by design: the phases of the load (warm-up, all active, ended, cycling) in the order
// they run, each followed by its memory sample.
pub async fn run_load(
    client: &NavClient,
    oracle: Option<&OracleHandle>,
    cfg: &LoadConfig,
    progress: &(dyn Fn(&RssSample) + Sync),
) -> Result<LoadReport, LoadError> {
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .map_err(|e| LoadError::Metrics {
            url: cfg.metrics_url.clone(),
            reason: e.to_string(),
        })?;
    let started = Instant::now();
    let eval_cfg = EvalConfig {
        episodes: cfg.episodes.max(1),
        seed: cfg.seed,
        ..EvalConfig::default()
    };
    let eps: Vec<Arc<EvalEpisode>> = eval::episodes(&eval_cfg)
        .into_iter()
        .map(Arc::new)
        .collect();
    let mut samples = Vec::new();
    let mut errors = Vec::new();
    let record = |s: RssSample, samples: &mut Vec<RssSample>| {
        progress(&s);
        samples.push(s);
    };

    record(sample(&http, cfg, "start", started).await?, &mut samples);
    // At the run's concurrency, so the baseline holds the working set of that many
    // decisions in flight.
    let warm: Vec<Result<(), ClientError>> = futures::stream::iter((0..cfg.warmup).map(|w| {
        let ep = eps[w % eps.len()].clone();
        async move {
            let id = open_episode(client, oracle, cfg, &ep, &format!("w{w}")).await?;
            client.end_episode(&id).await.map(|_| ())
        }
    }))
    .buffer_unordered(cfg.concurrency.max(1))
    .collect()
    .await;
    warm.into_iter().collect::<Result<Vec<()>, _>>()?;
    // Pages of the warm-up episodes go back within a second of their end.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let before = sample(&http, cfg, "warmed up", started).await?;
    let rss_before = before.rss_bytes;
    record(before, &mut samples);
    let opened: Vec<Result<String, ClientError>> =
        futures::stream::iter(eps.iter().take(cfg.episodes).map(|ep| {
            let ep = ep.clone();
            async move { open_episode(client, oracle, cfg, &ep, "a").await }
        }))
        .buffer_unordered(cfg.concurrency.max(1))
        .collect()
        .await;
    let mut ids = Vec::new();
    for r in opened {
        match r {
            Ok(id) => ids.push(id),
            Err(e) => errors.push(e.to_string()),
        }
    }
    let active = sample(&http, cfg, "all active", started).await?;
    let rss_active = active.rss_bytes;
    record(active, &mut samples);
    let ended: Vec<Result<pb::Episode, ClientError>> =
        futures::stream::iter(ids.iter().map(|id| client.end_episode(id)))
            .buffer_unordered(cfg.concurrency.max(1))
            .collect()
            .await;
    errors.extend(
        ended
            .into_iter()
            .filter_map(|r| r.err())
            .map(|e| e.to_string()),
    );
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let after = sample(&http, cfg, "all ended", started).await?;
    let rss_ended = after.rss_bytes;
    record(after, &mut samples);

    let mut cycle_samples: Vec<u64> = Vec::new();
    let every = cfg.sample_every.max(1);
    for c in 0..cfg.cycles {
        let ep = &eps[c % eps.len()];
        match open_episode(client, oracle, cfg, ep, &format!("c{c}")).await {
            Ok(id) => {
                if let Err(e) = client.end_episode(&id).await {
                    errors.push(e.to_string());
                }
            }
            Err(e) => errors.push(e.to_string()),
        }
        if (c + 1) % every == 0 || c + 1 == cfg.cycles {
            tokio::time::sleep(Duration::from_millis(1500)).await;
            let s = sample(&http, cfg, &format!("cycle {}", c + 1), started).await?;
            cycle_samples.push(s.rss_bytes);
            record(s, &mut samples);
        }
    }
    errors.truncate(20);
    let first = cycle_samples.first().copied();
    let last = cycle_samples.last().copied();
    Ok(LoadReport {
        episodes: ids.len(),
        observations_per_episode: cfg.observations,
        rig: format!("{:?}", cfg.rig).to_lowercase(),
        width: cfg.width,
        height: cfg.height,
        samples,
        rss_before_bytes: rss_before,
        rss_active_bytes: rss_active,
        rss_ended_bytes: rss_ended,
        ended_over_before: rss_ended as f64 / rss_before.max(1) as f64,
        cycles: cfg.cycles,
        cycle_rss_first_bytes: first,
        cycle_rss_last_bytes: last,
        cycle_rss_max_bytes: cycle_samples.iter().copied().max(),
        cycle_last_over_first: first.zip(last).map(|(f, l)| l as f64 / f.max(1) as f64),
        errors,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    #[test]
    fn gauges_are_read_by_exact_name() {
        let text = "# HELP x\nlavira_process_resident_bytes_total 9\n\
                    lavira_process_resident_bytes 123456\nlavira_live_episodes 7\n";
        assert_eq!(
            super::gauge(text, "lavira_process_resident_bytes"),
            Some(123456)
        );
        assert_eq!(super::gauge(text, "lavira_live_episodes"), Some(7));
        assert_eq!(super::gauge(text, "missing"), None);
    }
}
