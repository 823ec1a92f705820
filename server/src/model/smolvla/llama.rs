//! SmolLM2's decoder layer (transformers' `LlamaDecoderLayer`): RMSNorms
//! that scale by their weight (not `1 + w` as Gemma's), grouped-query
//! attention without biases, a SiLU-gated MLP. SmolVLA runs the VLM's
//! first layers and the expert's layers through it, one half at a time.

use super::super::config::GemmaDims;
use super::super::layers::{apply, gated, rms_norm, Dense, Gate, Kernels, Rows};
use super::super::weights::{Weights, WeightsError};
use candle_core::{Result, Tensor};

pub struct Layer {
    input_norm: Tensor,
    q: Dense,
    k: Dense,
    v: Dense,
    o: Dense,
    post_norm: Tensor,
    gate: Dense,
    up: Dense,
    down: Dense,
}

/// One weight set (the VLM's kept layers, or the expert) and its final norm.
pub struct Decoder {
    pub layers: Vec<Layer>,
    norm: Tensor,
    pub dims: GemmaDims,
    eps: f32,
    kernels: Kernels,
}

impl Decoder {
    pub fn new(
        w: &Weights,
        prefix: &str,
        dims: GemmaDims,
        eps: f32,
        kernels: Kernels,
        rows: Rows,
    ) -> std::result::Result<Self, WeightsError> {
        let lin = |name: String| Dense::load(w, &name, false, kernels, rows);
        let mut layers = Vec::with_capacity(dims.depth);
        for i in 0..dims.depth {
            let l = format!("{prefix}.layers.{i}");
            layers.push(Layer {
                input_norm: w.get(&format!("{l}.input_layernorm.weight"))?,
                q: lin(format!("{l}.self_attn.q_proj"))?,
                k: lin(format!("{l}.self_attn.k_proj"))?,
                v: lin(format!("{l}.self_attn.v_proj"))?,
                o: lin(format!("{l}.self_attn.o_proj"))?,
                post_norm: w.get(&format!("{l}.post_attention_layernorm.weight"))?,
                gate: lin(format!("{l}.mlp.gate_proj"))?,
                up: lin(format!("{l}.mlp.up_proj"))?,
                down: lin(format!("{l}.mlp.down_proj"))?,
            });
        }
        Ok(Self {
            layers,
            norm: w.get(&format!("{prefix}.norm.weight"))?,
            dims,
            eps,
            kernels,
        })
    }

    /// `x [B, T, w]` through layer `i`'s input norm.
    pub fn input_norm(&self, i: usize, x: &Tensor) -> Result<Tensor> {
        rms_norm(x, &self.layers[i].input_norm, self.eps, self.kernels)
    }

    /// `[B, T, in] → [B, n, T, head_dim]` through one of layer `i`'s
    /// projections.
    fn heads(&self, lin: &Dense, h: &Tensor, n: usize) -> Result<Tensor> {
        let (b, t, _) = h.dims3()?;
        apply(lin, h)?
            .reshape((b, t, n, self.dims.head_dim))?
            .transpose(1, 2)
    }

    /// Queries of normed `h`, `[B, H, T, D]` (before RoPE).
    pub fn queries(&self, i: usize, h: &Tensor) -> Result<Tensor> {
        self.heads(&self.layers[i].q, h, self.dims.num_heads)
    }

    /// Keys and values of `h` through layer `i`'s k/v projections,
    /// `[B, KV, T, D]` each (keys before RoPE). In SmolVLA's cross-attention
    /// layers `h` is the prefix's flattened K or V, not hidden states.
    pub fn keys(&self, i: usize, h: &Tensor) -> Result<Tensor> {
        self.heads(&self.layers[i].k, h, self.dims.num_kv_heads)
    }

    pub fn values(&self, i: usize, h: &Tensor) -> Result<Tensor> {
        self.heads(&self.layers[i].v, h, self.dims.num_kv_heads)
    }

    /// The rest of layer `i` after attention: output projection, residual,
    /// post-attention norm, MLP, residual.
    pub fn finish(&self, i: usize, x: &Tensor, att: &Tensor) -> Result<Tensor> {
        let l = &self.layers[i];
        let x = (x + apply(&l.o, att)?)?;
        let h = rms_norm(&x, &l.post_norm, self.eps, self.kernels)?;
        let act = gated(
            &apply(&l.gate, &h)?,
            &apply(&l.up, &h)?,
            Gate::Silu,
            self.kernels,
        )?;
        let mlp = apply(&l.down, &act)?;
        x + mlp
    }

    pub fn final_norm(&self, x: &Tensor) -> Result<Tensor> {
        rms_norm(x, &self.norm, self.eps, self.kernels)
    }
}
