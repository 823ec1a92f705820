//! SmolVLA as LeRobot 0.6.1 implements it (`policies/smolvla`): SmolVLM2's
//! vision tower and connector, its first `num_vlm_layers` SmolLM2 decoder
//! layers over [images, language, state], and an expert whose layers
//! either attend jointly to the prefix K/V and the (causal) action tokens,
//! or cross-attend to the prefix K/V passed through their own k/v
//! projections.
//!
//! Inference per request: one VLM pass over the prefix (its K/V cached;
//! the cross-attention layers' projected K/V computed once here, not at
//! every step as LeRobot does — same numbers), then one expert pass per
//! Euler step. The vision tower, the embeddings, the action heads and the
//! Euler loop are [`Pi0Model`](super::Pi0Model)'s.

pub mod config;
mod llama;

pub use config::{SmolDims, VlmConfig, SMOLVLM2_500M, VLM_CONFIG_FILE};

use super::config::{HistoryConfig, ModelDims};
use super::gemma::{KvBuffer, LayerKv, Rope};
use super::layers::{attention, key_padding_mask, rope, Kernels, Rows, MASK_VALUE};
use super::weights::{patch_channels, ParamSpec, Weights, WeightsError, STATE_OFFSET_EMBEDDING};
use candle_core::{Device, Result, Tensor};
use llama::Decoder;

/// Parameter prefix of SmolVLM2's vision tower.
pub const VISION: &str = "vlm_with_expert.vlm.model.vision_model";
/// Parameter prefix of the connector's linear projection (after the pixel shuffle).
pub const CONNECTOR: &str = "vlm_with_expert.vlm.model.connector.modality_projection.proj";
/// Parameter prefix of the VLM's SmolLM2 decoder.
pub const TEXT: &str = "vlm_with_expert.vlm.model.text_model";
/// Parameter prefix of the action expert.
pub const EXPERT: &str = "vlm_with_expert.lm_expert";
/// The VLM's token embedding table.
pub const EMBED_TOKENS: &str = "vlm_with_expert.vlm.model.text_model.embed_tokens.weight";
/// In LeRobot's state dict, never read (the VLM only fills the cache).
pub const LM_HEAD: &str = "vlm_with_expert.vlm.lm_head.weight";
/// SmolVLA's `apply_rope` wavelength (not SmolLM2's `rope_theta`).
const ROPE_WAVELENGTH: f32 = 10_000.0;

/// Every parameter SmolVLA reads, by its LeRobot name (without `model.`)
/// and shape, plus the history extensions the config enables.
pub fn manifest(
    dims: &ModelDims,
    smol: &SmolDims,
    history: &HistoryConfig,
    state_tokens: usize,
    (state_pad, action_pad): (usize, usize),
) -> Vec<ParamSpec> {
    let mut out = Vec::new();
    let mut push = |name: String, shape: &[usize]| {
        out.push(ParamSpec {
            name,
            shape: shape.to_vec(),
        })
    };
    let v = &dims.vision;
    let (h, f, p) = (v.hidden_size, v.intermediate_size, v.patch_size);
    push(
        format!("{VISION}.embeddings.patch_embedding.weight"),
        &[h, patch_channels(history), p, p],
    );
    push(format!("{VISION}.embeddings.patch_embedding.bias"), &[h]);
    let grid = smol.vision_image_size / p;
    push(
        format!("{VISION}.embeddings.position_embedding.weight"),
        &[grid * grid, h],
    );
    for i in 0..v.num_hidden_layers {
        let l = format!("{VISION}.encoder.layers.{i}");
        for n in ["layer_norm1", "layer_norm2"] {
            push(format!("{l}.{n}.weight"), &[h]);
            push(format!("{l}.{n}.bias"), &[h]);
        }
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            push(format!("{l}.self_attn.{n}.weight"), &[h, h]);
            push(format!("{l}.self_attn.{n}.bias"), &[h]);
        }
        push(format!("{l}.mlp.fc1.weight"), &[f, h]);
        push(format!("{l}.mlp.fc1.bias"), &[f]);
        push(format!("{l}.mlp.fc2.weight"), &[h, f]);
        push(format!("{l}.mlp.fc2.bias"), &[h]);
    }
    push(format!("{VISION}.post_layernorm.weight"), &[h]);
    push(format!("{VISION}.post_layernorm.bias"), &[h]);
    let s = smol.scale_factor;
    push(format!("{CONNECTOR}.weight"), &[dims.vlm.width, h * s * s]);
    push(EMBED_TOKENS.to_string(), &[dims.vocab_size, dims.vlm.width]);
    let vlm_kv = dims.vlm.num_kv_heads * dims.vlm.head_dim;
    for (prefix, g, expert) in [(TEXT, &dims.vlm, false), (EXPERT, &dims.expert, true)] {
        let w = g.width;
        let (q, kv) = (g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim);
        for i in 0..g.depth {
            let l = format!("{prefix}.layers.{i}");
            push(format!("{l}.input_layernorm.weight"), &[w]);
            push(format!("{l}.post_attention_layernorm.weight"), &[w]);
            // Cross-attention layers project the prefix's K/V, not hidden states.
            let kv_in = if expert && !smol.is_self_attn(i) {
                vlm_kv
            } else {
                w
            };
            push(format!("{l}.self_attn.q_proj.weight"), &[q, w]);
            push(format!("{l}.self_attn.k_proj.weight"), &[kv, kv_in]);
            push(format!("{l}.self_attn.v_proj.weight"), &[kv, kv_in]);
            push(format!("{l}.self_attn.o_proj.weight"), &[w, q]);
            push(format!("{l}.mlp.gate_proj.weight"), &[g.mlp_dim, w]);
            push(format!("{l}.mlp.up_proj.weight"), &[g.mlp_dim, w]);
            push(format!("{l}.mlp.down_proj.weight"), &[w, g.mlp_dim]);
        }
        push(format!("{prefix}.norm.weight"), &[w]);
    }
    let (wv, we) = (dims.vlm.width, dims.expert.width);
    for (name, o, i) in [
        ("state_proj", wv, state_pad),
        ("action_in_proj", we, action_pad),
        ("action_time_mlp_in", we, 2 * we),
        ("action_time_mlp_out", we, we),
        ("action_out_proj", action_pad, we),
    ] {
        push(format!("{name}.weight"), &[o, i]);
        push(format!("{name}.bias"), &[o]);
    }
    if history.state_history {
        push(STATE_OFFSET_EMBEDDING.to_string(), &[state_tokens, wv]);
    }
    out
}

/// What an expert layer attends to during denoising.
enum Attend {
    /// The prefix K/V with this step's own K/V written after them.
    Joint(KvBuffer),
    /// The same, joined by concatenation: one pass that gradients flow
    /// through (a buffer is written in place, which autograd does not see).
    JointCat(LayerKv),
    /// The prefix K/V through the layer's own k/v projections (fixed for
    /// the request).
    Cross(LayerKv),
}

/// How a [`Context`] holds the self-attention layers' prefix K/V.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContextUse {
    /// Ten Euler steps read it: buffers with room for the action tokens.
    Sampling,
    /// One training pass: concatenation, so the loss reaches the prefix.
    Training,
}

/// Everything the Euler steps of one request attend to.
pub struct Context {
    /// Per VLM layer that has an expert layer beside it: that expert
    /// layer's index and what it attends to (beside the others the action
    /// tokens pass through unchanged).
    attend: Vec<(usize, Attend)>,
    /// RoPE tables at `len_b + j` (joint layers) and `j` (cross layers).
    joint_rope: (Tensor, Tensor),
    cross_rope: (Tensor, Tensor),
    /// `[B, 1, H, Lmax + H]`: valid prefix keys, causal action keys.
    joint_mask: Tensor,
    /// `[B, 1, 1, Lmax]` when prefix lengths differ.
    cross_mask: Option<Tensor>,
}

/// The VLM's kept layers and the expert.
pub struct Streams {
    vlm: Decoder,
    expert: Decoder,
    smol: SmolDims,
    rope: Rope,
    kernels: Kernels,
}

impl Streams {
    /// The kept VLM layers and the expert from `w`; fails when a tensor is missing.
    pub fn new(
        w: &Weights,
        dims: &ModelDims,
        smol: SmolDims,
        kernels: Kernels,
    ) -> std::result::Result<Self, WeightsError> {
        Ok(Self {
            vlm: Decoder::new(w, TEXT, dims.vlm, smol.rms_eps, kernels, Rows::Many)?,
            expert: Decoder::new(w, EXPERT, dims.expert, smol.rms_eps, kernels, Rows::Few)?,
            rope: Rope::smolvla(dims.vlm.head_dim, ROPE_WAVELENGTH).for_kernels(kernels),
            smol,
            kernels,
        })
    }

    fn scale(&self) -> f64 {
        (self.vlm.dims.head_dim as f64).powf(-0.5)
    }

    /// The VLM pass over `prefix [B, Lmax, w]`, whose row `b` holds `lens[b]`
    /// valid tokens of which the last `states` are state tokens: those see
    /// everything valid, the others every valid token but the states.
    /// Returns per-layer post-RoPE K/V `[B, KV, Lmax, D]`.
    pub fn prefix_pass(
        &self,
        prefix: &Tensor,
        lens: &[usize],
        states: usize,
        device: &Device,
    ) -> Result<Vec<LayerKv>> {
        let (b, max, _) = prefix.dims3()?;
        let pos: Vec<Vec<u32>> = lens
            .iter()
            .map(|&l| {
                (0..max)
                    .map(|i| i.min(l.saturating_sub(1)) as u32)
                    .collect()
            })
            .collect();
        let (cos, sin) = self.rope.tables(&pos, device)?;
        let mut m = vec![0f32; b * max * max];
        for (r, &l) in lens.iter().enumerate() {
            let context = l.saturating_sub(states);
            for q in 0..max {
                for k in 0..max {
                    let ok = k < l && (k < context || q >= context);
                    if !ok {
                        m[(r * max + q) * max + k] = MASK_VALUE;
                    }
                }
            }
        }
        let mask = Tensor::from_vec(m, (b, 1, max, max), device)?;
        let k = self.kernels;
        let last = self.vlm.layers.len() - 1;
        let mut x = prefix.clone();
        let mut kv = Vec::with_capacity(self.vlm.layers.len());
        for i in 0..=last {
            let h = self.vlm.input_norm(i, &x)?;
            let q = rope(&self.vlm.queries(i, &h)?, &cos, &sin, k)?;
            let own = LayerKv {
                k: rope(&self.vlm.keys(i, &h)?, &cos, &sin, k)?,
                v: self.vlm.values(i, &h)?.contiguous()?,
            };
            if i < last {
                let att = attention(&q, &own.k, &own.v, Some(&mask), self.scale(), k)?;
                x = self.vlm.finish(i, &x, &att)?;
            }
            kv.push(own);
        }
        Ok(kv)
    }

    /// The cache the Euler steps read, for `tail` action tokens.
    pub fn context(
        &self,
        prefix_kv: Vec<LayerKv>,
        lens: &[usize],
        tail: usize,
        usage: ContextUse,
        device: &Device,
    ) -> Result<Context> {
        let max = lens.iter().copied().max().unwrap_or(0);
        let b = lens.len();
        let mut attend = Vec::with_capacity(prefix_kv.len());
        for (i, kv) in prefix_kv.into_iter().enumerate() {
            let Some(e) = self.smol.expert_layer(i) else {
                continue;
            };
            attend.push((
                e,
                if self.smol.is_self_attn(i) {
                    match usage {
                        ContextUse::Sampling => Attend::Joint(KvBuffer::new(&[&kv], tail)?),
                        ContextUse::Training => Attend::JointCat(kv),
                    }
                } else {
                    // [B, KV, L, D] → [B, L, KV·D], the layout LeRobot projects.
                    let flat = |t: &Tensor| -> Result<Tensor> {
                        t.transpose(1, 2)?.contiguous()?.reshape((b, max, ()))
                    };
                    Attend::Cross(LayerKv {
                        k: self.expert.keys(e, &flat(&kv.k)?)?.contiguous()?,
                        v: self.expert.values(e, &flat(&kv.v)?)?.contiguous()?,
                    })
                },
            ));
        }
        let joint_pos: Vec<Vec<u32>> = lens
            .iter()
            .map(|&l| (0..tail).map(|j| (l + j) as u32).collect())
            .collect();
        let cross_pos: Vec<Vec<u32>> = vec![(0..tail as u32).collect(); b];
        let mut m = vec![0f32; b * tail * (max + tail)];
        for (r, &l) in lens.iter().enumerate() {
            for q in 0..tail {
                for k in 0..max + tail {
                    let ok = if k < max { k < l } else { k - max <= q };
                    if !ok {
                        m[(r * tail + q) * (max + tail) + k] = MASK_VALUE;
                    }
                }
            }
        }
        let cross_mask = if lens.iter().all(|&l| l == max) {
            None
        } else {
            let valid: Vec<Vec<bool>> = lens
                .iter()
                .map(|&l| (0..max).map(|j| j < l).collect())
                .collect();
            Some(key_padding_mask(&valid, device)?)
        };
        Ok(Context {
            attend,
            joint_rope: self.rope.tables(&joint_pos, device)?,
            cross_rope: self.rope.tables(&cross_pos, device)?,
            joint_mask: Tensor::from_vec(m, (b, 1, tail, max + tail), device)?,
            cross_mask,
        })
    }

    /// One expert pass over action tokens `x [B, H, we]`: its final hidden
    /// states.
    pub fn denoise(&self, x: &Tensor, ctx: &Context) -> Result<Tensor> {
        let k = self.kernels;
        let mut x = x.clone();
        for &(i, ref attend) in &ctx.attend {
            let h = self.expert.input_norm(i, &x)?;
            let q = self.expert.queries(i, &h)?;
            let att = match attend {
                Attend::Joint(buf) => {
                    let (cos, sin) = &ctx.joint_rope;
                    let own = LayerKv {
                        k: rope(&self.expert.keys(i, &h)?, cos, sin, k)?,
                        v: self.expert.values(i, &h)?,
                    };
                    let (keys, values) = buf.fill(&own)?;
                    let q = rope(&q, cos, sin, k)?;
                    attention(&q, &keys, &values, Some(&ctx.joint_mask), self.scale(), k)?
                }
                Attend::JointCat(prefix) => {
                    let (cos, sin) = &ctx.joint_rope;
                    let own_k = rope(&self.expert.keys(i, &h)?, cos, sin, k)?;
                    let keys = Tensor::cat(&[&prefix.k, &own_k], 2)?;
                    let values = Tensor::cat(&[&prefix.v, &self.expert.values(i, &h)?], 2)?;
                    let q = rope(&q, cos, sin, k)?;
                    attention(&q, &keys, &values, Some(&ctx.joint_mask), self.scale(), k)?
                }
                Attend::Cross(kv) => {
                    let (cos, sin) = &ctx.cross_rope;
                    let q = rope(&q, cos, sin, k)?;
                    attention(&q, &kv.k, &kv.v, ctx.cross_mask.as_ref(), self.scale(), k)?
                }
            };
            x = self.expert.finish(i, &x, &att)?;
        }
        self.expert.final_norm(&x)
    }
}
