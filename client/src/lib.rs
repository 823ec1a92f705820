//! Thin FibVLA clients: the gRPC client library (connect, sessions,
//! streaming, an action queue), the simulator client (built-in
//! environments, episode recording) and the Agilex Piper bridge.

pub mod action_queue;
pub mod clocked;
pub mod link;
pub mod piper;
pub mod policy;
pub mod probe;
pub mod runner;
pub mod sim;
pub mod synthetic;

pub use action_queue::{ActionQueue, Merge, QueueError};
pub use policy::{
    ChunkReceiver, ClientError, ConnectOptions, ObservationSender, PolicyClient, Session,
};
