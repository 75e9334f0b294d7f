//! The LaViRA navigation service.
pub mod model;
pub mod robot_action;
