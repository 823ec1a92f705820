//! LeRobot batches as LeRobot writes them: a safetensors file saved from a
//! torch batch (`safetensors.torch.save_file`) holds each tensor in torch's
//! own dtype: `observation.language.attention_mask` is `bool` (LeRobot's
//! tokenizer step), the tokens `int64`, images and state `float32` (or
//! `float64` / `bfloat16` / `float16` when a user's pipeline makes them so).
//! candle's own loader refuses `BOOL`, so a batch file is read here, one
//! dtype rule for every tensor, into what [`super::lerobot::rows_from_batch`]
//! consumes:
//!
//! | stored | loaded as |
//! | --- | --- |
//! | `BOOL`, `U8` | `U8` (0 / 1 for bool: a mask) |
//! | `I8`, `I16`, `I32`, `I64`, `U16`, `U32`, `U64` | `I64` (tokens; a `U64` past `i64::MAX` is refused) |
//! | `F16`, `BF16`, `F32`, `F64` | `F32` (what the model computes in) |
//! | anything else (fp8, fp6, fp4, complex) | [`BatchFileError::UnsupportedDtype`], naming the tensor |
//!
//! `fibvla infer` and the parity tests read their batches through
//! [`read_batch`].

use candle_core::{DType, Device, Tensor};
use safetensors::{Dtype, SafeTensorError, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a LeRobot batch file could not be read.
#[derive(Debug, Error)]
pub enum BatchFileError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The batch file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid safetensors.
    #[error("{path} is not a safetensors file: {source}")]
    Format {
        /// The batch file.
        path: PathBuf,
        /// The safetensors parser's error.
        #[source]
        source: SafeTensorError,
    },
    /// A tensor's dtype is none a LeRobot batch holds (fp8, fp6, fp4, complex, …).
    #[error(
        "tensor {tensor:?} has dtype {dtype:?}, which a LeRobot batch does not hold \
         (expected bool, an integer type, or f16 / bf16 / f32 / f64)"
    )]
    UnsupportedDtype {
        /// The tensor's name.
        tensor: String,
        /// Its stored dtype.
        dtype: Dtype,
    },
    /// An unsigned integer tensor holds a value above `i64::MAX`.
    #[error("tensor {tensor:?} ({dtype:?}) holds {value}, which does not fit an i64")]
    OutOfRange {
        /// The tensor's name.
        tensor: String,
        /// Its stored dtype.
        dtype: Dtype,
        /// The first value that does not fit.
        value: u64,
    },
    /// A `BOOL` tensor holds a byte other than 0 or 1.
    #[error("tensor {tensor:?} is bool but holds the byte {byte} (only 0 and 1 are bools)")]
    NotABool {
        /// The tensor's name.
        tensor: String,
        /// The offending byte.
        byte: u8,
    },
    /// candle could not build the loaded tensor.
    #[error("tensor {tensor:?}: {source}")]
    Tensor {
        /// The tensor's name.
        tensor: String,
        /// candle's error.
        #[source]
        source: candle_core::Error,
    },
}

/// The dtype a stored dtype loads as, or `None` when a batch cannot hold it.
pub fn loaded_dtype(stored: Dtype) -> Option<DType> {
    match stored {
        Dtype::BOOL | Dtype::U8 => Some(DType::U8),
        Dtype::I8 | Dtype::I16 | Dtype::I32 | Dtype::I64 | Dtype::U16 | Dtype::U32 | Dtype::U64 => {
            Some(DType::I64)
        }
        Dtype::F16 | Dtype::BF16 | Dtype::F32 | Dtype::F64 => Some(DType::F32),
        _ => None,
    }
}

/// Little-endian elements of `N` bytes (safetensors' layout; the data need
/// not be aligned).
fn decode<const N: usize, T>(data: &[u8], f: impl Fn([u8; N]) -> T) -> Vec<T> {
    data.chunks_exact(N)
        .map(|c| f(c.try_into().expect("chunks_exact gives N bytes")))
        .collect()
}

/// One stored tensor, converted by the table above.
pub fn batch_tensor(
    name: &str,
    dtype: Dtype,
    shape: &[usize],
    data: &[u8],
    device: &Device,
) -> Result<Tensor, BatchFileError> {
    let unsupported = || BatchFileError::UnsupportedDtype {
        tensor: name.to_string(),
        dtype,
    };
    let shape = shape.to_vec();
    let made = match dtype {
        Dtype::BOOL => {
            if let Some(&byte) = data.iter().find(|&&b| b > 1) {
                return Err(BatchFileError::NotABool {
                    tensor: name.to_string(),
                    byte,
                });
            }
            Tensor::from_vec(data.to_vec(), shape, device)
        }
        Dtype::U8 => Tensor::from_vec(data.to_vec(), shape, device),
        Dtype::I8 => Tensor::from_vec(decode(data, |b| i8::from_le_bytes(b) as i64), shape, device),
        Dtype::I16 => Tensor::from_vec(
            decode(data, |b| i16::from_le_bytes(b) as i64),
            shape,
            device,
        ),
        Dtype::I32 => Tensor::from_vec(
            decode(data, |b| i32::from_le_bytes(b) as i64),
            shape,
            device,
        ),
        Dtype::I64 => Tensor::from_vec(decode(data, i64::from_le_bytes), shape, device),
        Dtype::U16 => Tensor::from_vec(
            decode(data, |b| u16::from_le_bytes(b) as i64),
            shape,
            device,
        ),
        Dtype::U32 => Tensor::from_vec(
            decode(data, |b| u32::from_le_bytes(b) as i64),
            shape,
            device,
        ),
        Dtype::U64 => {
            let wide = decode(data, u64::from_le_bytes);
            let narrow = wide
                .iter()
                .map(|&v| {
                    i64::try_from(v).map_err(|_| BatchFileError::OutOfRange {
                        tensor: name.to_string(),
                        dtype,
                        value: v,
                    })
                })
                .collect::<Result<Vec<i64>, _>>()?;
            Tensor::from_vec(narrow, shape, device)
        }
        Dtype::F16 => Tensor::from_vec(
            decode(data, |b| half::f16::from_le_bytes(b).to_f32()),
            shape,
            device,
        ),
        Dtype::BF16 => Tensor::from_vec(
            decode(data, |b| half::bf16::from_le_bytes(b).to_f32()),
            shape,
            device,
        ),
        Dtype::F32 => Tensor::from_vec(decode(data, f32::from_le_bytes), shape, device),
        Dtype::F64 => Tensor::from_vec(
            decode(data, |b| f64::from_le_bytes(b) as f32),
            shape,
            device,
        ),
        _ => return Err(unsupported()),
    };
    let t = made.map_err(|source| BatchFileError::Tensor {
        tensor: name.to_string(),
        source,
    })?;
    debug_assert_eq!(Some(t.dtype()), loaded_dtype(dtype));
    Ok(t)
}

/// Every tensor of a safetensors buffer, converted by the table above.
/// `path` only names the buffer in errors.
pub fn batch_from_bytes(
    bytes: &[u8],
    path: &Path,
    device: &Device,
) -> Result<HashMap<String, Tensor>, BatchFileError> {
    let st = SafeTensors::deserialize(bytes).map_err(|source| BatchFileError::Format {
        path: path.to_path_buf(),
        source,
    })?;
    st.iter()
        .map(|(name, view)| {
            let t = batch_tensor(name, view.dtype(), view.shape(), view.data(), device)?;
            Ok((name.to_string(), t))
        })
        .collect()
}

/// Reads a LeRobot batch file (see the module docs for the dtype rule).
pub fn read_batch(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>, BatchFileError> {
    let bytes = std::fs::read(path).map_err(|source| BatchFileError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    batch_from_bytes(&bytes, path, device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;

    /// A safetensors buffer of raw `(name, dtype, shape, bytes)` tensors.
    fn file(tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
        let views: Vec<(String, TensorView<'_>)> = tensors
            .iter()
            .map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize(views, None).unwrap()
    }

    fn bytes<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
        v.iter().flat_map(|&x| f(x)).collect()
    }

    fn load(buf: &[u8]) -> Result<HashMap<String, Tensor>, BatchFileError> {
        batch_from_bytes(buf, Path::new("batch.safetensors"), &Device::Cpu)
    }

    /// Exactly representable in f16 and bf16, so every float dtype must
    /// give the same f32 values.
    const PIXELS: [f32; 6] = [0.0, 0.25, 0.5, 0.75, 1.0, 0.125];
    const TOKENS: [i64; 4] = [2, 1023, 7, 0];
    const MASK: [u8; 4] = [1, 1, 1, 0];

    #[test]
    fn every_lerobot_dtype_loads_to_the_same_values() {
        let floats: Vec<(Dtype, Vec<u8>)> = vec![
            (Dtype::F32, bytes(&PIXELS, f32::to_le_bytes)),
            (Dtype::F64, bytes(&PIXELS.map(f64::from), f64::to_le_bytes)),
            (
                Dtype::BF16,
                bytes(&PIXELS.map(half::bf16::from_f32), half::bf16::to_le_bytes),
            ),
            (
                Dtype::F16,
                bytes(&PIXELS.map(half::f16::from_f32), half::f16::to_le_bytes),
            ),
        ];
        let ints: Vec<(Dtype, Vec<u8>)> = vec![
            (Dtype::I64, bytes(&TOKENS, i64::to_le_bytes)),
            (
                Dtype::I32,
                bytes(&TOKENS.map(|t| t as i32), i32::to_le_bytes),
            ),
            (
                Dtype::I16,
                bytes(&TOKENS.map(|t| t as i16), i16::to_le_bytes),
            ),
            (
                Dtype::U16,
                bytes(&TOKENS.map(|t| t as u16), u16::to_le_bytes),
            ),
            (
                Dtype::U32,
                bytes(&TOKENS.map(|t| t as u32), u32::to_le_bytes),
            ),
            (
                Dtype::U64,
                bytes(&TOKENS.map(|t| t as u64), u64::to_le_bytes),
            ),
        ];
        let masks: Vec<(Dtype, Vec<u8>)> =
            vec![(Dtype::BOOL, MASK.to_vec()), (Dtype::U8, MASK.to_vec())];
        let n = floats.len().max(ints.len()).max(masks.len());
        for i in 0..n {
            let (fd, fb) = &floats[i % floats.len()];
            let (sd, sb) = &floats[(i + 1) % floats.len()];
            let (td, tb) = &ints[i % ints.len()];
            let (md, mb) = &masks[i % masks.len()];
            let buf = file(&[
                ("observation.images.cam", *fd, vec![1, 3, 1, 2], fb.clone()),
                ("observation.state", *sd, vec![1, 6], sb.clone()),
                ("observation.language.tokens", *td, vec![1, 4], tb.clone()),
                (
                    "observation.language.attention_mask",
                    *md,
                    vec![1, 4],
                    mb.clone(),
                ),
            ]);
            let b = load(&buf).unwrap();
            let what = format!("images {fd:?}, state {sd:?}, tokens {td:?}, mask {md:?}");
            let img = &b["observation.images.cam"];
            assert_eq!(img.dtype(), DType::F32, "{what}");
            assert_eq!(img.dims(), [1, 3, 1, 2], "{what}");
            assert_eq!(
                img.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                PIXELS,
                "{what}"
            );
            let state = b["observation.state"].to_vec2::<f32>().unwrap();
            assert_eq!(state, [PIXELS.to_vec()], "{what}");
            let tok = b["observation.language.tokens"].to_vec2::<i64>().unwrap();
            assert_eq!(tok, [TOKENS.to_vec()], "{what}");
            let mask = b["observation.language.attention_mask"]
                .to_vec2::<u8>()
                .unwrap();
            assert_eq!(mask, [MASK.to_vec()], "{what}");
        }
    }

    #[test]
    fn signed_tokens_keep_their_sign_and_rank_zero_loads() {
        let buf = file(&[
            ("a", Dtype::I8, vec![3], vec![0xff, 0x05, 0x80]),
            ("t", Dtype::F64, vec![], 0.8f64.to_le_bytes().to_vec()),
        ]);
        let b = load(&buf).unwrap();
        assert_eq!(b["a"].to_vec1::<i64>().unwrap(), [-1, 5, -128]);
        assert_eq!(b["t"].to_scalar::<f32>().unwrap(), 0.8f32);
    }

    #[test]
    fn an_unsupported_dtype_names_its_tensor() {
        for dtype in [Dtype::F8_E5M2, Dtype::F8_E4M3, Dtype::C64] {
            let len = dtype.bitsize() / 8 * 2;
            let buf = file(&[
                ("observation.state", Dtype::F32, vec![1], vec![0; 4]),
                ("observation.images.wrist", dtype, vec![2], vec![0; len]),
            ]);
            let e = load(&buf).unwrap_err();
            assert!(
                matches!(&e, BatchFileError::UnsupportedDtype { tensor, .. } if tensor == "observation.images.wrist"),
                "{e:?}"
            );
            let msg = e.to_string();
            assert!(msg.contains("observation.images.wrist"), "{msg}");
            assert!(msg.contains(&format!("{dtype:?}")), "{msg}");
        }
    }

    #[test]
    fn a_u64_past_i64_and_a_bad_bool_are_refused_by_name() {
        let buf = file(&[("tok", Dtype::U64, vec![1], u64::MAX.to_le_bytes().to_vec())]);
        let e = load(&buf).unwrap_err();
        assert!(
            matches!(&e, BatchFileError::OutOfRange { tensor, .. } if tensor == "tok"),
            "{e:?}"
        );
        let buf = file(&[("m", Dtype::BOOL, vec![2], vec![1, 2])]);
        let e = load(&buf).unwrap_err();
        assert!(e.to_string().contains("\"m\""), "{e}");
    }

    #[test]
    fn not_a_safetensors_file_names_the_path() {
        let e = load(b"not safetensors").unwrap_err();
        assert!(e.to_string().contains("batch.safetensors"), "{e}");
    }

    /// The reference batch keeps LeRobot's native dtypes (what a user's
    /// `save_file(batch)` holds), and loads by the table.
    #[test]
    fn the_reference_batch_is_stored_as_lerobot_makes_it() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/fixtures/pi0_tiny/inputs.safetensors");
        let bytes = std::fs::read(&path).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let stored = |n: &str| st.tensor(n).unwrap().dtype();
        assert_eq!(stored("observation.language.attention_mask"), Dtype::BOOL);
        assert_eq!(stored("observation.language.tokens"), Dtype::I64);
        assert_eq!(stored("observation.images.base_0_rgb"), Dtype::F32);
        assert_eq!(stored("observation.state"), Dtype::F32);
        let b = read_batch(&path, &Device::Cpu).unwrap();
        let mask = b["observation.language.attention_mask"]
            .to_dtype(DType::U32)
            .unwrap()
            .sum(1)
            .unwrap()
            .to_vec1::<u32>()
            .unwrap();
        assert_eq!(mask, [11, 20], "valid tokens per row");
    }
}
