//! Generated types and service stubs for `lavira.v1`, with proto3-JSON (serde) support so the
//! HTTP mirror speaks the same messages as gRPC.
#![allow(clippy::all, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

pub mod v1 {
    tonic::include_proto!("lavira.v1");
    include!(concat!(env!("OUT_DIR"), "/lavira.v1.serde.rs"));
}

/// The encoded `FileDescriptorSet`, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("lavira_descriptor");
