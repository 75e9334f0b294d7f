//! The LaViRA navigation service.
pub mod robot_action;
