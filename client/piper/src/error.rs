//! Codec errors: decoding never panics, it reports one of these.

use thiserror::Error;

/// A received frame that is not a Piper frame we can decode.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// The id is not one of [`crate::ids`]'s.
    #[error("CAN id 0x{0:03X} is not a Piper frame this decoder knows")]
    UnknownId(u16),
    #[error("frame 0x{id:03X} has {len} data bytes; {need} are needed")]
    /// The frame is shorter than its layout.
    Short {
        /// The frame's CAN id.
        id: u16,
        /// Data bytes received.
        len: usize,
        /// Data bytes the layout needs.
        need: usize,
    },
    #[error("MIT frame 0x{id:03X}: crc nibble 0x{got:X}, computed 0x{want:X}")]
    /// A MIT control frame whose 4-bit checksum does not match its bytes.
    BadCrc {
        /// The frame's CAN id.
        id: u16,
        /// The checksum nibble in the frame.
        got: u8,
        /// The checksum computed from bytes 0..=6.
        want: u8,
    },
}

/// A command value the SDK would refuse (`ValueError`/`OverflowError` in piper_sdk).
#[derive(Debug, Error, Clone, PartialEq)]
#[error("{field} = {value} is out of range (allowed: {allowed})")]
pub struct RangeError {
    /// The SDK's name of the offending field.
    pub field: &'static str,
    /// The refused value, as text.
    pub value: String,
    /// What the SDK accepts, e.g. `"0..=100"`.
    pub allowed: &'static str,
}

impl RangeError {
    pub(crate) fn new(field: &'static str, value: impl ToString, allowed: &'static str) -> Self {
        Self {
            field,
            value: value.to_string(),
            allowed,
        }
    }
}

/// Checks that `value` is one of `allowed` (the SDK's `Literal[...]` checks).
pub(crate) fn one_of(
    field: &'static str,
    value: u8,
    allowed: &[u8],
    text: &'static str,
) -> Result<(), RangeError> {
    if allowed.contains(&value) {
        Ok(())
    } else {
        Err(RangeError::new(field, format!("0x{value:02X}"), text))
    }
}
