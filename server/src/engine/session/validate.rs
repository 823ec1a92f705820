//! Checks of everything a client sends, before a session mutates anything:
//! the opening request, prompts, image headers, and each observation.

use super::{Session, SessionContext};
use crate::engine::error::EngineError;
use crate::engine::types::{ImageInput, Observation, OpenSession};
use crate::imaging::{self, ImageFormat};
use crate::temporal::StepError;

pub(super) fn step_error(e: StepError) -> EngineError {
    EngineError::FailedPrecondition(format!("step: {e}"))
}

/// Per model camera: whether the client declared it (none declared: all).
pub(super) fn present_cameras(
    open: &OpenSession,
    ctx: &SessionContext,
) -> Result<Vec<bool>, EngineError> {
    let mut present = vec![open.cameras.is_empty(); ctx.cameras.len()];
    for (i, cam) in open.cameras.iter().enumerate() {
        let Some(slot) = ctx.cameras.iter().position(|c| c == cam) else {
            return Err(EngineError::invalid(
                format!("cameras[{i}]"),
                format!(
                    "unknown camera {cam:?}; the model's cameras are {:?}",
                    ctx.cameras
                ),
            ));
        };
        if present[slot] {
            return Err(EngineError::invalid(
                format!("cameras[{i}]"),
                format!("camera {cam:?} is listed twice"),
            ));
        }
        present[slot] = true;
    }
    Ok(present)
}

/// The session's L: the client's, else the engine's; within the chunk.
pub(super) fn execute_steps(open: &OpenSession, ctx: &SessionContext) -> Result<u32, EngineError> {
    let execute_steps = open.execute_steps.unwrap_or(ctx.default_execute_steps);
    if execute_steps == 0 || execute_steps as usize > ctx.chunk {
        return Err(EngineError::invalid(
            "execute_steps",
            format!(
                "{execute_steps} is outside 1..={} (the chunk length)",
                ctx.chunk
            ),
        ));
    }
    Ok(execute_steps)
}

pub(super) fn tokenize(
    ctx: &SessionContext,
    prompt: &str,
    field: &str,
) -> Result<Vec<u32>, EngineError> {
    if prompt.len() > ctx.max_prompt_bytes {
        return Err(EngineError::invalid(
            field,
            format!(
                "{} bytes, more than the limit {}",
                prompt.len(),
                ctx.max_prompt_bytes
            ),
        ));
    }
    let Some(tok) = &ctx.tokenizer else {
        // No tokenizer shipped: the prompt cannot reach the model.
        return Ok(Vec::new());
    };
    if tok.holds_state() {
        // pi0.5: the tokens hold the state, so each request makes its own
        // (`state_prompt_tokens`); the prompt is only checked here.
        return Ok(Vec::new());
    }
    let ids = tok
        .encode(prompt)
        .map_err(|e| EngineError::invalid(field, e.to_string()))?;
    in_vocabulary(ctx, ids)
}

/// pi0.5's tokens for one request: the prompt with the request's
/// normalised states discretised into it, as LeRobot's pi0.5 processor
/// writes the current one (`states[i]` at offset `offsets[i]`, the current
/// first; past ones only with state history). None for a checkpoint whose
/// prompt does not hold the state.
pub(super) fn state_prompt_tokens(
    ctx: &SessionContext,
    prompt: &str,
    offsets: &[u32],
    states: &[Vec<f32>],
) -> Result<Option<Vec<u32>>, EngineError> {
    let Some(tok) = ctx.tokenizer.as_ref().filter(|t| t.holds_state()) else {
        return Ok(None);
    };
    let Some((current, past)) = states.split_first() else {
        return Ok(None);
    };
    let past: Vec<(u32, &[f32])> = offsets
        .iter()
        .skip(1)
        .zip(past)
        .map(|(&k, s)| (k, s.as_slice()))
        .collect();
    let ids = tok
        .encode_pi05_history(prompt, current, &past)
        .map_err(|e| EngineError::invalid("prompt", e.to_string()))?;
    in_vocabulary(ctx, ids).map(Some)
}

fn in_vocabulary(ctx: &SessionContext, ids: Vec<u32>) -> Result<Vec<u32>, EngineError> {
    if let Some(bad) = ids.iter().find(|&&i| i as usize >= ctx.vocab_size) {
        return Err(EngineError::Internal(format!(
            "the tokenizer produced id {bad}, outside the model's vocabulary of {}",
            ctx.vocab_size
        )));
    }
    Ok(ids)
}

/// Checks an encoded image's header (format and size) without decoding it.
pub(super) fn check_header(img: &ImageInput, field: &str) -> Result<(), EngineError> {
    let bad = |m: String| EngineError::invalid(format!("{field}.data"), m);
    match img.format {
        ImageFormat::RawRgb => {
            let expected = img.width as u64 * img.height as u64 * 3;
            if img.width == 0
                || img.height == 0
                || img.width > imaging::MAX_IMAGE_SIDE
                || img.height > imaging::MAX_IMAGE_SIDE
            {
                return Err(EngineError::invalid(
                    format!("{field}.width"),
                    format!(
                        "{}x{} is not a valid image size (1..={} per side)",
                        img.width,
                        img.height,
                        imaging::MAX_IMAGE_SIDE
                    ),
                ));
            }
            if img.data.len() as u64 != expected {
                return Err(bad(format!(
                    "raw_rgb has {} bytes, {}x{}x3 = {expected} expected",
                    img.data.len(),
                    img.width,
                    img.height
                )));
            }
            Ok(())
        }
        ImageFormat::Jpeg | ImageFormat::Png => {
            if img.data.is_empty() {
                return Err(bad(format!("empty {} data", img.format.name())));
            }
            let f = if img.format == ImageFormat::Jpeg {
                image::ImageFormat::Jpeg
            } else {
                image::ImageFormat::Png
            };
            let (w, h) = image::ImageReader::with_format(std::io::Cursor::new(&img.data[..]), f)
                .into_dimensions()
                .map_err(|e| bad(format!("not a valid {} image: {e}", img.format.name())))?;
            if w == 0 || h == 0 || w > imaging::MAX_IMAGE_SIDE || h > imaging::MAX_IMAGE_SIDE {
                return Err(bad(format!(
                    "{w}x{h} is not a valid image size (1..={} per side)",
                    imaging::MAX_IMAGE_SIDE
                )));
            }
            if (img.width != 0 || img.height != 0) && (img.width != w || img.height != h) {
                return Err(bad(format!(
                    "the {} is {w}x{h} but width/height say {}x{}",
                    img.format.name(),
                    img.width,
                    img.height
                )));
            }
            Ok(())
        }
    }
}

impl Session {
    /// Validates an observation completely before anything is mutated, so a
    /// bad one leaves the session as it was. Returns, per model camera, the
    /// index of its image in `obs.images`.
    pub(super) fn validate(
        &self,
        obs: &Observation,
        ctx: &SessionContext,
    ) -> Result<Vec<Option<usize>>, EngineError> {
        let mut by_slot: Vec<Option<usize>> = vec![None; ctx.cameras.len()];
        for (i, img) in obs.images.iter().enumerate() {
            let field = format!("images[{i}]");
            let Some(slot) = ctx.cameras.iter().position(|c| *c == img.camera) else {
                return Err(EngineError::invalid(
                    format!("{field}.camera"),
                    format!(
                        "unknown camera {:?}; the model's cameras are {:?}",
                        img.camera, ctx.cameras
                    ),
                ));
            };
            if !self.present[slot] {
                return Err(EngineError::invalid(
                    format!("{field}.camera"),
                    format!(
                        "camera {:?} was not declared when the session was opened",
                        img.camera
                    ),
                ));
            }
            if by_slot[slot].is_some() {
                return Err(EngineError::invalid(
                    format!("{field}.camera"),
                    format!("camera {:?} appears twice", img.camera),
                ));
            }
            check_header(img, &field)?;
            by_slot[slot] = Some(i);
        }
        for (slot, cam) in ctx.cameras.iter().enumerate() {
            if self.present[slot] && by_slot[slot].is_none() {
                return Err(EngineError::invalid(
                    "images",
                    format!("camera {cam:?} is missing from the observation"),
                ));
            }
        }
        if obs.state.len() != ctx.state_dim {
            return Err(EngineError::invalid(
                "state",
                format!(
                    "{} values, the model takes {}",
                    obs.state.len(),
                    ctx.state_dim
                ),
            ));
        }
        if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::invalid(
                format!("state[{i}]"),
                format!("{} is not a finite number", obs.state[i]),
            ));
        }
        self.states.check_next(obs.step).map_err(step_error)?;
        if let Some(last) = self.states.latest_step() {
            if obs.step - last > ctx.max_step_gap {
                return Err(EngineError::invalid(
                    "step",
                    format!(
                        "{} is {} steps after the last step {last}; the largest gap accepted is {}",
                        obs.step,
                        obs.step - last,
                        ctx.max_step_gap
                    ),
                ));
            }
        }
        Ok(by_slot)
    }
}
