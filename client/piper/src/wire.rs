//! Big-endian field access shared by the command and feedback codecs.

use super::error::DecodeError;
use super::frame::CanFrame;

/// The frame's bytes zero-padded to 8, after checking that the first `need` exist.
pub(crate) fn payload(frame: &CanFrame, need: usize) -> Result<[u8; 8], DecodeError> {
    if frame.len() < need {
        return Err(DecodeError::Short {
            id: frame.id(),
            len: frame.len(),
            need,
        });
    }
    let mut d = [0u8; 8];
    d[..frame.len()].copy_from_slice(frame.data());
    Ok(d)
}

pub(crate) fn be_i32(d: &[u8; 8], at: usize) -> i32 {
    i32::from_be_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]])
}

pub(crate) fn be_u16(d: &[u8; 8], at: usize) -> u16 {
    u16::from_be_bytes([d[at], d[at + 1]])
}

pub(crate) fn be_i16(d: &[u8; 8], at: usize) -> i16 {
    i16::from_be_bytes([d[at], d[at + 1]])
}

pub(crate) fn put_i32(d: &mut [u8; 8], at: usize, v: i32) {
    d[at..at + 4].copy_from_slice(&v.to_be_bytes());
}

pub(crate) fn put_u16(d: &mut [u8; 8], at: usize, v: u16) {
    d[at..at + 2].copy_from_slice(&v.to_be_bytes());
}

/// `0x155`-style id for JSON.
pub(crate) fn hex_id(id: u16) -> String {
    format!("0x{id:03X}")
}
