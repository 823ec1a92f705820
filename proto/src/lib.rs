//! Generated protobuf types and gRPC stubs for `fibvla.v1`.
//!
//! The same messages travel over gRPC and, encoded with prost, as Zenoh
//! payloads, so every transport speaks one contract.

pub mod codec;

pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("fibvla.v1");
}

/// Encoded `FileDescriptorSet` of the proto, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/fibvla_descriptor.bin"));
