//! pi0 as LeRobot implements it, with FibVLA's temporal extensions:
//! state-history tokens and the hindsight image fused into the vision input;
//! and pi0.5 (LeRobot `policies/pi05`) on the same vision tower, prefix pass,
//! attention and Euler loop: no state token, and the time embedding, through
//! its own MLP, conditions the expert's adaRMS norms instead of being mixed
//! into the action tokens; and SmolVLA, whose streams (SmolLM2 layers, an
//! expert that cross-attends in every other layer) live in
//! [`super::smolvla`] while its vision tower, embeddings, action
//! heads and Euler loop are this model's.
//!
//! Inference per request: vision over every present image slot, one VLM
//! pass over the prefix (its K/V cached), one expert pass over the state
//! token(s) (they never attend to the actions, so their K/V join the cache
//! once instead of being recomputed at every step as LeRobot does — same
//! numbers, less work), then `num_inference_steps` Euler steps, each one
//! expert pass over the action tokens attending to the cache.

use super::config::{CheckpointConfig, Fusion, Policy};
use super::flow::{euler_dt, euler_grid, time_embedding};
use super::gemma::{KvBuffer, LayerKv, Past, Rope, Stream};
use super::layers::{apply, key_padding_mask, silu, Dense, Kernels, Rows, MASK_VALUE};
use super::rtc::{Guidance, Leftover};
use super::siglip::VisionTower;
use super::smolvla;
use super::smolvla::config::IMAGE_MARK_TOKENS;
use super::weights::{
    Weights, WeightsError, EMBED_TOKENS, EXPERT, LANGUAGE, STATE_OFFSET_EMBEDDING,
};
use crate::imaging::PlanarImage;
use candle_core::{DType, Device, Result, Tensor, D};
use std::sync::Arc;
use std::time::Instant;

const ROPE_BASE: f32 = 10_000.0;

/// One image slot of a request, in the model's slot order.
#[derive(Debug, Clone)]
pub enum SlotInput {
    /// A missing camera: masked, never computed.
    Missing,
    /// Pixels in [0, 1] at model resolution (3 planes), with the hindsight
    /// image for channel fusion.
    Image {
        /// The camera frame.
        pixels: Arc<PlanarImage>,
        /// The camera's hindsight image (channel fusion); `None` elsewhere.
        hindsight: Option<Arc<PlanarImage>>,
    },
    /// Image tokens computed earlier (`[P, vlm_width]`), e.g. a cached
    /// history frame in frame-stacking mode.
    Tokens(Tensor),
}

/// One row of a batch, prepared by the temporal core and the engine.
#[derive(Debug, Clone)]
pub struct PreparedRow {
    /// One input per image slot, [`ModelSpec::slot_count`] long.
    pub slots: Vec<SlotInput>,
    /// Valid language token ids (no padding).
    pub tokens: Vec<u32>,
    /// Normalised states, one per state token, each `state_dim` long (zero
    /// padding to max_state_dim happens here). pi0.5 ignores them: its
    /// tokens already hold the state.
    pub states: Vec<Vec<f32>>,
    /// `chunk × max_action_dim` standard-normal noise.
    pub noise: Vec<f32>,
}

/// Milliseconds per stage of one model call.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ModelTiming {
    /// Vision tower over every image slot, in ms.
    pub vision_ms: f64,
    /// Prefix pass (VLM over images, language and state; K/V cached), in ms.
    pub prefix_ms: f64,
    /// Each Euler step (expert pass and update), in ms, in order.
    pub denoise_ms: Vec<f64>,
}

impl ModelTiming {
    /// All Euler steps together, in ms.
    pub fn denoise_total_ms(&self) -> f64 {
        self.denoise_ms.iter().sum()
    }
}

/// Intermediates for parity tests.
#[derive(Debug, Default)]
pub struct Trace {
    /// The prefix embeddings fed to the VLM `[B, T, vlm_width]`.
    pub prefix_embeddings: Option<Tensor>,
    /// The prefix pass's first-layer keys and values.
    pub prefix_kv_layer0: Option<LayerKv>,
    /// The velocity of each Euler step `[B, chunk, max_action_dim]`.
    pub velocities: Vec<Tensor>,
    /// pi0.5: the expert's adaRMS conditioning at each Euler step.
    pub conditions: Vec<Tensor>,
}

/// The sizes the model was built with.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    /// The checkpoint's configuration the model was built from.
    pub config: CheckpointConfig,
    /// Which policy (pi0, pi0.5 or SmolVLA).
    pub policy: Policy,
    /// Camera names in slot order, including LeRobot's empty cameras.
    pub cameras: Vec<String>,
    /// Actions per chunk, in control steps.
    pub chunk: usize,
    /// Euler steps per chunk.
    pub steps: usize,
    /// Width the state is zero-padded to (`max_state_dim`).
    pub state_pad: usize,
    /// Width of the model's actions (`max_action_dim`).
    pub action_pad: usize,
    /// Real width of the state.
    pub state_dim: usize,
    /// Real width of the action (the first dims of each padded action).
    pub action_dim: usize,
    /// State tokens per request: one per offset with state history, else 1.
    pub state_tokens: usize,
    /// Side of the square model input, in pixels.
    pub image_size: usize,
    /// Most prompt tokens (`tokenizer_max_length`).
    pub max_tokens: usize,
}

impl ModelSpec {
    /// The sizes a checkpoint configuration implies; fails when its policy type
    /// or history sampling is invalid.
    pub fn new(config: CheckpointConfig) -> std::result::Result<Self, super::config::ConfigError> {
        let set = config.history.sampling_set()?;
        let p = &config.pi0;
        Ok(Self {
            policy: p.policy()?,
            cameras: p.cameras(),
            chunk: p.chunk_size,
            steps: p.num_inference_steps,
            state_pad: p.max_state_dim,
            action_pad: p.max_action_dim,
            state_dim: p.state_dim(),
            action_dim: p.action_dim(),
            state_tokens: config.history.state_tokens(&set),
            image_size: config.dims.image_size,
            max_tokens: p.tokenizer_max_length,
            config,
        })
    }

    /// How the hindsight image reaches the vision encoder.
    pub fn fusion(&self) -> Fusion {
        self.config.history.fusion
    }

    /// How camera frames are padded to the model's square.
    pub fn padding(&self) -> crate::imaging::Padding {
        match self.policy {
            Policy::SmolVla => crate::imaging::Padding::TopLeft,
            Policy::Pi0 | Policy::Pi05 => crate::imaging::Padding::Centered,
        }
    }

    /// Image slots per request: cameras, plus a hindsight slot per camera
    /// (slot fusion), or one slot per camera and offset (frame stacking).
    pub fn slot_count(&self) -> usize {
        let c = self.cameras.len();
        match self.fusion() {
            Fusion::None | Fusion::Channels => c,
            Fusion::Slot => 2 * c,
            Fusion::Stack => {
                let n = self
                    .config
                    .history
                    .sampling_set()
                    .map_or(1, |s| s.with_zero().len());
                c * n
            }
        }
    }
}

/// What the Euler steps of one request attend to.
enum StepContext<'a> {
    Gemma {
        expert: &'a Stream,
        /// Per layer, the prefix K/V with room for the suffix.
        buffers: Vec<KvBuffer>,
        /// RoPE tables and mask of an action-only step.
        rope: (Tensor, Tensor),
        mask: Option<Tensor>,
        /// pi0's state tokens, run with the first step's action tokens.
        states: Option<StateJoin>,
    },
    Smol(&'a smolvla::Streams, smolvla::Context),
}

/// pi0's state tokens join the first Euler step's pass, as in LeRobot's
/// joint suffix. They never see the action tokens, so their K/V are the
/// same at every step: the first step writes them into the buffers, and the
/// later steps fill only the action positions after them. One pass instead
/// of a separate small one saves its per-op overhead on every request.
struct StateJoin {
    /// `[B, Ns, expert_width]`.
    tokens: Tensor,
    /// RoPE tables of the state and action positions.
    rope: (Tensor, Tensor),
    /// The joint mask (state rows do not see action keys).
    mask: Tensor,
    /// The buffers with their fill point after the state tokens.
    later: Vec<KvBuffer>,
}

/// SmolVLA's image special tokens, embedded as LeRobot embeds them (the
/// table's rows, without the √width scale of language tokens).
struct ImageMarks {
    /// `<fake_token_around_image><global-img>` `[2, width]`, before an image.
    open: Tensor,
    /// `<fake_token_around_image>` `[1, width]`, after it.
    close: Tensor,
}

/// The language model and action expert: PaliGemma's Gemma with the Gemma
/// expert (pi0, pi0.5), or SmolVLM2's SmolLM2 layers with SmolVLA's expert.
enum Streams {
    Gemma { vlm: Stream, expert: Stream },
    Smol(smolvla::Streams),
}

/// The whole policy network: vision tower, language model, action expert and
/// the action / state / time heads, ready to sample chunks.
pub struct Pi0Model {
    spec: ModelSpec,
    vision: VisionTower,
    embed_tokens: Tensor,
    embed_scale: f64,
    /// SmolVLA scales image tokens by √width as it does language tokens.
    image_scale: Option<f64>,
    /// SmolVLA with `add_image_special_tokens`: the embeddings that open and
    /// close each image, once the tokenizer has named their ids.
    image_marks: Option<ImageMarks>,
    streams: Streams,
    /// pi0 and SmolVLA.
    state_proj: Option<Dense>,
    action_in_proj: Dense,
    /// pi0: `action_time_mlp_{in,out}` over [action, time] (2w → w → w);
    /// pi0.5: `time_mlp_{in,out}` over the time embedding (w → w → w).
    time_mlp_in: Dense,
    time_mlp_out: Dense,
    action_out_proj: Dense,
    state_offset: Option<Tensor>,
    rope: Rope,
    device: Device,
}

fn head(w: &Weights, name: &str, kernels: Kernels) -> std::result::Result<Dense, WeightsError> {
    Dense::load(w, name, true, kernels, Rows::Few)
}

impl Pi0Model {
    /// Builds the model `spec` describes from `w` on `device`; fails when a tensor
    /// it needs is missing.
    pub fn new(
        spec: ModelSpec,
        w: &Weights,
        kernels: Kernels,
        device: &Device,
    ) -> std::result::Result<Self, WeightsError> {
        let dims = spec.config.dims;
        let pi05 = spec.policy == Policy::Pi05;
        let time_mlp = if pi05 { "time_mlp" } else { "action_time_mlp" };
        // transformers keeps √width as a float32 scalar.
        let embed_scale = (dims.vlm.width as f64).sqrt() as f32 as f64;
        let (vision, embed_tokens, image_scale, streams, rope) = match spec.config.smol {
            Some(smol) if spec.policy == Policy::SmolVla => (
                VisionTower::smolvlm(
                    w,
                    smolvla::VISION,
                    smolvla::CONNECTOR,
                    &dims.vision,
                    dims.image_size,
                    smol.vision_image_size,
                    smol.scale_factor,
                    smol.vision_eps,
                    kernels,
                )?,
                w.get(smolvla::EMBED_TOKENS)?,
                Some(embed_scale),
                Streams::Smol(smolvla::Streams::new(w, &dims, smol, kernels)?),
                // Unused: SmolVLA's streams hold their own RoPE.
                Rope::smolvla(dims.vlm.head_dim, ROPE_BASE),
            ),
            _ => (
                VisionTower::new(w, &dims, kernels)?,
                w.get(EMBED_TOKENS)?,
                None,
                Streams::Gemma {
                    vlm: Stream::new(w, LANGUAGE, dims.vlm, kernels)?,
                    expert: Stream::with_norms(w, EXPERT, dims.expert, kernels, pi05, Rows::Few)?,
                },
                Rope::new(dims.vlm.head_dim, ROPE_BASE).for_kernels(kernels),
            ),
        };
        Ok(Self {
            vision,
            embed_tokens,
            embed_scale,
            image_scale,
            image_marks: None,
            streams,
            state_proj: if pi05 {
                None
            } else {
                Some(head(w, "state_proj", kernels)?)
            },
            action_in_proj: head(w, "action_in_proj", kernels)?,
            time_mlp_in: head(w, &format!("{time_mlp}_in"), kernels)?,
            time_mlp_out: head(w, &format!("{time_mlp}_out"), kernels)?,
            action_out_proj: head(w, "action_out_proj", kernels)?,
            state_offset: if spec.config.history.state_history && !pi05 {
                Some(w.get(STATE_OFFSET_EMBEDDING)?)
            } else {
                None
            },
            rope,
            device: device.clone(),
            spec,
        })
    }

    /// The sizes the model was built with.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The device its weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Whether the hindsight image changes the output (channel fusion with
    /// non-zero hindsight weights, or slot fusion).
    pub fn uses_hindsight(&self) -> bool {
        match self.spec.fusion() {
            Fusion::Channels => self.vision.uses_hindsight(),
            Fusion::Slot => true,
            Fusion::None | Fusion::Stack => false,
        }
    }

    /// Image tokens `[N, P, vlm_width]` (vision tower + projector).
    pub fn encode_images(
        &self,
        images: &[&PlanarImage],
        hindsight: Option<&[&PlanarImage]>,
    ) -> Result<Tensor> {
        let hindsight = hindsight.filter(|_| self.vision.uses_hindsight());
        let patches = self.vision.patch_matrix(images, hindsight, &self.device)?;
        self.vision.forward_patches(&patches)
    }

    /// Per row, the image tokens of each slot (None for missing slots).
    fn encode_slots(&self, rows: &[PreparedRow]) -> Result<Vec<Vec<Option<Tensor>>>> {
        let zero = PlanarImage::zeros(3, self.spec.image_size, self.spec.image_size);
        let with_hindsight = self.vision.uses_hindsight()
            && rows.iter().flat_map(|r| &r.slots).any(|s| {
                matches!(
                    s,
                    SlotInput::Image {
                        hindsight: Some(_),
                        ..
                    }
                )
            });
        let mut pixels: Vec<&PlanarImage> = Vec::new();
        let mut hindsight: Vec<&PlanarImage> = Vec::new();
        for slot in rows.iter().flat_map(|r| &r.slots) {
            if let SlotInput::Image {
                pixels: p,
                hindsight: h,
            } = slot
            {
                pixels.push(p);
                if with_hindsight {
                    hindsight.push(h.as_deref().unwrap_or(&zero));
                }
            }
        }
        let tokens = if pixels.is_empty() {
            None
        } else {
            Some(self.encode_images(&pixels, (!hindsight.is_empty()).then_some(&hindsight[..]))?)
        };
        let mut next = 0;
        let mut out = Vec::with_capacity(rows.len());
        for row in rows {
            let mut slots = Vec::with_capacity(row.slots.len());
            for slot in &row.slots {
                slots.push(match slot {
                    SlotInput::Missing => None,
                    SlotInput::Tokens(t) => Some(t.clone()),
                    SlotInput::Image { .. } => {
                        let t = tokens.as_ref().map(|t| t.get(next)).transpose()?;
                        next += 1;
                        t
                    }
                });
            }
            out.push(slots);
        }
        Ok(out)
    }

    /// The prefix `[B, Lmax, width]` of valid tokens only (missing cameras
    /// and language padding are dropped: they never influence valid tokens
    /// or positions), per-row valid lengths, and the padding flags.
    fn embed_prefix(
        &self,
        rows: &[PreparedRow],
        slot_tokens: &[Vec<Option<Tensor>>],
    ) -> Result<(Tensor, Vec<usize>)> {
        let mut parts = Vec::with_capacity(rows.len());
        // SmolVLA: the state tokens end the prefix.
        let states = match self.streams {
            Streams::Smol(_) => Some(self.embed_states(rows)?),
            Streams::Gemma { .. } => None,
        };
        let marks = self.image_marks()?;
        let cameras = self.spec.cameras.len();
        for (b, (row, slots)) in rows.iter().zip(slot_tokens).enumerate() {
            let mut pieces: Vec<Tensor> = Vec::with_capacity(3 * slots.len() + 2);
            let (camera_slots, extra_slots) = slots.split_at(cameras.min(slots.len()));
            for tokens in camera_slots.iter().flatten() {
                self.push_image(&mut pieces, tokens, marks)?;
            }
            if let Some(m) = marks {
                // LeRobot's empty cameras follow the present ones: their
                // image tokens are padding, their marks are not.
                let missing = camera_slots.iter().filter(|s| s.is_none()).count();
                for _ in 0..missing.min(self.spec.config.pi0.empty_cameras) {
                    pieces.push(m.open.clone());
                    pieces.push(m.close.clone());
                }
            }
            for tokens in extra_slots.iter().flatten() {
                self.push_image(&mut pieces, tokens, marks)?;
            }
            if row
                .tokens
                .iter()
                .any(|&t| t as usize >= self.spec.config.dims.vocab_size)
            {
                candle_core::bail!(
                    "token id out of range for vocab size {}",
                    self.spec.config.dims.vocab_size
                );
            }
            if !row.tokens.is_empty() {
                let ids = Tensor::from_vec(row.tokens.clone(), row.tokens.len(), &self.device)?;
                pieces.push((self.embed_tokens.index_select(&ids, 0)? * self.embed_scale)?);
            }
            if pieces.is_empty() {
                candle_core::bail!("a request needs at least one image or one language token");
            }
            if let Some(states) = &states {
                pieces.push(states.get(b)?);
            }
            parts.push(Tensor::cat(&pieces, 0)?);
        }
        let lens: Vec<usize> = parts.iter().map(|p| p.dim(0)).collect::<Result<_>>()?;
        let max = lens.iter().copied().max().unwrap_or(0);
        let padded: Vec<Tensor> = parts
            .iter()
            .zip(&lens)
            .map(|(p, &l)| p.pad_with_zeros(0, 0, max - l))
            .collect::<Result<_>>()?;
        Ok((Tensor::stack(&padded, 0)?, lens))
    }

    /// One image's tokens into the prefix: scaled as the policy scales
    /// them, between SmolVLA's image marks when it uses them.
    fn push_image(
        &self,
        pieces: &mut Vec<Tensor>,
        tokens: &Tensor,
        marks: Option<&ImageMarks>,
    ) -> Result<()> {
        if let Some(m) = marks {
            pieces.push(m.open.clone());
        }
        pieces.push(match self.image_scale {
            Some(scale) => (tokens * scale)?,
            None => tokens.clone(),
        });
        if let Some(m) = marks {
            pieces.push(m.close.clone());
        }
        Ok(())
    }

    /// The image marks when the checkpoint asks for them; an error naming
    /// what is missing when their ids were never given.
    fn image_marks(&self) -> Result<Option<&ImageMarks>> {
        let wanted = self
            .spec
            .config
            .smol
            .is_some_and(|s| s.image_special_tokens);
        match (&self.image_marks, wanted) {
            (_, false) => Ok(None),
            (Some(m), true) => Ok(Some(m)),
            (None, true) => candle_core::bail!(
                "add_image_special_tokens needs the ids of {} from a tokenizer: this \
                 checkpoint has no tokenizer.json (pass --tokenizer)",
                IMAGE_MARK_TOKENS.join(" and ")
            ),
        }
    }

    /// Gives SmolVLA's image marks their token ids (`<fake_token_around_image>`,
    /// `<global-img>`), which LeRobot reads from the VLM's tokenizer.
    pub fn set_image_mark_ids(&mut self, fake_image: u32, global_image: u32) -> Result<()> {
        let vocab = self.spec.config.dims.vocab_size;
        for (name, id) in IMAGE_MARK_TOKENS.iter().zip([fake_image, global_image]) {
            if id as usize >= vocab {
                candle_core::bail!("{name} has id {id}, outside the vocabulary of {vocab}");
            }
        }
        let rows = |ids: &[u32]| -> Result<Tensor> {
            let ids = Tensor::from_vec(ids.to_vec(), ids.len(), &self.device)?;
            self.embed_tokens.index_select(&ids, 0)
        };
        self.image_marks = Some(ImageMarks {
            open: rows(&[fake_image, global_image])?,
            close: rows(&[fake_image])?,
        });
        Ok(())
    }

    /// `[B, Ns, 32]`-padded states → state tokens `[B, Ns, expert_width]`.
    fn embed_states(&self, rows: &[PreparedRow]) -> Result<Tensor> {
        let (ns, pad) = (self.spec.state_tokens, self.spec.state_pad);
        let mut data = vec![0f32; rows.len() * ns * pad];
        for (b, row) in rows.iter().enumerate() {
            if row.states.len() != ns {
                candle_core::bail!(
                    "row {b} has {} states, the model takes {ns}",
                    row.states.len()
                );
            }
            for (i, s) in row.states.iter().enumerate() {
                if s.len() > pad {
                    candle_core::bail!(
                        "state has {} values, more than max_state_dim {pad}",
                        s.len()
                    );
                }
                let at = (b * ns + i) * pad;
                data[at..at + s.len()].copy_from_slice(s);
            }
        }
        let states = Tensor::from_vec(data, (rows.len(), ns, pad), &self.device)?;
        let Some(state_proj) = &self.state_proj else {
            candle_core::bail!("pi0.5 has no state token");
        };
        let tokens = apply(state_proj, &states)?;
        match &self.state_offset {
            Some(e) => tokens.broadcast_add(e),
            None => Ok(tokens),
        }
    }

    /// Action tokens for noisy actions `x [B, H, 32]` at flow time `t`, and
    /// (pi0.5) the expert's adaRMS conditioning `[B, expert_width]`.
    fn embed_actions(&self, x: &Tensor, times: &[f32]) -> Result<(Tensor, Option<Tensor>)> {
        let (b, h, _) = x.dims3()?;
        let we = self.spec.config.dims.expert.width;
        let p = &self.spec.config.pi0;
        let mut emb = Vec::with_capacity(b * we);
        for &t in times {
            emb.extend(time_embedding(t, we, p.min_period, p.max_period));
        }
        let time = Tensor::from_vec(emb, (b, 1, we), &self.device)?;
        let a = apply(&self.action_in_proj, x)?;
        if self.spec.policy == Policy::Pi05 {
            let hid = silu(&apply(&self.time_mlp_in, &time.squeeze(1)?)?)?;
            let cond = silu(&apply(&self.time_mlp_out, &hid)?)?;
            return Ok((a, Some(cond)));
        }
        let time = time.broadcast_as((b, h, we))?;
        let hid = apply(&self.time_mlp_in, &Tensor::cat(&[&a, &time], D::Minus1)?)?;
        Ok((apply(&self.time_mlp_out, &silu(&hid)?)?, None))
    }

    /// State tokens per request in the suffix: none for pi0.5, and none for
    /// SmolVLA, whose state tokens end the prefix.
    fn suffix_states(&self) -> usize {
        if self.spec.policy.has_state_token() && matches!(self.streams, Streams::Gemma { .. }) {
            self.spec.state_tokens
        } else {
            0
        }
    }

    /// Positions `start_b + 0..n` per row.
    fn positions(starts: &[usize], n: usize) -> Vec<Vec<u32>> {
        starts
            .iter()
            .map(|&s| (0..n).map(|i| (s + i) as u32).collect())
            .collect()
    }

    /// Key-padding mask over `[prefix (Lmax) | extra]` when rows have
    /// different prefix lengths; `None` when nothing is padded.
    fn prefix_mask(&self, lens: &[usize], extra: usize) -> Result<Option<Tensor>> {
        let max = lens.iter().copied().max().unwrap_or(0);
        if lens.iter().all(|&l| l == max) {
            return Ok(None);
        }
        let valid: Vec<Vec<bool>> = lens
            .iter()
            .map(|&l| (0..max + extra).map(|j| j < l || j >= max).collect())
            .collect();
        key_padding_mask(&valid, &self.device).map(Some)
    }

    /// `[B, 1, ns + h, max + ns + h]` additive mask of a joint suffix pass
    /// (state tokens, then action tokens): padding keys masked for every
    /// row, action keys masked for state rows.
    fn suffix_mask(&self, lens: &[usize], ns: usize, h: usize) -> Result<Tensor> {
        let max = lens.iter().copied().max().unwrap_or(0);
        let total = max + ns + h;
        let mut m = vec![0f32; lens.len() * (ns + h) * total];
        for (r, &l) in lens.iter().enumerate() {
            for q in 0..ns + h {
                for key in 0..total {
                    let pad = key >= l && key < max;
                    let future = q < ns && key >= max + ns;
                    if pad || future {
                        m[(r * (ns + h) + q) * total + key] = MASK_VALUE;
                    }
                }
            }
        }
        Tensor::from_vec(m, (lens.len(), 1, ns + h, total), &self.device)
    }

    /// The VLM pass over the prefix: per-layer K/V and per-row valid lengths.
    fn prefix_pass(
        &self,
        rows: &[PreparedRow],
        slot_tokens: &[Vec<Option<Tensor>>],
        trace: Option<&mut Trace>,
    ) -> Result<(Vec<LayerKv>, Vec<usize>)> {
        let (prefix, lens) = self.embed_prefix(rows, slot_tokens)?;
        let vlm = match &self.streams {
            Streams::Gemma { vlm, .. } => vlm,
            Streams::Smol(s) => {
                let ns = self.spec.state_tokens;
                let kv = s.prefix_pass(&prefix, &lens, ns, &self.device)?;
                if let Some(tr) = trace {
                    tr.prefix_embeddings = Some(prefix);
                    tr.prefix_kv_layer0 = kv.first().cloned();
                }
                return Ok((kv, lens));
            }
        };
        let max = prefix.dim(1)?;
        // Padding (rows shorter than the longest) repeats the last valid
        // position; it is masked anyway.
        let pos: Vec<Vec<u32>> = lens
            .iter()
            .map(|&l| {
                (0..max)
                    .map(|i| i.min(l.saturating_sub(1)) as u32)
                    .collect()
            })
            .collect();
        let (cos, sin) = self.rope.tables(&pos, &self.device)?;
        let mask = self.prefix_mask(&lens, 0)?;
        let kv = vlm
            .forward(&prefix, &cos, &sin, Past::None, mask.as_ref(), false, None)?
            .kv;
        if let Some(tr) = trace {
            tr.prefix_embeddings = Some(prefix);
            tr.prefix_kv_layer0 = kv.first().cloned();
        }
        Ok((kv, lens))
    }

    /// What every Euler step attends to: the prefix (and pi0's state) K/V
    /// in per-layer buffers, their RoPE tables and mask.
    fn step_context<'a>(
        &'a self,
        rows: &[PreparedRow],
        slot_tokens: &[Vec<Option<Tensor>>],
        trace: Option<&mut Trace>,
    ) -> Result<StepContext<'a>> {
        let h = self.spec.chunk;
        let expert = match &self.streams {
            Streams::Gemma { expert, .. } => expert,
            Streams::Smol(streams) => {
                let (kv, lens) = self.prefix_pass(rows, slot_tokens, trace)?;
                let ctx =
                    streams.context(kv, &lens, h, smolvla::ContextUse::Sampling, &self.device)?;
                return Ok(StepContext::Smol(streams, ctx));
            }
        };
        let (prefix_kv, lens) = self.prefix_pass(rows, slot_tokens, trace)?;
        let ns = self.suffix_states();
        let buffers: Vec<KvBuffer> = prefix_kv
            .iter()
            .map(|p| KvBuffer::new(&[p], ns + h))
            .collect::<Result<_>>()?;
        drop(prefix_kv);
        let states = if ns > 0 {
            Some(StateJoin {
                tokens: self.embed_states(rows)?,
                rope: self
                    .rope
                    .tables(&Self::positions(&lens, ns + h), &self.device)?,
                mask: self.suffix_mask(&lens, ns, h)?,
                later: buffers.iter().map(|buf| buf.keeping(ns)).collect(),
            })
        } else {
            None
        };
        let starts: Vec<usize> = lens.iter().map(|l| l + ns).collect();
        let rope = self
            .rope
            .tables(&Self::positions(&starts, h), &self.device)?;
        let mask = self.prefix_mask(&lens, ns + h)?;
        Ok(StepContext::Gemma {
            expert,
            buffers,
            rope,
            mask,
            states,
        })
    }

    /// Denoised actions `[B, chunk, max_action_dim]` (normalised, padded).
    pub fn sample_actions(
        &self,
        rows: &[PreparedRow],
        trace: Option<&mut Trace>,
    ) -> Result<(Tensor, ModelTiming)> {
        self.sample_actions_rtc(rows, &[], trace)
    }

    /// [`Self::sample_actions`] with real-time chunking: `leftovers[i]`, when
    /// given, steers row `i` towards what is left of its previous chunk
    /// (see [`rtc`](super::rtc)). An empty slice guides no row.
    pub fn sample_actions_rtc(
        &self,
        rows: &[PreparedRow],
        leftovers: &[Option<&Leftover>],
        mut trace: Option<&mut Trace>,
    ) -> Result<(Tensor, ModelTiming)> {
        let mut timing = ModelTiming::default();
        let start = Instant::now();
        let b = rows.len();
        let (h, ap) = (self.spec.chunk, self.spec.action_pad);
        if !leftovers.is_empty() && leftovers.len() != b {
            candle_core::bail!("{} rtc leftovers for a batch of {b} rows", leftovers.len());
        }
        let guidance = Guidance::new(leftovers, h, ap, &self.device)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        for (i, row) in rows.iter().enumerate() {
            if row.noise.len() != h * ap {
                candle_core::bail!(
                    "row {i} noise has {} values, expected {}",
                    row.noise.len(),
                    h * ap
                );
            }
        }
        let slot_tokens = self.encode_slots(rows)?;
        timing.vision_ms = start.elapsed().as_secs_f64() * 1e3;
        let prefix_start = Instant::now();
        let steps = self.step_context(rows, &slot_tokens, trace.as_deref_mut())?;
        timing.prefix_ms = prefix_start.elapsed().as_secs_f64() * 1e3;
        let noise: Vec<f32> = rows.iter().flat_map(|r| r.noise.iter().copied()).collect();
        let mut x = Tensor::from_vec(noise, (b, h, ap), &self.device)?;
        let dt = euler_dt(self.spec.steps) as f64;
        for (i, grid_t) in euler_grid(self.spec.steps).into_iter().enumerate() {
            let t = grid_t as f32;
            let step = Instant::now();
            let (tokens, cond) = self.embed_actions(&x, &vec![t; b])?;
            let hidden = match &steps {
                StepContext::Gemma {
                    expert,
                    buffers,
                    rope,
                    mask,
                    states,
                } => {
                    let first = i == 0;
                    let (input, (cos, sin), mask, past) = match states {
                        Some(join) if first => (
                            Tensor::cat(&[&join.tokens, &tokens], 1)?,
                            &join.rope,
                            Some(&join.mask),
                            buffers,
                        ),
                        Some(join) => (tokens, rope, mask.as_ref(), &join.later),
                        None => (tokens, rope, mask.as_ref(), buffers),
                    };
                    let out = expert.forward(
                        &input,
                        cos,
                        sin,
                        Past::Buffer(past),
                        mask,
                        true,
                        cond.as_ref(),
                    )?;
                    let Some(hidden) = out.hidden else {
                        candle_core::bail!("the expert pass returned no hidden states");
                    };
                    // The action tokens are the last `h` (after the states).
                    let suffix = hidden.dim(1)?;
                    hidden.narrow(1, suffix - h, h)?
                }
                StepContext::Smol(streams, ctx) => streams.denoise(&tokens, ctx)?,
            };
            let mut v = apply(&self.action_out_proj, &hidden)?;
            if let Some(g) = &guidance {
                v = g.steer(&x, &v, grid_t)?;
            }
            x = (x + (&v * dt)?)?;
            if let Some(tr) = trace.as_deref_mut() {
                tr.velocities.push(v);
                tr.conditions.extend(cond);
            }
            timing.denoise_ms.push(step.elapsed().as_secs_f64() * 1e3);
        }
        Ok((x, timing))
    }

    /// pi0's flow-matching loss (LeRobot's training target) for target actions
    /// `[B, chunk, 32]` (normalised, zero-padded), noise and times given:
    /// mean of `(v − (ε − a))²` over the first `action_dim` dims. The suffix
    /// (state tokens, then action tokens) runs as one pass in which state
    /// tokens do not see the actions: the joint forward of LeRobot.
    pub fn flow_loss(
        &self,
        rows: &[PreparedRow],
        actions: &Tensor,
        times: &[f32],
    ) -> Result<Tensor> {
        self.flow_loss_rows(rows, actions, times)?.mean_all()
    }

    /// [`Self::flow_loss`] per row, `[B]` (the trainer reports the loss by
    /// episode step; rows are equally sized, so their mean is the loss).
    pub fn flow_loss_rows(
        &self,
        rows: &[PreparedRow],
        actions: &Tensor,
        times: &[f32],
    ) -> Result<Tensor> {
        let b = rows.len();
        let (h, ap) = (self.spec.chunk, self.spec.action_pad);
        let noise: Vec<f32> = rows.iter().flat_map(|r| r.noise.iter().copied()).collect();
        let eps = Tensor::from_vec(noise, (b, h, ap), &self.device)?;
        let t = Tensor::from_vec(times.to_vec(), (b, 1, 1), &self.device)?;
        let x_t = (eps.broadcast_mul(&t)? + actions.broadcast_mul(&(1.0 - &t)?)?)?;
        let u = (&eps - actions)?;

        let slot_tokens = self.encode_slots(rows)?;
        let (prefix_kv, lens) = self.prefix_pass(rows, &slot_tokens, None)?;
        let expert = match &self.streams {
            Streams::Gemma { expert, .. } => expert,
            Streams::Smol(streams) => {
                // The state tokens end the prefix; the expert sees only the
                // action tokens, as in one of the Euler steps.
                let ctx = streams.context(
                    prefix_kv,
                    &lens,
                    h,
                    smolvla::ContextUse::Training,
                    &self.device,
                )?;
                let (tokens, _) = self.embed_actions(&x_t, times)?;
                let hidden = streams.denoise(&tokens, &ctx)?;
                return self.velocity_loss(&hidden, &u);
            }
        };
        // pi0.5: no state tokens; each row's time conditions the expert.
        let ns = self.suffix_states();
        let (action_tokens, cond) = self.embed_actions(&x_t, times)?;
        let suffix = if ns > 0 {
            Tensor::cat(&[&self.embed_states(rows)?, &action_tokens], 1)?
        } else {
            action_tokens
        };
        let (cos, sin) = self
            .rope
            .tables(&Self::positions(&lens, ns + h), &self.device)?;
        let mask = self.suffix_mask(&lens, ns, h)?;
        let segs = [prefix_kv];
        let out = expert.forward(
            &suffix,
            &cos,
            &sin,
            Past::Segments(&segs),
            Some(&mask),
            true,
            cond.as_ref(),
        )?;
        let Some(hidden) = out.hidden else {
            candle_core::bail!("the expert pass returned no hidden states");
        };
        self.velocity_loss(&hidden.narrow(1, ns, h)?, &u)
    }

    /// Per row, the mean of `(v − u)²` over the chunk and the first
    /// `action_dim` dims, `v` projected from the action tokens' `hidden`.
    fn velocity_loss(&self, hidden: &Tensor, u: &Tensor) -> Result<Tensor> {
        let v = apply(&self.action_out_proj, hidden)?;
        let ad = self.spec.action_dim;
        let err = (v - u)?.narrow(D::Minus1, 0, ad)?;
        err.sqr()?.mean((1, 2))?.to_dtype(DType::F32)
    }
}
