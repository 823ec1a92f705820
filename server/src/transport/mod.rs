//! Transports: thin adapters from a wire protocol to the engine API. Each
//! converts messages, maps [`crate::engine::ErrorCode`] to its own status,
//! and records its round trips; none holds session state of its own.

pub mod auth;
pub mod grpc;
pub mod handoff;
pub mod openpi;
pub mod proto;
pub mod zenoh;
