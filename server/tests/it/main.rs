//! The server's integration tests, gathered into one test binary: each file under this
//! directory used to be a binary of its own, linking the whole server again. Run one part
//! with a filter, e.g. `cargo test -p lavira-server --test it engine::`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

mod abuse;
mod api;
mod database_start;
mod decision_media;
mod deployment;
mod engine;
mod leases;
mod model_layer;
mod money;
mod prompt_snapshots;
mod replicas;
mod robot_action;
mod sigkill;
mod store_suite;
mod telemetry;
