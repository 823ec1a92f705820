//! Linux SocketCAN (`can0` behind a USB-CAN adapter, bitrate set with `ip link`).

use std::io::ErrorKind;
use std::time::{Duration, Instant};

use socketcan::{CanSocket, EmbeddedFrame, Id, Socket, StandardId};

use super::{BusError, CanBus};
use crate::frame::CanFrame;

/// A [`CanBus`] on a raw SocketCAN socket.
pub struct SocketCanBus {
    ifname: String,
    socket: CanSocket,
}

impl SocketCanBus {
    /// Opens a raw CAN socket on `ifname`; the interface must already be up at
    /// 1 Mbit/s (see docs/piper.md).
    pub fn open(ifname: &str) -> Result<Self, BusError> {
        let socket = CanSocket::open(ifname).map_err(|source| BusError::Io {
            bus: ifname.to_string(),
            source,
        })?;
        Ok(Self {
            ifname: ifname.to_string(),
            socket,
        })
    }

    fn io(&self, source: std::io::Error) -> BusError {
        BusError::Io {
            bus: self.ifname.clone(),
            source,
        }
    }
}

/// Our frame as a kernel frame. Infallible: ids are 11-bit and data ≤ 8 by construction.
pub fn to_socketcan(frame: &CanFrame) -> Option<socketcan::CanFrame> {
    let id = StandardId::new(frame.id())?;
    socketcan::CanFrame::new(id, frame.data())
}

/// A kernel frame as ours, or `None` for what the Piper never sends
/// (extended ids, remote and error frames).
pub fn from_socketcan(frame: &socketcan::CanFrame) -> Option<CanFrame> {
    match frame {
        socketcan::CanFrame::Data(d) => match d.id() {
            Id::Standard(sid) => CanFrame::new(sid.as_raw(), d.data()).ok(),
            Id::Extended(_) => None,
        },
        socketcan::CanFrame::Remote(_) | socketcan::CanFrame::Error(_) => None,
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let f =
            to_socketcan(frame).ok_or(crate::frame::FrameError::IdOutOfRange(frame.id().into()))?;
        // Not `write_frame_insist`: with the arm unplugged the kernel queue fills
        // (ENOBUFS) and retrying forever would stall the control loop.
        self.socket.write_frame(&f).map_err(|e| self.io(e))
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let deadline = super::deadline_after(timeout);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.socket.read_frame_timeout(left) {
                Ok(f) => {
                    if let Some(ours) = from_socketcan(&f) {
                        return Ok(Some(ours));
                    }
                    // Not a Piper frame: keep waiting for the rest of the timeout.
                }
                Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => {
                    return Ok(None)
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io(e)),
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use socketcan::{CanRemoteFrame, ExtendedId, Frame};

    // This machine has no AF_CAN, so only the conversions are tested here.
    #[test]
    fn frames_convert_both_ways() {
        let ours: CanFrame = "155#00002CC300002CC3".parse().unwrap();
        let k = to_socketcan(&ours).unwrap();
        assert!(!k.is_extended());
        assert_eq!(k.raw_id(), 0x155);
        assert_eq!(k.data(), ours.data());
        assert_eq!(from_socketcan(&k), Some(ours));
        let short: CanFrame = "2A8#0102".parse().unwrap();
        assert_eq!(from_socketcan(&to_socketcan(&short).unwrap()), Some(short));
    }

    #[test]
    fn foreign_frames_are_skipped() {
        let ext = socketcan::CanFrame::new(ExtendedId::new(0x155).unwrap(), &[1, 2]).unwrap();
        assert_eq!(from_socketcan(&ext), None);
        let remote = socketcan::CanFrame::Remote(
            CanRemoteFrame::new_remote(StandardId::new(0x2A1).unwrap(), 8).unwrap(),
        );
        assert_eq!(from_socketcan(&remote), None);
    }

    #[test]
    fn opening_a_missing_interface_is_an_error_not_a_panic() {
        assert!(SocketCanBus::open("fibvla-no-such-can").is_err());
    }
}
