//! Thin FibVLA clients: the gRPC client library, the simulator client
//! (built-in environments, episode recording) and the Agilex Piper bridge.

pub mod piper;
pub mod sim;
