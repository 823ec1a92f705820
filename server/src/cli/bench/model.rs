//! `fibvla bench model`: one inference per stage on a checkpoint
//! (generated from a preset or given), the model alone.

use super::{bench_checkpoint, environment, print, stats, CAMERAS};
use anyhow::Result;
use clap::Args;
use fibvla::imaging::PlanarImage;
use fibvla::model::make::Preset;
use fibvla::model::{Kernels, LoadedCheckpoint, PreparedRow, SlotInput};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct ModelArgs {
    /// Generate a checkpoint of this size (ignored with --checkpoint).
    #[arg(long, value_enum, default_value = "small")]
    pub preset: Preset,
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// History preset of the generated checkpoint.
    #[arg(long, default_value = "none")]
    pub history: String,
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Rows per model call.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Where generated checkpoints go (reused across runs).
    #[arg(long, default_value = "target/bench-checkpoints")]
    pub dir: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// A request with every slot filled with a random-ish image.
fn synthetic_row(ckpt: &LoadedCheckpoint, seed: u64) -> PreparedRow {
    let spec = ckpt.model.spec();
    let s = spec.image_size;
    let noise = fibvla::model::flow::gaussian(seed, 3 * s * s);
    let img = Arc::new(PlanarImage {
        channels: 3,
        height: s,
        width: s,
        data: noise
            .iter()
            .map(|v| (v * 0.2 + 0.5).clamp(0.0, 1.0))
            .collect(),
    });
    let hindsight = Arc::new(PlanarImage {
        channels: 3,
        height: s,
        width: s,
        data: noise
            .iter()
            .map(|v| if *v > 1.0 { 1.0 } else { 0.0 })
            .collect(),
    });
    let tokens = ckpt.tokenizer.as_ref().and_then(|t| {
        t.encode("pick up the red block and put it in the bowl")
            .ok()
    });
    PreparedRow {
        slots: (0..spec.slot_count())
            .map(|_| SlotInput::Image {
                pixels: img.clone(),
                hindsight: Some(hindsight.clone()),
            })
            .collect(),
        tokens: tokens.unwrap_or_else(|| vec![2, 5, 6, 7]),
        states: vec![vec![0.1; spec.state_dim]; spec.state_tokens],
        noise: fibvla::model::flow::gaussian(seed + 1, spec.chunk * spec.action_pad),
    }
}

pub fn run(args: ModelArgs) -> Result<()> {
    let dir = match &args.checkpoint {
        Some(d) => d.clone(),
        None => bench_checkpoint(
            &args.dir,
            args.preset,
            &super::super::model_tools::history_from_arg(&args.history)?,
            &args.history,
            &CAMERAS,
        )?,
    };
    let ckpt = LoadedCheckpoint::load(&dir, &candle_core::Device::Cpu, Kernels::Fast)?;
    let rows: Vec<PreparedRow> = (0..args.batch)
        .map(|i| synthetic_row(&ckpt, i as u64))
        .collect();
    let (mut vision, mut prefix, mut denoise, mut total) = (vec![], vec![], vec![], vec![]);
    for i in 0..args.warmup + args.iters {
        let t = Instant::now();
        let (_, timing) = ckpt.model.sample_actions(&rows, None)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if i >= args.warmup {
            vision.push(timing.vision_ms);
            prefix.push(timing.prefix_ms);
            denoise.push(timing.denoise_total_ms());
            total.push(ms);
        }
    }
    let out = json!({
        "checkpoint": dir.display().to_string(),
        "batch": args.batch,
        "environment": environment(),
        "vision": stats(&vision),
        "prefix": stats(&prefix),
        "denoise": stats(&denoise),
        "total": stats(&total),
    });
    print(&out, args.json)
}
