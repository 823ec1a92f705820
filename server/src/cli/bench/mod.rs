//! `fibvla bench`: measurements, never assertions. One module per bench:
//! `model` (the model alone), `kernels` (the fused element-wise kernels),
//! `history` (the history machinery through the
//! engine), `serve` (transport round trips against a server in this
//! process), `memory` (resident memory and bytes held per session). This
//! module holds what they share: sample statistics, generated checkpoints
//! and synthetic camera frames.

mod clients;
mod history;
mod kernels;
mod memory;
mod model;
mod products;
mod serve;
mod train;

use anyhow::{Context, Result};
use clap::Subcommand;
use fibvla::model::make::{make_checkpoint, MakeOptions, Preset};
use fibvla::model::{HistoryConfig, Policy};
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Per-stage latency of the model alone (vision, prefix, denoise).
    Model(model::ModelArgs),
    /// The fused element-wise kernels against candle's, and the CPU's
    /// gemm ceiling.
    Kernels(kernels::KernelsArgs),
    /// The history machinery through the engine: per-request preprocessing
    /// work and time for each sampling scheme, caches on and off.
    History(history::HistoryArgs),
    /// Server overhead: round trips over gRPC, Zenoh and openpi against a
    /// server in this process, minus the engine's own time; throughput and
    /// batch sizes with batching on and off.
    Serve(serve::ServeArgs),
    /// Resident memory with idle and active sessions, and bytes held per
    /// session against the retention rule's prediction.
    Memory(memory::MemoryArgs),
    /// Training throughput (rows per second) on a recorded dataset, per
    /// thread count.
    Train(train::TrainArgs),
}

pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Model(a) => model::run(a),
        BenchCommand::History(a) => history::run(a),
        BenchCommand::Kernels(a) => kernels::run(a),
        BenchCommand::Serve(a) => serve::run(a),
        BenchCommand::Memory(a) => memory::run(a),
        BenchCommand::Train(a) => train::run(a),
    }
}

/// Nearest-rank percentile (`p` in 0..=1) of ascending samples.
pub fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = (p * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

/// Median, p90, p99 and mean of samples (ms).
pub fn stats(samples: &[f64]) -> serde_json::Value {
    let mut s = samples.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let mean = (!s.is_empty()).then(|| s.iter().sum::<f64>() / s.len() as f64);
    json!({
        "median_ms": percentile(&s, 0.5),
        "p90_ms": percentile(&s, 0.9),
        "p99_ms": percentile(&s, 0.99),
        "mean_ms": mean,
        "n": s.len(),
    })
}

pub fn median(xs: &[f64]) -> Option<f64> {
    let mut s = xs.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    percentile(&s, 0.5)
}

pub fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len().max(1) as f64
}

/// The mean of `a` over the mean of `b` (paired samples) and its 95 %
/// bootstrap interval (2000 resamples of the pairs, a fixed seed).
pub fn ratio_ci(a: &[f64], b: &[f64]) -> (f64, [f64; 2]) {
    let ratio = |idx: &mut dyn Iterator<Item = usize>| {
        let (mut sa, mut sb) = (0.0, 0.0);
        for i in idx {
            sa += a[i];
            sb += b[i];
        }
        sa / sb
    };
    let n = a.len().min(b.len());
    let point = ratio(&mut (0..n));
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % n.max(1) as u64) as usize
    };
    let mut draws: Vec<f64> = (0..2000)
        .map(|_| ratio(&mut (0..n).map(|_| next())))
        .collect();
    draws.sort_by(f64::total_cmp);
    (point, [draws[50], draws[1949]])
}

/// Threads and build, recorded with every result.
pub fn environment() -> serde_json::Value {
    json!({
        "threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into()),
        "build": if cfg!(debug_assertions) { "debug" } else { "release" },
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "kernels_isa": fibvla_kernels::isa().name(),
        "gemm_kernels": fibvla::model::layers::gemm_kernels_name(),
    })
}

pub fn print(out: &serde_json::Value, compact: bool) -> Result<()> {
    if compact {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(out)?);
    }
    Ok(())
}

/// A generated checkpoint of `preset` with `history`, made once under
/// `dir/<preset>-<name>-<cameras>` and reused by later runs.
pub fn bench_checkpoint(
    dir: &Path,
    preset: Preset,
    history: &HistoryConfig,
    name: &str,
    cameras: &[&str],
) -> Result<PathBuf> {
    bench_checkpoint_for(dir, preset, Policy::Pi0, history, name, cameras)
}

/// [`bench_checkpoint`] of any policy (its name joins the directory's
/// unless it is pi0).
pub fn bench_checkpoint_for(
    dir: &Path,
    preset: Preset,
    policy: Policy,
    history: &HistoryConfig,
    name: &str,
    cameras: &[&str],
) -> Result<PathBuf> {
    let name = match policy {
        Policy::Pi0 => name.to_string(),
        other => format!("{}-{name}", other.name()),
    };
    // A history given as a file path still makes one flat directory name.
    let name: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let path = dir.join(format!("{preset:?}-{name}-{}", cameras.join("+")).to_lowercase());
    if !path.join("model.safetensors").exists() {
        let mut opts = MakeOptions::new(preset, 0);
        opts.set_policy(policy, preset)?;
        opts.history = history.clone();
        opts.cameras = cameras.iter().map(|c| c.to_string()).collect();
        make_checkpoint(&opts, &path).with_context(|| format!("generating {}", path.display()))?;
    }
    Ok(path)
}

/// The cameras of every generated bench checkpoint (LIBERO's).
pub const CAMERAS: [&str; 2] = ["image", "wrist_image"];

/// A frame with a square that moves with the step: row-major RGB, 8 bits
/// per channel (what a camera produces).
pub fn moving_rgb(step: u64, size: u32, camera: u32) -> image::RgbImage {
    let side = (size / 5).max(1);
    let span = size.saturating_sub(side).max(1);
    let x0 = (step as u32 * 7 + camera * 31) % span;
    let y0 = (step as u32 * 3 + camera * 17) % span;
    image::RgbImage::from_fn(size, size, |x, y| {
        if (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y) {
            image::Rgb([230, 40, 40])
        } else {
            image::Rgb([(x * 255 / size) as u8, (y * 255 / size) as u8, 90])
        }
    })
}

/// The moving frame, JPEG-encoded (what a camera client usually sends).
pub fn moving_frame(step: u64, size: u32, camera: u32) -> Vec<u8> {
    let img = moving_rgb(step, size, camera);
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(&img)
        .map(|_| out)
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let s: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&s, 0.5), Some(50.0));
        assert_eq!(percentile(&s, 0.99), Some(99.0));
        assert_eq!(percentile(&s, 1.0), Some(100.0));
        assert_eq!(percentile(&s, 0.0), Some(1.0));
        assert_eq!(percentile(&[7.0], 0.99), Some(7.0));
        assert_eq!(percentile(&[], 0.5), None);
        // Ten samples: p99 is the largest, the median the fifth.
        let t: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(percentile(&t, 0.99), Some(10.0));
        assert_eq!(percentile(&t, 0.5), Some(5.0));
    }

    #[test]
    fn stats_sorts_and_summarises() {
        let v = stats(&[3.0, 1.0, 2.0, 10.0]);
        assert_eq!(v["median_ms"], 2.0);
        assert_eq!(v["p99_ms"], 10.0);
        assert_eq!(v["mean_ms"], 4.0);
        assert_eq!(v["n"], 4);
        assert!(stats(&[])["median_ms"].is_null());
    }
}
