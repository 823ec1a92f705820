//! Where frames go: a small blocking bus trait and its back-ends.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::frame::{CanFrame, FrameError};

pub mod memory;
pub mod slcan;
#[cfg(target_os = "linux")]
pub mod socketcan;

pub use memory::{MemoryBus, MemoryHub};

/// Why a bus could not be opened, or a frame not sent or received.
#[derive(Debug, Error)]
pub enum BusError {
    /// An I/O error on a SocketCAN socket or an slcan adapter's serial stream.
    #[error("CAN I/O on {bus}")]
    Io {
        /// The interface or serial device it happened on.
        bus: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The serial port of an slcan adapter failed.
    #[error("serial port {device}")]
    Serial {
        /// The serial device, e.g. `/dev/ttyACM0`.
        device: String,
        /// The serial port error.
        #[source]
        source: serialport::Error,
    },
    #[error("slcan adapter on {device}: {reason}")]
    /// The slcan adapter refused a command or sent something unparseable.
    Slcan {
        /// The serial device.
        device: String,
        /// What went wrong.
        reason: String,
    },
    /// A frame could not be built (id or length out of range).
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// The bus kind does not exist on this OS (SocketCAN off Linux).
    #[error("{0} is not supported on this platform")]
    Unsupported(&'static str),
}

/// The `bus` of an `[[arm]]`, or a `--bus` spec on the command line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum BusConfig {
    /// Linux SocketCAN interface, already up at 1 Mbit/s.
    Socketcan {
        /// Interface name, e.g. `can0`.
        interface: String,
    },
    /// A serial (slcan) USB-CAN adapter.
    Slcan {
        /// Serial device, e.g. `/dev/ttyACM0`.
        device: String,
        /// CAN bit rate, bit/s (default 1 000 000, the Piper's).
        #[serde(default = "default_bitrate")]
        bitrate: u32,
        /// Serial line speed, baud (default 115 200).
        #[serde(default = "default_serial_baud")]
        serial_baud: u32,
    },
    /// The simulated arm on an in-process bus.
    Sim,
}

/// A `--bus` spec that is none of the three forms.
#[derive(Debug, Error)]
#[error("bus {spec:?}: expected socketcan:IFACE, slcan:DEVICE[@BITRATE] or sim")]
pub struct BusSpecError {
    /// The spec as given.
    pub spec: String,
}

impl std::str::FromStr for BusConfig {
    type Err = BusSpecError;

    /// `socketcan:can0`, `slcan:/dev/ttyACM0` (optionally `@BITRATE`), `sim`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || BusSpecError { spec: s.into() };
        match s.split_once(':') {
            Some(("socketcan", iface)) if !iface.is_empty() => Ok(BusConfig::Socketcan {
                interface: iface.into(),
            }),
            Some(("slcan", rest)) if !rest.is_empty() => {
                let (device, bitrate) = match rest.rsplit_once('@') {
                    Some((d, b)) => (d, b.parse().map_err(|_| bad())?),
                    None => (rest, default_bitrate()),
                };
                Ok(BusConfig::Slcan {
                    device: device.into(),
                    bitrate,
                    serial_baud: default_serial_baud(),
                })
            }
            None if s == "sim" => Ok(BusConfig::Sim),
            _ => Err(bad()),
        }
    }
}

fn default_bitrate() -> u32 {
    1_000_000
}
fn default_serial_baud() -> u32 {
    115_200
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bus_specs_parse() {
        assert_eq!(
            "socketcan:can1".parse::<BusConfig>().unwrap(),
            BusConfig::Socketcan {
                interface: "can1".into()
            }
        );
        assert_eq!(
            "slcan:/dev/ttyACM0@500000".parse::<BusConfig>().unwrap(),
            BusConfig::Slcan {
                device: "/dev/ttyACM0".into(),
                bitrate: 500_000,
                serial_baud: 115_200
            }
        );
        assert_eq!("sim".parse::<BusConfig>().unwrap(), BusConfig::Sim);
        for bad in ["", "can0", "socketcan:", "slcan:/dev/x@fast", "pcan:1"] {
            assert!(bad.parse::<BusConfig>().is_err(), "{bad}");
        }
    }
}
