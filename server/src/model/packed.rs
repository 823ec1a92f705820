//! A linear layer's weight packed once (for the action expert's few rows,
//! and for every layer where gemm runs AVX2 kernels), run by
//! `fibvla_kernels::packed` as a candle custom op with the output's columns
//! split over rayon's pool. Forward only: training keeps candle's matmul and
//! its gradients.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use fibvla_kernels::packed::{packed_matmul, Columns};
use rayon::prelude::*;
use std::sync::Arc;

/// Multiply-adds below which one thread does the whole product: splitting
/// it saves less than the hand-off costs.
const MIN_SPLIT_WORK: usize = 1 << 19;

/// `W [out, inp]` in `fibvla_kernels::packed`'s panels, and the bias.
#[derive(Debug, Clone)]
pub struct PackedWeight {
    panels: Arc<[f32]>,
    bias: Option<Arc<[f32]>>,
    out: usize,
    inp: usize,
}

impl PackedWeight {
    /// Packs `w [out, inp]` and the optional bias `b [out]` (copied to the
    /// host as f32); [`Self::forward`] runs on the CPU only.
    pub fn new(w: &Tensor, b: Option<&Tensor>) -> Result<Self> {
        let (out, inp) = w.dims2()?;
        let flat = w.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let bias = match b {
            Some(b) => {
                let b = b.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                if b.len() != out {
                    candle_core::bail!("packed linear: bias of {} for {out} outputs", b.len());
                }
                Some(b.into())
            }
            None => None,
        };
        Ok(Self {
            panels: fibvla_kernels::packed::pack(&flat, out, inp).into(),
            bias,
            out,
            inp,
        })
    }

    /// `x [.., inp]` (f32 on the CPU) → `[.., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }

    /// The weight's shape as stored, `(out, inp)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.out, self.inp)
    }
}

impl CustomOp1 for PackedWeight {
    fn name(&self) -> &'static str {
        "packed-linear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = layout.shape().dims();
        if dims.last() != Some(&self.inp) {
            candle_core::bail!(
                "{}: input {:?} is not [.., {}]",
                self.name(),
                dims,
                self.inp
            );
        }
        let x = match layout.contiguous_offsets() {
            Some((start, end)) => &storage.as_slice::<f32>()?[start..end],
            None => candle_core::bail!("{}: input is not contiguous", self.name()),
        };
        let rows = x.len() / self.inp;
        let mut y = vec![0f32; rows * self.out];
        let bias = self.bias.as_deref();
        let threads = if rows * self.inp * self.out < MIN_SPLIT_WORK {
            1
        } else {
            rayon::current_num_threads()
        };
        // Each thread takes its own panels: it reads only its share of the weight.
        Columns::all(&mut y, self.out)
            .split(threads)
            .into_par_iter()
            .for_each(|cols| packed_matmul(x, self.inp, &self.panels, self.out, bias, cols));
        let mut shape = dims.to_vec();
        if let Some(last) = shape.last_mut() {
            *last = self.out;
        }
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::super::parity_tests::max_abs_diff;
    use super::*;
    use candle_core::Device;

    /// A seeded tensor of values in [−0.5, 0.5) on the CPU.
    pub(in super::super) fn random(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut s = seed;
        let v: Vec<f32> = (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Against candle's matmul on every row remainder (1–6), whole and
    /// partial panels, odd and even panel counts, one thread and a split,
    /// with and without bias.
    #[test]
    fn packed_linear_is_the_matmul() {
        for &(rows, inp, out) in &[
            (1, 3, 5),
            (5, 17, 16),
            (7, 64, 33),
            (13, 300, 48),
            (51, 600, 80),
            (300, 520, 200),
        ] {
            let x = random(&[1, rows, inp], 1);
            let w = random(&[out, inp], 2);
            let b = random(&[out], 3);
            for bias in [None, Some(&b)] {
                let want = x.broadcast_matmul(&w.t().unwrap()).unwrap();
                let want = match bias {
                    Some(b) => want.broadcast_add(b).unwrap(),
                    None => want,
                };
                let got = PackedWeight::new(&w, bias).unwrap().forward(&x).unwrap();
                assert_eq!(got.dims(), &[1, rows, out]);
                let diff = max_abs_diff(&got, &want);
                assert!(
                    diff < 1e-5,
                    "{rows}×{inp} → {out}, bias {}: off by {diff}",
                    bias.is_some()
                );
            }
        }
    }

    /// Sizes whose products wrap around `usize` are refused before any
    /// pointer is formed, not multiplied through dangling pointers.
    #[test]
    #[should_panic(expected = "too large to pack")]
    fn a_size_that_wraps_is_refused() {
        let mut y: Vec<f32> = Vec::new();
        let out = 1 << 63;
        let cols = Columns::all(&mut y, out);
        packed_matmul(&[0.0; 4], 2, &[], out, None, cols);
    }

    /// Every split covers the panels once, in order, in non-empty parts that
    /// start on a pair of panels (an AVX-512 tile fills two).
    #[test]
    fn splits_cover_every_panel_once() {
        for out in [1, 16, 17, 48, 80, 256, 2048] {
            for n in [0, 1, 2, 3, 7, 200] {
                let mut y = vec![0.0; 3 * out];
                let parts: Vec<_> = Columns::all(&mut y, out)
                    .split(n)
                    .into_iter()
                    .map(|c| c.panels())
                    .collect();
                let panels = out.div_ceil(fibvla_kernels::packed::PANEL);
                assert!(
                    !parts.is_empty() && parts.len() <= n.max(1),
                    "{out}, {n}: {parts:?}"
                );
                assert_eq!(parts[0].start, 0);
                assert_eq!(parts.last().map(|p| p.end), Some(panels));
                for pair in parts.windows(2) {
                    assert_eq!(pair[0].end, pair[1].start, "{out}, {n}: {parts:?}");
                }
                for p in &parts {
                    assert!(!p.is_empty() && p.start % 2 == 0, "{out}, {n}: {parts:?}");
                }
            }
        }
    }
}
