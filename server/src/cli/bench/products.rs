//! The matmuls of one `small` pi0 call (two cameras), each timed alone as
//! the model runs it: linear layers through [`Dense`] in the layout inference
//! picks for their rows, attention's per-head products through the same
//! views. Per product: its time, its GFLOP/s and its share of the call's
//! matmul time, so a profile that says "gemm" can say which gemm.

use super::{mean, median};
use anyhow::Result;
use candle_core::{Device, Tensor};
use fibvla::model::layers::{Dense, Rows, WeightLayout};
use serde_json::{json, Value};
use std::time::Instant;

/// One product: its name, how often one model call runs it, its flops, and
/// the call itself.
struct Product {
    name: String,
    per_call: usize,
    flops: f64,
    run: Box<dyn Fn() -> candle_core::Result<Tensor>>,
}

fn random(shape: &[usize], scale: f64) -> Result<Tensor> {
    Ok((Tensor::randn(0f32, 1.0, shape, &Device::Cpu)? * scale)?)
}

/// `x [batch, rows, inp] · Wᵀ (+ b)`, `W [out, inp]`, as the model's `Dense`
/// holds it in `layout`.
fn linear(
    stage: &str,
    (batch, rows, inp, out): (usize, usize, usize, usize),
    bias: bool,
    per_call: usize,
    layout: WeightLayout,
) -> Result<Product> {
    let x = random(&[batch, rows, inp], 1.0)?;
    let w = random(&[out, inp], 0.02)?;
    let b = if bias {
        Some(random(&[out], 0.02)?)
    } else {
        None
    };
    let dense = Dense::with_layout(&w, b, layout)?;
    Ok(Product {
        name: format!("{stage}: linear [{batch}, {rows}, {inp}] -> {out} ({layout:?})"),
        per_call,
        flops: 2.0 * (batch * rows * inp * out) as f64,
        run: Box::new(move || dense.forward(&x)),
    })
}

/// Attention's two products on `q [b, h, tq, d]` against `k`/`v [b, h, tk, d]`:
/// the scores `q · kᵀ` (k's transposed view) and `probs · v`.
fn attention(
    stage: &str,
    (b, h, tq, tk, d): (usize, usize, usize, usize, usize),
    per_call: usize,
) -> Result<[Product; 2]> {
    let q = random(&[b, h, tq, d], 1.0)?;
    let k = random(&[b, h, tk, d], 1.0)?;
    let v = random(&[b, h, tk, d], 1.0)?;
    let probs = random(&[b, h, tq, tk], 0.01)?;
    let flops = 2.0 * (b * h * tq * tk * d) as f64;
    Ok([
        Product {
            name: format!("{stage}: scores [{b}, {h}, {tq}, {d}] x [{tk}, {d}]^T"),
            per_call,
            flops,
            run: Box::new(move || q.matmul(&k.t()?)),
        },
        Product {
            name: format!("{stage}: probs [{b}, {h}, {tq}, {tk}] x [{tk}, {d}]"),
            per_call,
            flops,
            run: Box::new(move || probs.matmul(&v)),
        },
    ])
}

/// `small`'s products: SigLIP (6 layers, 2 images of 256 patches, 384 wide,
/// 6 heads of 64), the Gemma prefix (4 layers, 560 tokens, 512 wide, 8 query
/// heads on 1 K/V head of 256, folded into 4480 query rows) and the expert
/// (4 layers × 10 Euler steps, 51 rows, 256 wide, keys 560 + 51).
fn small() -> Result<Vec<Product>> {
    let (vision, prefix, expert) = (6, 4, 4 * 10);
    let mut p = Vec::new();
    // Each layer in the layout inference picks for its rows, counted in the
    // call, and (not counted) in the other one it could take, for comparison.
    let mut layer = |stage: &str, dims, bias, per_call, rows| -> Result<()> {
        let picked = WeightLayout::for_inference(rows);
        let other = match picked {
            WeightLayout::Packed => WeightLayout::for_gemm(),
            _ => WeightLayout::Packed,
        };
        p.push(linear(stage, dims, bias, per_call, picked)?);
        p.push(linear(stage, dims, bias, 0, other)?);
        Ok(())
    };
    layer("vision", (2, 256, 384, 384), true, 4 * vision, Rows::Many)?;
    layer("vision", (2, 256, 384, 1536), true, vision, Rows::Many)?;
    layer("vision", (2, 256, 1536, 384), true, vision, Rows::Many)?;
    layer("prefix", (1, 560, 512, 2048), false, 3 * prefix, Rows::Many)?;
    layer("prefix", (1, 560, 512, 256), false, 2 * prefix, Rows::Many)?;
    layer("prefix", (1, 560, 2048, 512), false, 2 * prefix, Rows::Many)?;
    for (inp, out, n) in [
        (256, 2048, 1),
        (256, 1024, 2),
        (256, 256, 2),
        (2048, 256, 1),
        (1024, 256, 1),
    ] {
        layer("expert", (1, 51, inp, out), false, n * expert, Rows::Few)?;
    }
    p.extend(attention("vision", (2, 6, 256, 256, 64), vision)?);
    p.extend(attention("prefix", (1, 1, 8 * 560, 560, 256), prefix)?);
    p.extend(attention("expert", (1, 1, 8 * 51, 611, 256), expert)?);
    Ok(p)
}

/// Times every product of a `small` call `iters` times, round-robin so that
/// drift lands on all of them alike.
pub fn run(iters: usize) -> Result<Value> {
    let products = small()?;
    let mut ms = vec![Vec::with_capacity(iters); products.len()];
    for p in &products {
        (p.run)()?;
    }
    for _ in 0..iters {
        for (p, times) in products.iter().zip(&mut ms) {
            let start = Instant::now();
            std::hint::black_box((p.run)()?);
            times.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    let medians: Vec<f64> = ms.iter().map(|t| median(t).unwrap_or(0.0)).collect();
    let per_call_ms: Vec<f64> = products
        .iter()
        .zip(&medians)
        .map(|(p, med)| med * p.per_call as f64)
        .collect();
    let total: f64 = per_call_ms.iter().sum();
    let flops: f64 = products.iter().map(|p| p.flops * p.per_call as f64).sum();
    let rows: Vec<Value> = products
        .iter()
        .zip(ms.iter().zip(&medians))
        .zip(&per_call_ms)
        .map(|((p, (t, &med)), &in_call)| {
            json!({
                "product": p.name,
                "median_ms": med,
                "mean_ms": mean(t),
                "gflops": p.flops / (med * 1e-3) / 1e9,
                "per_model_call": p.per_call,
                "ms_per_model_call": in_call,
                "share": in_call / total,
            })
        })
        .collect();
    Ok(json!({
        "preset": "small",
        "products": rows,
        "matmul_ms_per_model_call": total,
        "matmul_gflop_per_model_call": flops / 1e9,
        "matmul_gflops": flops / (total * 1e-3) / 1e9,
    }))
}
