//! LeRobot-style batches (what `PI0Policy.predict_action_chunk` receives,
//! after its preprocessor) to prepared rows: per-camera resize-with-pad to
//! model resolution, missing cameras as masked slots, language tokens by
//! their attention mask. `fibvla infer` and the parity tests use this, on
//! batches read by [`super::batch_file::read_batch`].

use super::config::{Fusion, IMAGE_FEATURE_PREFIX, STATE_FEATURE};
use super::flow::gaussian;
use super::pi0::{ModelSpec, PreparedRow, SlotInput};
use super::ModelError;
use crate::imaging::{resize_with_padding, PlanarImage};
use candle_core::{DType, Tensor};
use std::collections::HashMap;
use std::sync::Arc;

/// The prompt's token ids `[B, T]` (padded).
pub const TOKENS: &str = "observation.language.tokens";
/// Which token positions are valid `[B, T]` (bool or 0 / 1); all valid when absent.
pub const TOKEN_MASK: &str = "observation.language.attention_mask";
/// Optional starting noise `[B, chunk, max_action_dim]`; drawn from the seed when absent.
pub const NOISE: &str = "noise";
/// FibVLA extras: states at every offset of K' `[B, N+1, S]`, and each
/// camera's hindsight image `[B, 3, S, S]` in [0, 1].
pub const STATE_HISTORY: &str = "observation.state_history";
/// Prefix of a camera's hindsight image; the camera's name follows.
pub const HINDSIGHT_PREFIX: &str = "observation.hindsight.";

fn input(msg: impl Into<String>) -> ModelError {
    ModelError::Input(msg.into())
}

/// Per-row planar images in [0, 1] from `[B, 3, H, W]` or `[B, H, W, 3]`.
fn images(t: &Tensor, name: &str) -> Result<Vec<PlanarImage>, ModelError> {
    let t = t.to_dtype(DType::F32)?;
    let dims = t.dims().to_vec();
    let (t, h, w) = match dims.as_slice() {
        [_, 3, h, w] => (t, *h, *w),
        [_, h, w, 3] => (t.permute((0, 3, 1, 2))?.contiguous()?, *h, *w),
        _ => {
            return Err(input(format!(
                "{name} has shape {dims:?}; expected [B, 3, H, W] or [B, H, W, 3]"
            )))
        }
    };
    let b = dims[0];
    let flat = t.flatten_all()?.to_vec1::<f32>()?;
    if flat.iter().any(|v| !v.is_finite()) {
        return Err(input(format!("{name} contains NaN or infinite values")));
    }
    let n = 3 * h * w;
    Ok((0..b)
        .map(|i| PlanarImage {
            channels: 3,
            height: h,
            width: w,
            data: flat[i * n..(i + 1) * n].to_vec(),
        })
        .collect())
}

fn rows_of(t: &Tensor, name: &str, b: usize) -> Result<Vec<Vec<f32>>, ModelError> {
    if t.dim(0)? != b {
        return Err(input(format!(
            "{name} has batch {} but the images have {b}",
            t.dim(0)?
        )));
    }
    let t = t.to_dtype(DType::F32)?.flatten_from(1)?;
    Ok(t.to_vec2::<f32>()?)
}

/// Token ids per row from any integer (or integral float) dtype; an id
/// outside `0..=u32::MAX` is refused rather than wrapped.
fn token_rows(t: &Tensor, b: usize) -> Result<Vec<Vec<u32>>, ModelError> {
    if t.rank() != 2 || t.dim(0)? != b {
        return Err(input(format!(
            "{TOKENS} has shape {:?}, expected [{b}, T]",
            t.dims()
        )));
    }
    let ids = t.to_dtype(DType::I64)?.to_vec2::<i64>()?;
    ids.into_iter()
        .map(|row| {
            row.into_iter()
                .map(|id| {
                    u32::try_from(id)
                        .map_err(|_| input(format!("{TOKENS} holds {id}, not a token id")))
                })
                .collect()
        })
        .collect()
}

/// Converts a LeRobot batch to prepared rows for `spec`.
pub fn rows_from_batch(
    spec: &ModelSpec,
    batch: &HashMap<String, Tensor>,
    seed: u64,
) -> Result<Vec<PreparedRow>, ModelError> {
    let size = spec.image_size;
    let mut per_camera: Vec<Option<Vec<PlanarImage>>> = Vec::new();
    let mut b = None;
    for cam in &spec.cameras {
        let key = format!("{IMAGE_FEATURE_PREFIX}{cam}");
        per_camera.push(match batch.get(&key) {
            Some(t) => {
                let imgs = images(t, &key)?;
                if b.is_some_and(|b| b != imgs.len()) {
                    return Err(input(format!(
                        "{key} has batch {} unlike the other cameras",
                        imgs.len()
                    )));
                }
                b = Some(imgs.len());
                Some(
                    imgs.iter()
                        .map(|i| resize_with_padding(i, size, size, spec.padding()))
                        .collect(),
                )
            }
            None => None,
        });
    }
    for key in batch.keys() {
        if let Some(cam) = key.strip_prefix(IMAGE_FEATURE_PREFIX) {
            if !spec.cameras.iter().any(|c| c == cam) {
                return Err(input(format!(
                    "{key}: camera {cam} is not one of the model's {:?}",
                    spec.cameras
                )));
            }
        }
    }
    let state = batch
        .get(STATE_FEATURE)
        .ok_or_else(|| input(format!("missing {STATE_FEATURE}")))?;
    let b = b.unwrap_or(state.dim(0)?);
    let tokens = batch
        .get(TOKENS)
        .ok_or_else(|| input(format!("missing {TOKENS}")))?;
    let tokens = token_rows(tokens, b)?;
    let mask = match batch.get(TOKEN_MASK) {
        Some(m) => rows_of(&m.to_dtype(DType::F32)?, TOKEN_MASK, b)?,
        None => tokens.iter().map(|r| vec![1.0; r.len()]).collect(),
    };
    if mask.first().map(Vec::len) != tokens.first().map(Vec::len) {
        return Err(input(format!(
            "{TOKEN_MASK} has shape {:?} unlike {TOKENS} {:?}",
            batch.get(TOKEN_MASK).map(|m| m.dims().to_vec()),
            batch.get(TOKENS).map(|t| t.dims().to_vec()),
        )));
    }
    let states: Vec<Vec<Vec<f32>>> = if spec.state_tokens > 1 {
        let hist = batch.get(STATE_HISTORY).ok_or_else(|| {
            input(format!(
                "this checkpoint uses state history: give {STATE_HISTORY} [B, {}, S]",
                spec.state_tokens
            ))
        })?;
        let dims = hist.dims3()?;
        if dims.0 != b || dims.1 != spec.state_tokens {
            return Err(input(format!(
                "{STATE_HISTORY} has shape {:?}, expected [{b}, {}, S]",
                hist.dims(),
                spec.state_tokens
            )));
        }
        hist.to_dtype(DType::F32)?.to_vec3::<f32>()?
    } else {
        rows_of(state, STATE_FEATURE, b)?
            .into_iter()
            .map(|s| vec![s])
            .collect()
    };
    let hindsight: Vec<Option<Vec<PlanarImage>>> = spec
        .cameras
        .iter()
        .map(|cam| {
            batch
                .get(&format!("{HINDSIGHT_PREFIX}{cam}"))
                .map(|t| images(t, cam))
                .transpose()
        })
        .collect::<Result<_, _>>()?;
    let (h, ap) = (spec.chunk, spec.action_pad);
    let noise: Vec<Vec<f32>> = match batch.get(NOISE) {
        Some(n) => {
            if n.dims() != [b, h, ap] {
                return Err(input(format!(
                    "noise has shape {:?}, expected [{b}, {h}, {ap}]",
                    n.dims()
                )));
            }
            rows_of(n, NOISE, b)?
        }
        None => (0..b)
            .map(|i| gaussian(seed.wrapping_add(i as u64), h * ap))
            .collect(),
    };
    let mut rows = Vec::with_capacity(b);
    for i in 0..b {
        let mut slots: Vec<SlotInput> = per_camera
            .iter()
            .zip(&hindsight)
            .map(|(imgs, hs)| match imgs {
                Some(imgs) => SlotInput::Image {
                    pixels: Arc::new(imgs[i].clone()),
                    hindsight: hs.as_ref().map(|h| Arc::new(h[i].clone())),
                },
                None => SlotInput::Missing,
            })
            .collect();
        if spec.fusion() == Fusion::Slot {
            let extra: Vec<SlotInput> = hindsight
                .iter()
                .map(|hs| match hs {
                    Some(h) => SlotInput::Image {
                        pixels: Arc::new(h[i].clone()),
                        hindsight: None,
                    },
                    None => SlotInput::Missing,
                })
                .collect();
            slots.extend(extra);
        }
        let valid: Vec<u32> = tokens[i]
            .iter()
            .zip(&mask[i])
            .filter(|(_, &m)| m != 0.0)
            .map(|(&t, _)| t)
            .collect();
        rows.push(PreparedRow {
            slots,
            tokens: valid,
            states: states[i].clone(),
            noise: noise[i].clone(),
        });
    }
    if spec.fusion() == Fusion::Stack {
        return Err(input(
            "frame-stacking checkpoints take their history from a session, not a single batch",
        ));
    }
    Ok(rows)
}
