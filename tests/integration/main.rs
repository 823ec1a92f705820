//! The integration tests: one binary (fast to link), one module per area.

mod grpc;
mod openpi;
mod zenoh;
