//! A bounded, zero-copy MessagePack decoder. Values borrow from the frame
//! (so image bytes reach the engine without a copy), and depth and element
//! counts are capped: a 64 MiB frame of one-byte `nil`s must not become
//! gigabytes of decoded values.
//!
//! Semantics follow Python `msgpack.unpackb` as openpi calls it
//! (`raw=False`, `strict_map_key=True`): str must be UTF-8, map keys must be
//! str or bin, trailing bytes are an error.

use thiserror::Error;

/// Deepest nesting accepted (openpi observations nest 3 levels).
pub const MAX_DEPTH: usize = 32;
/// Most array elements plus map entries in one message.
pub const MAX_ITEMS: usize = 1 << 20;

#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Nil,
    Bool(bool),
    /// Every integer, widened (msgpack's range is i64 ∪ u64).
    Int(i128),
    F32(f32),
    F64(f64),
    Str(&'a str),
    Bin(&'a [u8]),
    Array(Vec<Value<'a>>),
    /// Entries in wire order; keys are `Str` or `Bin`.
    Map(Vec<(Value<'a>, Value<'a>)>),
    Ext(i8, &'a [u8]),
}

impl<'a> Value<'a> {
    /// The bytes of a str or bin key.
    pub fn key_bytes(&self) -> Option<&'a [u8]> {
        match self {
            Value::Str(s) => Some(s.as_bytes()),
            Value::Bin(b) => Some(b),
            _ => None,
        }
    }

    /// The value of `key` in a map, matching str and bin keys alike.
    pub fn get(&self, key: &str) -> Option<&Value<'a>> {
        match self {
            Value::Map(entries) => entries
                .iter()
                .find(|(k, _)| k.key_bytes() == Some(key.as_bytes()))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// What msgpack calls this value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::F32(_) | Value::F64(_) => "float",
            Value::Str(_) => "str",
            Value::Bin(_) => "bin",
            Value::Array(_) => "array",
            Value::Map(_) => "map",
            Value::Ext(..) => "ext",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("truncated at byte {offset}: {need} more bytes expected")]
    Truncated { offset: usize, need: usize },
    #[error("byte {offset}: 0xc1 is not a msgpack type")]
    Reserved { offset: usize },
    #[error("byte {offset}: str is not valid UTF-8")]
    Utf8 { offset: usize },
    #[error("byte {offset}: map key of type {found} (keys must be str or bin)")]
    MapKey { offset: usize, found: &'static str },
    #[error("nested deeper than {MAX_DEPTH} levels")]
    TooDeep,
    #[error("more than {MAX_ITEMS} array elements and map entries")]
    TooManyItems,
    #[error("{extra} bytes after the end of the message")]
    Trailing { extra: usize },
}

/// Decodes one complete message (trailing bytes are an error).
pub fn decode(buf: &[u8]) -> Result<Value<'_>, DecodeError> {
    let mut d = Decoder {
        buf,
        pos: 0,
        items: 0,
    };
    let v = d.value(0)?;
    if d.pos != buf.len() {
        return Err(DecodeError::Trailing {
            extra: buf.len() - d.pos,
        });
    }
    Ok(v)
}

struct Decoder<'a> {
    buf: &'a [u8],
    pos: usize,
    items: usize,
}

impl<'a> Decoder<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let rest = self.buf.len() - self.pos;
        if n > rest {
            return Err(DecodeError::Truncated {
                offset: self.pos,
                need: n - rest,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.array::<1>()?[0])
    }

    fn u16(&mut self) -> Result<usize, DecodeError> {
        Ok(u16::from_be_bytes(self.array()?) as usize)
    }

    fn u32(&mut self) -> Result<usize, DecodeError> {
        Ok(u32::from_be_bytes(self.array()?) as usize)
    }

    fn str(&mut self, len: usize) -> Result<Value<'a>, DecodeError> {
        let offset = self.pos;
        let bytes = self.take(len)?;
        std::str::from_utf8(bytes)
            .map(Value::Str)
            .map_err(|_| DecodeError::Utf8 { offset })
    }

    fn ext(&mut self, len: usize) -> Result<Value<'a>, DecodeError> {
        let ty = self.u8()? as i8;
        Ok(Value::Ext(ty, self.take(len)?))
    }

    fn count(&mut self, len: usize) -> Result<(), DecodeError> {
        self.items = self.items.saturating_add(len);
        if self.items > MAX_ITEMS {
            return Err(DecodeError::TooManyItems);
        }
        Ok(())
    }

    fn seq(&mut self, len: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        self.count(len)?;
        // Every element takes at least one byte: never reserve more than
        // the bytes left.
        let mut out = Vec::with_capacity(len.min(self.buf.len() - self.pos));
        for _ in 0..len {
            out.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(out))
    }

    fn map(&mut self, len: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        self.count(len)?;
        let mut out = Vec::with_capacity(len.min((self.buf.len() - self.pos) / 2));
        for _ in 0..len {
            let offset = self.pos;
            let k = self.value(depth + 1)?;
            if k.key_bytes().is_none() {
                return Err(DecodeError::MapKey {
                    offset,
                    found: k.type_name(),
                });
            }
            let v = self.value(depth + 1)?;
            out.push((k, v));
        }
        Ok(Value::Map(out))
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>, DecodeError> {
        if depth >= MAX_DEPTH {
            return Err(DecodeError::TooDeep);
        }
        let offset = self.pos;
        let m = self.u8()?;
        Ok(match m {
            0x00..=0x7f => Value::Int(m as i128),
            0x80..=0x8f => return self.map((m & 0x0f) as usize, depth),
            0x90..=0x9f => return self.seq((m & 0x0f) as usize, depth),
            0xa0..=0xbf => return self.str((m & 0x1f) as usize),
            0xc0 => Value::Nil,
            0xc1 => return Err(DecodeError::Reserved { offset }),
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4 => {
                let n = self.u8()? as usize;
                Value::Bin(self.take(n)?)
            }
            0xc5 => {
                let n = self.u16()?;
                Value::Bin(self.take(n)?)
            }
            0xc6 => {
                let n = self.u32()?;
                Value::Bin(self.take(n)?)
            }
            0xc7 => {
                let n = self.u8()? as usize;
                return self.ext(n);
            }
            0xc8 => {
                let n = self.u16()?;
                return self.ext(n);
            }
            0xc9 => {
                let n = self.u32()?;
                return self.ext(n);
            }
            0xca => Value::F32(f32::from_be_bytes(self.array()?)),
            0xcb => Value::F64(f64::from_be_bytes(self.array()?)),
            0xcc => Value::Int(self.u8()? as i128),
            0xcd => Value::Int(self.u16()? as i128),
            0xce => Value::Int(self.u32()? as i128),
            0xcf => Value::Int(u64::from_be_bytes(self.array()?) as i128),
            0xd0 => Value::Int(i8::from_be_bytes(self.array()?) as i128),
            0xd1 => Value::Int(i16::from_be_bytes(self.array()?) as i128),
            0xd2 => Value::Int(i32::from_be_bytes(self.array()?) as i128),
            0xd3 => Value::Int(i64::from_be_bytes(self.array()?) as i128),
            0xd4 => return self.ext(1),
            0xd5 => return self.ext(2),
            0xd6 => return self.ext(4),
            0xd7 => return self.ext(8),
            0xd8 => return self.ext(16),
            0xd9 => {
                let n = self.u8()? as usize;
                return self.str(n);
            }
            0xda => {
                let n = self.u16()?;
                return self.str(n);
            }
            0xdb => {
                let n = self.u32()?;
                return self.str(n);
            }
            0xdc => {
                let n = self.u16()?;
                return self.seq(n, depth);
            }
            0xdd => {
                let n = self.u32()?;
                return self.seq(n, depth);
            }
            0xde => {
                let n = self.u16()?;
                return self.map(n, depth);
            }
            0xdf => {
                let n = self.u32()?;
                return self.map(n, depth);
            }
            0xe0..=0xff => Value::Int((m as i8) as i128),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_and_containers() {
        // {"a": [1, -1, 1.5, nil, true], b"k": b"\x01"}
        let buf = [
            0x82, 0xa1, b'a', 0x95, 0x01, 0xff, 0xcb, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0, 0xc0, 0xc3,
            0xc4, 0x01, b'k', 0xc4, 0x01, 0x01,
        ];
        let v = decode(&buf).unwrap();
        assert_eq!(
            v.get("a"),
            Some(&Value::Array(vec![
                Value::Int(1),
                Value::Int(-1),
                Value::F64(1.5),
                Value::Nil,
                Value::Bool(true)
            ]))
        );
        assert_eq!(v.get("k"), Some(&Value::Bin(&[1])));
        assert_eq!(v.get("zz"), None);
    }

    #[test]
    fn wide_integers() {
        let v = decode(&[0xcf, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff]).unwrap();
        assert_eq!(v, Value::Int(u64::MAX as i128));
        let v = decode(&[0xd3, 0x80, 0, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(v, Value::Int(i64::MIN as i128));
    }

    #[test]
    fn malformed_inputs_are_errors_not_panics() {
        assert!(matches!(decode(&[]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(decode(&[0xc1]), Err(DecodeError::Reserved { .. })));
        assert!(matches!(
            decode(&[0xa2, 0xff, 0xfe]),
            Err(DecodeError::Utf8 { .. })
        ));
        assert!(matches!(
            decode(&[0x81, 0x01, 0x02]),
            Err(DecodeError::MapKey { found: "int", .. })
        ));
        assert!(matches!(
            decode(&[0x01, 0x02]),
            Err(DecodeError::Trailing { extra: 1 })
        ));
        // A bin32 that claims 4 GiB in a 5-byte message.
        assert!(matches!(
            decode(&[0xc6, 0xff, 0xff, 0xff, 0xff]),
            Err(DecodeError::Truncated { .. })
        ));
        // An array32 claiming 4 G elements fails on the item cap before
        // allocating anything.
        assert_eq!(
            decode(&[0xdd, 0xff, 0xff, 0xff, 0xff]),
            Err(DecodeError::TooManyItems)
        );
        let deep = vec![0x91u8; 100];
        assert_eq!(decode(&deep), Err(DecodeError::TooDeep));
        // Arbitrary bytes never panic.
        let mut x = 0x2545_f491_4f6c_dd1du64;
        for len in 0..400 {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 24) as u8
                })
                .collect();
            let _ = decode(&bytes);
        }
    }
}
