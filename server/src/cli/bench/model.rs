//! `fibvla bench model`: one inference per stage on a checkpoint
//! (generated from a preset or given), the model alone.

use super::{bench_checkpoint_for, environment, print, ratio_ci, stats, CAMERAS};
use anyhow::Result;
use clap::Args;
use fibvla::imaging::PlanarImage;
use fibvla::model::make::Preset;
use fibvla::model::rtc::{Leftover, RtcParams};
use fibvla::model::Policy;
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
    /// Policy of the generated checkpoint (ignored with --checkpoint).
    #[arg(long, value_enum, default_value = "pi0")]
    pub policy: Policy,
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
    /// Also time each call with real-time chunking at this delay (a
    /// leftover of the chunk minus 3 steps, LeRobot's defaults otherwise),
    /// interleaved with the plain calls; reports the ratio with a 95 %
    /// bootstrap interval over the paired rounds.
    #[arg(long)]
    pub rtc_delay: Option<usize>,
}

/// A previous chunk's remainder in model space, as the engine would hand it.
fn synthetic_leftover(ckpt: &LoadedCheckpoint, delay: usize) -> Leftover {
    let spec = ckpt.model.spec();
    let steps = spec.chunk.saturating_sub(3).max(1);
    Leftover {
        actions: fibvla::model::flow::gaussian(7, steps * spec.action_dim),
        steps,
        dims: spec.action_dim,
        inference_delay: delay.min(steps),
        params: RtcParams::default(),
    }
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
    let task = "pick up the red block and put it in the bowl";
    let state = vec![0.1; spec.state_dim];
    // pi0.5's prompt holds the (normalised) state, as a served request's does.
    let tokens = ckpt.tokenizer.as_ref().and_then(|t| {
        if t.holds_state() {
            t.encode_pi05(task, &state).ok()
        } else {
            t.encode(task).ok()
        }
    });
    PreparedRow {
        slots: (0..spec.slot_count())
            .map(|_| SlotInput::Image {
                pixels: img.clone(),
                hindsight: Some(hindsight.clone()),
            })
            .collect(),
        tokens: tokens.unwrap_or_else(|| vec![2, 5, 6, 7]),
        states: vec![state; spec.state_tokens],
        noise: fibvla::model::flow::gaussian(seed + 1, spec.chunk * spec.action_pad),
    }
}

pub fn run(args: ModelArgs) -> Result<()> {
    let dir = match &args.checkpoint {
        Some(d) => d.clone(),
        None => bench_checkpoint_for(
            &args.dir,
            args.preset,
            args.policy,
            &super::super::model_tools::history_from_arg(&args.history)?,
            &args.history,
            &CAMERAS,
        )?,
    };
    let ckpt = LoadedCheckpoint::load(&dir, &candle_core::Device::Cpu, Kernels::Fast)?;
    let rows: Vec<PreparedRow> = (0..args.batch)
        .map(|i| synthetic_row(&ckpt, i as u64))
        .collect();
    let leftover = args.rtc_delay.map(|d| synthetic_leftover(&ckpt, d));
    let leftovers: Vec<Option<&Leftover>> = rows.iter().map(|_| leftover.as_ref()).collect();
    let (mut vision, mut prefix, mut denoise, mut total) = (vec![], vec![], vec![], vec![]);
    let mut guided = Vec::new();
    for i in 0..args.warmup + args.iters {
        let plain = || -> Result<(f64, fibvla::model::ModelTiming)> {
            let t = Instant::now();
            let (_, timing) = ckpt.model.sample_actions(&rows, None)?;
            Ok((t.elapsed().as_secs_f64() * 1e3, timing))
        };
        let steered = || -> Result<f64> {
            let t = Instant::now();
            ckpt.model.sample_actions_rtc(&rows, &leftovers, None)?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        };
        // Alternating which goes first cancels a drift between the two.
        let (ms, timing, rtc_ms) = match (leftover.is_some(), i % 2) {
            (false, _) => {
                let (ms, timing) = plain()?;
                (ms, timing, None)
            }
            (true, 0) => {
                let (ms, timing) = plain()?;
                (ms, timing, Some(steered()?))
            }
            (true, _) => {
                let rtc = steered()?;
                let (ms, timing) = plain()?;
                (ms, timing, Some(rtc))
            }
        };
        if i >= args.warmup {
            vision.push(timing.vision_ms);
            prefix.push(timing.prefix_ms);
            denoise.push(timing.denoise_total_ms());
            total.push(ms);
            guided.extend(rtc_ms);
        }
    }
    let rtc = leftover.as_ref().map(|l| {
        let (ratio, ci) = ratio_ci(&guided, &total);
        json!({
            "inference_delay": l.inference_delay,
            "leftover_steps": l.steps,
            "total": stats(&guided),
            "rtc_over_plain": ratio,
            "rtc_over_plain_ci95": ci,
        })
    });
    let out = json!({
        "checkpoint": dir.display().to_string(),
        "batch": args.batch,
        "environment": environment(),
        "vision": stats(&vision),
        "prefix": stats(&prefix),
        "denoise": stats(&denoise),
        "total": stats(&total),
        "rtc": rtc,
    });
    print(&out, args.json)
}
