//! Building blocks shared by the vision tower and the Gemma streams, each in
//! two kernel flavours: candle's fused CPU kernels for inference, and
//! compositions of differentiable primitives for training (candle's fused
//! kernels have no backward pass).

use super::packed::PackedWeight;
use super::weights::{Weights, WeightsError};
use candle_core::{DType, Result, Tensor, D};

pub use super::fused::Gate;

/// Which implementation of norms, softmax and RoPE to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernels {
    /// Fused kernels (inference).
    #[default]
    Fast,
    /// Differentiable compositions (training).
    Autograd,
}

/// The additive mask value LeRobot uses for disallowed attention. Finite on
/// purpose: a fully masked row must not produce NaN.
pub const MASK_VALUE: f32 = -2.381_976_3e38;

/// How a [`Dense`] layer holds its weight. The sums are the same in all
/// but for rounding in the last bits; which is fastest depends on the rows a
/// layer multiplies and on gemm's kernels (`fibvla bench kernels --products`
/// measures them on the CPU at hand).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightLayout {
    /// `[out, in]` as checkpoints store it, multiplied through a transposed
    /// view (candle_nn's `Linear`). gemm repacks the weight on every call.
    Stored,
    /// `Wᵀ` laid out once, contiguous `[in, out]`: gemm reads it in place.
    Transposed,
    /// Packed once in panels for [`super::packed`]'s few-row kernel (CPU, f32).
    Packed,
}

/// How many rows a layer multiplies at a time, which decides its layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rows {
    /// Hundreds: the vision tower's patches, the VLM's prefix.
    Many,
    /// Tens, again and again: the action expert's actions and state at each
    /// Euler step.
    Few,
}

impl WeightLayout {
    /// The faster layout for inference on this CPU at `rows`.
    ///
    /// * Few rows: packed wherever the packed kernel runs vector code. At the
    ///   expert's 51 rows gemm repacks a stored weight on every call, which
    ///   costs as much as the product, or reads a transposed one slowly.
    /// * Many rows, where gemm runs its AVX2 kernels: packed too. gemm packs
    ///   both operands on every call; the packed kernel only reads (the
    ///   vision tower ran 9 % faster on `small`, the prefix the same).
    /// * Many rows on gemm's AVX-512 kernels: the transposed layout, which
    ///   they read in place (they repack a stored weight slowly); there the
    ///   packed kernel is no faster. Unless `FIBVLA_MAX_ISA` caps our loops
    ///   at AVX2: then packed, as on an AVX2 machine, so that an AVX-512
    ///   machine runs (and its tests check) that path too.
    pub fn for_inference(rows: Rows) -> Self {
        use fibvla_kernels::Isa;
        let isa = fibvla_kernels::isa();
        let vector = isa != Isa::Baseline;
        let all_avx512 = gemm_runs_avx512() && isa == Isa::Avx512;
        match rows {
            Rows::Few if vector => Self::Packed,
            Rows::Many if vector && !all_avx512 => Self::Packed,
            _ => Self::for_gemm(),
        }
    }

    /// The layout candle's matmul (gemm) multiplies fastest on this CPU.
    pub fn for_gemm() -> Self {
        if gemm_runs_avx512() {
            Self::Transposed
        } else {
            Self::Stored
        }
    }
}

/// What [`gemm_runs_avx512`] says, as logs and benchmarks report it.
pub fn gemm_kernels_name() -> &'static str {
    if gemm_runs_avx512() {
        "avx512"
    } else {
        "avx2 or narrower"
    }
}

/// Whether candle's matmuls run gemm's AVX-512 kernels: built with the
/// `avx512` feature, on a CPU that has AVX-512F. (`FIBVLA_MAX_ISA` caps only
/// our own loops; gemm picks its kernels itself.)
pub fn gemm_runs_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    if cfg!(feature = "avx512") {
        return std::arch::is_x86_feature_detected!("avx512f");
    }
    false
}

/// A linear layer, `x · Wᵀ + b` over the last dimension, from a weight
/// `[out, in]` as checkpoints store it. Inference holds the weight in
/// [`WeightLayout::for_inference`]. Training keeps it as stored: its weights
/// are new every step, and its gradients stay those of the stored layout.
#[derive(Debug, Clone)]
pub struct Dense(DenseWeight);

#[derive(Debug, Clone)]
enum DenseWeight {
    /// Through candle's matmul: `Wᵀ` `[in, out]`, contiguous or a view of the stored `W`.
    Matmul {
        wt: Tensor,
        bias: Option<Tensor>,
    },
    Packed(PackedWeight),
}

impl Dense {
    /// The layer of weight `w [out, in]` and optional bias `b [out]`, for
    /// products of `rows`.
    pub fn new(w: &Tensor, b: Option<Tensor>, kernels: Kernels, rows: Rows) -> Result<Self> {
        let layout = match kernels {
            Kernels::Fast => WeightLayout::for_inference(rows),
            Kernels::Autograd => WeightLayout::Stored,
        };
        Self::with_layout(w, b, layout)
    }

    /// The layer holding its weight in `layout`. A weight the packed kernel
    /// cannot take (not f32 on the CPU) goes through candle's matmul.
    pub fn with_layout(w: &Tensor, b: Option<Tensor>, layout: WeightLayout) -> Result<Self> {
        let packable = w.device().is_cpu() && w.dtype() == DType::F32;
        Ok(Self(match layout {
            WeightLayout::Packed if packable => {
                DenseWeight::Packed(PackedWeight::new(w, b.as_ref())?)
            }
            WeightLayout::Transposed => DenseWeight::Matmul {
                wt: w.t()?.contiguous()?,
                bias: b,
            },
            // The packed kernel is CPU-only: elsewhere, the layout gemm reads best.
            WeightLayout::Packed => return Self::with_layout(w, b, WeightLayout::for_gemm()),
            WeightLayout::Stored => DenseWeight::Matmul {
                wt: w.t()?,
                bias: b,
            },
        }))
    }

    /// The layer `{name}.weight` (and `{name}.bias` when `bias`) of `w`.
    pub fn load(
        w: &Weights,
        name: &str,
        bias: bool,
        kernels: Kernels,
        rows: Rows,
    ) -> std::result::Result<Self, WeightsError> {
        let weight = w.get(&format!("{name}.weight"))?;
        let b = if bias {
            Some(w.get(&format!("{name}.bias"))?)
        } else {
            None
        };
        Self::new(&weight, b, kernels, rows).map_err(|source| WeightsError::Candle {
            name: name.to_string(),
            source,
        })
    }

    /// `x [.., in]` → `[.., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.0 {
            DenseWeight::Matmul { wt, bias } => {
                let y = x.broadcast_matmul(wt)?;
                match bias {
                    Some(b) => y.broadcast_add(b),
                    None => Ok(y),
                }
            }
            DenseWeight::Packed(p) => p.forward(x),
        }
    }

    /// The weight's element type.
    pub fn dtype(&self) -> DType {
        match &self.0 {
            DenseWeight::Matmul { wt, .. } => wt.dtype(),
            DenseWeight::Packed(_) => DType::F32,
        }
    }

    /// The device the weight lives on.
    pub fn device(&self) -> &candle_core::Device {
        static CPU: candle_core::Device = candle_core::Device::Cpu;
        match &self.0 {
            DenseWeight::Matmul { wt, .. } => wt.device(),
            DenseWeight::Packed(_) => &CPU,
        }
    }

    /// The weight's shape as stored, `(out, in)`.
    pub fn dims(&self) -> Result<(usize, usize)> {
        match &self.0 {
            DenseWeight::Matmul { wt, .. } => {
                let (i, o) = wt.dims2()?;
                Ok((o, i))
            }
            DenseWeight::Packed(p) => Ok(p.dims()),
        }
    }
}

/// `x · Wᵀ + b` over the last dimension.
pub fn apply(layer: &Dense, x: &Tensor) -> Result<Tensor> {
    layer.forward(x)
}

/// Gemma's RMSNorm, `x · rsqrt(mean(x²) + eps) · scale`, where `scale` is
/// already `1 + w` (checkpoints store the offset from 1).
pub fn rms_norm(x: &Tensor, scale: &Tensor, eps: f32, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fast => candle_nn::ops::rms_norm(&x.contiguous()?, scale, eps),
        Kernels::Autograd => candle_nn::ops::rms_norm_slow(x, scale, eps),
    }
}

/// LayerNorm over the last dimension with weight `w`, bias `b` and epsilon `eps`.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fast => candle_nn::ops::layer_norm(&x.contiguous()?, w, b, eps),
        Kernels::Autograd => candle_nn::ops::layer_norm_slow(x, w, b, eps),
    }
}

/// Non-interleaved ("rotate half") RoPE on `[B, H, T, D]` with per-row
/// tables `cos`, `sin` of shape `[B, T, D/2]`.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fast => candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin),
        Kernels::Autograd => {
            let half = x.dim(D::Minus1)? / 2;
            let cos = Tensor::cat(&[cos, cos], D::Minus1)?.unsqueeze(1)?;
            let sin = Tensor::cat(&[sin, sin], D::Minus1)?.unsqueeze(1)?;
            let x1 = x.narrow(D::Minus1, 0, half)?;
            let x2 = x.narrow(D::Minus1, half, half)?;
            let rotated = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
            x.broadcast_mul(&cos)? + rotated.broadcast_mul(&sin)?
        }
    }
}

/// Multi-head attention with grouped (multi-query) K/V, never repeating K/V:
/// `q [B, H, Tq, D]`, `k`/`v [B, KV, Tk, D]`, optional additive `mask`
/// broadcastable to `[B, H, Tq, Tk]`. Returns `[B, Tq, H·D]`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    scale: f64,
    kernels: Kernels,
) -> Result<Tensor> {
    let (b, h, tq, d) = q.dims4()?;
    let (_, kv, tk, _) = k.dims4()?;
    let groups = h / kv;
    // Heads of one group share a K/V head: fold them into the query rows.
    let q = q.contiguous()?.reshape((b, kv, groups * tq, d))?;
    let scores = q.matmul(&k.contiguous()?.t()?)?;
    let probs = match kernels {
        Kernels::Fast => super::fused::scaled_softmax(&scores, (b, h, tq), scale as f32, mask)?,
        Kernels::Autograd => {
            let scores = (scores * scale)?;
            let scores = match mask {
                Some(m) => scores.reshape((b, h, tq, tk))?.broadcast_add(m)?.reshape((
                    b,
                    kv,
                    groups * tq,
                    tk,
                ))?,
                None => scores,
            };
            candle_nn::ops::softmax(&scores, D::Minus1)?
        }
    };
    let out = probs.matmul(&v.contiguous()?)?; // [B, KV, G·Tq, D]
    out.reshape((b, h, tq, d))?
        .transpose(1, 2)?
        .reshape((b, tq, h * d))
}

/// Unmasked attention of `heads` heads from and to the projections' own
/// layout: `q [B, Tq, H·D]`, `k`/`v [B, Tk, H·D]` → `[B, Tq, H·D]`. The
/// fast kernels run each head whole on one thread
/// ([`packed_attention`](super::packed_attention)).
pub fn attention_heads(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f64,
    kernels: Kernels,
) -> Result<Tensor> {
    if kernels == Kernels::Fast && super::packed_attention::applies(q) {
        return super::packed_attention::packed_attention(q, k, v, heads, scale as f32);
    }
    let split = |t| split_heads(t, heads);
    attention(&split(q)?, &split(k)?, &split(v)?, None, scale, kernels)
}

/// `[B, T, H·D]` → `[B, H, T, D]`, the view [`attention`] takes.
pub fn split_heads(t: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, width) = t.dims3()?;
    t.reshape((b, n, heads, width / heads))?.transpose(1, 2)
}

/// Additive key-padding mask `[B, 1, 1, S]` from per-row valid flags.
pub fn key_padding_mask(valid: &[Vec<bool>], device: &candle_core::Device) -> Result<Tensor> {
    let b = valid.len();
    let s = valid.first().map_or(0, |r| r.len());
    let data: Vec<f32> = valid
        .iter()
        .flat_map(|row| row.iter().map(|&ok| if ok { 0.0 } else { MASK_VALUE }))
        .collect();
    Tensor::from_vec(data, (b, 1, 1, s), device)
}

/// PyTorch's tanh-approximated GELU.
pub fn gelu(x: &Tensor, k: Kernels) -> Result<Tensor> {
    match k {
        Kernels::Fast => super::fused::gelu_tanh(x),
        Kernels::Autograd => x.gelu(),
    }
}

/// `act(gate) · up`, the gated MLP's activation.
pub fn gated(gate: &Tensor, up: &Tensor, act: Gate, k: Kernels) -> Result<Tensor> {
    match (k, act) {
        (Kernels::Fast, _) => super::fused::gated(gate, up, act),
        (Kernels::Autograd, Gate::GeluTanh) => gate.gelu()? * up,
        (Kernels::Autograd, Gate::Silu) => gate.silu()? * up,
    }
}

/// `x · sigmoid(x)`.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    x.silu()
}

/// Converts a tensor to f32 (checkpoints may mix bf16, f16 and f32).
pub fn to_f32(t: Tensor) -> Result<Tensor> {
    if t.dtype() == DType::F32 {
        Ok(t)
    } else {
        t.to_dtype(DType::F32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(data: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_slice(data, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn rms_norm_uses_one_plus_w_and_both_kernels_agree() {
        let x = t(&[1.0, 2.0, 3.0, 4.0], &[1, 4]);
        let w = t(&[0.0, 0.5, -0.5, 1.0], &[4]);
        let scale = (w + 1.0).unwrap();
        let fast = rms_norm(&x, &scale, 1e-6, Kernels::Fast).unwrap();
        let slow = rms_norm(&x, &scale, 1e-6, Kernels::Autograd).unwrap();
        let rms = ((1.0f32 + 4.0 + 9.0 + 16.0) / 4.0 + 1e-6).sqrt();
        let want = [1.0 / rms, 2.0 * 1.5 / rms, 3.0 * 0.5 / rms, 4.0 * 2.0 / rms];
        for (a, b) in fast
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(want)
        {
            assert!((a - b).abs() < 1e-6);
        }
        let diff = (fast - slow).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
    }

    /// RoPE pairs dimension i with i + D/2 (not interleaved), and both
    /// kernels agree.
    #[test]
    fn rope_is_rotate_half() {
        let d = 4;
        let x = t(&[1.0, 2.0, 3.0, 4.0], &[1, 1, 1, d]);
        let theta = [0.3f32, 0.7];
        let cos = t(&[theta[0].cos(), theta[1].cos()], &[1, 1, 2]);
        let sin = t(&[theta[0].sin(), theta[1].sin()], &[1, 1, 2]);
        let fast = rope(&x, &cos, &sin, Kernels::Fast)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let slow = rope(&x, &cos, &sin, Kernels::Autograd)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // Pair (x0, x2) rotates by θ0, pair (x1, x3) by θ1.
        let want = [
            1.0 * theta[0].cos() - 3.0 * theta[0].sin(),
            2.0 * theta[1].cos() - 4.0 * theta[1].sin(),
            3.0 * theta[0].cos() + 1.0 * theta[0].sin(),
            4.0 * theta[1].cos() + 2.0 * theta[1].sin(),
        ];
        for i in 0..4 {
            assert!((fast[i] - want[i]).abs() < 1e-6, "{fast:?} vs {want:?}");
            assert!((slow[i] - want[i]).abs() < 1e-6);
        }
    }

    /// Grouped attention equals attention with K/V repeated per head.
    #[test]
    fn grouped_attention_matches_repeated_kv() {
        let dev = Device::Cpu;
        let q = Tensor::arange(0f32, 2.0 * 4.0 * 3.0 * 2.0, &dev)
            .unwrap()
            .reshape((2, 4, 3, 2))
            .unwrap()
            .affine(0.05, -0.3)
            .unwrap();
        let k = Tensor::arange(0f32, 2.0 * 5.0 * 2.0, &dev)
            .unwrap()
            .reshape((2, 1, 5, 2))
            .unwrap()
            .affine(-0.07, 0.2)
            .unwrap();
        let v = Tensor::arange(0f32, 2.0 * 5.0 * 2.0, &dev)
            .unwrap()
            .reshape((2, 1, 5, 2))
            .unwrap()
            .affine(0.1, 0.0)
            .unwrap();
        let mask =
            key_padding_mask(&[vec![true; 5], vec![true, true, false, true, false]], &dev).unwrap();
        let grouped = attention(&q, &k, &v, Some(&mask), 0.5, Kernels::Fast).unwrap();
        let kr = k.repeat((1, 4, 1, 1)).unwrap();
        let vr = v.repeat((1, 4, 1, 1)).unwrap();
        let scores = (q.matmul(&kr.t().unwrap()).unwrap() * 0.5)
            .unwrap()
            .broadcast_add(&mask)
            .unwrap();
        let probs = candle_nn::ops::softmax(&scores, D::Minus1).unwrap();
        let naive = probs
            .matmul(&vr)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((2, 3, 8))
            .unwrap();
        let diff = crate::model::parity_tests::max_abs_diff(&grouped, &naive);
        assert!(diff < 1e-6, "{diff}");
    }
}
