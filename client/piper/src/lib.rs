//! The FibVLA Agilex Piper bridge: the arm over CAN, with the wire codec
//! (checked against piper_sdk's own vectors), bus back-ends, a simulated arm
//! (`twin`), and the safety + I/O layer the policy bridge drives. See
//! docs/piper.md.
//!
//! Everything here is synchronous: a bus is a blocking `send` plus a
//! `recv_timeout`, and time comes from a [`clock::Clock`], so tests run the
//! simulated arm in lock-step with the code under test (no threads, no
//! wall-clock thresholds).
//!
//! Errors are `thiserror` enums; wrapper variants keep the cause as their
//! `source()` rather than repeating it in `Display`, so print chains with
//! `{:#}` (anyhow) to see the whole story.

pub mod codec;
pub mod command;
pub mod error;
pub mod feedback;
pub mod frame;
pub mod ids;
pub mod kinematics;
pub mod limits;
pub mod sdk;
pub mod units;
mod wire;

#[cfg(test)]
mod vectors;

pub use codec::{decode_any, Message};
pub use command::Command;
pub use error::{DecodeError, RangeError};
pub use feedback::Feedback;
pub use frame::{CanFrame, FrameError};

pub mod arm;
pub mod audit;
pub mod bridge;
pub mod bus;
pub mod camera;
pub mod clock;
pub mod config;
pub mod connect;
pub mod group;
pub mod guard;
pub mod pixfmt;
pub mod policy_link;
pub mod safety;
pub mod twin;
#[cfg(all(feature = "v4l2", target_os = "linux"))]
pub mod v4l2;

#[cfg(test)]
mod arm_tests;
#[cfg(test)]
mod bridge_tests;

pub use arm::{Arm, ArmError};
pub use bridge::{Bridge, BridgeConfig, BridgeError, BridgeReport, EndReason, Pacing};
pub use bus::{BusError, CanBus};
pub use clock::{Clock, SystemClock};
pub use config::PiperConfig;
pub use connect::connect;
pub use group::ArmGroup;
pub use guard::ArmGuard;
pub use policy_link::{GrpcPolicyLink, PolicyCheck, PolicyLink, ReconnectError};
pub use safety::{SafetyFilter, Watchdog, WatchdogState};
