//! `fibvla make-checkpoint` and `fibvla infer`.

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use fibvla::model::batch_file::read_batch;
use fibvla::model::config::{HistoryConfig, HISTORY_PRESETS};
use fibvla::model::lerobot::rows_from_batch;
use fibvla::model::make::{make_checkpoint, MakeOptions, Preset};
use fibvla::model::rtc::{Leftover, PrefixSchedule, RtcParams};
use fibvla::model::{Kernels, LoadedCheckpoint, Policy};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct MakeArgs {
    /// Model size.
    #[arg(long, value_enum, default_value = "tiny")]
    pub preset: Preset,
    /// LeRobot policy type written to config.json (its weights and processors).
    #[arg(long, value_enum, default_value = "pi0")]
    pub policy: Policy,
    /// Seed of the random weights (same seed, same checkpoint).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (LeRobot layout).
    #[arg(long)]
    pub out: PathBuf,
    /// Sizes from a dims.json instead of the preset's (pi0 and pi0.5),
    /// e.g. the real widths with few layers, to time each full-size
    /// component (tests/reference/README.md has the schema).
    #[arg(long)]
    pub dims: Option<PathBuf>,
    #[arg(long, default_value_t = 8)]
    pub state_dim: usize,
    #[arg(long, default_value_t = 7)]
    pub action_dim: usize,
    /// Camera names, in slot order.
    #[arg(long, value_delimiter = ',', default_value = "image,wrist_image")]
    pub cameras: Vec<String>,
    /// Actions per chunk.
    #[arg(long, default_value_t = 50)]
    pub chunk: usize,
    /// History: a preset (none, fibvla, fibvla-slot, wo-cte, wo-sampling,
    /// logarithmic, long-short, dense10) or a fibvla.json file.
    #[arg(long, default_value = "none")]
    pub history: String,
}

pub fn history_from_arg(arg: &str) -> Result<HistoryConfig> {
    if let Some(h) = HistoryConfig::preset(arg) {
        return Ok(h);
    }
    let text = std::fs::read_to_string(arg).with_context(|| {
        format!(
            "--history {arg:?} is neither a preset ({}) nor a readable file",
            HISTORY_PRESETS.join(", ")
        )
    })?;
    let h: HistoryConfig = serde_json::from_str(&text).with_context(|| format!("parsing {arg}"))?;
    h.validate()?;
    Ok(h)
}

pub fn make(args: MakeArgs) -> Result<()> {
    let mut opts = MakeOptions::new(args.preset, args.seed);
    if args.cameras.is_empty() || args.cameras.iter().any(|c| c.is_empty()) {
        bail!("--cameras needs at least one non-empty name");
    }
    if args.state_dim == 0 || args.state_dim > 32 || args.action_dim == 0 || args.action_dim > 32 {
        bail!("--state-dim and --action-dim must be within 1..=32 (pi0 pads to 32)");
    }
    if args.chunk == 0 {
        bail!("--chunk must be at least 1");
    }
    opts.cameras = args.cameras;
    opts.state_dim = args.state_dim;
    opts.action_dim = args.action_dim;
    opts.chunk = args.chunk;
    opts.history = history_from_arg(&args.history)?;
    opts.set_policy(args.policy, args.preset)?;
    if let Some(path) = &args.dims {
        if args.policy == Policy::SmolVla {
            bail!("--dims sizes pi0 and pi0.5; SmolVLA's sizes come from its VLM's configuration");
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("--dims {}: cannot read it", path.display()))?;
        opts.dims = serde_json::from_str(&text)
            .with_context(|| format!("--dims {}: not a dims.json", path.display()))?;
        opts.standard_dims = false;
    }
    make_checkpoint(&opts, &args.out)?;
    let sizes = match &args.dims {
        Some(path) => format!("the sizes of {}", path.display()),
        None => format!("{:?}", args.preset),
    };
    println!(
        "wrote a {} checkpoint ({sizes}) to {}",
        args.policy.name(),
        args.out.display()
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct InferArgs {
    /// A LeRobot pi0 or pi05 checkpoint directory (config.json + model.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A LeRobot batch as LeRobot saves it: observation.images.<camera>
    /// [B,3,H,W] in [0,1], observation.state [B,S] (any float dtype),
    /// observation.language.tokens [B,T] (int64 or any integer),
    /// observation.language.attention_mask [B,T] (bool or u8), optional
    /// noise [B,chunk,32].
    #[arg(long)]
    pub inputs: PathBuf,
    /// Where to write `actions` [B,chunk,action_dim] and `actions_padded`.
    #[arg(long)]
    pub output: PathBuf,
    /// Seed of the noise when the batch has none.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Real-time chunking, applied when the batch holds
    /// `rtc.prev_chunk_left_over` f32 [B,T,A] (normalised model space, the
    /// previous chunk from this step on): the steps that run before the
    /// chunk arrives.
    #[arg(long, default_value_t = 0)]
    pub rtc_delay: usize,
    /// Where the soft prefix mask ends (LeRobot's `execution_horizon`).
    #[arg(long, default_value_t = RtcParams::default().execution_horizon)]
    pub rtc_execution_horizon: usize,
    #[arg(long, value_enum, default_value_t = RtcParams::default().schedule)]
    pub rtc_schedule: PrefixSchedule,
    /// β, the clip of the guidance weight.
    #[arg(long, default_value_t = RtcParams::default().max_guidance_weight)]
    pub rtc_max_guidance_weight: f32,
}

/// The batch's RTC leftovers, one per row, when it has them.
fn leftovers_from_batch(
    batch: &std::collections::HashMap<String, Tensor>,
    rows: usize,
    args: &InferArgs,
) -> Result<Vec<Leftover>> {
    let Some(t) = batch.get("rtc.prev_chunk_left_over") else {
        return Ok(Vec::new());
    };
    let (b, steps, dims) = t
        .dims3()
        .context("rtc.prev_chunk_left_over must be [B, T, action_dim]")?;
    if b != rows {
        bail!("rtc.prev_chunk_left_over has {b} rows, the batch {rows}");
    }
    let params = RtcParams {
        schedule: args.rtc_schedule,
        max_guidance_weight: args.rtc_max_guidance_weight,
        execution_horizon: args.rtc_execution_horizon,
    };
    (0..b)
        .map(|i| {
            Ok(Leftover {
                actions: t
                    .get(i)?
                    .to_dtype(candle_core::DType::F32)?
                    .flatten_all()?
                    .to_vec1()?,
                steps,
                dims,
                inference_delay: args.rtc_delay,
                params,
            })
        })
        .collect()
}

pub fn infer(args: InferArgs) -> Result<()> {
    let device = Device::Cpu;
    let ckpt = LoadedCheckpoint::load(&args.checkpoint, &device, Kernels::Fast)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let batch = read_batch(&args.inputs, &device)?;
    let rows = rows_from_batch(ckpt.model.spec(), &batch, args.seed)?;
    let leftovers = leftovers_from_batch(&batch, rows.len(), &args)?;
    let guides: Vec<Option<&Leftover>> = leftovers.iter().map(Some).collect();
    let (padded, timing) = ckpt.model.sample_actions_rtc(&rows, &guides, None)?;
    let action_dim = ckpt.model.spec().action_dim;
    let actions = padded.narrow(2, 0, action_dim)?.contiguous()?;
    let out: std::collections::HashMap<String, Tensor> = [
        ("actions".to_string(), actions),
        ("actions_padded".to_string(), padded),
    ]
    .into();
    candle_core::safetensors::save(&out, &args.output)
        .with_context(|| format!("writing {}", args.output.display()))?;
    println!(
        "{}",
        serde_json::json!({
            "batch": rows.len(),
            "rtc": !leftovers.is_empty(),
            "output": args.output.display().to_string(),
            "vision_ms": timing.vision_ms,
            "prefix_ms": timing.prefix_ms,
            "denoise_ms": timing.denoise_total_ms(),
        })
    );
    Ok(())
}
