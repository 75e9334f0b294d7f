//! `lavira demo`: the whole loop in one process — the service on embedded defaults, the
//! oracle model, and one simulated episode — printing each decision as it happens and
//! writing the episode's map picture and trace. With `profile` set, the episode uses that
//! configured profile (e.g. `openai-gpt-4o` with `OPENAI_API_KEY`) and no oracle starts.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use lavira_proto::v1 as pb;
use lavira_server::config::Settings;
use lavira_server::server::RunningServer;

use lavira_client::NavClient;
/// The key of the development tenant a server without tenants accepts.
use lavira_client::api_key::DEV_KEY;
use lavira_sim::eval::{self, DecisionSink, EvalConfig};
use lavira_sim::oracle::OracleNoise;

#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// A configured profile for both stages instead of the oracle.
    pub profile: Option<String>,
    /// Where the map, the trace and the server's data go.
    pub out_dir: PathBuf,
    /// Seed of the generated episode.
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// Print decisions as they happen.
    pub verbose: bool,
}

/// Server settings for the demo: ephemeral ports, data under `data_dir`, and when
/// `oracle_url` is set the `oracle` profile pointed at it.
pub fn demo_settings(data_dir: &Path, oracle_url: Option<&str>) -> anyhow::Result<Settings> {
    let mut profiles = toml::Table::new();
    if let Some(url) = oracle_url {
        profiles = toml::from_str(&format!(
            "[oracle]\nbase_url = \"{url}\"\nmodel = \"oracle\"\nprovider = \"oracle\"\n\
             box_format = \"normalized_1000_xyxy\"\n"
        ))
        .context("oracle profile")?;
    }
    Ok(Settings {
        grpc_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        http_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        admin_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        data_dir: data_dir.to_path_buf(),
        profiles,
        shutdown_grace_s: 2.0,
        ..Settings::default()
    })
}

/// The planner's action as the prompt and the oracle name it.
fn decision_action_name(a: pb::DecisionAction) -> &'static str {
    match a {
        pb::DecisionAction::Navigate => "navigate",
        pb::DecisionAction::Backtrack => "backtrack",
        pb::DecisionAction::Stop => "stop",
        pb::DecisionAction::Unspecified => "unspecified",
    }
}

fn describe(d: &pb::Decision) -> String {
    let mut s = format!(
        "decision {:>2} at step {:>3}: {}",
        d.index,
        d.step,
        decision_action_name(d.action())
    );
    if !d.direction.is_empty() {
        s.push_str(&format!(" {}", d.direction));
    }
    if let Some(w) = d.backtrack_waypoint {
        s.push_str(&format!(" to waypoint W{w}"));
    }
    if let Some(t) = d.target {
        s.push_str(&format!(" → target ({:.2}, {:.2})", t.x, t.y));
    }
    if !d.target_description.is_empty() {
        s.push_str(&format!(" \"{}\"", d.target_description));
    }
    if !d.fallbacks.is_empty() {
        s.push_str(&format!(" fallbacks [{}]", d.fallbacks.join(", ")));
    }
    let (mut input, mut output, mut hits) = (0u64, 0u64, 0usize);
    for u in &d.usage {
        input += u.input_tokens.unwrap_or(0);
        output += u.output_tokens.unwrap_or(0);
        hits += usize::from(u.cache_hit);
    }
    s.push_str(&format!(
        " | {} call(s), {input} in / {output} out tokens",
        d.usage.len()
    ));
    if hits > 0 {
        s.push_str(&format!(", {hits} cache hit(s)"));
    }
    s
}

/// Runs the demo; it prints where it wrote the map and the trace.
pub async fn run_demo(opts: &DemoOptions) -> anyhow::Result<()> {
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating {}", opts.out_dir.display()))?;
    let oracle = eval::start_oracle(
        opts.profile.as_deref(),
        SocketAddr::from(([127, 0, 0, 1], 0)),
        &OracleNoise::default(),
    )
    .await
    .context("starting the oracle")?;
    let settings = demo_settings(
        &opts.out_dir.join("data"),
        oracle.as_ref().map(|o| o.base_url()).as_deref(),
    )?;
    let server = RunningServer::start(settings)
        .await
        .context("starting the server")?;
    println!(
        "server: gRPC {} HTTP {}{}",
        server.grpc_addr,
        server.http_addr,
        oracle
            .as_ref()
            .map(|o| format!(", oracle model at {}", o.base_url()))
            .unwrap_or_default()
    );
    let client = NavClient::connect(&format!("http://{}", server.grpc_addr), Some(DEV_KEY))
        .await
        .context("connecting to the in-process server")?;
    let cfg = EvalConfig {
        episodes: 1,
        concurrency: 1,
        seed: opts.seed,
        repeats: 1,
        profile: opts.profile.clone(),
        width: opts.width,
        height: opts.height,
        ..EvalConfig::default()
    };
    let Some(ep) = eval::episodes(&cfg).into_iter().next() else {
        anyhow::bail!("no episode could be generated from seed {}", opts.seed);
    };
    println!(
        "episode {} ({} → {}, {:.1} m): \"{}\"",
        ep.episode.id,
        ep.episode.start_room,
        ep.episode.goal_room,
        ep.episode.geodesic_start_m,
        ep.episode.instruction
    );
    let verbose = opts.verbose;
    let sink: DecisionSink = Arc::new(move |_ep, d| {
        if verbose {
            println!("  {}", describe(d));
        }
    });
    let handle = oracle.as_ref().map(|o| o.handle());
    let result = eval::run_episode(&client, handle.as_ref(), &cfg, &ep, 0, Some(&sink)).await;
    if let Some(e) = &result.error {
        anyhow::bail!("episode failed: {e}");
    }
    let map = client.map(&result.episode_id).await?;
    let map_path = opts.out_dir.join("map.png");
    std::fs::write(&map_path, &map.png)
        .with_context(|| format!("writing {}", map_path.display()))?;
    let trace = client.trace(&result.episode_id).await?;
    let trace_path = opts.out_dir.join("trace.json");
    std::fs::write(&trace_path, serde_json::to_vec_pretty(&trace)?)
        .with_context(|| format!("writing {}", trace_path.display()))?;
    let m = &result.metrics;
    println!(
        "{}: {} ({}), NE {} m, SPL {:.2}, {} steps, {} decisions, {} tokens in / {} out, ${:.4}",
        result.episode_id,
        result.status,
        result.end_reason,
        m.ne.map_or("n/a".to_string(), |d| format!("{d:.2}")),
        m.spl,
        result.steps,
        result.decisions,
        result.input_tokens,
        result.output_tokens,
        result.cost_usd
    );
    println!("success: {}", m.success);
    println!("map:   {}", map_path.display());
    println!("trace: {}", trace_path.display());
    server.shutdown().await;
    if let Some(o) = oracle {
        o.shutdown().await;
    }
    Ok(())
}
