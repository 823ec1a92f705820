//! Generated protobuf types and gRPC stubs for `fibvla.v1`.
//!
//! The same messages travel over gRPC and, encoded with prost, as Zenoh
//! payloads, so every transport speaks one contract.

pub mod codec;

/// gRPC metadata naming the session a call belongs to: the server sets it
/// on the OpenSession reply, clients repeat it on every later call, so a
/// load balancer in front of several replicas keeps a session on the one
/// that holds its history.
pub const SESSION_HEADER: &str = "x-fibvla-session";

/// gRPC metadata on the OpenSession reply naming the replica that opened
/// the session.
pub const REPLICA_HEADER: &str = "x-fibvla-replica";

/// gRPC trailer metadata on the UNAVAILABLE status of a session that moved
/// to another replica (a drained replica's handoff): the first step the new
/// replica has not seen. The client opens its stream again through the
/// balancer and sends its observations from that step on.
pub const MOVED_HEADER: &str = "x-fibvla-moved-step";

pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("fibvla.v1");
}

/// Encoded `FileDescriptorSet` of the proto, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/fibvla_descriptor.bin"));
