//! The bridge's DDS stack stays its own: no other crate of the workspace compiles RustDDS,
//! and the bridge compiles no server, simulator or HTTP stack (read from `cargo tree`, as
//! `client/grpc/tests/dependencies.rs` does for the gRPC client).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::process::Command;

/// The dependencies of `package` along `edges` (`normal`, or `normal,build,dev`), by name.
fn tree(package: &str, edges: &str) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "-p",
            package,
            "-e",
            edges,
            "--prefix",
            "none",
        ])
        .args(["--format", "{p}"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("running cargo tree");
    assert!(
        out.status.success(),
        "cargo tree -p {package} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut names: Vec<String> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect();
    names.sort();
    names.dedup();
    names
}

/// Crates only the ROS 2 bridge needs.
const DDS_ONLY: &[&str] = &["ros2-client", "rustdds", "cdr-encoding", "speedy", "netdev"];

#[test]
fn no_other_crate_compiles_the_dds_stack() {
    for package in [
        "lavira-proto",
        "lavira-client",
        "lavira-server",
        "lavira-sim",
        "lavira",
        "lavira-e2e",
    ] {
        // Their tests and build scripts too: nothing of theirs needs DDS.
        let names = tree(package, "normal,build,dev");
        assert!(
            names.iter().any(|n| n == package) && names.len() > 5,
            "the tree of {package} was not read: {names:?}"
        );
        let found: Vec<&&str> = DDS_ONLY
            .iter()
            .filter(|c| names.iter().any(|n| n == **c))
            .collect();
        assert!(found.is_empty(), "{package} depends on {found:?}");
    }
}

#[test]
fn the_bridge_compiles_no_server_or_simulator() {
    let names = tree("lavira-ros2", "normal");
    assert!(
        names.iter().any(|n| n == "rustdds"),
        "the tree was not read: {names:?}"
    );
    for forbidden in ["lavira-server", "lavira-sim", "axum", "reqwest", "image"] {
        assert!(
            !names.iter().any(|n| n == forbidden),
            "lavira-ros2 depends on {forbidden}"
        );
    }
}
