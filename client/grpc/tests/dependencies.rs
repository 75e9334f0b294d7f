//! What a robot integrator compiles with `lavira-client`: the typed gRPC client and nothing of
//! a server, the simulator or the command line. Read from `cargo tree` on this package's
//! normal dependencies, with the features they are built with.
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

/// `(crate, features)` of every package in the normal dependency tree of `lavira-client`.
fn tree() -> Vec<(String, Vec<String>)> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "-p",
            "lavira-client",
            "-e",
            "normal",
            "--prefix",
            "none",
            "--format",
            "{p}|{f}",
        ])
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
    let tree = tree();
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
