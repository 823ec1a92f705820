//! A model request for one step, built from the session's stores: the
//! image slots (one builder per fusion mode), the states, and the noise.

use super::frames::{AheadHindsight, PreparedFrame};
use super::{Session, SessionContext};
use crate::engine::error::EngineError;
use crate::engine::types::CacheReport;
use crate::imaging::PlanarImage;
use crate::model::flow::{gaussian, request_seed};
use crate::model::{Fusion, PreparedRow, SlotInput};
use crate::temporal::cte::{hindsight_from_masks, MotionMask, PendingHindsight};
use std::collections::HashMap;
use std::sync::Arc;

/// A stacked frame whose image tokens the model thread computes and the
/// session then caches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenSlot {
    /// The frame's index among the request's image slots.
    pub slot: usize,
    /// The frame's camera (index into the model's cameras).
    pub camera: usize,
    /// The frame's step.
    pub step: u64,
}

/// A request ready for the model thread.
pub struct PreparedRequest {
    /// The model inputs: image slots, tokens, states and noise.
    pub row: PreparedRow,
    /// Image slots whose tokens the session will cache.
    pub cache_tokens: Vec<TokenSlot>,
    /// The episode the request belongs to: tokens of an ended one are not
    /// cached.
    pub episode: u64,
    /// The step the request answers.
    pub step: u64,
    /// Whether the step is a scheduled one.
    pub aligned: bool,
    /// The step at which the session's next chunk is due.
    pub next_step: u64,
    /// The session's L.
    pub execute_steps: u32,
    /// What the history caches saved.
    pub cache: CacheReport,
    /// From the start of the observation's ingest to the prepared request,
    /// in ms (set by the ingest).
    pub preprocess_ms: f64,
    /// The raw current state, added back to relative actions after
    /// unnormalising (None for absolute actions).
    pub action_origin: Option<Vec<f32>>,
}

/// The image slots of a request, in the model's order.
#[derive(Default)]
struct Images {
    slots: Vec<SlotInput>,
    cache_tokens: Vec<TokenSlot>,
}

/// The states of a request.
struct States {
    /// Normalised, one per state token.
    states: Vec<Vec<f32>>,
    /// The raw current state, for relative actions.
    action_origin: Option<Vec<f32>>,
}

/// One camera's frames at the sampled offsets, prepared.
struct Sampled {
    /// Store index per offset, the current frame (offset 0) first.
    indices: Vec<usize>,
    /// Step and prepared frame per distinct index.
    frames: HashMap<usize, (u64, PreparedFrame)>,
}

impl Sampled {
    fn current_pixels(&self) -> Result<Arc<PlanarImage>, EngineError> {
        self.frames[&self.indices[0]]
            .1
            .pixels
            .clone()
            .ok_or_else(|| EngineError::Internal("current frame has no pixels".into()))
    }
}

impl Session {
    /// Builds the model request for step `t` from the stores.
    pub(super) fn prepare(
        &mut self,
        t: u64,
        aligned: bool,
        ctx: &SessionContext,
    ) -> Result<PreparedRequest, EngineError> {
        let offsets: Vec<u32> = ctx.set.with_zero().to_vec();
        let mut report = CacheReport::default();
        let images = match ctx.fusion {
            Fusion::None => self.images_current(t, &offsets, ctx, &mut report)?,
            Fusion::Channels => self.images_channels(t, &offsets, ctx, &mut report)?,
            Fusion::Slot => self.images_slot(t, &offsets, ctx, &mut report)?,
            Fusion::Stack => self.images_stack(t, &offsets, ctx, &mut report)?,
        };
        let States {
            states,
            action_origin,
        } = self.request_states(t, &offsets, ctx)?;
        // pi0.5 writes the normalised states into its prompt: the current
        // one, then, with state history, each offset's.
        let tokens =
            super::validate::state_prompt_tokens(ctx, &self.prompt.text, &offsets, &states)?;
        self.stats.requests += 1;
        if aligned {
            self.stats.aligned_requests += 1;
        }
        self.stats.cache_hits += report.frames_reused as u64;
        self.stats.cache_misses += report.frames_computed as u64;
        Ok(PreparedRequest {
            row: PreparedRow {
                slots: images.slots,
                tokens: tokens.unwrap_or_else(|| self.prompt.tokens.clone()),
                states,
                noise: starting_noise(request_seed(self.seed, t), ctx),
            },
            cache_tokens: images.cache_tokens,
            episode: self.episode,
            step: t,
            aligned,
            next_step: self.next_due,
            execute_steps: self.execute_steps,
            cache: report,
            preprocess_ms: 0.0,
            action_origin,
        })
    }

    /// No history: each camera's current frame.
    fn images_current(
        &mut self,
        t: u64,
        offsets: &[u32],
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Result<Images, EngineError> {
        let mut images = Images::default();
        for slot in 0..ctx.cameras.len() {
            let Some(s) = self.sample(slot, t, offsets, ctx, report)? else {
                images.slots.push(SlotInput::Missing);
                continue;
            };
            images.slots.push(SlotInput::Image {
                pixels: s.current_pixels()?,
                hindsight: None,
            });
        }
        Ok(images)
    }

    /// Channel fusion: each camera's current frame with its hindsight image
    /// as extra channels.
    fn images_channels(
        &mut self,
        t: u64,
        offsets: &[u32],
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Result<Images, EngineError> {
        let mut images = Images::default();
        for slot in 0..ctx.cameras.len() {
            let Some(s) = self.sample(slot, t, offsets, ctx, report)? else {
                images.slots.push(SlotInput::Missing);
                continue;
            };
            let h = self.hindsight_of(slot, &s, ctx, report)?;
            images.slots.push(SlotInput::Image {
                pixels: s.current_pixels()?,
                hindsight: Some(h),
            });
        }
        Ok(images)
    }

    /// Slot fusion: every camera's current frame, then every camera's
    /// hindsight image as slots of their own.
    fn images_slot(
        &mut self,
        t: u64,
        offsets: &[u32],
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Result<Images, EngineError> {
        let mut images = Images::default();
        let mut hindsight_slots = Vec::with_capacity(ctx.cameras.len());
        for slot in 0..ctx.cameras.len() {
            let Some(s) = self.sample(slot, t, offsets, ctx, report)? else {
                images.slots.push(SlotInput::Missing);
                hindsight_slots.push(SlotInput::Missing);
                continue;
            };
            let h = self.hindsight_of(slot, &s, ctx, report)?;
            images.slots.push(SlotInput::Image {
                pixels: s.current_pixels()?,
                hindsight: None,
            });
            hindsight_slots.push(SlotInput::Image {
                pixels: h,
                hindsight: None,
            });
        }
        images.slots.extend(hindsight_slots);
        Ok(images)
    }

    /// Frame stacking: one slot per camera and offset, as cached tokens or
    /// as pixels whose tokens the model thread returns for caching.
    fn images_stack(
        &mut self,
        t: u64,
        offsets: &[u32],
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Result<Images, EngineError> {
        let mut images = Images::default();
        for slot in 0..ctx.cameras.len() {
            let Some(s) = self.sample(slot, t, offsets, ctx, report)? else {
                images
                    .slots
                    .extend((0..offsets.len()).map(|_| SlotInput::Missing));
                continue;
            };
            for &i in &s.indices {
                let entry = self.cams[slot]
                    .frames
                    .get(i)
                    .map(|(step, e)| (step, e.tokens.clone()));
                match entry {
                    Some((_, Some(tok))) if ctx.cache => images.slots.push(SlotInput::Tokens(tok)),
                    Some((step, _)) => {
                        let pixels = s.frames[&i].1.pixels.clone().ok_or_else(|| {
                            EngineError::Internal("stacked frame without pixels".into())
                        })?;
                        // Encoded one frame at a time, cached or not, so
                        // both paths compute identical tokens.
                        images.cache_tokens.push(TokenSlot {
                            slot: images.slots.len(),
                            camera: slot,
                            step,
                        });
                        images.slots.push(SlotInput::Image {
                            pixels,
                            hindsight: None,
                        });
                    }
                    None => return Err(EngineError::Internal("stacked frame vanished".into())),
                }
            }
        }
        Ok(images)
    }

    /// Camera `slot`'s frames at every offset of step `t`, prepared; None
    /// (and no hindsight image any more) for a camera the client does not
    /// send.
    fn sample(
        &mut self,
        slot: usize,
        t: u64,
        offsets: &[u32],
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Result<Option<Sampled>, EngineError> {
        if !self.present[slot] {
            self.last_hindsight[slot] = None;
            return Ok(None);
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
        let mut frames = HashMap::new();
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
        Ok(Some(Sampled { indices, frames }))
    }

    /// The hindsight image of camera `slot` from the motion masks between
    /// consecutive sampled frames; kept as the camera's last one. Only the
    /// newest pair is left to fold where the image was folded ahead for
    /// these frames ([`Session::fold_hindsight_ahead`]).
    fn hindsight_of(
        &mut self,
        slot: usize,
        sampled: &Sampled,
        ctx: &SessionContext,
        report: &mut CacheReport,
    ) -> Result<Arc<PlanarImage>, EngineError> {
        let step_of = |i: &usize| sampled.frames[i].0;
        let ahead = self.cams[slot].ahead.take().filter(|a| {
            sampled.indices.len() > 1
                && a.older_steps
                    .iter()
                    .copied()
                    .eq(sampled.indices[1..].iter().map(step_of))
        });
        let mut mask = |this: &mut Self, w: &[usize]| {
            let (sa, fa) = &sampled.frames[&w[0]];
            let (sb, fb) = &sampled.frames[&w[1]];
            this.motion_mask(slot, (*sa, fa), (*sb, fb), ctx, report)
        };
        let image = match ahead {
            Some(AheadHindsight {
                older_steps,
                pending,
            }) => {
                let newest = mask(self, &sampled.indices[..2]);
                let folded = older_steps.windows(2).filter(|w| w[0] != w[1]).count();
                report.pairs_reused += folded as u32;
                pending.finish(&newest)
            }
            None => {
                let masks: Vec<Arc<MotionMask>> =
                    sampled.indices.windows(2).map(|w| mask(self, w)).collect();
                let refs: Vec<&MotionMask> = masks.iter().map(|m| m.as_ref()).collect();
                hindsight_from_masks(&refs, ctx.image_size, ctx.image_size, &ctx.cte)
            }
        };
        let h = Arc::new(image.map_err(|e| EngineError::Internal(e.to_string()))?);
        self.last_hindsight[slot] = Some(h.clone());
        Ok(h)
    }

    /// While the session waits for step `t`: folds each camera's hindsight
    /// image for `t` over every pair that does not need `t`'s own frame,
    /// so that request is left one mask and one pass per camera. A camera
    /// whose older frames are not all prepared is left to its request.
    pub(super) fn fold_hindsight_ahead(&mut self, t: u64, ctx: &SessionContext) {
        let offsets = ctx.set.with_zero();
        for slot in 0..ctx.cameras.len() {
            self.cams[slot].ahead = None;
            if offsets.len() < 2 || !self.present[slot] {
                continue;
            }
            let older: Option<Vec<(u64, PreparedFrame)>> = offsets[1..]
                .iter()
                .map(|&k| {
                    let (step, entry) = self.cams[slot].frames.resolve_offset(t, k)?;
                    Some((step, entry.prepared.clone()?))
                })
                .collect();
            let Some(older) = older else {
                continue;
            };
            let mut scratch = CacheReport::default();
            let masks: Vec<Arc<MotionMask>> = older
                .windows(2)
                .map(|w| {
                    let (a, b) = (&w[0], &w[1]);
                    self.motion_mask(slot, (a.0, &a.1), (b.0, &b.1), ctx, &mut scratch)
                })
                .collect();
            let refs: Vec<&MotionMask> = masks.iter().map(|m| m.as_ref()).collect();
            if let Ok(pending) =
                PendingHindsight::new(&refs, ctx.image_size, ctx.image_size, &ctx.cte)
            {
                self.cams[slot].ahead = Some(AheadHindsight {
                    older_steps: older.iter().map(|(s, _)| *s).collect(),
                    pending,
                });
            }
        }
    }

    /// The normalised states at the offsets (or the current one only), and
    /// the raw current state when actions are relative to it.
    fn request_states(
        &self,
        t: u64,
        offsets: &[u32],
        ctx: &SessionContext,
    ) -> Result<States, EngineError> {
        let no_state = || EngineError::Internal("no state stored".into());
        let state_offsets = if ctx.state_tokens > 1 {
            offsets
        } else {
            &offsets[..1]
        };
        let action_origin = if ctx.relative_actions {
            let (_, s) = self.states.resolve_offset(t, 0).ok_or_else(no_state)?;
            Some(s.clone())
        } else {
            None
        };
        let mut states = Vec::with_capacity(state_offsets.len());
        for &k in state_offsets {
            let (_, s) = self.states.resolve_offset(t, k).ok_or_else(no_state)?;
            let mut s = s.clone();
            ctx.normalizer.state.normalize(&mut s);
            states.push(s);
        }
        Ok(States {
            states,
            action_origin,
        })
    }
}

/// A request's starting noise: the seeded standard normal times the
/// context's scale (no draw at all for the deterministic 0).
fn starting_noise(seed: u64, ctx: &SessionContext) -> Vec<f32> {
    let n = ctx.chunk * ctx.action_pad;
    if ctx.noise_scale == 0.0 {
        return vec![0.0; n];
    }
    let mut noise = gaussian(seed, n);
    if ctx.noise_scale != 1.0 {
        noise.iter_mut().for_each(|v| *v *= ctx.noise_scale);
    }
    noise
}
