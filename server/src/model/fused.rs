//! CPU kernels for the element-wise work candle leaves to scalar libm calls:
//! tanh-GELU (alone, and fused with the gate product of Gemma's MLP; SiLU
//! likewise for SmolVLM's) and attention's softmax, with the score scale
//! and the mask folded in. candle's versions call `tanhf` / `expf` once per
//! element, GELU on one thread, and the scale and mask each cost a pass and
//! a tensor; these evaluate `exp` with a branch-free polynomial the compiler
//! vectorises (AVX-512 or AVX2 + FMA when the CPU has them, chosen at run
//! time), and split the work over rayon's pool, the one candle's matmuls use.
//!
//! GELU is computed as `x / (1 + exp(-2u))`, `u = √(2/π)·(x + 0.044715·x³)`,
//! which equals `0.5·x·(1 + tanh u)` exactly in real arithmetic and has no
//! cancellation for negative `x`. The polynomial `exp` is within 2 ulp of
//! the correctly rounded value over its range, so both kernels agree with
//! candle's to ~1e-6 relative (the tests bound it).
//!
//! Only f32 tensors on the CPU take these paths (strided views are made
//! contiguous first); another dtype or a CUDA tensor falls back to candle.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per rayon task: large enough that scheduling is noise, small
/// enough that two threads share a Gemma MLP activation evenly.
const CHUNK: usize = 16 * 1024;

/// `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`, as PyTorch's
/// `gelu(approximate="tanh")`.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if takes_fast_path(x) {
        x.contiguous()?.apply_op1_no_bwd(&GeluTanh)
    } else {
        x.gelu()
    }
}

/// The activation of a gated MLP (`act(gate) · up`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gate {
    /// Gemma's (`gelu_pytorch_tanh`).
    GeluTanh,
    /// Llama's and SmolVLM's (`silu`).
    Silu,
}

/// `act(gate) · up`, one pass and one allocation instead of three.
pub fn gated(gate: &Tensor, up: &Tensor, act: Gate) -> Result<Tensor> {
    if takes_fast_path(gate) && takes_fast_path(up) && gate.shape() == up.shape() {
        gate.contiguous()?
            .apply_op2_no_bwd(&up.contiguous()?, &GatedMul(act))
    } else {
        match act {
            Gate::GeluTanh => gate.gelu()? * up,
            Gate::Silu => gate.silu()? * up,
        }
    }
}

/// `softmax(scale · scores + mask)` over the last dimension, in one pass:
/// attention's scores `[B, H, Tq, Tk]` (any contiguous shape whose leading
/// dimensions flatten to `B·H·Tq` rows), the mask broadcastable to
/// `[B, H, Tq, Tk]`. Element for element the same arithmetic as scaling,
/// adding and then taking the softmax, without two intermediate tensors.
pub fn scaled_softmax(
    scores: &Tensor,
    (b, h, tq): (usize, usize, usize),
    scale: f32,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let scores = scores.contiguous()?;
    let tk = scores.dim(candle_core::D::Minus1)?;
    if scores.elem_count() != b * h * tq * tk {
        candle_core::bail!(
            "scaled softmax: {:?} is not {b}·{h}·{tq} rows",
            scores.shape()
        );
    }
    let broadcast = match mask {
        Some(m) => MaskBroadcast::of(m, (b, h, tq, tk)),
        None => Some(MaskBroadcast::default()),
    };
    match (takes_fast_path(&scores), broadcast, mask) {
        (true, Some(broadcast), None) => scores.apply_op1_no_bwd(&ScaledSoftmax {
            scale,
            rows: (h, tq),
            mask: broadcast,
        }),
        (true, Some(broadcast), Some(m)) if takes_fast_path(m) => scores.apply_op2_no_bwd(
            &m.contiguous()?,
            &ScaledSoftmax {
                scale,
                rows: (h, tq),
                mask: broadcast,
            },
        ),
        _ => {
            let scaled = (scores * scale as f64)?;
            let logits = match mask {
                Some(m) => scaled
                    .reshape((b, h, tq, tk))?
                    .broadcast_add(m)?
                    .reshape(scaled.shape())?,
                None => scaled,
            };
            candle_nn::ops::softmax_last_dim(&logits)
        }
    }
}

/// How a mask `[Bm, Hm, Tqm, Tk]` repeats over `[B, H, Tq, Tk]`: each of
/// its leading dimensions is either full or 1. Zero-sized = no mask.
#[derive(Debug, Clone, Copy, Default)]
struct MaskBroadcast {
    dims: [usize; 3],
}

impl MaskBroadcast {
    fn of(mask: &Tensor, (b, h, tq, tk): (usize, usize, usize, usize)) -> Option<Self> {
        let d = mask.dims();
        let lead: [usize; 3] = match d.len() {
            4 if d[3] == tk => [d[0], d[1], d[2]],
            _ => return None,
        };
        let fits = lead
            .iter()
            .zip([b, h, tq])
            .all(|(&m, full)| m == 1 || m == full);
        fits.then_some(Self { dims: lead })
    }

    /// The mask row that applies to scores row `(bi, hi, qi)`.
    fn row(&self, (bi, hi, qi): (usize, usize, usize)) -> usize {
        let pick = |n: usize, i: usize| if n == 1 { 0 } else { i };
        let [bm, hm, qm] = self.dims;
        (pick(bm, bi) * hm + pick(hm, hi)) * qm + pick(qm, qi)
    }
}

fn takes_fast_path(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

/// The f32 elements a contiguous layout covers.
fn contiguous<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: the input is not contiguous"),
    }
}

struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "fused-gelu-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous(storage, layout, self.name())?;
        let mut dst = vec![0f32; src.len()];
        dst.par_chunks_mut(CHUNK)
            .zip(src.par_chunks(CHUNK))
            .for_each(|(d, s)| fibvla_kernels::gelu(s, d));
        Ok((CpuStorage::F32(dst), layout.shape().clone()))
    }
}

struct GatedMul(Gate);

impl CustomOp2 for GatedMul {
    fn name(&self) -> &'static str {
        match self.0 {
            Gate::GeluTanh => "fused-gelu-tanh-mul",
            Gate::Silu => "fused-silu-mul",
        }
    }

    fn cpu_fwd(
        &self,
        gate: &CpuStorage,
        gate_layout: &Layout,
        up: &CpuStorage,
        up_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = contiguous(gate, gate_layout, self.name())?;
        let u = contiguous(up, up_layout, self.name())?;
        if g.len() != u.len() {
            candle_core::bail!(
                "{}: {} gate vs {} up elements",
                self.name(),
                g.len(),
                u.len()
            );
        }
        let mut dst = vec![0f32; g.len()];
        let kernel = match self.0 {
            Gate::GeluTanh => fibvla_kernels::gelu_mul,
            Gate::Silu => fibvla_kernels::silu_mul,
        };
        dst.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK).zip(u.par_chunks(CHUNK)))
            .for_each(|(d, (g, u))| kernel(g, u, d));
        Ok((CpuStorage::F32(dst), gate_layout.shape().clone()))
    }
}

struct ScaledSoftmax {
    scale: f32,
    /// Heads and query rows per batch row: how a scores row maps to the mask.
    rows: (usize, usize),
    mask: MaskBroadcast,
}

impl ScaledSoftmax {
    fn run(&self, src: &[f32], width: usize, mask: Option<&[f32]>) -> Vec<f32> {
        let mut dst = vec![0f32; src.len()];
        let rows_per_task = (CHUNK / width.max(1)).max(1);
        let (h, tq) = self.rows;
        dst.par_chunks_mut(rows_per_task * width)
            .zip(src.par_chunks(rows_per_task * width))
            .enumerate()
            .for_each(|(task, (d, s))| {
                let rows = d.chunks_exact_mut(width).zip(s.chunks_exact(width));
                for (i, (d, s)) in rows.enumerate() {
                    let r = task * rows_per_task + i;
                    let m = mask.map(|m| {
                        let at = self.mask.row((r / (h * tq), (r / tq) % h, r % tq)) * width;
                        &m[at..at + width]
                    });
                    fibvla_kernels::scaled_softmax_row(s, self.scale, m.unwrap_or(&[]), d);
                }
            });
        dst
    }
}

impl CustomOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "fused-scaled-softmax"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous(storage, layout, CustomOp1::name(self))?;
        let width = layout.shape().dims().last().copied().unwrap_or(1);
        Ok((
            CpuStorage::F32(self.run(src, width, None)),
            layout.shape().clone(),
        ))
    }
}

impl CustomOp2 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "fused-scaled-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        scores: &CpuStorage,
        layout: &Layout,
        mask: &CpuStorage,
        mask_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let src = contiguous(scores, layout, CustomOp2::name(self))?;
        let m = contiguous(mask, mask_layout, CustomOp2::name(self))?;
        let width = layout.shape().dims().last().copied().unwrap_or(1);
        let [bm, hm, qm] = self.mask.dims;
        if m.len() != bm * hm * qm * width {
            candle_core::bail!(
                "scaled softmax: a mask of {} values for {bm}·{hm}·{qm}·{width}",
                m.len()
            );
        }
        Ok((
            CpuStorage::F32(self.run(src, width, Some(m))),
            layout.shape().clone(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use fibvla_kernels::Isa;

    /// `FIBVLA_MAX_ISA`'s names, and a cap never widens what the CPU has.
    #[test]
    fn isa_names_and_the_cap() {
        for isa in [Isa::Baseline, Isa::Avx2Fma, Isa::Avx512] {
            assert_eq!(Isa::from_name(isa.name()), Some(isa));
        }
        assert_eq!(Isa::from_name(" AVX2 "), Some(Isa::Avx2Fma));
        assert_eq!(Isa::from_name("avx512"), Some(Isa::Avx512));
        assert_eq!(Isa::from_name("sse4"), None);
        assert!(fibvla_kernels::isa() <= Isa::detected());
    }

    /// Values from -12 to 12 plus the extremes GELU and softmax meet.
    fn inputs(n: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..n).map(|i| -12.0 + 24.0 * i as f32 / n as f32).collect();
        v.extend([
            0.0, -0.0, 1e-7, -1e-7, 30.0, -30.0, 100.0, -100.0, 1e30, -1e30,
        ]);
        v
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f32 / 200_000.0;
            let (got, want) = (fibvla_kernels::exp(x), x.exp());
            let ulp = (got.to_bits() as i64 - want.to_bits() as i64).abs();
            assert!(ulp <= 2, "exp({x}) = {got}, libm {want}: {ulp} ulp");
        }
        assert_eq!(fibvla_kernels::exp(-1e30), 0.0);
        assert_eq!(fibvla_kernels::exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(fibvla_kernels::exp(1e30), f32::INFINITY);
    }

    /// Against PyTorch's formula in f64: ours is accurate in relative terms
    /// even where `1 + tanh u` cancels (large negative x), which candle's
    /// f32 formula is not, so candle is held to an absolute bound only.
    #[test]
    fn gelu_matches_the_f64_formula_and_candle() {
        let v = inputs(100_003);
        let x = Tensor::from_slice(&v, v.len(), &Device::Cpu).unwrap();
        let ours = gelu_tanh(&x).unwrap().to_vec1::<f32>().unwrap();
        // (0.5·x·(1 + tanh u) without its cancellation, |2u|)
        let exact: Vec<(f32, f64)> = v
            .iter()
            .map(|&x| {
                let x = x as f64;
                let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
                ((x / (1.0 + (-2.0 * u).exp())) as f32, (2.0 * u).abs())
            })
            .collect();
        let candle = x.gelu().unwrap().to_vec1::<f32>().unwrap();
        assert!(ours.iter().all(|y| y.is_finite()));
        for i in 0..v.len() {
            let (o, (e, two_u), c) = (ours[i], exact[i], candle[i]);
            // u's own f32 rounding is amplified by |2u| through exp; where
            // exp(-2u) leaves f32's range both are within 1e-30 of 0.
            let tol = 2e-7 * (2.0 + two_u);
            let rel = ((o - e).abs() / e.abs()) as f64;
            assert!(
                rel < tol || (o - e).abs() < 1e-30,
                "gelu({}) = {o}, exact {e}",
                v[i]
            );
            assert!((o - c).abs() < 1e-6, "gelu({}) = {o}, candle {c}", v[i]);
        }
    }

    #[test]
    fn gated_activations_match_candle() {
        let v = inputs(40_000);
        let g = Tensor::from_slice(&v, (2, v.len() / 2), &Device::Cpu).unwrap();
        let u = (g.sin().unwrap() * 3.0).unwrap();
        for (act, reference) in [
            (Gate::GeluTanh, (g.gelu().unwrap() * &u).unwrap()),
            (Gate::Silu, (g.silu().unwrap() * &u).unwrap()),
        ] {
            let ours = gated(&g, &u, act).unwrap().flatten_all().unwrap();
            let a = ours.to_vec1::<f32>().unwrap();
            let b = reference.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let abs = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(abs < 3e-5, "{act:?}: abs {abs}");
        }
    }

    fn composed(scores: &Tensor, scale: f64, mask: Option<&Tensor>, dims: &[usize]) -> Vec<f32> {
        let scaled = (scores * scale).unwrap();
        let logits = match mask {
            Some(m) => scaled.reshape(dims).unwrap().broadcast_add(m).unwrap(),
            None => scaled,
        };
        let p = candle_nn::ops::softmax_last_dim(&logits).unwrap();
        p.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn scaled_softmax_matches_scale_add_softmax() {
        let (b, h, tq, tk) = (2, 3, 5, 301);
        let v: Vec<f32> = (0..b * h * tq * tk)
            .map(|i| ((i * 7919) % 1000) as f32 / 37.0 - 13.0)
            .collect();
        let scores = Tensor::from_slice(&v, (b, h, tq, tk), &Device::Cpu).unwrap();
        let mask_value = crate::model::layers::MASK_VALUE;
        // Key padding per batch row ([B, 1, 1, Tk]), a causal-like mask per
        // query ([1, 1, Tq, Tk]) and one with every dimension full.
        let padding: Vec<f32> = (0..b * tk)
            .map(|i| {
                if i % tk >= 280 - 100 * (i / tk) {
                    mask_value
                } else {
                    0.0
                }
            })
            .collect();
        let per_query: Vec<f32> = (0..tq * tk)
            .map(|i| {
                if i % tk > 50 * (i / tk) {
                    mask_value
                } else {
                    0.0
                }
            })
            .collect();
        let full: Vec<f32> = (0..b * h * tq * tk)
            .map(|i| ((i % 13) as f32) - 6.0)
            .collect();
        let masks = [
            None,
            Some(Tensor::from_slice(&padding, (b, 1, 1, tk), &Device::Cpu).unwrap()),
            Some(Tensor::from_slice(&per_query, (1, 1, tq, tk), &Device::Cpu).unwrap()),
            Some(Tensor::from_slice(&full, (b, h, tq, tk), &Device::Cpu).unwrap()),
        ];
        // As attention calls it: query heads folded into rows of [B, KV, G·Tq, Tk].
        let folded = scores.reshape((b, 1, h * tq, tk)).unwrap();
        for mask in &masks {
            let ours = scaled_softmax(&folded, (b, h, tq), 0.125, mask.as_ref()).unwrap();
            let ours: Vec<f32> = ours.flatten_all().unwrap().to_vec1().unwrap();
            let theirs = composed(&scores, 0.125, mask.as_ref(), &[b, h, tq, tk]);
            let abs = ours
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                abs < 1e-6,
                "mask {:?}: abs {abs}",
                mask.as_ref().map(|m| m.dims().to_vec())
            );
            assert!(ours
                .iter()
                .zip(&theirs)
                .all(|(a, b)| (*a == 0.0) == (*b == 0.0)));
        }
    }

    #[test]
    fn a_fully_masked_row_is_uniform_not_nan() {
        let mask =
            Tensor::full(crate::model::layers::MASK_VALUE, (1, 1, 1, 7), &Device::Cpu).unwrap();
        let scores = Tensor::zeros((1, 2, 1, 7), DType::F32, &Device::Cpu).unwrap();
        let p = scaled_softmax(&scores, (1, 2, 1), 1.0, Some(&mask)).unwrap();
        let p: Vec<f32> = p.flatten_all().unwrap().to_vec1().unwrap();
        assert!(p.iter().all(|&x| (x - 1.0 / 7.0).abs() < 1e-7), "{p:?}");
    }

    #[test]
    fn strided_views_other_dtypes_and_odd_masks_fall_back() {
        let x = Tensor::arange(0f32, 12.0, &Device::Cpu)
            .unwrap()
            .reshape((3, 4))
            .unwrap();
        let t = x.t().unwrap();
        let a = scaled_softmax(&t.contiguous().unwrap(), (1, 1, 4), 1.0, None).unwrap();
        let b = scaled_softmax(&t, (1, 1, 4), 1.0, None).unwrap();
        let diff = crate::model::parity_tests::max_abs_diff(&a, &b);
        assert!(diff < 1e-6);
        let h = x.to_dtype(DType::F64).unwrap();
        assert_eq!(gelu_tanh(&h).unwrap().dtype(), DType::F64);
        // A 2-D mask is not a [B, H, Tq, Tk] broadcast: candle's path takes it.
        let scores = x.reshape((1, 1, 3, 4)).unwrap();
        let mask = Tensor::zeros((3, 4), DType::F32, &Device::Cpu).unwrap();
        let p = scaled_softmax(&scores, (1, 1, 3), 1.0, Some(&mask)).unwrap();
        assert_eq!(p.dims(), &[1, 1, 3, 4]);
        assert!(scaled_softmax(&scores, (1, 2, 3), 1.0, None).is_err());
    }
}
