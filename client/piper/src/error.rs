//! Codec errors: decoding never panics, it reports one of these.

use thiserror::Error;

/// A received frame that is not a Piper frame we can decode.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum DecodeError {
    #[error("CAN id 0x{0:03X} is not a Piper frame this decoder knows")]
    UnknownId(u16),
    #[error("frame 0x{id:03X} has {len} data bytes; {need} are needed")]
    Short { id: u16, len: usize, need: usize },
    #[error("MIT frame 0x{id:03X}: crc nibble 0x{got:X}, computed 0x{want:X}")]
    BadCrc { id: u16, got: u8, want: u8 },
}

/// A command value the SDK would refuse (`ValueError`/`OverflowError` in piper_sdk).
#[derive(Debug, Error, Clone, PartialEq)]
#[error("{field} = {value} is out of range (allowed: {allowed})")]
pub struct RangeError {
    pub field: &'static str,
    pub value: String,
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
