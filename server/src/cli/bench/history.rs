//! `fibvla bench history`: the history machinery through the engine, per
//! sampling scheme, caches on and off, configurations interleaved step by
//! step so machine drift hits all alike.

use super::{
    bench_checkpoint, environment, mean, median, moving_frame, print, ratio_ci, stats, CAMERAS,
};
use anyhow::Result;
use clap::Args;
use fibvla::engine::ChunkWhen;
use fibvla::model::make::Preset;
use fibvla::model::{Kernels, LoadedCheckpoint};
use serde_json::json;
use std::path::PathBuf;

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
    /// Actions executed per chunk, the same for every configuration, so
    /// all of them infer at the same steps and each request pairs with
    /// pi0's at that step (the ratios' intervals are paired).
    #[arg(long, default_value_t = 3)]
    pub execute_steps: u32,
    /// Caches to run each configuration with (comma-separated): `on`
    /// only halves the run when the cache-off figures are not wanted.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "on,off")]
    pub caches: Vec<Cache>,
    #[arg(long, default_value = "target/bench-checkpoints")]
    pub dir: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// Whether a configuration's engine keeps its caches (frames, masks,
/// vision tokens) between requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Cache {
    On,
    Off,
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

async fn subject(
    dir: &std::path::Path,
    config: &str,
    cache: bool,
    execute_steps: u32,
) -> Result<Subject> {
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
            execute_steps: Some(execute_steps),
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
        rtc_delay: None,
        resent: false,
    };
    let Some(ticket) = s.engine.observe(obs, ChunkWhen::Due).await? else {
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

pub fn run(args: HistoryArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let mut subjects = Vec::new();
    for name in &args.configs {
        let history = config_history(name)?;
        let dir = bench_checkpoint(&args.dir, args.preset, &history, name, &CAMERAS)?;
        for &cache in &args.caches {
            let on = cache == Cache::On;
            subjects.push(rt.block_on(subject(&dir, name, on, args.execute_steps))?);
        }
    }
    // Interleaved: every subject takes step t before any takes t + 1, so
    // machine drift hits all configurations alike; the order turns round
    // every step, so no configuration always follows the same one.
    for step in 0..args.steps {
        let frames: Vec<bytes::Bytes> = (0..2)
            .map(|c| moving_frame(step, args.frame_size, c).into())
            .collect();
        let n = subjects.len();
        for i in 0..n {
            let k = if step % 2 == 0 { i } else { n - 1 - i };
            rt.block_on(feed(&mut subjects[k], step, &frames))?;
        }
    }
    let pi0 = |cache: bool| {
        subjects
            .iter()
            .find(|s| s.config == "pi0" && s.cache == cache)
    };
    let results: Vec<serde_json::Value> = subjects
        .iter()
        .map(|s| {
            let info = s.engine.info();
            let total = stats(&s.total);
            let base = pi0(s.cache);
            let ratio = match (median(&s.total), base.and_then(|p| median(&p.total))) {
                (Some(m), Some(p)) if p > 0.0 => json!(m / p),
                _ => json!(null),
            };
            // Same steps for every subject: request i of each is paired.
            let mean_ratio = match base {
                Some(p) if !p.total.is_empty() && p.total.len() == s.total.len() => {
                    let (r, ci) = ratio_ci(&s.total, &p.total);
                    json!({"ratio": r, "ci95": ci})
                }
                _ => json!(null),
            };
            json!({
                "config": s.config,
                "cache": s.cache,
                "median_ms": total["median_ms"],
                "p90_ms": total["p90_ms"],
                "ratio_to_pi0": ratio,
                "mean_ratio_to_pi0": mean_ratio,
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
    let out = json!({
        "preset": format!("{:?}", args.preset).to_lowercase(),
        "steps": args.steps,
        "frame_size": args.frame_size,
        "cameras": 2,
        "environment": environment(),
        "results": results,
    });
    print(&out, args.json)
}
