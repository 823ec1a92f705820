//! `fibvla train`: flow-matching training of a FibVLA / pi0 checkpoint on
//! recorded episodes (docs/episodes.md), on candle's autograd.
//!
//! The recipe is the paper's, scaled down: pi0's loss (PI0_LEROBOT.md §9,
//! [`Pi0Model::flow_loss`]), flow times from Beta(1.5, 1), AdamW (0.9,
//! 0.95), warm-up then cosine decay, gradient clipping at 1. Inputs come
//! from replaying the episodes through the serving session code
//! ([`samples`]); the output is a LeRobot-layout checkpoint that
//! `fibvla serve --checkpoint` loads, plus `training.json`.

pub mod episodes;
pub mod optim;
pub mod samples;

use crate::engine::session::SessionContext;
use crate::engine::EngineConfig;
use crate::model::flow::{gaussian, sample_time};
use crate::model::make::{options_manifest, random_weights, write_metadata, MakeOptions, Preset};
use crate::model::normalize::write_stats;
use crate::model::weights::Weights;
use crate::model::{HistoryConfig, Kernels, LoadedCheckpoint, ModelError, Pi0Model};
use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("dataset {path}: {why}")]
    Dataset { path: String, why: String },
    #[error("replaying episode {episode} at step {step}: {why}")]
    Replay {
        episode: usize,
        step: usize,
        why: String,
    },
    #[error("invalid training option: {0}")]
    Option(String),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {why}")]
    Io { path: String, why: String },
}

/// What to train.
#[derive(Debug, Clone, Serialize)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    #[serde(skip)]
    pub preset: Preset,
    pub history: HistoryConfig,
    pub chunk: usize,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub min_lr: f64,
    pub warmup: usize,
    pub weight_decay: f64,
    pub clip: f64,
    pub seed: u64,
    /// Use only the first N episodes (all when `None`).
    pub episodes: Option<usize>,
}

/// What a run measured; written to `training.json` beside the weights.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub env: String,
    pub episodes: usize,
    pub samples: usize,
    pub parameters: usize,
    pub seconds: f64,
    pub replay_seconds: f64,
    /// Mean loss over the first and the last 5 % of steps.
    pub first_loss: f64,
    pub final_loss: f64,
    /// (step, mean loss over the preceding interval).
    pub curve: Vec<(usize, f64)>,
    pub options: TrainOptions,
    pub command: String,
}

fn io(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    }
}

impl TrainOptions {
    fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::Option(m.into()));
        if self.steps == 0 || self.batch == 0 {
            return bad("steps and batch must be at least 1");
        }
        if self.chunk == 0 || self.history.execute_steps as usize > self.chunk {
            return bad("need 1 <= execute_steps <= chunk");
        }
        if !(self.lr > 0.0 && self.min_lr >= 0.0 && self.min_lr <= self.lr) {
            return bad("need lr > 0 and 0 <= min_lr <= lr");
        }
        if self.clip <= 0.0 {
            return bad("clip must be positive");
        }
        Ok(())
    }
}

/// Progress callback: (step, loss, learning rate).
pub type Progress<'a> = &'a mut dyn FnMut(usize, f64, f64);

/// Trains and writes the checkpoint to `opts.out`.
pub fn train(
    opts: &TrainOptions,
    command: &str,
    progress: Progress,
) -> Result<TrainReport, TrainError> {
    opts.validate()?;
    let started = Instant::now();
    let meta = episodes::read_meta(&opts.data)?;
    let take = opts
        .episodes
        .unwrap_or(meta.episodes.len())
        .min(meta.episodes.len());
    let eps: Vec<_> = meta.episodes[..take]
        .iter()
        .map(|e| episodes::read_episode(&opts.data, &meta, e))
        .collect::<Result<_, _>>()?;

    // The checkpoint's files first: training reads its spec, tokenizer and
    // normaliser back from them exactly as `fibvla serve` will.
    let mut make = MakeOptions::new(opts.preset, opts.seed);
    make.cameras = meta.cameras.iter().map(|c| c.name.clone()).collect();
    make.state_dim = meta.state_dim;
    make.action_dim = meta.action_dim;
    make.chunk = opts.chunk;
    make.history = opts.history.clone();
    write_metadata(&make, &opts.out)?;
    write_stats(
        &opts.out,
        &samples::mean_std(eps.iter().flat_map(|e| e.states.iter()), meta.state_dim),
        &samples::mean_std(eps.iter().flat_map(|e| e.actions.iter()), meta.action_dim),
    )?;
    let device = Device::Cpu;
    let init = random_weights(&options_manifest(&make)?, &make.dims, opts.seed, &device)?;
    let weights_path = opts.out.join(crate::model::config::WEIGHTS_FILE);
    candle_core::safetensors::save(&init, &weights_path)?;
    let ckpt = LoadedCheckpoint::load(&opts.out, &device, Kernels::Autograd)?;
    let spec = ckpt.model.spec().clone();
    let limits = EngineConfig {
        cache: false,
        ..EngineConfig::default()
    };
    let ctx = SessionContext::new(
        &spec,
        ckpt.tokenizer.map(Arc::new),
        ckpt.normalizer.clone(),
        opts.history.execute_steps,
        &limits,
    )
    .map_err(ModelError::from)?;

    let replay_started = Instant::now();
    let mut data = Vec::new();
    for (i, e) in eps.iter().enumerate() {
        data.extend(samples::replay(i, e, &ctx, opts.history.execute_steps)?);
    }
    let replay_seconds = replay_started.elapsed().as_secs_f64();
    drop(eps);

    let mut names: Vec<String> = init.keys().cloned().collect();
    names.sort();
    let vars: Vec<Var> = names
        .iter()
        .map(|n| Var::from_tensor(&init[n]))
        .collect::<Result<_, _>>()?;
    let parameters = vars.iter().map(|v| v.elem_count()).sum();
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: opts.lr,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: opts.weight_decay,
        },
    )?;

    let mut rng = rand::rngs::StdRng::seed_from_u64(opts.seed ^ 0x0074_7261_696e);
    let (chunk, pad) = (spec.chunk, spec.action_pad);
    let mut losses = Vec::with_capacity(opts.steps);
    let mut curve = Vec::new();
    let every = (opts.steps / 50).max(1);
    for step in 0..opts.steps {
        let lr = optim::learning_rate(step, opts.warmup, opts.steps, opts.lr, opts.min_lr);
        opt.set_learning_rate(lr);
        // The model is rebuilt from the variables each step: construction
        // derives tensors (patch-kernel splits) that must see new values.
        let w = Weights::from_map(
            names
                .iter()
                .cloned()
                .zip(vars.iter().map(|v| v.as_tensor().clone()))
                .collect::<HashMap<_, _>>(),
        );
        let model = Pi0Model::new(spec.clone(), &w, Kernels::Autograd, &device)
            .map_err(ModelError::from)?;
        let mut rows = Vec::with_capacity(opts.batch);
        let mut targets = Vec::with_capacity(opts.batch * chunk * pad);
        let mut times = Vec::with_capacity(opts.batch);
        for _ in 0..opts.batch {
            let s = &data[rng.random_range(0..data.len())];
            let mut row = s.row.clone();
            row.noise = gaussian(rng.random(), chunk * pad);
            rows.push(row);
            targets.extend_from_slice(&s.actions);
            times.push(sample_time(&mut rng, 1.5, 0.999, 0.001));
        }
        let actions = Tensor::from_vec(targets, (opts.batch, chunk, pad), &device)?;
        let loss = model.flow_loss(&rows, &actions, &times)?;
        let value = loss.to_scalar::<f32>()? as f64;
        if !value.is_finite() {
            return Err(TrainError::Option(format!(
                "the loss became {value} at step {step}; lower --lr"
            )));
        }
        let mut grads = loss.backward()?;
        optim::clip_grad_norm(&vars, &mut grads, opts.clip)?;
        opt.step(&grads)?;
        losses.push(value);
        if (step + 1) % every == 0 || step + 1 == opts.steps {
            let from = curve.last().map_or(0, |&(s, _)| s);
            let window = &losses[from..];
            curve.push((step + 1, window.iter().sum::<f64>() / window.len() as f64));
        }
        progress(step, value, lr);
    }

    let trained: HashMap<String, Tensor> = names
        .iter()
        .cloned()
        .zip(vars.iter().map(|v| v.as_tensor().detach()))
        .collect();
    candle_core::safetensors::save(&trained, &weights_path)?;
    let tail = (opts.steps / 20).max(1);
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len().max(1) as f64;
    let report = TrainReport {
        env: meta.env.clone(),
        episodes: take,
        samples: data.len(),
        parameters,
        seconds: started.elapsed().as_secs_f64(),
        replay_seconds,
        first_loss: mean(&losses[..tail.min(losses.len())]),
        final_loss: mean(&losses[losses.len().saturating_sub(tail)..]),
        curve,
        options: opts.clone(),
        command: command.to_string(),
    };
    let path = opts.out.join("training.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| io(&path, e))?;
    std::fs::write(&path, text + "\n").map_err(|e| io(&path, e))?;
    Ok(report)
}
