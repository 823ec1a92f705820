//! One client's episode state: rolling frame and state stores keyed by
//! absolute step, per-frame and per-pair caches, the schedule, and the
//! preparation of a model request from them.
//!
//! Everything here is synchronous and deterministic, so a session that uses
//! every cache and one that recomputes everything from the raw frames give
//! bit-identical requests (tested in `cache_tests`).

use super::error::EngineError;
use super::types::{CacheReport, ImageInput, Observation, OpenSession, SessionSummary, Timing};
use crate::imaging::{self, ImageFormat, PlanarImage};
use crate::model::flow::{gaussian, request_seed};
use crate::model::normalize::Normalizer;
use crate::model::text::PromptTokenizer;
use crate::model::{Fusion, PreparedRow, SlotInput};
use crate::temporal::cte::{hindsight_from_masks, CteConfig, MotionMask};
use crate::temporal::{SamplingSet, Schedule, StepError, StepStore};
use bytes::Bytes;
use candle_core::Tensor;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

/// What every session of one engine shares: the model's input contract and
/// the history configuration.
pub struct SessionContext {
    pub cameras: Vec<String>,
    pub image_size: usize,
    pub state_dim: usize,
    pub chunk: usize,
    pub action_pad: usize,
    pub state_tokens: usize,
    pub fusion: Fusion,
    pub set: SamplingSet,
    pub cte: CteConfig,
    pub default_execute_steps: u32,
    pub tokenizer: Option<Arc<PromptTokenizer>>,
    pub normalizer: Normalizer,
    /// Reuse per-frame and per-pair work (off: recompute from raw frames).
    pub cache: bool,
    pub max_step_gap: u64,
    pub max_prompt_bytes: usize,
    pub vocab_size: usize,
    /// The checkpoint predicts actions relative to the current state.
    pub relative_actions: bool,
}

impl SessionContext {
    /// The context of a model's sessions: the engine's, and the trainer's,
    /// which replays recorded episodes through the same code.
    pub fn new(
        spec: &crate::model::ModelSpec,
        tokenizer: Option<Arc<PromptTokenizer>>,
        normalizer: Normalizer,
        execute_steps: u32,
        limits: &super::EngineConfig,
    ) -> Result<Self, crate::model::config::ConfigError> {
        let history = &spec.config.history;
        Ok(Self {
            cameras: spec.cameras.clone(),
            image_size: spec.image_size,
            state_dim: spec.state_dim,
            chunk: spec.chunk,
            action_pad: spec.action_pad,
            state_tokens: spec.state_tokens,
            fusion: history.fusion,
            set: history.sampling_set()?,
            cte: history.cte.clone(),
            default_execute_steps: execute_steps,
            tokenizer,
            normalizer,
            cache: limits.cache,
            max_step_gap: limits.max_step_gap,
            max_prompt_bytes: limits.max_prompt_bytes,
            vocab_size: spec.config.dims.vocab_size,
            relative_actions: history.relative_actions,
        })
    }
}

/// A client frame as received: decoded only when needed.
#[derive(Clone)]
struct RawFrame {
    format: ImageFormat,
    width: u32,
    height: u32,
    data: Bytes,
}

/// A frame at model resolution: pixels in [0, 1] and luma.
#[derive(Clone)]
struct PreparedFrame {
    /// Dropped once the frame is no longer anyone's current frame (only
    /// luma is needed for history), unless frames are stacked.
    pixels: Option<Arc<PlanarImage>>,
    luma: Arc<Vec<f32>>,
}

struct FrameEntry {
    raw: RawFrame,
    prepared: Option<PreparedFrame>,
    /// Image tokens (frame stacking), computed on the model thread.
    tokens: Option<Tensor>,
    /// Sampled by some request of this episode already.
    used: bool,
}

#[derive(Default)]
struct CameraHistory {
    frames: StepStore<FrameEntry>,
    /// Motion masks by (newer step, older step).
    pairs: HashMap<(u64, u64), Arc<MotionMask>>,
}

/// Counters shown by the HTTP API.
#[derive(Debug, Clone, Default)]
pub struct SessionStats {
    pub steps_seen: u64,
    pub requests: u64,
    pub aligned_requests: u64,
    pub cache_hits: u64,
    pub cache_misses: u64,
    pub last_timing: Option<Timing>,
}

pub struct Session {
    pub id: String,
    pub client: String,
    instruction: String,
    prompt: String,
    tokens: Vec<u32>,
    /// Per model camera: whether the client sends it.
    present: Vec<bool>,
    execute_steps: u32,
    seed: u64,
    schedule: Option<Schedule>,
    next_due: u64,
    episode: u64,
    cams: Vec<CameraHistory>,
    states: StepStore<Vec<f32>>,
    last_hindsight: Vec<Option<Arc<PlanarImage>>>,
    pub stats: SessionStats,
    pub last_active: Instant,
}

/// A request ready for the model thread.
pub struct PreparedRequest {
    pub row: PreparedRow,
    /// Image slots whose tokens the session will cache: (slot, camera, step).
    pub cache_tokens: Vec<(usize, usize, u64)>,
    pub step: u64,
    pub aligned: bool,
    pub next_step: u64,
    pub execute_steps: u32,
    pub cache: CacheReport,
    pub preprocess_ms: f64,
    /// The raw current state, added back to relative actions after
    /// unnormalising (None for absolute actions).
    pub action_origin: Option<Vec<f32>>,
}

fn step_error(e: StepError) -> EngineError {
    EngineError::FailedPrecondition(format!("step: {e}"))
}

fn tokenize(ctx: &SessionContext, prompt: &str, field: &str) -> Result<Vec<u32>, EngineError> {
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
    let ids = tok
        .encode(prompt)
        .map_err(|e| EngineError::invalid(field, e.to_string()))?;
    if let Some(bad) = ids.iter().find(|&&i| i as usize >= ctx.vocab_size) {
        return Err(EngineError::Internal(format!(
            "the tokenizer produced id {bad}, outside the model's vocabulary of {}",
            ctx.vocab_size
        )));
    }
    Ok(ids)
}

/// Checks an encoded image's header (format and size) without decoding it.
fn check_header(img: &ImageInput, field: &str) -> Result<(), EngineError> {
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

fn prepare_frame(raw: &RawFrame, size: usize) -> Result<PreparedFrame, imaging::ImageError> {
    let img = imaging::decode(raw.format, &raw.data, raw.width, raw.height)?;
    let pixels = imaging::resize_with_pad(&img, size, size);
    let luma = imaging::luma(&pixels);
    Ok(PreparedFrame {
        pixels: Some(Arc::new(pixels)),
        luma: Arc::new(luma),
    })
}

impl Session {
    pub fn new(id: String, open: &OpenSession, ctx: &SessionContext) -> Result<Self, EngineError> {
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
        let tokens = tokenize(ctx, &open.instruction, "instruction")?;
        Ok(Self {
            id,
            client: open.client.clone(),
            instruction: open.instruction.clone(),
            prompt: open.instruction.clone(),
            tokens,
            present,
            execute_steps,
            seed: open.seed.unwrap_or(0),
            schedule: None,
            next_due: 0,
            episode: 0,
            cams: (0..ctx.cameras.len())
                .map(|_| CameraHistory::default())
                .collect(),
            states: StepStore::new(),
            last_hindsight: vec![None; ctx.cameras.len()],
            stats: SessionStats::default(),
            last_active: Instant::now(),
        })
    }

    pub fn execute_steps(&self) -> u32 {
        self.execute_steps
    }

    /// A new episode: history cleared, the next observation starts it.
    pub fn reset(&mut self) {
        for c in &mut self.cams {
            *c = CameraHistory::default();
        }
        self.states.clear();
        self.schedule = None;
        self.next_due = 0;
        self.episode += 1;
        self.prompt = self.instruction.clone();
        self.last_active = Instant::now();
    }

    /// Validates an observation completely before anything is mutated, so a
    /// bad one leaves the session as it was.
    fn validate(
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

    /// Ingests one observation; returns a prepared request when a chunk is
    /// due at this step (aligned) or `force` asks for one (unary inference).
    pub fn ingest(
        &mut self,
        obs: Observation,
        ctx: &SessionContext,
        force: bool,
    ) -> Result<Option<PreparedRequest>, EngineError> {
        let started = Instant::now();
        let by_slot = self.validate(&obs, ctx)?;
        let step = obs.step;
        let new_tokens = match &obs.prompt {
            Some(p) if !p.is_empty() && *p != self.prompt => Some(tokenize(ctx, p, "prompt")?),
            _ => None,
        };
        let schedule = self
            .schedule
            .clone()
            .unwrap_or_else(|| Schedule::new(ctx.set.clone(), self.execute_steps, step));
        let due = self.schedule.is_none() || step >= self.next_due;
        // Decode at ingest the frames an aligned request will sample (with
        // a frame at every step: the common case), so the request itself
        // only waits for the model. Others stay raw until someone asks.
        let decode_now =
            ctx.cache && (force || due || schedule.last_needed(step, Some(step + 1)).is_some());
        let mut entries: Vec<Option<FrameEntry>> = Vec::with_capacity(by_slot.len());
        for (slot, idx) in by_slot.iter().enumerate() {
            let Some(i) = *idx else {
                entries.push(None);
                continue;
            };
            let img = &obs.images[i];
            let raw = RawFrame {
                format: img.format,
                width: img.width,
                height: img.height,
                data: img.data.clone(),
            };
            let prepared = if decode_now {
                Some(prepare_frame(&raw, ctx.image_size).map_err(|e| {
                    EngineError::invalid(
                        format!("images[{i}] (camera {:?})", ctx.cameras[slot]),
                        e.to_string(),
                    )
                })?)
            } else {
                None
            };
            entries.push(Some(FrameEntry {
                raw,
                prepared,
                tokens: None,
                used: false,
            }));
        }
        // Everything validated: mutate.
        if let Some(t) = new_tokens {
            self.tokens = t;
            self.prompt = obs.prompt.clone().unwrap_or_default();
        }
        if self.schedule.is_none() {
            self.schedule = Some(schedule);
            self.next_due = step;
        }
        self.states.push(step, obs.state).map_err(step_error)?;
        for (cam, entry) in self.cams.iter_mut().zip(entries) {
            if let Some(e) = entry {
                cam.frames.push(step, e).map_err(step_error)?;
            }
        }
        self.stats.steps_seen += 1;
        self.last_active = Instant::now();
        if due {
            if step != self.next_due {
                // The client skipped the aligned step: the phase moves here.
                if let Some(s) = &mut self.schedule {
                    s.realign(step);
                }
            }
            self.next_due = step + self.execute_steps as u64;
        }
        let request = if due || force {
            let mut req = self.prepare(step, due, ctx)?;
            req.preprocess_ms = started.elapsed().as_secs_f64() * 1e3;
            Some(req)
        } else {
            None
        };
        self.evict(step, ctx);
        Ok(request)
    }

    /// Ensures the entry at `index` of camera `slot` is prepared; returns it
    /// and whether this request did the work.
    fn prepared(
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
        if ctx.cache {
            if let Some(p) = &entry.prepared {
                // History frames need only luma; stacked frames need pixels
                // until their tokens are cached.
                if p.pixels.is_some() || ctx.fusion != Fusion::Stack || entry.tokens.is_some() {
                    return Ok((p.clone(), first_use));
                }
            }
        }
        let p = prepare_frame(&entry.raw, ctx.image_size).map_err(|e| {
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

    fn motion_mask(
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

    /// Builds the model request for step `t` from the stores.
    fn prepare(
        &mut self,
        t: u64,
        aligned: bool,
        ctx: &SessionContext,
    ) -> Result<PreparedRequest, EngineError> {
        let offsets: Vec<u32> = ctx.set.with_zero().to_vec();
        let mut report = CacheReport::default();
        let mut slots: Vec<SlotInput> = Vec::new();
        let mut hindsight_slots: Vec<SlotInput> = Vec::new();
        let mut cache_tokens = Vec::new();
        for slot in 0..ctx.cameras.len() {
            if !self.present[slot] {
                let n = if ctx.fusion == Fusion::Stack {
                    offsets.len()
                } else {
                    1
                };
                slots.extend((0..n).map(|_| SlotInput::Missing));
                hindsight_slots.push(SlotInput::Missing);
                self.last_hindsight[slot] = None;
                continue;
            }
            // Resolve every offset to a stored frame (hold / clamp).
            let indices: Vec<usize> = offsets
                .iter()
                .map(|&k| {
                    self.cams[slot]
                        .frames
                        .resolve_index(t.saturating_sub(k as u64))
                        .ok_or_else(|| {
                            EngineError::Internal("no frame stored for a sampled step".into())
                        })
                })
                .collect::<Result<_, _>>()?;
            let mut distinct = indices.clone();
            distinct.dedup();
            let mut frames: HashMap<usize, (u64, PreparedFrame)> = HashMap::new();
            for &i in &distinct {
                let (p, computed) = self.prepared(slot, i, ctx)?;
                if computed {
                    report.frames_computed += 1;
                } else {
                    report.frames_reused += 1;
                }
                let step = self.cams[slot].frames.get(i).map(|(s, _)| s).unwrap_or(t);
                frames.insert(i, (step, p));
            }
            let current = &frames[&indices[0]].1;
            let pixels = current.pixels.clone();
            let current_pixels = || {
                pixels
                    .clone()
                    .ok_or_else(|| EngineError::Internal("current frame has no pixels".into()))
            };
            match ctx.fusion {
                Fusion::None => slots.push(SlotInput::Image {
                    pixels: current_pixels()?,
                    hindsight: None,
                }),
                Fusion::Channels | Fusion::Slot => {
                    let mut masks = Vec::with_capacity(indices.len().saturating_sub(1));
                    for w in indices.windows(2) {
                        let (sa, fa) = &frames[&w[0]];
                        let (sb, fb) = &frames[&w[1]];
                        masks.push(self.motion_mask(slot, (*sa, fa), (*sb, fb), ctx, &mut report));
                    }
                    let refs: Vec<&MotionMask> = masks.iter().map(|m| m.as_ref()).collect();
                    let h = Arc::new(
                        hindsight_from_masks(&refs, ctx.image_size, ctx.image_size, &ctx.cte)
                            .map_err(|e| EngineError::Internal(e.to_string()))?,
                    );
                    self.last_hindsight[slot] = Some(h.clone());
                    if ctx.fusion == Fusion::Channels {
                        slots.push(SlotInput::Image {
                            pixels: current_pixels()?,
                            hindsight: Some(h),
                        });
                    } else {
                        slots.push(SlotInput::Image {
                            pixels: current_pixels()?,
                            hindsight: None,
                        });
                        hindsight_slots.push(SlotInput::Image {
                            pixels: h,
                            hindsight: None,
                        });
                    }
                }
                Fusion::Stack => {
                    for &i in &indices {
                        let entry = self.cams[slot]
                            .frames
                            .get(i)
                            .map(|(s, e)| (s, e.tokens.clone()));
                        match entry {
                            Some((_, Some(tok))) if ctx.cache => slots.push(SlotInput::Tokens(tok)),
                            Some((step, _)) => {
                                let p = frames[&i].1.pixels.clone().ok_or_else(|| {
                                    EngineError::Internal("stacked frame without pixels".into())
                                })?;
                                // Encoded one frame at a time, cached or not, so
                                // both paths compute identical tokens.
                                cache_tokens.push((slots.len(), slot, step));
                                slots.push(SlotInput::Image {
                                    pixels: p,
                                    hindsight: None,
                                });
                            }
                            None => {
                                return Err(EngineError::Internal("stacked frame vanished".into()))
                            }
                        }
                    }
                }
            }
        }
        if ctx.fusion == Fusion::Slot {
            slots.extend(hindsight_slots);
        }
        // States at the offsets (or the current one), normalised.
        let state_offsets: &[u32] = if ctx.state_tokens > 1 {
            &offsets
        } else {
            &offsets[..1]
        };
        let action_origin = if ctx.relative_actions {
            let (_, s) = self
                .states
                .resolve_offset(t, 0)
                .ok_or_else(|| EngineError::Internal("no state stored".into()))?;
            Some(s.clone())
        } else {
            None
        };
        let mut states = Vec::with_capacity(state_offsets.len());
        for &k in state_offsets {
            let (_, s) = self
                .states
                .resolve_offset(t, k)
                .ok_or_else(|| EngineError::Internal("no state stored".into()))?;
            let mut s = s.clone();
            ctx.normalizer.state.normalize(&mut s);
            states.push(s);
        }
        self.stats.requests += 1;
        if aligned {
            self.stats.aligned_requests += 1;
        }
        self.stats.cache_hits += report.frames_reused as u64;
        self.stats.cache_misses += report.frames_computed as u64;
        Ok(PreparedRequest {
            row: PreparedRow {
                slots,
                tokens: self.tokens.clone(),
                states,
                noise: gaussian(request_seed(self.seed, t), ctx.chunk * ctx.action_pad),
            },
            cache_tokens,
            step: t,
            aligned,
            next_step: self.next_due,
            execute_steps: self.execute_steps,
            cache: report,
            preprocess_ms: 0.0,
            action_origin,
        })
    }

    /// Drops what no future request can use: raw frames outside the
    /// history window, prepared data no later aligned request samples
    /// ([`Schedule::last_needed`]), pixels of frames that are nobody's
    /// current frame, and motion masks of dropped frames.
    fn evict(&mut self, now: u64, ctx: &SessionContext) {
        let Some(schedule) = self.schedule.clone() else {
            return;
        };
        let next_due = self.next_due;
        let stack = ctx.fusion == Fusion::Stack;
        for cam in &mut self.cams {
            cam.frames
                .evict_front(|_, hold, _| schedule.in_window(hold, now + 1));
            cam.frames.for_each_mut(|step, hold, e| {
                let needed = schedule
                    .last_needed(step, hold)
                    .is_some_and(|last| last >= next_due);
                if !needed {
                    e.prepared = None;
                    e.tokens = None;
                } else if let Some(p) = &mut e.prepared {
                    let tokens_ready = e.tokens.is_some();
                    if hold.is_some() && (!stack || tokens_ready) {
                        p.pixels = None;
                    }
                }
            });
            let mut kept: Vec<u64> = Vec::new();
            for (step, e) in cam.frames.iter() {
                if e.prepared.is_some() {
                    kept.push(step);
                }
            }
            cam.pairs
                .retain(|(a, b), _| kept.binary_search(a).is_ok() && kept.binary_search(b).is_ok());
        }
        self.states
            .evict_front(|_, hold, _| schedule.in_window(hold, now + 1));
    }

    /// Stores image tokens the model thread computed for stacked frames.
    pub fn store_tokens(&mut self, slot: usize, step: u64, tokens: Tensor) {
        let cam = &mut self.cams[slot];
        if let Some(i) = cam.frames.resolve_index(step) {
            if let Some((s, e)) = cam.frames.get_mut(i) {
                if s == step && e.prepared.is_some() {
                    e.tokens = Some(tokens);
                }
            }
        }
    }

    /// The hindsight image of the last request for camera `camera`.
    pub fn hindsight(&self, camera: usize) -> Option<Arc<PlanarImage>> {
        self.last_hindsight.get(camera).cloned().flatten()
    }

    /// Bytes of frame data held (raw + prepared), and frames held.
    pub fn held(&self) -> (usize, usize) {
        let mut bytes = 0;
        let mut frames = 0;
        for cam in &self.cams {
            for (_, e) in cam.frames.iter() {
                frames += 1;
                bytes += e.raw.data.len();
                if let Some(p) = &e.prepared {
                    bytes += p.luma.len() * 4 + p.pixels.as_ref().map_or(0, |px| px.data.len() * 4);
                }
                if let Some(t) = &e.tokens {
                    bytes += t.elem_count() * 4;
                }
            }
            bytes += cam.pairs.values().map(|m| m.0.len()).sum::<usize>();
        }
        (frames, bytes)
    }

    pub fn summary(&self, ctx: &SessionContext) -> SessionSummary {
        let (frames_held, bytes_held) = self.held();
        SessionSummary {
            session_id: self.id.clone(),
            client: self.client.clone(),
            instruction: self.instruction.clone(),
            cameras: ctx
                .cameras
                .iter()
                .zip(&self.present)
                .filter(|(_, &p)| p)
                .map(|(c, _)| c.clone())
                .collect(),
            execute_steps: self.execute_steps,
            episode: self.episode,
            episode_start: self.schedule.as_ref().map(|s| s.episode_start()),
            last_step: self.states.latest_step(),
            next_step: self.schedule.as_ref().map(|_| self.next_due),
            steps_seen: self.stats.steps_seen,
            requests: self.stats.requests,
            aligned_requests: self.stats.aligned_requests,
            cache_hits: self.stats.cache_hits,
            cache_misses: self.stats.cache_misses,
            frames_held,
            bytes_held,
            idle_ms: self.last_active.elapsed().as_millis() as u64,
            last_timing: self.stats.last_timing.clone(),
            has_hindsight: self.last_hindsight.iter().any(|h| h.is_some()),
            hindsight_cameras: ctx
                .cameras
                .iter()
                .zip(&self.last_hindsight)
                .filter(|(_, h)| h.is_some())
                .map(|(c, _)| c.clone())
                .collect(),
        }
    }
}
