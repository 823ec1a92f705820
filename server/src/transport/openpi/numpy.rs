//! openpi's msgpack-numpy convention: an ndarray travels as a map
//! `{b"__ndarray__": true, b"data": bin, b"dtype": str, b"shape": [..]}`
//! (C order), a numpy scalar as `{b"__npgeneric__": true, b"data": value,
//! b"dtype": str}`. Decoding accepts what `msgpack_numpy.unpackb` accepts
//! (dtype as str or bin, `.str` forms or names, either byte order, extra
//! keys); encoding writes exactly what `msgpack_numpy.packb` writes.

use super::msgpack::Value;
use rmpv::Value as Out;
use thiserror::Error;

const NDARRAY: &str = "__ndarray__";
const NPGENERIC: &str = "__npgeneric__";

/// The element types a numeric observation can use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F16,
    F32,
    F64,
}

impl Kind {
    pub fn size(self) -> usize {
        match self {
            Kind::Bool | Kind::U8 | Kind::I8 => 1,
            Kind::U16 | Kind::I16 | Kind::F16 => 2,
            Kind::U32 | Kind::I32 | Kind::F32 => 4,
            Kind::U64 | Kind::I64 | Kind::F64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, Kind::F16 | Kind::F32 | Kind::F64)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DType {
    pub kind: Kind,
    pub big_endian: bool,
}

impl DType {
    /// Parses numpy's dtype spellings: `"<f4"`, `"|u1"`, `">i2"`, `"f8"`,
    /// `"float32"`, `"uint8"`, `"bool"`, …
    pub fn parse(s: &str) -> Result<Self, NdError> {
        let named = match s {
            "bool" | "bool_" | "?" => Some(Kind::Bool),
            "uint8" | "ubyte" | "B" => Some(Kind::U8),
            "int8" | "byte" | "b" => Some(Kind::I8),
            "uint16" | "ushort" | "H" => Some(Kind::U16),
            "int16" | "short" | "h" => Some(Kind::I16),
            "uint32" | "uintc" | "I" => Some(Kind::U32),
            "int32" | "intc" | "i" => Some(Kind::I32),
            "uint64" | "uint" | "L" | "Q" => Some(Kind::U64),
            "int64" | "int" | "long" | "l" | "q" => Some(Kind::I64),
            "float16" | "half" | "e" => Some(Kind::F16),
            "float32" | "single" | "f" => Some(Kind::F32),
            "float64" | "double" | "float" | "d" => Some(Kind::F64),
            _ => None,
        };
        if let Some(kind) = named {
            return Ok(Self {
                kind,
                big_endian: false,
            });
        }
        let (big_endian, rest) = match s.as_bytes().first() {
            Some(b'>') | Some(b'!') => (true, &s[1..]),
            Some(b'<') | Some(b'=') | Some(b'|') => (false, &s[1..]),
            _ => (false, s),
        };
        let kind = match rest {
            "b1" => Kind::Bool,
            "u1" => Kind::U8,
            "i1" => Kind::I8,
            "u2" => Kind::U16,
            "i2" => Kind::I16,
            "u4" => Kind::U32,
            "i4" => Kind::I32,
            "u8" => Kind::U64,
            "i8" => Kind::I64,
            "f2" => Kind::F16,
            "f4" => Kind::F32,
            "f8" => Kind::F64,
            _ => return Err(NdError::Dtype(s.to_string())),
        };
        Ok(Self { kind, big_endian })
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum NdError {
    #[error("ndarray map has no {0:?} entry")]
    Missing(&'static str),
    #[error("ndarray {field} is a msgpack {found}, expected {expected}")]
    Type {
        field: &'static str,
        found: &'static str,
        expected: &'static str,
    },
    #[error("unsupported dtype {0:?} (use bool, int, uint or float)")]
    Dtype(String),
    #[error("shape {0} is not a list of non-negative integers")]
    Shape(String),
    #[error("shape {shape:?} of {dtype} needs {need} bytes of data, got {have}")]
    TooSmall {
        shape: Vec<usize>,
        dtype: String,
        need: usize,
        have: usize,
    },
}

/// A decoded ndarray, borrowing its C-order buffer from the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    pub dtype: DType,
    /// How the client spelled the dtype (for error messages).
    pub dtype_name: String,
    pub shape: Vec<usize>,
    /// Exactly `product(shape) × itemsize` bytes.
    pub data: &'a [u8],
}

impl NdArray<'_> {
    /// How many elements (the product of the shape).
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
    }

    /// Element `i` as f64 (exact for every kind but 64-bit integers).
    pub fn get_f64(&self, i: usize) -> f64 {
        let n = self.dtype.kind.size();
        let b = &self.data[i * n..(i + 1) * n];
        let be = self.dtype.big_endian;
        macro_rules! num {
            ($t:ty) => {{
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(b);
                (if be {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self.dtype.kind {
            Kind::Bool => (b[0] != 0) as u8 as f64,
            Kind::U8 => b[0] as f64,
            Kind::I8 => b[0] as i8 as f64,
            Kind::U16 => num!(u16),
            Kind::I16 => num!(i16),
            Kind::U32 => num!(u32),
            Kind::I32 => num!(i32),
            Kind::U64 => num!(u64),
            Kind::I64 => num!(i64),
            Kind::F16 => {
                let bits = if be {
                    u16::from_be_bytes([b[0], b[1]])
                } else {
                    u16::from_le_bytes([b[0], b[1]])
                };
                half::f16::from_bits(bits).to_f64()
            }
            Kind::F32 => num!(f32),
            Kind::F64 => num!(f64),
        }
    }

    /// Every element, in C order, as f32.
    pub fn to_f32(&self) -> Vec<f32> {
        (0..self.elements())
            .map(|i| self.get_f64(i) as f32)
            .collect()
    }
}

/// `Some` when `v` is an ndarray map (detected, as numpy does, by the
/// `__ndarray__` key alone); an error when it is one but malformed.
pub fn ndarray<'a>(v: &Value<'a>) -> Result<Option<NdArray<'a>>, NdError> {
    if v.get(NDARRAY).is_none() {
        return Ok(None);
    }
    let data = match v.get("data").ok_or(NdError::Missing("data"))? {
        Value::Bin(b) => *b,
        other => {
            return Err(NdError::Type {
                field: "data",
                found: other.type_name(),
                expected: "bin",
            })
        }
    };
    let dtype_name = match v.get("dtype").ok_or(NdError::Missing("dtype"))? {
        Value::Str(s) => s.to_string(),
        Value::Bin(b) => String::from_utf8_lossy(b).into_owned(),
        other => {
            return Err(NdError::Type {
                field: "dtype",
                found: other.type_name(),
                expected: "str",
            })
        }
    };
    let dtype = DType::parse(&dtype_name)?;
    let shape_v = v.get("shape").ok_or(NdError::Missing("shape"))?;
    let shape = match shape_v {
        Value::Array(items) => items
            .iter()
            .map(|d| match d {
                Value::Int(n) => usize::try_from(*n).ok(),
                _ => None,
            })
            .collect::<Option<Vec<usize>>>(),
        // A bare integer is a 1-d shape to numpy.
        Value::Int(n) => usize::try_from(*n).ok().map(|n| vec![n]),
        _ => None,
    }
    .ok_or_else(|| NdError::Shape(format!("{shape_v:?}")))?;
    let need = shape
        .iter()
        .try_fold(dtype.kind.size(), |acc, &d| acc.checked_mul(d));
    match need {
        Some(need) if need <= data.len() => Ok(Some(NdArray {
            dtype,
            dtype_name,
            shape,
            data: &data[..need],
        })),
        _ => Err(NdError::TooSmall {
            need: need.unwrap_or(usize::MAX),
            have: data.len(),
            shape,
            dtype: dtype_name,
        }),
    }
}

/// The native value inside a numpy scalar map, or `v` itself.
pub fn unwrap_generic<'v, 'a>(v: &'v Value<'a>) -> &'v Value<'a> {
    if v.get(NPGENERIC).is_some() {
        if let Some(inner) = v.get("data") {
            return inner;
        }
    }
    v
}

fn bin_key(k: &str) -> Out {
    Out::Binary(k.as_bytes().to_vec())
}

/// A float32 ndarray exactly as `msgpack_numpy.pack_array` writes it:
/// bin keys in the order `__ndarray__`, `data`, `dtype`, `shape`.
pub fn f32_array(values: &[f32], shape: &[usize]) -> Out {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Out::Map(vec![
        (bin_key(NDARRAY), Out::Boolean(true)),
        (bin_key("data"), Out::Binary(data)),
        (bin_key("dtype"), Out::from("<f4")),
        (
            bin_key("shape"),
            Out::Array(shape.iter().map(|&d| Out::from(d as u64)).collect()),
        ),
    ])
}

#[cfg(test)]
mod tests {
    use super::super::msgpack::decode;
    use super::*;

    fn array_map(data: &[u8], dtype: Value<'static>, shape: Vec<i128>) -> Vec<u8> {
        // Hand-encode {b"__ndarray__": true, b"data": data, b"dtype": .., b"shape": [..]}.
        let mut out = vec![0x84, 0xc4, 11];
        out.extend_from_slice(b"__ndarray__");
        out.extend_from_slice(&[0xc3, 0xc4, 4]);
        out.extend_from_slice(b"data");
        out.extend_from_slice(&[0xc4, data.len() as u8]);
        out.extend_from_slice(data);
        out.extend_from_slice(&[0xc4, 5]);
        out.extend_from_slice(b"dtype");
        match dtype {
            Value::Str(s) => {
                out.push(0xa0 | s.len() as u8);
                out.extend_from_slice(s.as_bytes());
            }
            Value::Bin(b) => {
                out.extend_from_slice(&[0xc4, b.len() as u8]);
                out.extend_from_slice(b);
            }
            _ => unreachable!(),
        }
        out.extend_from_slice(&[0xc4, 5]);
        out.extend_from_slice(b"shape");
        out.push(0x90 | shape.len() as u8);
        out.extend(shape.iter().map(|&d| d as u8));
        out
    }

    #[test]
    fn dtype_spellings() {
        for (s, kind, be) in [
            ("|u1", Kind::U8, false),
            ("<f4", Kind::F32, false),
            (">f4", Kind::F32, true),
            ("<f8", Kind::F64, false),
            ("float32", Kind::F32, false),
            ("uint8", Kind::U8, false),
            ("|b1", Kind::Bool, false),
            ("<i8", Kind::I64, false),
            ("<f2", Kind::F16, false),
        ] {
            assert_eq!(
                DType::parse(s).unwrap(),
                DType {
                    kind,
                    big_endian: be
                },
                "{s}"
            );
        }
        for bad in ["<c8", "|O", "<U5", "|V4", "", "<f3"] {
            assert!(DType::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn decodes_both_byte_orders_and_bin_dtype() {
        let le = array_map(&1.5f32.to_le_bytes(), Value::Str("<f4"), vec![1]);
        let be = array_map(&1.5f32.to_be_bytes(), Value::Str(">f4"), vec![1]);
        let bin = array_map(&1.5f32.to_le_bytes(), Value::Bin(b"float32"), vec![1]);
        for buf in [le, be, bin] {
            let v = decode(&buf).unwrap();
            let a = ndarray(&v).unwrap().unwrap();
            assert_eq!(a.to_f32(), vec![1.5]);
        }
        let f64s: Vec<u8> = [0.25f64, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let buf = array_map(&f64s, Value::Str("<f8"), vec![2]);
        let v = decode(&buf).unwrap();
        assert_eq!(ndarray(&v).unwrap().unwrap().to_f32(), vec![0.25, -2.0]);
    }

    #[test]
    fn malformed_arrays() {
        // 2x2 float32 needs 16 bytes.
        let buf = array_map(&[0; 8], Value::Str("<f4"), vec![2, 2]);
        let v = decode(&buf).unwrap();
        let e = ndarray(&v).unwrap_err();
        assert!(e.to_string().contains("needs 16 bytes"), "{e}");
        let buf = array_map(&[0; 8], Value::Str("<c8"), vec![1]);
        let v = decode(&buf).unwrap();
        assert!(matches!(ndarray(&v), Err(NdError::Dtype(_))));
        // A plain map is not an array.
        let v = decode(&[0x81, 0xa1, b'a', 0x01]).unwrap();
        assert_eq!(ndarray(&v), Ok(None));
        // A shape far larger than the data is refused, naming both sizes
        // (dims stay positive fixints: the helper encodes one byte each).
        let buf = array_map(&[0; 8], Value::Str("<f8"), vec![100, 100]);
        let v = decode(&buf).unwrap();
        assert!(matches!(ndarray(&v), Err(NdError::TooSmall { .. })));
    }

    #[test]
    fn huge_shapes_overflow_instead_of_wrapping() {
        // {b"__ndarray__": true, b"data": b"\x00", b"dtype": "|u1",
        //  b"shape": [u64::MAX, u64::MAX]}: the product wraps to 1 in
        // unchecked arithmetic, which would accept the 1-byte buffer.
        let mut buf = vec![0x84, 0xc4, 11];
        buf.extend_from_slice(b"__ndarray__");
        buf.extend_from_slice(&[0xc3, 0xc4, 4]);
        buf.extend_from_slice(b"data");
        buf.extend_from_slice(&[0xc4, 1, 0, 0xc4, 5]);
        buf.extend_from_slice(b"dtype");
        buf.extend_from_slice(&[0xa3, b'|', b'u', b'1', 0xc4, 5]);
        buf.extend_from_slice(b"shape");
        buf.push(0x92);
        for _ in 0..2 {
            buf.push(0xcf);
            buf.extend_from_slice(&u64::MAX.to_be_bytes());
        }
        let v = decode(&buf).unwrap();
        assert!(matches!(
            ndarray(&v),
            Err(NdError::TooSmall {
                need: usize::MAX,
                have: 1,
                ..
            })
        ));
    }

    #[test]
    fn extra_bytes_and_keys_are_ignored() {
        let mut buf = array_map(&[7, 8, 9], Value::Str("|u1"), vec![2]);
        buf[0] = 0x85;
        buf.extend_from_slice(&[0xa5, b'e', b'x', b't', b'r', b'a', 0xc0]);
        let v = decode(&buf).unwrap();
        let a = ndarray(&v).unwrap().unwrap();
        assert_eq!(a.data, &[7, 8]);
    }
}
