//! The two transports. Each handler authenticates, translates, calls the core, translates back.
pub mod connections;
pub mod grpc;
pub mod grpc_status;
pub mod http;
pub mod openapi;
