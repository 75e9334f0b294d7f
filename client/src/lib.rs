//! Thin client library for the LaViRA navigation service.

pub mod oracle;
pub mod sim;
