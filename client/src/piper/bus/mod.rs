//! Where frames go: a small blocking bus trait and its back-ends.

use std::time::{Duration, Instant};

use thiserror::Error;

use super::frame::{CanFrame, FrameError};

pub mod memory;
pub mod slcan;
#[cfg(target_os = "linux")]
pub mod socketcan;

pub use memory::{MemoryBus, MemoryHub};

#[derive(Debug, Error)]
pub enum BusError {
    #[error("CAN I/O on {bus}")]
    Io {
        bus: String,
        #[source]
        source: std::io::Error,
    },
    #[error("serial port {device}")]
    Serial {
        device: String,
        #[source]
        source: serialport::Error,
    },
    #[error("slcan adapter on {device}: {reason}")]
    Slcan { device: String, reason: String },
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error("{0} is not supported on this platform")]
    Unsupported(&'static str),
}

/// A CAN bus endpoint. Blocking by design: the control loop is a plain loop
/// at the control rate, and the simulator runs in lock-step in tests.
pub trait CanBus: Send {
    /// Queues one frame for transmission.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError>;
    /// The next received frame, waiting at most `timeout` (zero = poll).
    /// Frames the Piper protocol cannot carry (extended ids, remote and error
    /// frames) are skipped, not returned.
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError>;
}

/// `now + timeout`, saturating (a year) instead of panicking on huge timeouts.
pub(crate) fn deadline_after(timeout: Duration) -> Instant {
    let now = Instant::now();
    now.checked_add(timeout)
        .unwrap_or_else(|| now + Duration::from_secs(365 * 24 * 3600))
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        (**self).send(frame)
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        (**self).recv_timeout(timeout)
    }
}
