//! The integration tests: one binary (fast to link), one module per area.

mod fleet;
mod grpc;
mod http;
mod openpi;
mod piper;
mod reliability;
mod tls;
mod zenoh;
