//! `fibvla bench train`: training throughput (rows per second) on a
//! recorded dataset, per thread count, interleaved round by round so that
//! machine load affects every configuration alike.

use super::{environment, median, print};
use anyhow::{Context, Result};
use clap::Args;
use fibvla::model::make::Preset;
use fibvla::model::HistoryConfig;
use fibvla::train::{train, DimsOverride, TrainOptions};
use serde_json::json;
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// A dataset recorded by `fibvla-sim record`.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, default_value = "fibvla")]
    pub history: String,
    #[arg(long, value_enum, default_value = "tiny")]
    pub preset: Preset,
    #[arg(long)]
    pub image_size: Option<usize>,
    #[arg(long)]
    pub depth: Option<usize>,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Timed steps per run (after 3 untimed ones).
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    /// Thread counts to compare.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    #[arg(long, default_value_t = 2)]
    pub rounds: usize,
    /// Train on the first N episodes (replay time grows with it).
    #[arg(long, default_value_t = 40)]
    pub episodes: usize,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let history = super::super::model_tools::history_from_arg(&a.history)?;
    let warm = 3;
    let mut per_config: Vec<Vec<f64>> = vec![Vec::new(); a.threads.len()];
    for _ in 0..a.rounds {
        for (i, &threads) in a.threads.iter().enumerate() {
            let out =
                std::env::temp_dir().join(format!("fibvla-bench-train-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&out);
            let opts = options(&a, history.clone(), out.clone(), threads, warm);
            let mut times = Vec::new();
            let mut last = Instant::now();
            train(&opts, "bench train", &mut |s| {
                if s.step >= warm {
                    times.push(last.elapsed().as_secs_f64());
                }
                last = Instant::now();
                ControlFlow::Continue(())
            })
            .with_context(|| format!("training with {threads} threads"))?;
            let _ = std::fs::remove_dir_all(&out);
            per_config[i].push(median(&times).unwrap_or(f64::NAN));
        }
    }
    let results: Vec<_> = a
        .threads
        .iter()
        .zip(&per_config)
        .map(|(&threads, rounds)| {
            let s = median(rounds).unwrap_or(f64::NAN);
            json!({
                "threads": threads,
                "seconds_per_step": s,
                "samples_per_second": a.batch as f64 / s,
                "rounds": rounds,
            })
        })
        .collect();
    let out = json!({
        "bench": "train",
        "history": a.history,
        "preset": format!("{:?}", a.preset).to_lowercase(),
        "image_size": a.image_size,
        "depth": a.depth,
        "batch": a.batch,
        "steps": a.steps,
        "environment": environment(),
        "results": results,
    });
    print(&out, a.json)
}

fn options(
    a: &TrainArgs,
    history: HistoryConfig,
    out: PathBuf,
    threads: usize,
    warm: usize,
) -> TrainOptions {
    let steps = a.steps + warm;
    TrainOptions {
        data: a.data.clone(),
        out,
        policy: Default::default(),
        preset: a.preset,
        dims: DimsOverride {
            image_size: a.image_size,
            patch_size: None,
            depth: a.depth,
            kv_heads: None,
        },
        history,
        chunk: 10,
        steps,
        batch: a.batch,
        lr: 3e-4,
        min_lr: 1e-5,
        warmup: 10,
        decay_steps: None,
        weight_decay: 1e-4,
        clip: 1.0,
        seed: 0,
        episodes: Some(a.episodes),
        ema_decay: 0.999,
        oversample: None,
        checkpoint_every: 0,
        log_every: steps,
        threads,
        init: None,
    }
}
