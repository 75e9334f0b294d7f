//! Thin client library for the LaViRA navigation service.

pub mod api;
pub mod api_key;
#[cfg(feature = "demo")]
pub mod demo;
pub mod eval;
pub mod load;
pub mod oracle;
pub mod sim;

pub use api::{ClientError, ConnectOptions, DriveSession, NavClient};
