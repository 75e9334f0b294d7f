//! Thin client library for the LaViRA navigation service.
