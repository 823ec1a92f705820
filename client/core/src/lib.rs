//! The FibVLA client library a robot integrator links: connect, sessions,
//! streaming (`PolicyClient`), one API over gRPC and Zenoh (`Link`) and an
//! action queue. The simulator client is `fibvla-sim`, the Agilex Piper
//! bridge `fibvla-piper`; both build on this crate.
//!
//! Feature `synthetic` adds synthetic camera frames (and the `image`
//! codecs they need) for the `fibvla-client` CLI and tests.

pub mod action_queue;
pub mod link;
pub mod policy;
pub mod stats;
#[cfg(feature = "synthetic")]
pub mod synthetic;

pub use action_queue::{ActionQueue, Merge, QueueError};
pub use policy::{
    ChunkReceiver, ClientError, ConnectOptions, ObservationSender, PolicyClient, Session,
};
