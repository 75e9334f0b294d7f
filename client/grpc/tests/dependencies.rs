//! What each audience compiles, read from `cargo tree` (normal dependencies, with the features
//! they are built with): a robot integrator's `lavira-client` is the typed gRPC client and
//! nothing of a server, the simulator or the command line; the README's demo embeds the server
//! without what only a deployment uses.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::process::Command;

/// Crates that mean an HTTP server, an image codec, a command line, an HTTP client or a log
/// subscriber.
const FORBIDDEN_CRATES: &[&str] = &[
    "axum",
    "image",
    "clap",
    "reqwest",
    "tracing-subscriber",
    "lavira-server",
    "lavira-sim",
];

/// Features that turn on the server side of a crate the client does need: tonic's channel
/// needs hyper's client, never its server.
const FORBIDDEN_FEATURES: &[(&str, &[&str])] = &[
    ("tonic", &["server", "router", "transport"]),
    ("lavira-proto", &["server"]),
    ("hyper", &["server"]),
    ("hyper-util", &["server", "server-auto"]),
];

/// `(crate, features)` of every package in the normal dependency tree of `package` built
/// with `features`, as `cargo build -p package --features features` would build it.
fn tree(package: &str, features: &str) -> Vec<(String, Vec<String>)> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut command = Command::new(cargo);
    command.args(["tree", "--offline", "-p", package]);
    if !features.is_empty() {
        command.args(["--features", features]);
    }
    let out = command
        .args(["-e", "normal", "--prefix", "none", "--format", "{p}|{f}"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("running cargo tree");
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter_map(|line| {
            let (package, features) = line.split_once('|')?;
            // `{p}` is `name vX.Y.Z [(path)] [(*)]`.
            let name = package.split_whitespace().next()?.to_string();
            let features = features
                .split(',')
                .filter(|f| !f.is_empty())
                .map(str::to_string)
                .collect();
            Some((name, features))
        })
        .collect()
}

#[test]
fn the_client_depends_on_no_server_simulator_or_command_line() {
    let tree = tree("lavira-client", "");
    assert!(
        tree.iter().any(|(name, _)| name == "tonic"),
        "the tree was not read: {tree:?}"
    );
    let mut found = Vec::new();
    for (name, features) in &tree {
        if FORBIDDEN_CRATES.contains(&name.as_str()) {
            found.push(name.clone());
        }
        for (krate, forbidden) in FORBIDDEN_FEATURES {
            if name == krate {
                for f in features.iter().filter(|f| forbidden.contains(&f.as_str())) {
                    found.push(format!("{name} feature {f}"));
                }
            }
        }
    }
    found.sort();
    found.dedup();
    assert!(
        found.is_empty(),
        "lavira-client's dependencies include {found:?}"
    );
}

/// What the demo's first build need not compile: the PostgreSQL client, the OpenTelemetry
/// stack and jemalloc serve a deployed `lavira-server`, not one process on SQLite.
const DEPLOYMENT_ONLY: &[&str] = &[
    "tokio-postgres",
    "deadpool-postgres",
    "opentelemetry_sdk",
    "opentelemetry-otlp",
    "tracing-opentelemetry",
    "tikv-jemallocator",
];

#[test]
fn the_demo_embeds_the_server_without_what_only_a_deployment_uses() {
    let names = |tree: Vec<(String, Vec<String>)>| -> Vec<String> {
        tree.into_iter().map(|(name, _)| name).collect()
    };
    let demo = names(tree("lavira", "demo"));
    assert!(
        demo.iter().any(|n| n == "lavira-server") && demo.iter().any(|n| n == "rusqlite"),
        "the demo's tree was not read: {demo:?}"
    );
    let found: Vec<&&str> = DEPLOYMENT_ONLY
        .iter()
        .filter(|c| demo.iter().any(|n| n == **c))
        .collect();
    assert!(found.is_empty(), "the demo build compiles {found:?}");

    // The server binary keeps them all: they are its default features.
    let server = names(tree("lavira-server", ""));
    let missing: Vec<&&str> = DEPLOYMENT_ONLY
        .iter()
        .filter(|c| !server.iter().any(|n| n == **c))
        .collect();
    assert!(
        missing.is_empty(),
        "lavira-server's defaults lack {missing:?}"
    );
}
