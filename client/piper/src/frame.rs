//! A classic CAN 2.0A data frame and its candump `ID#DATA` text form.

use std::fmt;
use std::str::FromStr;

use thiserror::Error;

/// Largest 11-bit standard identifier.
pub const MAX_STD_ID: u16 = 0x7FF;

/// Why a frame could not be built or parsed.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum FrameError {
    /// The id is above [`MAX_STD_ID`].
    #[error("CAN id 0x{0:X} does not fit in 11 bits (standard frames only)")]
    IdOutOfRange(u32),
    /// More than 8 data bytes.
    #[error("{0} data bytes: a classic CAN frame carries at most 8")]
    TooLong(usize),
    #[error("cannot parse {input:?} as a candump frame ID#DATA: {reason}")]
    /// Text that is not candump `ID#DATA`.
    Parse {
        /// The text given.
        input: String,
        /// What is wrong with it.
        reason: &'static str,
    },
}

/// A standard-id data frame. The Piper only uses these, always with 8 bytes,
/// but received frames may be shorter, so the length is kept.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: u16,
    data: [u8; 8],
    len: u8,
}

impl CanFrame {
    /// A frame with `data.len()` bytes (0..=8).
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        if id > MAX_STD_ID {
            return Err(FrameError::IdOutOfRange(id.into()));
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            data: buf,
            len: data.len() as u8,
        })
    }

    /// An 8-byte frame for an id known at compile time (our encoders).
    pub(crate) const fn full(id: u16, data: [u8; 8]) -> Self {
        assert!(id <= MAX_STD_ID);
        Self { id, data, len: 8 }
    }

    /// The first `len` (clamped to 8) bytes of `data`, for ids known to be valid.
    pub(crate) fn with_len(id: u16, data: [u8; 8], len: u8) -> Self {
        debug_assert!(id <= MAX_STD_ID);
        let len = len.min(8);
        let mut buf = [0u8; 8];
        buf[..usize::from(len)].copy_from_slice(&data[..usize::from(len)]);
        Self {
            id: id & MAX_STD_ID,
            data: buf,
            len,
        }
    }

    /// The 11-bit identifier.
    pub fn id(&self) -> u16 {
        self.id
    }

    /// The `len` valid bytes.
    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }

    /// Number of data bytes, 0..=8.
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }

    /// Whether the frame carries no data.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl fmt::Display for CanFrame {
    /// candump's compact form: `155#00002CC300002CC3`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "CanFrame({self})")
    }
}

impl FromStr for CanFrame {
    type Err = FrameError;

    /// Accepts `ID#DATA` as candump/cansend write it: 1–3 hex digits of id,
    /// up to 16 hex digits of data, optional `.` separators between bytes.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason| FrameError::Parse {
            input: s.to_string(),
            reason,
        };
        let s_trim = s.trim();
        let (id_s, data_s) = s_trim.split_once('#').ok_or_else(|| err("missing '#'"))?;
        if id_s.is_empty() || id_s.len() > 3 {
            return Err(err("the id must be 1 to 3 hex digits (11-bit standard id)"));
        }
        let id = u16::from_str_radix(id_s, 16).map_err(|_| err("the id is not hex"))?;
        if id > MAX_STD_ID {
            return Err(FrameError::IdOutOfRange(id.into()));
        }
        if data_s.starts_with(['R', 'r', '#']) {
            return Err(err("remote and CAN FD frames are not supported"));
        }
        let hex: Vec<u8> = data_s.bytes().filter(|&b| b != b'.').collect();
        if hex.len() & 1 == 1 {
            return Err(err(
                "the data must be whole bytes (an even number of hex digits)",
            ));
        }
        if hex.len() > 16 {
            return Err(FrameError::TooLong(hex.len() / 2));
        }
        let mut data = Vec::with_capacity(8);
        for pair in hex.chunks(2) {
            let digits = std::str::from_utf8(pair).map_err(|_| err("the data is not hex"))?;
            data.push(u8::from_str_radix(digits, 16).map_err(|_| err("the data is not hex"))?);
        }
        CanFrame::new(id, &data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_like_candump() {
        let f = CanFrame::new(0x155, &[0, 0, 0x2C, 0xC3, 0, 0, 0x2C, 0xC3]).unwrap();
        assert_eq!(f.to_string(), "155#00002CC300002CC3");
        let short = CanFrame::new(0x1, &[0xAB]).unwrap();
        assert_eq!(short.to_string(), "001#AB");
    }

    #[test]
    fn parses_candump_forms() {
        let f: CanFrame = "2a5#00002cc3FFFFD33D".parse().unwrap();
        assert_eq!(f.id(), 0x2A5);
        assert_eq!(f.data(), &[0, 0, 0x2C, 0xC3, 0xFF, 0xFF, 0xD3, 0x3D]);
        let dotted: CanFrame = "471#07.02.00".parse().unwrap();
        assert_eq!(dotted.data(), &[7, 2, 0]);
        let empty: CanFrame = "7FF#".parse().unwrap();
        assert!(empty.is_empty());
    }

    #[test]
    fn rejects_bad_text() {
        for bad in [
            "",
            "155",
            "#00",
            "1555#00",
            "800#00",
            "155#0",
            "155#GG",
            "155#R",
            "155##0011",
            "155#001122334455667788",
            "1x5#00",
        ] {
            assert!(bad.parse::<CanFrame>().is_err(), "{bad:?} parsed");
        }
        assert!(CanFrame::new(0x800, &[]).is_err());
        assert!(CanFrame::new(0x100, &[0; 9]).is_err());
    }
}
