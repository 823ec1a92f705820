//! An openpi observation frame → the engine's inputs: camera images as raw
//! RGB (HWC uint8 zero-copy; CHW transposed; floats scaled as openpi's
//! `_parse_image` does), the state as f32, the prompt.

use super::error::RequestError;
use super::mapping::{lookup, KeyMap};
use super::msgpack::{self, Value};
use super::numpy::{ndarray, unwrap_generic, Kind, NdArray};
use crate::engine::ImageInput;
use crate::imaging::{ImageFormat, MAX_IMAGE_SIDE};
use bytes::Bytes;

/// What one frame carries, ready for `engine.infer`.
#[derive(Debug)]
pub struct Parsed {
    /// One image per model camera the observation has, in camera order.
    pub images: Vec<ImageInput>,
    /// The state vector, `state_dim` values (empty when the model takes none).
    pub state: Vec<f32>,
    /// The instruction, if the observation has one.
    pub prompt: Option<String>,
}

/// Top-level keys, for "missing key" messages.
fn keys_of(v: &Value) -> Vec<String> {
    match v {
        Value::Map(entries) => entries
            .iter()
            .filter_map(|(k, _)| k.key_bytes())
            .map(|b| String::from_utf8_lossy(b).into_owned())
            .collect(),
        _ => Vec::new(),
    }
}

/// Parses one msgpack observation `frame` with the key mapping `map`; fails
/// (naming the key) when it is not a map, has no camera image, lacks a state
/// the model needs, or a field has the wrong type or size.
pub fn parse(frame: &Bytes, map: &KeyMap, state_dim: usize) -> Result<Parsed, RequestError> {
    let root = msgpack::decode(frame)?;
    if !matches!(root, Value::Map(_)) {
        return Err(RequestError::NotAMap(root.type_name()));
    }
    let mut images = Vec::new();
    for (key, camera) in &map.cameras {
        if let Some(v) = lookup(&root, key) {
            images.push(image(frame, key, camera, v)?);
        }
    }
    if images.is_empty() && !map.cameras.is_empty() {
        let wanted: Vec<&str> = map.cameras.iter().map(|(k, _)| k.as_str()).collect();
        return Err(RequestError::field(
            "observation",
            format!(
                "no camera image: expected {wanted:?} (openpi preset {:?}), the observation has keys {:?}",
                map.preset,
                keys_of(&root)
            ),
        ));
    }
    let state = match lookup(&root, &map.state) {
        Some(v) => checked_state(&map.state, state(&map.state, v)?, state_dim)?,
        None if state_dim == 0 => Vec::new(),
        None => {
            return Err(RequestError::field(
                &map.state,
                format!(
                "missing (the model takes {state_dim} state values); the observation has keys {:?}",
                keys_of(&root)
            ),
            ))
        }
    };
    let prompt = match lookup(&root, &map.prompt).map(unwrap_generic) {
        None | Some(Value::Nil) => None,
        Some(Value::Str(s)) => Some(s.to_string()),
        Some(Value::Bin(b)) => Some(
            std::str::from_utf8(b)
                .map_err(|_| RequestError::field(&map.prompt, "bin prompt is not UTF-8"))?
                .to_string(),
        ),
        Some(other) => {
            return Err(RequestError::field(
                &map.prompt,
                format!("expected a string, got msgpack {}", other.type_name()),
            ))
        }
    };
    Ok(Parsed {
        images,
        state,
        prompt,
    })
}

fn number(v: &Value) -> Option<f32> {
    match unwrap_generic(v) {
        Value::Int(i) => Some(*i as f32),
        Value::F32(f) => Some(*f),
        Value::F64(f) => Some(*f as f32),
        Value::Bool(b) => Some(*b as u8 as f32),
        _ => None,
    }
}

/// A state vector: an ndarray of any numeric dtype (flattened), a list of
/// numbers, or one number.
fn state(key: &str, v: &Value) -> Result<Vec<f32>, RequestError> {
    if let Some(a) = ndarray(v).map_err(|e| RequestError::array(key, e))? {
        return Ok(a.to_f32());
    }
    match unwrap_generic(v) {
        Value::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, x)| {
                number(x).ok_or_else(|| {
                    RequestError::field(
                        &format!("{key}[{i}]"),
                        format!("expected a number, got msgpack {}", x.type_name()),
                    )
                })
            })
            .collect(),
        other => number(other).map(|x| vec![x]).ok_or_else(|| {
            RequestError::field(
                key,
                format!(
                    "expected a numeric ndarray or list, got msgpack {}",
                    other.type_name()
                ),
            )
        }),
    }
}

/// The engine checks these too, but its messages name its own field
/// (`state`); the client should read the key it sent.
fn checked_state(key: &str, values: Vec<f32>, dim: usize) -> Result<Vec<f32>, RequestError> {
    if values.len() != dim {
        return Err(RequestError::field(
            key,
            format!("{} values, the model takes {dim}", values.len()),
        ));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(RequestError::field(
            &format!("{key}[{i}]"),
            format!("{} is not a finite number", values[i]),
        ));
    }
    Ok(values)
}

fn bad_image(key: &str, a: &NdArray) -> RequestError {
    RequestError::field(
        key,
        format!(
            "image of shape {:?} and dtype {:?}: expected uint8 or float (in [0, 1]) with shape (H, W, 3) or (3, H, W)",
            a.shape, a.dtype_name
        ),
    )
}

/// One camera image as raw HWC RGB.
fn image(frame: &Bytes, key: &str, camera: &str, v: &Value) -> Result<ImageInput, RequestError> {
    let Some(a) = ndarray(v).map_err(|e| RequestError::array(key, e))? else {
        return Err(RequestError::field(
            key,
            format!(
                "expected an image ndarray (msgpack-numpy), got msgpack {}",
                v.type_name()
            ),
        ));
    };
    let (chw, h, w) = match a.shape[..] {
        // openpi's _parse_image treats a leading 3 as channels-first.
        [3, h, w] => (true, h, w),
        [h, w, 3] => (false, h, w),
        _ => return Err(bad_image(key, &a)),
    };
    if a.dtype.kind != Kind::U8 && !a.dtype.kind.is_float() {
        return Err(bad_image(key, &a));
    }
    if h == 0 || w == 0 || h > MAX_IMAGE_SIDE as usize || w > MAX_IMAGE_SIDE as usize {
        return Err(RequestError::field(
            key,
            format!("image of {w}x{h} pixels: each side must be 1..={MAX_IMAGE_SIDE}"),
        ));
    }
    let data = if a.dtype.kind == Kind::U8 && !chw {
        // The common case (LIBERO): the frame's bytes as they are.
        frame.slice_ref(a.data)
    } else {
        let px = |i: usize| -> u8 {
            if a.dtype.kind == Kind::U8 {
                a.data[i]
            } else {
                // openpi: (255 * x).astype(uint8); `as` also clips and
                // maps NaN to 0 where numpy's cast is undefined.
                (255.0 * a.get_f64(i)) as u8
            }
        };
        let n = h * w;
        let mut out = Vec::with_capacity(n * 3);
        for i in 0..n {
            for c in 0..3 {
                out.push(px(if chw { c * n + i } else { i * 3 + c }));
            }
        }
        Bytes::from(out)
    };
    Ok(ImageInput {
        camera: camera.to_string(),
        format: ImageFormat::RawRgb,
        width: w as u32,
        height: h as u32,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An observation recorded from openpi-client's `WebsocketClientPolicy`
    /// (two 2×2 RGB uint8 images, an f32 state, a prompt).
    pub const RECORDED_OBS: &str = concat!(
        "84b16f62736572766174696f6e2f696d61676584c40b5f5f6e6461727261795f5fc3c40464617461c40c000102030405060708090a0bc4056474797065a37c75",
        "31c405736861706593020203b76f62736572766174696f6e2f77726973745f696d61676584c40b5f5f6e6461727261795f5fc3c40464617461c40c0000000000",
        "00000000000000c4056474797065a37c7531c405736861706593020203b16f62736572766174696f6e2f737461746584c40b5f5f6e6461727261795f5fc3c404",
        "64617461c4080000003f000080bfc4056474797065a33c6634c40573686170659102a670726f6d7074a474696e79",
    );

    pub fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
            .collect()
    }

    fn libero() -> KeyMap {
        KeyMap {
            preset: "libero".into(),
            cameras: vec![
                ("observation/image".into(), "image".into()),
                ("observation/wrist_image".into(), "wrist_image".into()),
            ],
            state: "observation/state".into(),
            prompt: "prompt".into(),
        }
    }

    #[test]
    fn recorded_openpi_observation() {
        let frame = Bytes::from(hex(RECORDED_OBS));
        assert_eq!(frame.len(), 238);
        let p = parse(&frame, &libero(), 2).unwrap();
        assert_eq!(p.state, vec![0.5, -1.0]);
        assert_eq!(p.prompt.as_deref(), Some("tiny"));
        assert_eq!(p.images.len(), 2);
        let img = &p.images[0];
        assert_eq!(
            (img.camera.as_str(), img.width, img.height),
            ("image", 2, 2)
        );
        assert_eq!(img.format, ImageFormat::RawRgb);
        assert_eq!(&img.data[..], &(0u8..12).collect::<Vec<_>>()[..]);
        // Zero-copy: the image bytes are the frame's own.
        let base = frame.as_ptr() as usize;
        let at = img.data.as_ptr() as usize;
        assert!(at > base && at < base + frame.len());
        assert_eq!(p.images[1].camera, "wrist_image");
        assert_eq!(&p.images[1].data[..], &[0u8; 12][..]);
    }

    #[test]
    fn errors_name_the_key() {
        let frame = Bytes::from(hex(RECORDED_OBS));
        let mut m = libero();
        m.state = "state".into();
        let e = parse(&frame, &m, 8).unwrap_err().wire_message();
        assert!(
            e.starts_with("invalid_argument: state: missing") && e.contains("observation/state"),
            "{e}"
        );
        let e = parse(&Bytes::from_static(&[0x93, 1, 2, 3]), &libero(), 2).unwrap_err();
        assert!(e.wire_message().contains("must be a msgpack map"), "{e}");
        let e = parse(&Bytes::from_static(b"\xc1garbage"), &libero(), 2).unwrap_err();
        assert!(
            e.wire_message()
                .starts_with("invalid_argument: the observation is not valid msgpack"),
            "{e}"
        );
        let mut m = libero();
        m.cameras = vec![("cam".into(), "image".into())];
        let e = parse(&frame, &m, 2).unwrap_err().wire_message();
        assert!(
            e.contains("no camera image") && e.contains("\"cam\""),
            "{e}"
        );
    }

    /// `{"img": ndarray}` for an image test.
    fn one_array(dtype: &str, shape: &[u8], data: &[u8]) -> Bytes {
        let mut out = vec![0x82, 0xa3, b'i', b'm', b'g', 0x84, 0xc4, 11];
        out.extend_from_slice(b"__ndarray__");
        out.extend_from_slice(&[0xc3, 0xc4, 4]);
        out.extend_from_slice(b"data");
        out.push(0xc5);
        out.extend_from_slice(&(data.len() as u16).to_be_bytes());
        out.extend_from_slice(data);
        out.extend_from_slice(&[0xc4, 5]);
        out.extend_from_slice(b"dtype");
        out.push(0xa0 | dtype.len() as u8);
        out.extend_from_slice(dtype.as_bytes());
        out.extend_from_slice(&[0xc4, 5]);
        out.extend_from_slice(b"shape");
        out.push(0x90 | shape.len() as u8);
        out.extend_from_slice(shape);
        // "s": [1, 2.5]
        out.extend_from_slice(&[0xa1, b's', 0x92, 0x01, 0xcb]);
        out.extend_from_slice(&2.5f64.to_be_bytes());
        Bytes::from(out)
    }

    fn img_map() -> KeyMap {
        KeyMap {
            preset: String::new(),
            cameras: vec![("img".into(), "image".into())],
            state: "s".into(),
            prompt: "prompt".into(),
        }
    }

    #[test]
    fn chw_is_transposed_and_floats_scaled() {
        // CHW 3x1x2: R plane [1,2], G [3,4], B [5,6].
        let p = parse(
            &one_array("|u1", &[3, 1, 2], &[1, 2, 3, 4, 5, 6]),
            &img_map(),
            2,
        )
        .unwrap();
        assert_eq!(&p.images[0].data[..], &[1, 3, 5, 2, 4, 6]);
        assert_eq!((p.images[0].width, p.images[0].height), (2, 1));
        assert_eq!(p.state, vec![1.0, 2.5]);
        assert_eq!(p.prompt, None);
        // HWC float32 1x1x3: 0.5 → 127 (truncated), 2.0 → 255 (clipped), -1 → 0.
        let data: Vec<u8> = [0.5f32, 2.0, -1.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let p = parse(&one_array("<f4", &[1, 1, 3], &data), &img_map(), 2).unwrap();
        assert_eq!(&p.images[0].data[..], &[127, 255, 0]);
    }

    #[test]
    fn state_must_fit_the_model() {
        let frame = one_array("|u1", &[1, 1, 3], &[1, 2, 3]);
        let e = parse(&frame, &img_map(), 3).unwrap_err().wire_message();
        assert_eq!(e, "invalid_argument: s: 2 values, the model takes 3");
        let e = checked_state("s", vec![0.0, f32::NAN], 2)
            .unwrap_err()
            .wire_message();
        assert_eq!(e, "invalid_argument: s[1]: NaN is not a finite number");
        assert_eq!(checked_state("s", vec![1.0], 1).unwrap(), vec![1.0]);
    }

    #[test]
    fn bad_images_are_refused() {
        for (dtype, shape, data) in [
            ("|u1", &[2u8, 2][..], &[0u8; 4][..]),
            ("|u1", &[2, 2, 4], &[0; 16]),
            ("<i8", &[1, 1, 3], &[0; 24]),
            ("|u1", &[0, 4, 3], &[]),
        ] {
            let e = parse(&one_array(dtype, shape, data), &img_map(), 2)
                .unwrap_err()
                .wire_message();
            assert!(e.starts_with("invalid_argument: img: "), "{e}");
        }
    }
}
