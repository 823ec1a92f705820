//! `fibvla bench kernels`: the element-wise kernels against candle's on the
//! shapes of a `small` model call, linear layers with the weight laid out
//! for inference against a transposed view of it (full-size expert and
//! prefix shapes), and a large matmul for the CPU's gemm ceiling (what the
//! model's matmuls can at best reach here), the vision tower's attention
//! (full size: 2 images, 16 heads of 256 × 72) one head per thread against
//! candle's batched matmuls, and the vision tower's patch matrix (two
//! 224 px cameras, with and without hindsight) built in one pass against
//! candle's map, concatenation and permute; with `--products`, each matmul
//! of a `small` call alone.

use super::{environment, print, ratio_ci};
use anyhow::Result;
use candle_core::{Device, Tensor};
use clap::Args;
use fibvla::imaging::PlanarImage;
use fibvla::model::fused::{self, Gate};
use fibvla::model::layers::{
    attention, attention_heads, split_heads, Dense, Kernels, Rows, WeightLayout,
};
use fibvla::model::siglip::{patch_matrix, patch_matrix_by_tensors};
use serde_json::json;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct KernelsArgs {
    /// Timed calls per kernel and implementation (interleaved).
    #[arg(long, default_value_t = 200)]
    pub iters: usize,
    /// Also time each matmul of a `small` call alone (`products` in the output).
    #[arg(long)]
    pub products: bool,
    #[arg(long)]
    pub json: bool,
}

fn timed(f: &mut dyn FnMut() -> candle_core::Result<Tensor>) -> Result<f64> {
    let start = Instant::now();
    std::hint::black_box(f()?);
    Ok(start.elapsed().as_secs_f64() * 1e3)
}

fn random(shape: &[usize], scale: f64) -> Result<Tensor> {
    Ok((Tensor::randn(0f32, 1.0, shape, &Device::Cpu)? * scale)?)
}

pub fn run(args: KernelsArgs) -> Result<()> {
    // `small`'s prefix: 560 tokens, Gemma MLP 2048 wide, 8 heads of 560 keys.
    let gate = random(&[1, 560, 2048], 2.0)?;
    let up = random(&[1, 560, 2048], 1.0)?;
    let scores = random(&[1, 1, 8 * 560, 560], 8.0)?;
    let scale = 1.0 / 16.0;
    // The full vision tower's attention: 2 images of 256 patches, 16 heads
    // of 72 dimensions, as its projections lay them out.
    let (images, patches, heads, head_dim) = (2, 256, 16, 72);
    let qkv: Vec<Tensor> = (0..3)
        .map(|_| random(&[images, patches, heads * head_dim], 1.0))
        .collect::<Result<_>>()?;
    let split = |t| split_heads(t, heads);
    let vision_scale = (head_dim as f64).powf(-0.5);
    // The patch matrix of two 224 px cameras (patch 14), as pi0 and as
    // channel fusion (with each camera's hindsight image) take it; candle's
    // route is the tensor arithmetic it replaced.
    let (side, patch) = (224, 14);
    let planar = || -> Result<PlanarImage> {
        let t = Tensor::rand(0f32, 1.0, (3, side, side), &Device::Cpu)?;
        Ok(PlanarImage {
            channels: 3,
            height: side,
            width: side,
            data: t.flatten_all()?.to_vec1()?,
        })
    };
    let cams = [planar()?, planar()?];
    let hind = [planar()?, planar()?];
    let cam_refs: Vec<&PlanarImage> = cams.iter().collect();
    let hind_refs: Vec<&PlanarImage> = hind.iter().collect();
    type Kernel<'a> = Box<dyn FnMut() -> candle_core::Result<Tensor> + 'a>;
    let cases: Vec<(&str, Kernel, Kernel)> = vec![
        (
            "gelu_tanh [1, 560, 2048]",
            Box::new(|| fused::gelu_tanh(&gate)),
            Box::new(|| gate.gelu()),
        ),
        (
            "gelu_tanh(gate) * up [1, 560, 2048]",
            Box::new(|| fused::gated(&gate, &up, Gate::GeluTanh)),
            Box::new(|| gate.gelu()? * &up),
        ),
        (
            "softmax(scale * scores) [1, 1, 4480, 560]",
            Box::new(|| fused::scaled_softmax(&scores, (1, 8, 560), scale as f32, None)),
            Box::new(|| candle_nn::ops::softmax_last_dim(&(&scores * scale)?)),
        ),
    ];
    // Linear layers of full pi0: the expert's MLP at one Euler step (50
    // actions and the state, 1024 → 4096 and back) and the VLM's query
    // projection at a two-camera prefix (560 tokens, 2048 → 8 heads of 256).
    let dense = |rows: usize, inp: usize, out: usize| -> Result<(Tensor, Dense, Dense)> {
        let w = random(&[out, inp], 0.02)?;
        Ok((
            random(&[1, rows, inp], 1.0)?,
            Dense::with_layout(&w, None, WeightLayout::Transposed)?,
            Dense::with_layout(&w, None, WeightLayout::Stored)?,
        ))
    };
    let expert_up = dense(51, 1024, 4096)?;
    let expert_down = dense(51, 4096, 1024)?;
    let prefix_q = dense(560, 2048, 2048)?;
    let mut cases = cases;
    for (name, (x, laid_out, view)) in [
        (
            "linear [1, 51, 1024] -> 4096 (Wt laid out vs stored [out, in])",
            &expert_up,
        ),
        (
            "linear [1, 51, 4096] -> 1024 (Wt laid out vs stored [out, in])",
            &expert_down,
        ),
        (
            "linear [1, 560, 2048] -> 2048 (Wt laid out vs stored [out, in])",
            &prefix_q,
        ),
    ] {
        cases.push((
            name,
            Box::new(move || laid_out.forward(x)),
            Box::new(move || view.forward(x)),
        ));
    }
    cases.push((
        "vision attention [2, 256, 16 x 72] (a head per thread vs batched matmuls)",
        Box::new(|| {
            attention_heads(
                &qkv[0],
                &qkv[1],
                &qkv[2],
                heads,
                vision_scale,
                Kernels::Fast,
            )
        }),
        Box::new(|| {
            let (q, k, v) = (split(&qkv[0])?, split(&qkv[1])?, split(&qkv[2])?);
            attention(&q, &k, &v, None, vision_scale, Kernels::Fast)
        }),
    ));
    cases.push((
        "patch matrix [2, 3 x 224², patch 14] (one pass vs map and permute)",
        Box::new(|| patch_matrix(&cam_refs, None, side, patch, &Device::Cpu)),
        Box::new(|| patch_matrix_by_tensors(&cam_refs, None, side, patch, &Device::Cpu)),
    ));
    cases.push((
        "patch matrix [2, 6 x 224², patch 14] with hindsight (one pass vs map, cat and permute)",
        Box::new(|| patch_matrix(&cam_refs, Some(&hind_refs), side, patch, &Device::Cpu)),
        Box::new(|| {
            patch_matrix_by_tensors(&cam_refs, Some(&hind_refs), side, patch, &Device::Cpu)
        }),
    ));
    let mut results = Vec::new();
    for (name, mut ours, mut theirs) in cases {
        ours()?;
        theirs()?;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for _ in 0..args.iters {
            a.push(timed(&mut ours)?);
            b.push(timed(&mut theirs)?);
        }
        let (ratio, ci) = ratio_ci(&a, &b);
        results.push(json!({
            "kernel": name,
            "fused_mean_ms": super::mean(&a),
            "candle_mean_ms": super::mean(&b),
            "fused_over_candle": ratio,
            "ci95": ci,
        }));
    }
    // The gemm ceiling: one 2048³ f32 matmul, 2·2048³ flops.
    let (x, y) = (random(&[2048, 2048], 1.0)?, random(&[2048, 2048], 1.0)?);
    x.matmul(&y)?;
    let reps = 5;
    let mut ms = Vec::new();
    for _ in 0..reps {
        ms.push(timed(&mut || x.matmul(&y))?);
    }
    let best = ms.iter().copied().fold(f64::INFINITY, f64::min);
    let gflops = 2.0 * 2048f64.powi(3) / (best * 1e-3) / 1e9;
    let products = if args.products {
        super::products::run(args.iters)?
    } else {
        serde_json::Value::Null
    };
    let out = json!({
        "environment": environment(),
        "isa": fibvla_kernels::isa().name(),
        "threads": candle_core::utils::get_num_threads(),
        "kernels": results,
        "inference_layout": format!("{:?}", WeightLayout::for_inference(Rows::Many)),
        "few_rows_layout": format!("{:?}", WeightLayout::for_inference(Rows::Few)),
        "matmul_2048_best_ms": best,
        "matmul_2048_gflops": gflops,
        "products": products,
    });
    print(&out, args.json)
}
