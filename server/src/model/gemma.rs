//! A Gemma decoder whose layers expose their halves, so two weight sets (the
//! VLM and the action expert) can share one attention per layer (each
//! stream's Q/K/V concatenated, as LeRobot's joint forward does), and whose
//! K/V per layer are ours to cache.
//!
//! Because prefix tokens never attend to the suffix, the joint forward of
//! pi0 splits exactly into passes: the VLM over the prefix (its K/V
//! cached), then the expert over later tokens attending to the cached K/V
//! plus their own. [`Stream::forward`] is one such pass.

use super::config::GemmaDims;
use super::layers::{apply, attention, gated, rms_norm, rope, Dense, Gate, Kernels, Rows};
use super::weights::{Weights, WeightsError};
use candle_core::{Result, Tensor};

const RMS_EPS: f32 = 1e-6;

/// A Gemma RMSNorm: a learned scale (pi0, the pi0.5 VLM), or pi0.5's
/// adaRMS, whose scale, shift and residual gate come from a dense layer of
/// the time conditioning (LeRobot `PiGemmaRMSNorm` with `cond_dim`).
enum Norm {
    /// `1 + weight`.
    Scale(Tensor),
    /// `dense: cond [B, w] → [B, 3w]` = (scale, shift, gate); `ones` is the
    /// unit scale the plain RMS kernel is given.
    Ada { dense: Dense, ones: Tensor },
}

/// A norm's output and the gate its residual is multiplied by (adaRMS).
struct Normed {
    y: Tensor,
    gate: Option<Tensor>,
}

impl Norm {
    fn load(
        w: &Weights,
        name: &str,
        adaptive: bool,
        kernels: Kernels,
    ) -> std::result::Result<Self, WeightsError> {
        if !adaptive {
            let t = w.get(&format!("{name}.weight"))?;
            let scale = (t + 1.0).map_err(|source| WeightsError::Candle {
                name: name.to_string(),
                source,
            })?;
            return Ok(Self::Scale(scale));
        }
        let dense = Dense::load(w, &format!("{name}.dense"), true, kernels, Rows::Few)?;
        let ones = dense
            .dims()
            .and_then(|(_, width)| Tensor::ones(width, dense.dtype(), dense.device()))
            .map_err(|source| WeightsError::Candle {
                name: name.to_string(),
                source,
            })?;
        Ok(Self::Ada { dense, ones })
    }

    /// `x [B, T, w]`; `cond [B, w]` is required by an adaptive norm.
    fn forward(&self, x: &Tensor, cond: Option<&Tensor>, k: Kernels) -> Result<Normed> {
        match self {
            Self::Scale(scale) => Ok(Normed {
                y: rms_norm(x, scale, RMS_EPS, k)?,
                gate: None,
            }),
            Self::Ada { dense, ones } => {
                let Some(cond) = cond else {
                    candle_core::bail!("an adaRMS norm needs the time conditioning");
                };
                let m = apply(dense, cond)?.unsqueeze(1)?; // [B, 1, 3w]
                let w = ones.dim(0)?;
                let scale = (m.narrow(2, 0, w)? + 1.0)?;
                let shift = m.narrow(2, w, w)?;
                let gate = m.narrow(2, 2 * w, w)?;
                let y = rms_norm(x, ones, RMS_EPS, k)?
                    .broadcast_mul(&scale)?
                    .broadcast_add(&shift)?;
                Ok(Normed {
                    y,
                    gate: Some(gate),
                })
            }
        }
    }
}

/// `x + y`, or `x + y · gate` after an adaRMS norm (LeRobot `_gated_residual`).
fn residual(x: &Tensor, y: Tensor, gate: Option<&Tensor>) -> Result<Tensor> {
    match gate {
        Some(g) => x + y.broadcast_mul(g)?,
        None => x + y,
    }
}

struct Layer {
    input_norm: Norm,
    q: Dense,
    k: Dense,
    v: Dense,
    o: Dense,
    post_norm: Norm,
    gate: Dense,
    up: Dense,
    down: Dense,
}

/// One weight set (VLM or expert) over all layers.
pub struct Stream {
    layers: Vec<Layer>,
    final_norm: Norm,
    dims: GemmaDims,
    kernels: Kernels,
}

/// One layer's keys and values after RoPE: `[B, KV, T, D]` each.
#[derive(Debug, Clone)]
pub struct LayerKv {
    /// Keys `[B, KV, T, D]`, rotated.
    pub k: Tensor,
    /// Values `[B, KV, T, D]`.
    pub v: Tensor,
}

/// Per-layer K/V of tokens already processed, attended to by later passes.
/// Either segments concatenated per call (training: differentiable) or a
/// buffer preallocated once per request whose tail each denoising step
/// overwrites (inference: no per-step copy of the prefix).
pub enum Past<'a> {
    /// Nothing earlier: the pass attends only to itself.
    None,
    /// Earlier segments, each one [`LayerKv`] per layer, concatenated along
    /// time in this call.
    Segments(&'a [Vec<LayerKv>]),
    /// Per layer, a preallocated buffer whose tail this pass fills.
    Buffer(&'a [KvBuffer]),
}

/// `[B, KV, prefix + tail, D]` keys and values with the prefix filled in.
pub struct KvBuffer {
    k: Tensor,
    v: Tensor,
    prefix: usize,
}

impl KvBuffer {
    /// Copies the given segments into a buffer with `tail` free positions.
    pub fn new(segments: &[&LayerKv], tail: usize) -> Result<Self> {
        let ks: Vec<&Tensor> = segments.iter().map(|s| &s.k).collect();
        let vs: Vec<&Tensor> = segments.iter().map(|s| &s.v).collect();
        let k = Tensor::cat(&ks, 2)?;
        let v = Tensor::cat(&vs, 2)?;
        let prefix = k.dim(2)?;
        let pad = |t: &Tensor| -> Result<Tensor> { t.pad_with_zeros(2, 0, tail)?.contiguous() };
        Ok(Self {
            k: pad(&k)?,
            v: pad(&v)?,
            prefix,
        })
    }

    /// The same storage with its fill point `n` positions later, so that what
    /// a first pass wrote there stays for every later pass.
    pub(crate) fn keeping(&self, n: usize) -> Self {
        Self {
            k: self.k.clone(),
            v: self.v.clone(),
            prefix: self.prefix + n,
        }
    }

    /// Writes this step's K/V after the prefix and returns the full tensors.
    pub(crate) fn fill(&self, kv: &LayerKv) -> Result<(Tensor, Tensor)> {
        self.k.slice_set(&kv.k.contiguous()?, 2, self.prefix)?;
        self.v.slice_set(&kv.v.contiguous()?, 2, self.prefix)?;
        Ok((self.k.clone(), self.v.clone()))
    }
}

/// What a pass returns: the last layer's hidden states (after the stream's
/// final norm) unless skipped, and the pass's own K/V per layer.
pub struct PassOutput {
    /// `[B, T, width]` after the final norm; `None` when the pass was asked to skip it.
    pub hidden: Option<Tensor>,
    /// This pass's own keys and values, one entry per layer.
    pub kv: Vec<LayerKv>,
}

impl Stream {
    /// The stream under `prefix` in `w` (e.g. [`LANGUAGE`](super::weights::LANGUAGE)),
    /// with plain RMSNorms, for products of many rows (the VLM's prefix);
    /// fails when one of its tensors is missing.
    pub fn new(
        w: &Weights,
        prefix: &str,
        dims: GemmaDims,
        kernels: Kernels,
    ) -> std::result::Result<Self, WeightsError> {
        Self::with_norms(w, prefix, dims, kernels, false, Rows::Many)
    }

    /// A stream whose norms are adaRMS when `adaptive` (the pi0.5 expert),
    /// its weights laid out for products of `rows`.
    pub fn with_norms(
        w: &Weights,
        prefix: &str,
        dims: GemmaDims,
        kernels: Kernels,
        adaptive: bool,
        rows: Rows,
    ) -> std::result::Result<Self, WeightsError> {
        let lin = |name: String| Dense::load(w, &name, false, kernels, rows);
        let norm = |name: String| Norm::load(w, &name, adaptive, kernels);
        let mut layers = Vec::with_capacity(dims.depth);
        for i in 0..dims.depth {
            let l = format!("{prefix}.layers.{i}");
            layers.push(Layer {
                input_norm: norm(format!("{l}.input_layernorm"))?,
                q: lin(format!("{l}.self_attn.q_proj"))?,
                k: lin(format!("{l}.self_attn.k_proj"))?,
                v: lin(format!("{l}.self_attn.v_proj"))?,
                o: lin(format!("{l}.self_attn.o_proj"))?,
                post_norm: norm(format!("{l}.post_attention_layernorm"))?,
                gate: lin(format!("{l}.mlp.gate_proj"))?,
                up: lin(format!("{l}.mlp.up_proj"))?,
                down: lin(format!("{l}.mlp.down_proj"))?,
            });
        }
        Ok(Self {
            layers,
            final_norm: norm(format!("{prefix}.norm"))?,
            dims,
            kernels,
        })
    }

    /// The stream's geometry.
    pub fn dims(&self) -> &GemmaDims {
        &self.dims
    }

    /// One pass over `x [B, T, width]` at RoPE tables `cos`/`sin`
    /// `[B, T, head_dim/2]`, attending to `past` then to itself, with an
    /// optional additive mask over all keys (`[B|1, 1, T|1, past + T]`).
    /// With `need_hidden = false` the last layer stops after its K/V (its
    /// outputs are unused when only the cache matters). `cond [B, width]`
    /// conditions adaRMS norms (pi0.5's expert; `None` elsewhere).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        past: Past<'_>,
        mask: Option<&Tensor>,
        need_hidden: bool,
        cond: Option<&Tensor>,
    ) -> Result<PassOutput> {
        let (b, t, _) = x.dims3()?;
        let d = &self.dims;
        let k = self.kernels;
        let scale = (d.head_dim as f64).powf(-0.5);
        let mut x = x.clone();
        let mut kv = Vec::with_capacity(self.layers.len());
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let Normed { y: h, gate } = layer.input_norm.forward(&x, cond, k)?;
            let heads = |lin: &Dense, n: usize| -> Result<Tensor> {
                apply(lin, &h)?
                    .reshape((b, t, n, d.head_dim))?
                    .transpose(1, 2)
            };
            let q = rope(&heads(&layer.q, d.num_heads)?, cos, sin, k)?;
            let own = LayerKv {
                k: rope(&heads(&layer.k, d.num_kv_heads)?, cos, sin, k)?,
                v: heads(&layer.v, d.num_kv_heads)?.contiguous()?,
            };
            let (keys, values) = match past {
                Past::None => (own.k.clone(), own.v.clone()),
                Past::Segments(segs) => {
                    let mut ks: Vec<&Tensor> = segs.iter().map(|s| &s[i].k).collect();
                    let mut vs: Vec<&Tensor> = segs.iter().map(|s| &s[i].v).collect();
                    ks.push(&own.k);
                    vs.push(&own.v);
                    (Tensor::cat(&ks, 2)?, Tensor::cat(&vs, 2)?)
                }
                Past::Buffer(bufs) => bufs[i].fill(&own)?,
            };
            kv.push(own);
            if i == last && !need_hidden {
                return Ok(PassOutput { hidden: None, kv });
            }
            let att = attention(&q, &keys, &values, mask, scale, k)?;
            x = residual(&x, apply(&layer.o, &att)?, gate.as_ref())?;
            let Normed { y: h, gate } = layer.post_norm.forward(&x, cond, k)?;
            let mlp = apply(
                &layer.down,
                &gated(
                    &apply(&layer.gate, &h)?,
                    &apply(&layer.up, &h)?,
                    Gate::GeluTanh,
                    k,
                )?,
            )?;
            x = residual(&x, mlp, gate.as_ref())?;
        }
        let hidden = self.final_norm.forward(&x, cond, k)?.y;
        Ok(PassOutput {
            hidden: Some(hidden),
            kv,
        })
    }
}

/// RoPE frequencies computed as transformers' Gemma rotary embedding does,
/// in float32: `inv_freq_i = 1 / base^(2i / D)`, `θ = pos · inv_freq_i`;
/// or as SmolVLA's own `apply_rope` does: `θ = pos / base^((2/D)·i)`.
///
/// Every request asks for the same positions again (the prefix from 0, the
/// suffix after it), so inference keeps the tables of the first positions
/// ([`Rope::for_kernels`]). Computed per request, a `small` call's 611
/// positions × 128 frequencies took ≈ 1.9 ms of cos and sin.
#[derive(Debug, Clone)]
pub struct Rope {
    inv_freq: Vec<f32>,
    /// `inv_freq` holds timescales to divide by (SmolVLA).
    divide: bool,
    /// `cos`, `sin` of the cached positions, `[position, D/2]`.
    cos: Vec<f32>,
    sin: Vec<f32>,
}

/// Positions whose tables inference keeps: pi0's prefix with seven 224 px
/// cameras and 48 prompt tokens, plus its suffix. Later ones are computed.
const CACHED_POSITIONS: usize = 2048;

impl Rope {
    /// Gemma's (transformers') frequencies for `head_dim`-wide heads and base `base`.
    pub fn new(head_dim: usize, base: f32) -> Self {
        let inv_freq = (0..head_dim / 2)
            .map(|i| 1.0f32 / base.powf((2 * i) as f32 / head_dim as f32))
            .collect();
        Self::uncached(inv_freq, false)
    }

    /// SmolVLA's RoPE (its own `apply_rope`, not SmolLM2's rotary embedding).
    pub fn smolvla(head_dim: usize, max_wavelength: f32) -> Self {
        let exponent = (2.0 / head_dim as f64) as f32;
        let timescales = (0..head_dim / 2)
            .map(|i| max_wavelength.powf(exponent * i as f32))
            .collect();
        Self::uncached(timescales, true)
    }

    fn uncached(inv_freq: Vec<f32>, divide: bool) -> Self {
        Self {
            inv_freq,
            divide,
            cos: Vec::new(),
            sin: Vec::new(),
        }
    }

    /// The same frequencies, for a model run with `kernels`: inference asks
    /// for the same positions on every request and keeps their tables;
    /// training builds its model anew every step and keeps none.
    pub fn for_kernels(self, kernels: Kernels) -> Self {
        match kernels {
            Kernels::Fast => self.with_cache(CACHED_POSITIONS),
            Kernels::Autograd => self,
        }
    }

    /// The same frequencies with the tables of positions `0..positions`
    /// computed now (the values [`Self::tables`] would compute).
    fn with_cache(mut self, positions: usize) -> Self {
        let n = positions * self.inv_freq.len();
        let (mut cos, mut sin) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for p in 0..positions as u32 {
            self.push_angles(p, &mut cos, &mut sin);
        }
        (self.cos, self.sin) = (cos, sin);
        self
    }

    /// Appends `cos` and `sin` of position `p`'s angles.
    fn push_angles(&self, p: u32, cos: &mut Vec<f32>, sin: &mut Vec<f32>) {
        for &f in &self.inv_freq {
            // The product rounds to f32 as torch's does; cos/sin of
            // that f32 angle are then correctly rounded via f64.
            let theta = if self.divide {
                (p as f32 / f) as f64
            } else {
                (p as f32 * f) as f64
            };
            cos.push(theta.cos() as f32);
            sin.push(theta.sin() as f32);
        }
    }

    /// `cos`, `sin` `[B, T, D/2]` for per-row positions.
    pub fn tables(
        &self,
        positions: &[Vec<u32>],
        device: &candle_core::Device,
    ) -> Result<(Tensor, Tensor)> {
        let b = positions.len();
        let t = positions.first().map_or(0, |p| p.len());
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(b * t * half);
        let mut sin = Vec::with_capacity(b * t * half);
        for row in positions {
            for &p in row {
                let at = p as usize * half;
                match (self.cos.get(at..at + half), self.sin.get(at..at + half)) {
                    (Some(c), Some(s)) => {
                        cos.extend_from_slice(c);
                        sin.extend_from_slice(s);
                    }
                    _ => self.push_angles(p, &mut cos, &mut sin),
                }
            }
        }
        Ok((
            Tensor::from_vec(cos, (b, t, half), device)?,
            Tensor::from_vec(sin, (b, t, half), device)?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Tables read from the cache are bit for bit the computed ones, on
    /// both sides of its end and for both kinds of frequencies.
    #[test]
    fn cached_rope_tables_are_the_computed_ones() {
        let positions = vec![vec![0, 3, 7, 8, 12], vec![5, 5, 5, 9, 1]];
        for rope in [Rope::new(32, 10_000.0), Rope::smolvla(32, 10_000.0)] {
            let cached = rope.clone().with_cache(8);
            let (cos, sin) = rope.tables(&positions, &Device::Cpu).unwrap();
            let (cached_cos, cached_sin) = cached.tables(&positions, &Device::Cpu).unwrap();
            let bits = |t: &Tensor| -> Vec<u32> {
                t.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .into_iter()
                    .map(f32::to_bits)
                    .collect()
            };
            assert_eq!(bits(&cos), bits(&cached_cos));
            assert_eq!(bits(&sin), bits(&cached_sin));
        }
    }
}
