//! `fibvla bench`: measurements, never assertions. `model` times one
//! inference per stage on a checkpoint (generated from a preset or given).

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use fibvla::imaging::PlanarImage;
use fibvla::model::make::{make_checkpoint, MakeOptions, Preset};
use fibvla::model::{Kernels, LoadedCheckpoint, PreparedRow, SlotInput};
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Per-stage latency of the model alone (vision, prefix, denoise).
    Model(ModelArgs),
    /// The history machinery through the engine: per-request preprocessing
    /// work and time for each sampling scheme, caches on and off.
    History(HistoryArgs),
}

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

/// Median and p90 of samples (ms).
pub fn stats(samples: &[f64]) -> serde_json::Value {
    let mut s = samples.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    json!({"median_ms": q(0.5), "p90_ms": q(0.9), "n": s.len()})
}

/// A generated checkpoint for (preset, history), made once.
pub fn bench_checkpoint(
    dir: &std::path::Path,
    preset: Preset,
    history: &str,
    cameras: &[&str],
) -> Result<PathBuf> {
    let path = dir.join(format!("{preset:?}-{history}-{}", cameras.join("+")).to_lowercase());
    if !path.join("model.safetensors").exists() {
        let mut opts = MakeOptions::new(preset, 0);
        opts.history = super::model_tools::history_from_arg(history)?;
        opts.cameras = cameras.iter().map(|c| c.to_string()).collect();
        make_checkpoint(&opts, &path).with_context(|| format!("generating {}", path.display()))?;
    }
    Ok(path)
}

/// A request with every slot filled with a random-ish image.
pub fn synthetic_row(ckpt: &LoadedCheckpoint, seed: u64) -> PreparedRow {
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

pub fn model(args: ModelArgs) -> Result<()> {
    let dir = match &args.checkpoint {
        Some(d) => d.clone(),
        None => bench_checkpoint(
            &args.dir,
            args.preset,
            &args.history,
            &["image", "wrist_image"],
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
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let out = json!({
        "checkpoint": dir.display().to_string(),
        "batch": args.batch,
        "threads": threads,
        "vision": stats(&vision),
        "prefix": stats(&prefix),
        "denoise": stats(&denoise),
        "total": stats(&total),
        "build": if cfg!(debug_assertions) { "debug" } else { "release" },
    });
    if args.json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct HistoryArgs {
    /// Model size of the generated checkpoints (one per configuration).
    #[arg(long, value_enum, default_value = "small")]
    pub preset: Preset,
    /// Configurations to compare (comma-separated): pi0, fibvla-channels,
    /// fibvla-slot, fibonacci, logarithmic, long-short, dense10, or any
    /// history preset.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "pi0,fibvla-channels,fibvla-slot,fibonacci,logarithmic,long-short,dense10"
    )]
    pub configs: Vec<String>,
    /// Control steps per episode (a request every L of them).
    #[arg(long, default_value_t = 40)]
    pub steps: u64,
    /// Side of the JPEG frames the client sends (LIBERO renders 256).
    #[arg(long, default_value_t = 256)]
    pub frame_size: u32,
    #[arg(long, default_value = "target/bench-checkpoints")]
    pub dir: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// The history preset behind a benchmark configuration name. `fibonacci`
/// is FibVLA's sampling with CTE but without state history, so that it,
/// `logarithmic` and `long-short` differ in the sampling scheme only.
fn config_history(name: &str) -> Result<fibvla::model::HistoryConfig> {
    use fibvla::model::HistoryConfig;
    let preset = match name {
        "pi0" => "none",
        "fibvla-channels" => "fibvla",
        "fibonacci" => "fibvla",
        other => other,
    };
    let mut h = HistoryConfig::preset(preset).ok_or_else(|| {
        anyhow::anyhow!("--configs: {name:?} is not a configuration or history preset")
    })?;
    if matches!(name, "fibonacci" | "logarithmic" | "long-short") {
        h.state_history = false;
    }
    Ok(h)
}

/// A frame with a square that moves with the step, JPEG-encoded (what a
/// camera client sends).
fn moving_frame(step: u64, size: u32, camera: u32) -> Vec<u8> {
    let side = (size / 5).max(1);
    let span = size.saturating_sub(side).max(1);
    let x0 = (step as u32 * 7 + camera * 31) % span;
    let y0 = (step as u32 * 3 + camera * 17) % span;
    let img = image::RgbImage::from_fn(size, size, |x, y| {
        if (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y) {
            image::Rgb([230, 40, 40])
        } else {
            image::Rgb([(x * 255 / size) as u8, (y * 255 / size) as u8, 90])
        }
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(&img)
        .map(|_| out)
        .unwrap_or_default()
}

/// One configuration under test: its engine, session and samples.
struct Subject {
    config: String,
    cache: bool,
    engine: fibvla::engine::Engine,
    session: String,
    total: Vec<f64>,
    preprocess: Vec<f64>,
    vision: Vec<f64>,
    prefix: Vec<f64>,
    denoise: Vec<f64>,
    frames_computed: Vec<f64>,
    frames_reused: Vec<f64>,
    pairs_computed: Vec<f64>,
    pairs_reused: Vec<f64>,
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len().max(1) as f64
}

fn median(xs: &[f64]) -> Option<f64> {
    stats(xs)["median_ms"].as_f64()
}

async fn subject(dir: &std::path::Path, config: &str, cache: bool) -> Result<Subject> {
    use fibvla::engine::{Engine, EngineConfig, OpenSession};
    let ckpt = LoadedCheckpoint::load(dir, &candle_core::Device::Cpu, Kernels::Fast)?;
    let engine = Engine::start(
        ckpt,
        EngineConfig {
            cache,
            ..EngineConfig::default()
        },
    )?;
    engine.warm_up().await?;
    let opened = engine
        .open_session(OpenSession {
            instruction: "put the bowl on the plate".into(),
            seed: Some(0),
            ..OpenSession::default()
        })
        .await?;
    Ok(Subject {
        config: config.to_string(),
        cache,
        engine,
        session: opened.session_id,
        total: vec![],
        preprocess: vec![],
        vision: vec![],
        prefix: vec![],
        denoise: vec![],
        frames_computed: vec![],
        frames_reused: vec![],
        pairs_computed: vec![],
        pairs_reused: vec![],
    })
}

/// Feeds one control step to a subject; records the chunk if one was due.
async fn feed(s: &mut Subject, step: u64, frames: &[bytes::Bytes]) -> Result<()> {
    use fibvla::engine::{ImageInput, Observation};
    use fibvla::imaging::ImageFormat;
    let info = s.engine.info().clone();
    let obs = Observation {
        session_id: s.session.clone(),
        step,
        images: info
            .cameras
            .iter()
            .zip(frames)
            .map(|(c, f)| ImageInput {
                camera: c.clone(),
                format: ImageFormat::Jpeg,
                width: 0,
                height: 0,
                data: f.clone(),
            })
            .collect(),
        state: vec![0.1; info.state_dim as usize],
        prompt: None,
    };
    let Some(ticket) = s.engine.observe(obs, false).await? else {
        return Ok(());
    };
    let chunk = ticket.wait().await?;
    // The first request has no history to reuse: steady state only.
    if step > 0 {
        let t = &chunk.timing;
        s.total.push(t.total_ms);
        s.preprocess.push(t.preprocess_ms);
        s.vision.push(t.vision_ms);
        s.prefix.push(t.prefix_ms);
        s.denoise.push(t.denoise_ms);
        s.frames_computed.push(chunk.cache.frames_computed as f64);
        s.frames_reused.push(chunk.cache.frames_reused as f64);
        s.pairs_computed.push(chunk.cache.pairs_computed as f64);
        s.pairs_reused.push(chunk.cache.pairs_reused as f64);
    }
    Ok(())
}

pub fn history(args: HistoryArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let mut subjects = Vec::new();
    for name in &args.configs {
        let history = config_history(name)?;
        let dir = args
            .dir
            .join(format!("{:?}-bench-{name}", args.preset).to_lowercase());
        if !dir.join("model.safetensors").exists() {
            let mut opts = MakeOptions::new(args.preset, 0);
            opts.history = history;
            make_checkpoint(&opts, &dir)
                .with_context(|| format!("generating {}", dir.display()))?;
        }
        for cache in [true, false] {
            subjects.push(rt.block_on(subject(&dir, name, cache))?);
        }
    }
    // Interleaved: every subject takes step t before any takes t + 1, so
    // machine drift hits all configurations alike.
    for step in 0..args.steps {
        let frames: Vec<bytes::Bytes> = (0..2)
            .map(|c| moving_frame(step, args.frame_size, c).into())
            .collect();
        for s in &mut subjects {
            rt.block_on(feed(s, step, &frames))?;
        }
    }
    let pi0 = |cache: bool| {
        subjects
            .iter()
            .find(|s| s.config == "pi0" && s.cache == cache)
            .and_then(|s| median(&s.total))
    };
    let results: Vec<serde_json::Value> = subjects
        .iter()
        .map(|s| {
            let info = s.engine.info();
            let total = stats(&s.total);
            let ratio = match (median(&s.total), pi0(s.cache)) {
                (Some(m), Some(p)) if p > 0.0 => json!(m / p),
                _ => json!(null),
            };
            json!({
                "config": s.config,
                "cache": s.cache,
                "median_ms": total["median_ms"],
                "p90_ms": total["p90_ms"],
                "ratio_to_pi0": ratio,
                "stages": {
                    "preprocess": stats(&s.preprocess),
                    "vision": stats(&s.vision),
                    "prefix": stats(&s.prefix),
                    "denoise": stats(&s.denoise),
                },
                "offsets": info.offsets,
                "execute_steps": info.execute_steps,
                "fusion": info.fusion,
                "state_history": info.state_history,
                "work_per_request": {
                    "frames_computed": mean(&s.frames_computed),
                    "frames_reused": mean(&s.frames_reused),
                    "pairs_computed": mean(&s.pairs_computed),
                    "pairs_reused": mean(&s.pairs_reused),
                    "predicted_new_frames": info.new_frames_per_request,
                    "predicted_reused_from_previous": info.reused_from_previous,
                },
            })
        })
        .collect();
    for s in &subjects {
        s.engine.shutdown();
    }
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let out = json!({
        "preset": format!("{:?}", args.preset).to_lowercase(),
        "steps": args.steps,
        "frame_size": args.frame_size,
        "cameras": 2,
        "threads": threads,
        "build": if cfg!(debug_assertions) { "debug" } else { "release" },
        "results": results,
    });
    if args.json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
