//! The LaViRA navigation service.

// The test support shared with the integration tests names this crate by its name.
#[cfg(test)]
extern crate self as lavira_server;

pub mod config;
pub mod decision;
pub mod episode_config;
pub mod error;
pub mod field_limits;
pub mod fuzz;
pub mod language_action;
pub mod limits;
pub mod look_around;
pub mod map_picture;
pub mod memory;
pub mod migrations;
pub mod model;
pub mod observation;
pub mod progress;
pub mod prompts;
pub mod robot_action;
pub mod server;
pub mod service;
pub mod store;
pub mod telemetry;
pub mod tenants;
pub mod transport;
pub mod vision_action;
pub mod whole_image;
