//! `fibvla train`: flow-matching training on recorded episodes.

use super::model_tools::history_from_arg;
use anyhow::{Context, Result};
use clap::Args;
use fibvla::model::make::Preset;
use fibvla::train::{train, TrainOptions};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// A dataset recorded by `fibvla-sim record` (docs/episodes.md).
    #[arg(long)]
    data: PathBuf,
    /// Output checkpoint directory (LeRobot layout, `fibvla serve --checkpoint` loads it).
    #[arg(long)]
    out: PathBuf,
    /// History: a preset (none, fibvla, wo-cte, wo-sampling, …) or a fibvla.json file.
    #[arg(long, default_value = "fibvla")]
    history: String,
    /// Model size.
    #[arg(long, value_enum, default_value = "tiny")]
    preset: Preset,
    /// Actions per chunk (H).
    #[arg(long, default_value_t = 10)]
    chunk: usize,
    /// Actions executed per request (L); overrides the history preset's.
    #[arg(long)]
    execute_steps: Option<u32>,
    #[arg(long, default_value_t = 3000)]
    steps: usize,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Learning rate at the end of the cosine decay.
    #[arg(long, default_value_t = 1e-5)]
    min_lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    #[arg(long, default_value_t = 1e-4)]
    weight_decay: f64,
    /// Gradient clipping (global L2 norm).
    #[arg(long, default_value_t = 1.0)]
    clip: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train on the first N episodes only.
    #[arg(long)]
    episodes: Option<usize>,
    /// No progress bar (logs and CI).
    #[arg(long)]
    quiet: bool,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let mut history = history_from_arg(&a.history)?;
    if let Some(l) = a.execute_steps {
        history.execute_steps = l;
    }
    let opts = TrainOptions {
        data: a.data,
        out: a.out,
        preset: a.preset,
        history,
        chunk: a.chunk,
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        min_lr: a.min_lr,
        warmup: a.warmup,
        weight_decay: a.weight_decay,
        clip: a.clip,
        seed: a.seed,
        episodes: a.episodes,
    };
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    // Without a terminal (logs, CI) the bar is hidden: print a line every
    // 5 % instead, unless --quiet.
    let interactive = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let bar = if a.quiet || !interactive {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(opts.steps as u64)
    };
    let log_every = (opts.steps / 20).max(1);
    let log_lines = !a.quiet && !interactive;
    let started = std::time::Instant::now();
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut ema: Option<f64> = None;
    let report = train(&opts, &command, &mut |step, loss, lr| {
        let e = ema.map_or(loss, |m| 0.98 * m + 0.02 * loss);
        ema = Some(e);
        bar.set_position(step as u64 + 1);
        bar.set_message(format!("loss {e:.4} lr {lr:.2e}"));
        if log_lines && (step + 1) % log_every == 0 {
            eprintln!(
                "step {}/{}: loss {e:.4} lr {lr:.2e} ({:.0} s)",
                step + 1,
                opts.steps,
                started.elapsed().as_secs_f64()
            );
        }
    })
    .with_context(|| format!("training on {}", opts.data.display()))?;
    bar.finish_and_clear();
    println!(
        "{}",
        serde_json::json!({
            "out": opts.out,
            "env": report.env,
            "episodes": report.episodes,
            "samples": report.samples,
            "parameters": report.parameters,
            "seconds": report.seconds,
            "first_loss": report.first_loss,
            "final_loss": report.final_loss,
        })
    );
    Ok(())
}
