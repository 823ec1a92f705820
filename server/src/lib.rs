//! FibVLA-serve: a history-aware vision-language-action policy server.
//!
//! Rooms, with dependencies pointing one way (see docs/ARCHITECTURE.md):
//! `temporal` (pure history math) and `imaging` → `model` (candle) →
//! `engine` (sessions, caches, scheduling, batching) → `transport` and
//! `http` (thin adapters) → the `fibvla` binary.

pub mod allocator;
pub mod config;
pub mod embedded;
pub mod engine;
#[cfg(any(test, fuzzing))]
pub mod fuzzing;
pub mod http;
pub mod imaging;
pub mod model;
pub mod serve;
pub mod temporal;
pub mod tls;
pub mod train;
pub mod transport;
