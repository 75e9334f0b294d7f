//! Typed gRPC client of the LaViRA navigation service, for a robot's computer: no HTTP
//! server, simulator or command line in its dependencies (`tests/dependencies.rs` checks).

pub mod api;
pub mod api_key;

pub use api::{ClientError, ConnectOptions, DriveSession, NavClient};
