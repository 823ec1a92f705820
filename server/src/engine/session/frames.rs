//! The session's frame stores: frames as received or, where it is smaller
//! and all a later request reads, as prepared luma; per-frame (pixels, luma,
//! stacked tokens) and per-pair (motion mask) caches; and the eviction that
//! keeps only what a later request samples.

use super::{Session, SessionContext};
use crate::engine::error::EngineError;
use crate::engine::types::{CacheReport, ImageInput, Observation};
use crate::imaging::{self, ImageFormat, PlanarImage};
use crate::model::Fusion;
use crate::temporal::cte::{MotionMask, PendingHindsight};
use crate::temporal::StepStore;
use bytes::Bytes;
use candle_core::Tensor;
use std::collections::HashMap;
use std::sync::Arc;

/// A client frame as received: decoded only when needed.
#[derive(Clone)]
pub(super) struct RawFrame {
    format: ImageFormat,
    width: u32,
    height: u32,
    data: Bytes,
}

impl RawFrame {
    /// The frame as camera `camera` sent it (for a handoff).
    pub(super) fn as_input(&self, camera: &str) -> ImageInput {
        ImageInput {
            camera: camera.to_string(),
            format: self.format,
            width: self.width,
            height: self.height,
            data: self.data.clone(),
        }
    }

    /// A frame received from a client or a handoff, not yet decoded.
    pub(super) fn from_input(img: ImageInput) -> Self {
        Self {
            format: img.format,
            width: img.width,
            height: img.height,
            data: img.data,
        }
    }

    /// A store entry of this frame with nothing cached yet.
    pub(super) fn into_entry(self) -> FrameEntry {
        FrameEntry {
            raw: Some(self),
            prepared: None,
            tokens: None,
            used: false,
        }
    }

    /// Bytes as received.
    pub(super) fn len(&self) -> usize {
        self.data.len()
    }
}

/// A frame at model resolution: pixels in [0, 1] and luma.
#[derive(Clone)]
pub(super) struct PreparedFrame {
    /// Dropped once the frame is no longer anyone's current frame (only
    /// luma is needed for history), unless frames are stacked.
    pub(super) pixels: Option<Arc<PlanarImage>>,
    pub(super) luma: Arc<Vec<f32>>,
}

pub(super) struct FrameEntry {
    // Invariant: `raw` or `prepared` is always present.
    /// As received; `None` once the prepared luma stands in for it
    /// ([`luma_stands_in`]).
    pub(super) raw: Option<RawFrame>,
    pub(super) prepared: Option<PreparedFrame>,
    /// Image tokens (frame stacking), computed on the model thread.
    pub(super) tokens: Option<Tensor>,
    /// Sampled by some request of this episode already.
    used: bool,
}

impl FrameEntry {
    /// An entry of a frame known only prepared (a handoff): its luma at
    /// model size `size` and, for a camera's newest frame, its RGB planes.
    pub(super) fn from_prepared(
        luma: Vec<f32>,
        pixels: Option<Vec<f32>>,
        size: usize,
    ) -> Result<Self, String> {
        let px = size * size;
        if luma.len() != px {
            return Err(format!(
                "{} luma values, the model's {size}×{size} input has {px}",
                luma.len()
            ));
        }
        if let Some(p) = &pixels {
            if p.len() != 3 * px {
                return Err(format!(
                    "{} pixel values, the model's {size}×{size} RGB input has {}",
                    p.len(),
                    3 * px
                ));
            }
        }
        let pixels = pixels.map(|data| {
            Arc::new(PlanarImage {
                channels: 3,
                height: size,
                width: size,
                data,
            })
        });
        Ok(Self {
            raw: None,
            prepared: Some(PreparedFrame {
                pixels,
                luma: Arc::new(luma),
            }),
            tokens: None,
            used: false,
        })
    }

    /// Whether the frame can still be some request's current frame.
    pub(super) fn has_pixels(&self) -> bool {
        self.raw.is_some() || self.prepared.as_ref().is_some_and(|p| p.pixels.is_some())
    }
}

#[derive(Default)]
pub(super) struct CameraHistory {
    pub(super) frames: StepStore<FrameEntry>,
    /// Motion masks by (newer step, older step).
    pairs: HashMap<(u64, u64), Arc<MotionMask>>,
    /// The next aligned request's hindsight image, folded ahead but for
    /// its newest pair; taken by the next request that builds one.
    pub(super) ahead: Option<AheadHindsight>,
}

/// A hindsight image folded before its request arrived.
pub(super) struct AheadHindsight {
    /// Steps of the frames it was folded from, offsets 1…N in order: the
    /// request uses it only if it samples these same frames.
    pub(super) older_steps: Vec<u64>,
    pub(super) pending: PendingHindsight,
}

/// What a session holds of frame data.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Held {
    /// Frames stored, over all cameras.
    pub frames: usize,
    /// Raw, prepared and token bytes of those frames, plus motion masks.
    pub bytes: usize,
}

/// Whether a frame of `raw_len` bytes is kept as its prepared luma instead:
/// when caching, when history frames are read only as luma (stacking reads
/// their pixels again), and when the luma is the smaller. The frame is then
/// prepared at ingest and its raw bytes dropped; the luma stays as long as
/// the window holds the frame, for off-schedule requests too.
pub(super) fn luma_stands_in(raw_len: usize, ctx: &SessionContext) -> bool {
    ctx.cache && ctx.fusion != Fusion::Stack && luma_bytes(ctx.image_size) < raw_len
}

/// Bytes of one frame's luma at model size `size` (f32 per pixel).
pub fn luma_bytes(size: usize) -> usize {
    size * size * std::mem::size_of::<f32>()
}

fn prepare_frame(
    raw: &RawFrame,
    size: usize,
    padding: imaging::Padding,
) -> Result<PreparedFrame, imaging::ImageError> {
    let img = imaging::decode(raw.format, &raw.data, raw.width, raw.height)?;
    let pixels = imaging::into_padded(img, size, size, padding);
    let luma = imaging::luma(&pixels);
    Ok(PreparedFrame {
        pixels: Some(Arc::new(pixels)),
        luma: Arc::new(luma),
    })
}

/// The store entries of a validated observation, per model camera (None
/// for cameras the session does not have); decoded now if `decode_now`.
pub(super) fn entries(
    obs: &Observation,
    by_slot: &[Option<usize>],
    decode_now: bool,
    ctx: &SessionContext,
) -> Result<Vec<Option<FrameEntry>>, EngineError> {
    let mut entries = Vec::with_capacity(by_slot.len());
    for (slot, idx) in by_slot.iter().enumerate() {
        let Some(i) = *idx else {
            entries.push(None);
            continue;
        };
        let raw = RawFrame::from_input(obs.images[i].clone());
        let stands_in = luma_stands_in(raw.len(), ctx);
        let prepared = if decode_now || stands_in {
            Some(
                prepare_frame(&raw, ctx.image_size, ctx.padding).map_err(|e| {
                    EngineError::invalid(
                        format!("images[{i}] (camera {:?})", ctx.cameras[slot]),
                        e.to_string(),
                    )
                })?,
            )
        } else {
            None
        };
        let mut entry = raw.into_entry();
        entry.prepared = prepared;
        if stands_in {
            entry.raw = None;
        }
        entries.push(Some(entry));
    }
    Ok(entries)
}

impl Session {
    /// Ensures the entry at `index` of camera `slot` is prepared; returns it
    /// and whether this request did the work.
    pub(super) fn prepared(
        &mut self,
        slot: usize,
        index: usize,
        ctx: &SessionContext,
    ) -> Result<(PreparedFrame, bool), EngineError> {
        let cam_name = &ctx.cameras[slot];
        let (step, entry) = self.cams[slot].frames.get_mut(index).ok_or_else(|| {
            EngineError::Internal(format!("frame index {index} of camera {cam_name} vanished"))
        })?;
        let first_use = !entry.used;
        entry.used = true;
        // Without its raw bytes the prepared frame is all there is.
        if ctx.cache || entry.raw.is_none() {
            if let Some(p) = &entry.prepared {
                // History frames need only luma; stacked frames need pixels
                // until their tokens are cached.
                if p.pixels.is_some() || ctx.fusion != Fusion::Stack || entry.tokens.is_some() {
                    return Ok((p.clone(), first_use));
                }
            }
        }
        let raw = entry.raw.as_ref().ok_or_else(|| {
            EngineError::Internal(format!(
                "frame at step {step} of camera {cam_name} has neither raw bytes nor pixels"
            ))
        })?;
        let p = prepare_frame(raw, ctx.image_size, ctx.padding).map_err(|e| {
            EngineError::invalid(
                format!("images (camera {cam_name:?}, step {step})"),
                e.to_string(),
            )
        })?;
        if ctx.cache {
            entry.prepared = Some(p.clone());
        }
        Ok((p, true))
    }

    /// The motion mask between two prepared frames of camera `slot`,
    /// computed once per pair when caching.
    pub(super) fn motion_mask(
        &mut self,
        slot: usize,
        newer: (u64, &PreparedFrame),
        older: (u64, &PreparedFrame),
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Arc<MotionMask> {
        if newer.0 == older.0 {
            return Arc::new(MotionMask::still(newer.1.luma.len()));
        }
        let key = (newer.0, older.0);
        if ctx.cache {
            if let Some(m) = self.cams[slot].pairs.get(&key) {
                report.pairs_reused += 1;
                return m.clone();
            }
        }
        report.pairs_computed += 1;
        let m = Arc::new(MotionMask::between(
            &newer.1.luma,
            &older.1.luma,
            ctx.cte.xi,
        ));
        if ctx.cache {
            self.cams[slot].pairs.insert(key, m.clone());
        }
        m
    }

    /// Drops what no future request can use: frames outside the history
    /// window, prepared data no later aligned request samples
    /// ([`crate::temporal::Schedule::last_needed`]) unless it stands in for
    /// the raw frame, pixels of frames that are nobody's current frame, and
    /// motion masks no later aligned request reads.
    pub(super) fn evict(&mut self, now: u64, ctx: &SessionContext) {
        let Some(schedule) = self.schedule.clone() else {
            return;
        };
        let next_due = self.next_due;
        let stack = ctx.fusion == Fusion::Stack;
        for cam in &mut self.cams {
            cam.frames
                .evict_front(|_, hold, _| schedule.in_window(hold, now + 1));
            let mut kept: Vec<u64> = Vec::new();
            cam.frames.for_each_mut(|step, hold, e| {
                let needed = schedule
                    .last_needed(step, hold)
                    .is_some_and(|last| last >= next_due);
                if !needed {
                    e.tokens = None;
                    if e.raw.is_some() {
                        e.prepared = None;
                    }
                }
                if let Some(p) = &mut e.prepared {
                    if hold.is_some() && (!stack || e.tokens.is_some()) {
                        p.pixels = None;
                    }
                    if needed {
                        kept.push(step);
                    }
                }
            });
            cam.pairs
                .retain(|(a, b), _| kept.binary_search(a).is_ok() && kept.binary_search(b).is_ok());
        }
        self.states
            .evict_front(|_, hold, _| schedule.in_window(hold, now + 1));
    }

    /// Stores image tokens the model thread computed for a stacked frame,
    /// if the frame is still stored and prepared.
    pub(super) fn store_tokens(&mut self, slot: usize, step: u64, tokens: Tensor) {
        let Some(cam) = self.cams.get_mut(slot) else {
            return;
        };
        if let Some(i) = cam.frames.resolve_index(step) {
            if let Some((s, e)) = cam.frames.get_mut(i) {
                if s == step && e.prepared.is_some() {
                    e.tokens = Some(tokens);
                }
            }
        }
    }

    /// Frame data held: stored frames, and tokens not yet written back.
    pub fn held(&self) -> Held {
        let mut held = Held {
            frames: 0,
            bytes: self.write_back.pending_token_bytes(),
        };
        for cam in &self.cams {
            for (_, e) in cam.frames.iter() {
                held.frames += 1;
                held.bytes += e.raw.as_ref().map_or(0, RawFrame::len);
                if let Some(p) = &e.prepared {
                    held.bytes +=
                        p.luma.len() * 4 + p.pixels.as_ref().map_or(0, |px| px.data.len() * 4);
                }
                if let Some(t) = &e.tokens {
                    held.bytes += t.elem_count() * 4;
                }
            }
            held.bytes += cam.pairs.values().map(|m| m.0.len()).sum::<usize>();
            held.bytes += cam.ahead.as_ref().map_or(0, |a| a.pending.bytes());
        }
        held
    }
}
