//! `fibvla train`: flow-matching training on recorded episodes, and
//! `fibvla train --resume DIR` to continue a stopped run.

use super::model_tools::history_from_arg;
use anyhow::{bail, Context, Result};
use clap::Args;
use fibvla::model::config::Policy;
use fibvla::model::make::Preset;
use fibvla::model::CheckpointConfig;
use fibvla::train::{
    resume, train, DimsOverride, Oversample, ResumeOverrides, StepInfo, TrainOptions, TrainReport,
};
use indicatif::{ProgressBar, ProgressStyle};
use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Continue the run saved in this output directory (its options are
    /// kept; --steps, --decay-steps, --checkpoint-every and --data, a
    /// curriculum's next dataset, may change).
    #[arg(long, conflicts_with = "out")]
    resume: Option<PathBuf>,
    /// Fine-tune: start from this checkpoint's weights, with its history,
    /// size, chunk and normalisation (a new optimiser and schedule).
    #[arg(long, conflicts_with_all = ["resume", "policy", "preset", "image_size", "patch_size", "depth", "kv_heads", "chunk", "execute_steps", "relative_actions", "history"])]
    init: Option<PathBuf>,
    /// The policy a run from scratch trains (LeRobot's `type`).
    #[arg(long, value_enum, default_value = "pi0")]
    policy: Policy,
    /// A dataset recorded by `fibvla-sim record` (docs/episodes.md).
    #[arg(long, required_unless_present = "resume")]
    data: Option<PathBuf>,
    /// Output checkpoint directory (LeRobot layout, `fibvla serve --checkpoint` loads it).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// History: a preset (none, fibvla, wo-cte, wo-sampling, …) or a fibvla.json file
    /// [default: fibvla].
    #[arg(long)]
    history: Option<String>,
    /// Model size.
    #[arg(long, value_enum, default_value = "tiny")]
    preset: Preset,
    /// Input image side (default: the preset's; 64 keeps shell-game's camera resolution).
    #[arg(long)]
    image_size: Option<usize>,
    /// Vision patch side (default: the preset's).
    #[arg(long)]
    patch_size: Option<usize>,
    /// Layers of the VLM and of the action expert (default: the preset's).
    #[arg(long)]
    depth: Option<usize>,
    /// Key/value heads of the VLM and of the action expert (default: the
    /// preset's; must divide the 8 query heads).
    #[arg(long)]
    kv_heads: Option<usize>,
    /// Actions per chunk (H) [default: 10].
    #[arg(long)]
    chunk: Option<usize>,
    /// Actions executed per request (L); overrides the history preset's.
    #[arg(long)]
    execute_steps: Option<u32>,
    /// Predict actions relative to the current state (stored in fibvla.json;
    /// the server adds the state back).
    #[arg(long)]
    relative_actions: bool,
    /// Steps in all [default: 3000; a resumed run keeps its own unless given].
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    /// Learning rate at the end of the decay.
    #[arg(long, default_value_t = 1e-5)]
    min_lr: f64,
    #[arg(long, default_value_t = 1000)]
    warmup: usize,
    /// Steps of the final cosine decay; before it the rate holds at --lr
    /// (warmup-stable-decay, so a run can be extended). Default: all steps
    /// after warm-up (plain cosine).
    #[arg(long)]
    decay_steps: Option<usize>,
    #[arg(long, default_value_t = 1e-4)]
    weight_decay: f64,
    /// Gradient clipping (global L2 norm).
    #[arg(long, default_value_t = 1.0)]
    clip: f64,
    /// Maximum EMA decay of the saved weights (0: save the raw weights).
    #[arg(long, default_value_t = 0.999)]
    ema: f64,
    /// Draw episode steps FROM..=TO this many times as often: FROM:TO:FACTOR
    /// (e.g. 4:15:3, the memory task's decision window).
    #[arg(long, value_parser = parse_oversample)]
    oversample: Option<Oversample>,
    /// Save the run's state every K steps, 0: at the end only [default: 500;
    /// a resumed run keeps its own unless given].
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Steps per point of the loss curve (default: steps / 50).
    #[arg(long)]
    log_every: Option<usize>,
    /// Threads a batch is split over (data parallel).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train on the first N episodes only.
    #[arg(long)]
    episodes: Option<usize>,
    /// No progress bar or log lines (CI).
    #[arg(long)]
    quiet: bool,
}

fn parse_oversample(s: &str) -> Result<Oversample, String> {
    let parts: Vec<&str> = s.split(':').collect();
    let [from, to, factor] = parts[..] else {
        return Err(format!("{s:?}: expected FROM:TO:FACTOR, e.g. 4:15:3"));
    };
    let num = |x: &str| x.parse::<usize>().map_err(|e| format!("{x:?}: {e}"));
    Ok(Oversample {
        from: num(from)?,
        to: num(to)?,
        factor: factor.parse().map_err(|e| format!("{factor:?}: {e}"))?,
    })
}

/// Set once SIGINT or SIGTERM arrives: the run then stops after the step
/// under way and saves its state, so a stopped run loses no step to
/// `--resume` (a kill between checkpoints would lose up to K of them).
fn stop_on_signal() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let set = flag.clone();
    std::thread::spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        else {
            return;
        };
        rt.block_on(async {
            use tokio::signal::unix::{signal, SignalKind};
            let Ok(mut term) = signal(SignalKind::terminate()) else {
                return;
            };
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            eprintln!("stopping after this step and saving the run (continue it with --resume)");
            set.store(true, Ordering::Relaxed);
        });
    });
    flag
}

pub fn run(a: TrainArgs) -> Result<()> {
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let quiet = a.quiet;
    let interactive = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut display = Display::new(quiet, interactive);
    let stop = stop_on_signal();
    let mut progress = |s: &StepInfo| {
        if stop.load(Ordering::Relaxed) {
            return ControlFlow::Break(());
        }
        display.step(s)
    };
    let report = if let Some(dir) = &a.resume {
        let overrides = ResumeOverrides {
            data: a.data.clone(),
            steps: a.steps,
            decay_steps: a.decay_steps,
            checkpoint_every: a.checkpoint_every,
        };
        resume(dir, &overrides, &command, &mut progress)
            .with_context(|| format!("resuming the run in {}", dir.display()))?
    } else {
        let opts = options(a)?;
        train(&opts, &command, &mut progress)
            .with_context(|| format!("training on {}", opts.data.display()))?
    };
    display.finish();
    print_summary(&report);
    Ok(())
}

fn options(a: TrainArgs) -> Result<TrainOptions> {
    let (Some(data), Some(out)) = (a.data, a.out) else {
        bail!("--data and --out are needed to start a run");
    };
    let (policy, history, chunk) = match &a.init {
        Some(from) => {
            let config = CheckpointConfig::load(from)
                .with_context(|| format!("--init {}", from.display()))?;
            (config.pi0.policy()?, config.history, config.pi0.chunk_size)
        }
        None => {
            let mut history = history_from_arg(a.history.as_deref().unwrap_or("fibvla"))?;
            if let Some(l) = a.execute_steps {
                history.execute_steps = l;
            }
            history.relative_actions |= a.relative_actions;
            (a.policy, history, a.chunk.unwrap_or(10))
        }
    };
    let steps = a.steps.unwrap_or(3000);
    Ok(TrainOptions {
        data,
        out,
        policy,
        preset: a.preset,
        dims: DimsOverride {
            image_size: a.image_size,
            patch_size: a.patch_size,
            depth: a.depth,
            kv_heads: a.kv_heads,
        },
        history,
        chunk,
        steps,
        batch: a.batch,
        lr: a.lr,
        min_lr: a.min_lr,
        warmup: a.warmup,
        decay_steps: a.decay_steps,
        weight_decay: a.weight_decay,
        clip: a.clip,
        seed: a.seed,
        episodes: a.episodes,
        ema_decay: a.ema,
        oversample: a.oversample,
        checkpoint_every: a.checkpoint_every.unwrap_or(500),
        log_every: a.log_every.unwrap_or((steps / 50).max(1)),
        threads: a.threads,
        init: a.init,
    })
}

/// A progress bar on a terminal; otherwise a line every 5 % (with rate
/// and ETA) unless quiet.
struct Display {
    bar: ProgressBar,
    lines: bool,
    started: Instant,
    first: Option<usize>,
    smoothed: Option<f64>,
}

impl Display {
    fn new(quiet: bool, interactive: bool) -> Self {
        let bar = if quiet || !interactive {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(0)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Self {
            bar,
            lines: !quiet && !interactive,
            started: Instant::now(),
            first: None,
            smoothed: None,
        }
    }

    fn step(&mut self, s: &StepInfo) -> ControlFlow<()> {
        let first = *self.first.get_or_insert(s.step);
        let e = self.smoothed.map_or(s.loss, |m| 0.98 * m + 0.02 * s.loss);
        self.smoothed = Some(e);
        self.bar.set_length(s.steps as u64);
        self.bar.set_position(s.step as u64 + 1);
        self.bar.set_message(format!("loss {e:.4} lr {:.2e}", s.lr));
        let every = (s.steps / 20).max(1);
        if self.lines && (s.step + 1).is_multiple_of(every) {
            let elapsed = self.started.elapsed().as_secs_f64();
            let per_step = elapsed / (s.step + 1 - first) as f64;
            eprintln!(
                "step {}/{}: loss {e:.4} lr {:.2e} ({:.3} s/step, {:.0} s elapsed, ETA {:.0} s)",
                s.step + 1,
                s.steps,
                s.lr,
                per_step,
                elapsed,
                per_step * (s.steps - s.step - 1) as f64
            );
        }
        ControlFlow::Continue(())
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

fn print_summary(report: &TrainReport) {
    println!(
        "{}",
        serde_json::json!({
            "out": report.options.out,
            "env": report.env,
            "episodes": report.episodes,
            "samples": report.samples,
            "parameters": report.parameters,
            "steps": report.steps_done,
            "seconds": report.seconds,
            "samples_per_second": report.samples_per_second,
            "first_loss": report.first_loss,
            "final_loss": report.final_loss,
        })
    );
}
