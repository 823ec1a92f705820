//! Unmasked multi-head attention (the vision tower's) as a candle custom op:
//! one `fibvla_kernels::attention` head per rayon task, so each thread runs
//! whole heads instead of every head's small products being split over all
//! of them. Forward only, f32 on the CPU; [`super::layers::attention_heads`]
//! falls back to the general [`super::layers::attention`] elsewhere.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use fibvla_kernels::attention::{attend, HeadRows, Scratch};
use rayon::prelude::*;
use std::cell::RefCell;

/// Whether [`packed_attention`] runs these operands.
pub fn applies(q: &Tensor) -> bool {
    q.device().is_cpu() && q.dtype() == DType::F32
}

/// `q [B, Tq, H·D]`, `k`/`v [B, Tk, H·D]` → `[B, Tq, H·D]`: each head's
/// `softmax(scale · q kᵀ) v`, no mask.
pub fn packed_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    scale: f32,
) -> Result<Tensor> {
    let (b, tq, width) = q.dims3()?;
    let op = HeadsAttention { heads, scale };
    let out = q
        .contiguous()?
        .apply_op3_no_bwd(&k.contiguous()?, &v.contiguous()?, &op)?;
    // [B, H, Tq, D] → [B, Tq, H·D]
    out.transpose(1, 2)?.reshape((b, tq, width))
}

thread_local! {
    /// Each pool thread's buffers, kept between calls: fresh ones for every
    /// head would be fresh pages, faulted in on every call.
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// An operand's floats and its `(B, T, D)`.
struct Operand<'a> {
    data: &'a [f32],
    dims: (usize, usize, usize),
}

struct HeadsAttention {
    heads: usize,
    scale: f32,
}

impl HeadsAttention {
    /// `[B, T, H·D]` from a contiguous layout.
    fn operand<'a>(
        &self,
        storage: &'a CpuStorage,
        layout: &Layout,
        what: &str,
    ) -> Result<Operand<'a>> {
        let (b, t, width) = layout.shape().dims3()?;
        if self.heads == 0 || !width.is_multiple_of(self.heads) || width == 0 {
            candle_core::bail!(
                "{}: {what} is {t} tokens of {width}, not {} heads",
                self.name(),
                self.heads
            );
        }
        let data = match layout.contiguous_offsets() {
            Some((start, end)) => &storage.as_slice::<f32>()?[start..end],
            None => candle_core::bail!("{}: {what} is not contiguous", self.name()),
        };
        Ok(Operand {
            data,
            dims: (b, t, width / self.heads),
        })
    }
}

impl CustomOp3 for HeadsAttention {
    fn name(&self) -> &'static str {
        "packed-attention"
    }

    fn cpu_fwd(
        &self,
        sq: &CpuStorage,
        lq: &Layout,
        sk: &CpuStorage,
        lk: &Layout,
        sv: &CpuStorage,
        lv: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (q, k, v) = (
            self.operand(sq, lq, "q")?,
            self.operand(sk, lk, "k")?,
            self.operand(sv, lv, "v")?,
        );
        let ((b, tq, d), (bk, tk, dk)) = (q.dims, k.dims);
        if (bk, dk) != (b, d) || v.dims != (b, tk, d) || tk == 0 {
            candle_core::bail!(
                "{}: q {:?}, k {:?}, v {:?} do not match",
                self.name(),
                lq.shape(),
                lk.shape(),
                lv.shape()
            );
        }
        let (q, k, v) = (q.data, k.data, v.data);
        let (h, width) = (self.heads, self.heads * d);
        let mut out = vec![0f32; b * h * tq * d];
        let shape = Shape::from((b, h, tq, d));
        if out.is_empty() {
            return Ok((CpuStorage::F32(out), shape));
        }
        // Head `i % h` of batch row `i / h`: its columns of each of `t` tokens.
        let start = |t: usize, i: usize| (i / h) * t * width + (i % h) * d;
        out.par_chunks_mut(tq * d).enumerate().for_each(|(i, o)| {
            SCRATCH.with_borrow_mut(|scratch| {
                attend(
                    head(q, start(tq, i), tq, width),
                    head(k, start(tk, i), tk, width),
                    head(v, start(tk, i), tk, width),
                    d,
                    self.scale,
                    o,
                    scratch,
                )
            })
        });
        Ok((CpuStorage::F32(out), shape))
    }
}

/// The rows `t` of a head starting at `start` of `data`, `width` apart.
fn head(data: &[f32], start: usize, t: usize, width: usize) -> HeadRows<'_> {
    HeadRows {
        data: &data[start..],
        rows: t,
        stride: width,
    }
}

#[cfg(test)]
mod tests {
    use super::super::layers::{attention, split_heads, Kernels};
    use super::super::parity_tests::max_abs_diff;
    use super::*;

    /// Values in [−2, 2), so that the softmax has peaks to find.
    fn random(shape: &[usize], seed: u64) -> Tensor {
        (super::super::packed::tests::random(shape, seed) * 4.0).unwrap()
    }

    /// Against candle's own matmuls and softmax (the training path): row
    /// remainders of the packed kernel, a partial panel (72 dimensions,
    /// the full vision tower's), more keys than queries, several images.
    #[test]
    fn packed_attention_is_the_general_attention() {
        for &(b, h, tq, tk, d) in &[
            (1, 1, 1, 1, 1),
            (2, 3, 7, 7, 16),
            (1, 4, 5, 37, 72),
            (3, 2, 50, 50, 64),
        ] {
            let q = random(&[b, tq, h * d], 1);
            let k = random(&[b, tk, h * d], 2);
            let v = random(&[b, tk, h * d], 3);
            let split = |t| split_heads(t, h).unwrap();
            let scale = (d as f64).powf(-0.5);
            let want = attention(
                &split(&q),
                &split(&k),
                &split(&v),
                None,
                scale,
                Kernels::Autograd,
            )
            .unwrap();
            let got = packed_attention(&q, &k, &v, h, scale as f32).unwrap();
            assert_eq!(got.dims(), &[b, tq, h * d]);
            let diff = max_abs_diff(&got, &want);
            assert!(diff < 1e-5, "{b}×{h} heads, {tq}×{tk}×{d}: off by {diff}");
        }
    }

    /// No queries give no rows (candle's own softmax refuses the empty input).
    #[test]
    fn packed_attention_of_no_queries_is_empty() {
        let (q, kv) = (random(&[1, 0, 16], 1), random(&[1, 3, 16], 2));
        let got = packed_attention(&q, &kv, &kv, 2, 1.0).unwrap();
        assert_eq!(got.dims(), &[1, 0, 16]);
    }

    /// Heads that do not divide the width are refused with the shapes named.
    #[test]
    fn packed_attention_refuses_a_width_the_heads_do_not_divide() {
        let q = random(&[1, 4, 10], 1);
        let err = packed_attention(&q, &q, &q, 3, 1.0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("not 3 heads"), "{err}");
    }
}
