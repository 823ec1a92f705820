//! `fibvla train`: flow-matching training of a FibVLA / pi0 checkpoint on
//! recorded episodes (docs/episodes.md), on candle's autograd.
//!
//! The recipe is the paper's, scaled down: pi0's loss
//! ([`Pi0Model::flow_loss`]), flow times from Beta(1.5, 1), AdamW (0.9,
//! 0.95) with warm-up, a stable phase and cosine decay, gradient clipping at
//! 1, an EMA of the weights (what the checkpoint stores). Inputs come from
//! replaying the episodes through the serving session code ([`samples`]);
//! the output is a LeRobot-layout checkpoint that `fibvla serve
//! --checkpoint` loads, plus `training.json`.
//!
//! A run saves its whole state every `checkpoint_every` steps
//! ([`state`]) and [`resume`] continues it: N steps in one go and N/2 +
//! resume + N/2 give the same weights bit for bit.

pub mod episodes;
pub mod optim;
pub mod samples;
pub mod state;

use crate::engine::session::SessionContext;
use crate::engine::EngineConfig;
use crate::model::flow::{gaussian, sample_time};
use crate::model::make::{options_manifest, random_weights, write_metadata, MakeOptions, Preset};
use crate::model::normalize::write_stats;
use crate::model::weights::Weights;
use crate::model::{HistoryConfig, Kernels, LoadedCheckpoint, ModelError, ModelSpec, Pi0Model};
use candle_core::{Device, Tensor, Var};
use optim::{AdamParams, AdamW, Ema};
use rand::{Rng, SeedableRng};
use samples::Sample;
use serde::{Deserialize, Serialize};
use state::{RunMeta, RunState};
use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Why a training run could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The dataset is unreadable or inconsistent.
    #[error("dataset {path}: {why}")]
    Dataset {
        /// The dataset directory or file.
        path: String,
        /// What is wrong with it.
        why: String,
    },
    /// Replaying an episode through the history pipeline failed.
    #[error("replaying episode {episode} at step {step}: {why}")]
    Replay {
        /// Index of the episode in the dataset.
        episode: usize,
        /// The control step within it.
        step: usize,
        /// What failed.
        why: String,
    },
    /// The options are inconsistent; says which bound was broken.
    #[error("invalid training option: {0}")]
    Option(String),
    /// Building, loading or saving the model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// Reading or writing a run file failed.
    #[error("{path}: {why}")]
    Io {
        /// The file or directory.
        path: String,
        /// The I/O (or encoding) error's text.
        why: String,
    },
}

/// Episode steps `[from, to]` drawn `factor` times as often as the others
/// (e.g. the decision window of the memory task).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Oversample {
    /// First episode step drawn more often.
    pub from: usize,
    /// Last episode step drawn more often (inclusive).
    pub to: usize,
    /// How many times as often (> 0).
    pub factor: f64,
}

/// Size changes on top of the preset (the memory rungs' larger input and
/// deeper streams).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DimsOverride {
    /// Side of the (square) input image, in pixels.
    pub image_size: Option<usize>,
    /// Side of a vision patch, in pixels.
    pub patch_size: Option<usize>,
    /// Layers of both Gemma streams (pi0 pairs them layer by layer).
    pub depth: Option<usize>,
    /// Key/value heads of both streams (their joint attention shares the
    /// K/V geometry); more than one gives the tiny model's 8-wide heads
    /// more than one shared key space.
    pub kv_heads: Option<usize>,
}

impl DimsOverride {
    /// Writes the overridden sizes into `dims`, leaving the others.
    pub fn apply(&self, dims: &mut crate::model::ModelDims) {
        if let Some(s) = self.image_size {
            dims.image_size = s;
        }
        if let Some(p) = self.patch_size {
            dims.vision.patch_size = p;
        }
        if let Some(d) = self.depth {
            dims.vlm.depth = d;
            dims.expert.depth = d;
        }
        if let Some(k) = self.kv_heads {
            dims.vlm.num_kv_heads = k;
            dims.expert.num_kv_heads = k;
        }
    }
}

/// What to train.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOptions {
    /// The episode dataset directory.
    pub data: PathBuf,
    /// Output directory: the checkpoint, `training.json` and the run's state.
    pub out: PathBuf,
    /// What a run from scratch trains: pi0, pi0.5 or SmolVLA (a fine-tune
    /// takes its checkpoint's).
    #[serde(default)]
    pub policy: crate::model::config::Policy,
    /// The model size a run from scratch builds.
    pub preset: Preset,
    /// Size changes on top of `preset`.
    #[serde(default)]
    pub dims: DimsOverride,
    /// The history (sampling set, execute steps, CTE) the model is trained with.
    pub history: HistoryConfig,
    /// Actions per predicted chunk.
    pub chunk: usize,
    /// Optimiser steps of the whole run.
    pub steps: usize,
    /// Rows (samples) per step.
    pub batch: usize,
    /// Peak learning rate, reached after warm-up.
    pub lr: f64,
    /// Learning rate at the end of the decay.
    pub min_lr: f64,
    /// Steps of linear warm-up.
    pub warmup: usize,
    /// Steps of the final cosine decay (None: every step after warm-up).
    pub decay_steps: Option<usize>,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// Maximum global gradient norm; larger gradients are scaled down to it.
    pub clip: f64,
    /// Seed of the initial weights and of each step's draws (rows, noise).
    pub seed: u64,
    /// Use only the first N episodes (all when `None`).
    pub episodes: Option<usize>,
    /// Maximum EMA decay of the saved weights (0: no EMA, save the raw ones).
    pub ema_decay: f64,
    /// Draw some episode steps more often (`None`: uniformly).
    pub oversample: Option<Oversample>,
    /// Save the run's state (and the checkpoint) every K steps (0: at the end only).
    pub checkpoint_every: usize,
    /// Steps per point of the loss curve.
    pub log_every: usize,
    /// Rows of a batch are split over this many threads (data parallel).
    pub threads: usize,
    /// Start from this checkpoint's weights and normalisation instead of
    /// random ones (fine-tuning); a fresh optimiser and schedule.
    #[serde(default)]
    pub init: Option<PathBuf>,
}

/// Width in episode steps of one loss bucket.
pub const BUCKET_STEPS: usize = 4;

/// One point of the loss curve: the mean over the steps since the previous
/// point, overall and per episode-step bucket (`[4k, 4k + 4)`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Steps done when the point was taken.
    pub step: usize,
    /// Mean loss over the steps since the previous point.
    pub loss: f64,
    /// Mean loss per bucket over those steps; `None` where no row fell in it.
    pub bucket_loss: Vec<Option<f64>>,
    /// Rows per bucket over those steps.
    pub bucket_rows: Vec<u32>,
}

/// The loss of one episode-step bucket.
#[derive(Debug, Clone, Serialize)]
pub struct BucketLoss {
    /// First episode step of the bucket.
    pub from_step: usize,
    /// Last episode step of the bucket (inclusive).
    pub to_step: usize,
    /// Mean loss; `None` if no row fell in the bucket.
    pub loss: Option<f64>,
    /// Rows the mean is over.
    pub rows: u64,
}

/// What a run measured; written to `training.json` beside the weights.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    /// The dataset's environment.
    pub env: String,
    /// Episodes trained on.
    pub episodes: usize,
    /// Training samples (rows) replayed from them.
    pub samples: usize,
    /// Number of trained parameters (scalars).
    pub parameters: usize,
    /// Training seconds over all sittings of the run.
    pub seconds: f64,
    /// This sitting's training throughput (rows per second).
    pub samples_per_second: f64,
    /// Seconds spent replaying episodes into samples (this sitting).
    pub replay_seconds: f64,
    /// Steps done, over all sittings.
    pub steps_done: usize,
    /// Mean loss over the first and the last 5 % of steps.
    pub first_loss: f64,
    /// Mean loss over the last 5 % of steps.
    pub final_loss: f64,
    /// Loss by episode step over the last 10 % of steps.
    pub final_bucket_loss: Vec<BucketLoss>,
    /// Which weights were saved: `ema` or `raw`.
    pub weights: &'static str,
    /// The loss curve, one point per `log_every` steps.
    pub curve: Vec<CurvePoint>,
    /// The options the run was trained with.
    pub options: TrainOptions,
    /// The command line that started (or resumed) the run.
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
        if !(0.0..1.0).contains(&self.ema_decay) {
            return bad("ema decay must be in [0, 1)");
        }
        if self.threads == 0 || self.threads > self.batch {
            return bad("need 1 <= threads <= batch");
        }
        if self.log_every == 0 {
            return bad("log_every must be at least 1");
        }
        if let Some(o) = self.oversample {
            if !(o.factor.is_finite() && o.factor > 0.0) || o.from > o.to {
                return bad("oversample needs from <= to and a positive factor");
            }
        }
        Ok(())
    }

    /// The step the final decay starts at.
    fn decay_start(&self) -> usize {
        match self.decay_steps {
            Some(d) => self.steps.saturating_sub(d).max(self.warmup),
            None => self.warmup,
        }
    }
}

/// One step's figures, for progress display.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    /// 0-based step just taken.
    pub step: usize,
    /// Steps of the whole run.
    pub steps: usize,
    /// Loss of this step.
    pub loss: f64,
    /// Learning rate used for this step.
    pub lr: f64,
}

/// Progress callback, after every step; `Break` stops the run there (its
/// state saved, so [`resume`] continues it).
pub type Progress<'a> = &'a mut dyn FnMut(&StepInfo) -> ControlFlow<()>;

/// The random stream of one step: the data order and every draw are a
/// function of `(seed, step)`, so a resumed run needs only the step.
fn step_rng(seed: u64, step: usize) -> rand::rngs::StdRng {
    let mut z = seed ^ 0x0074_7261_696e ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    // splitmix64 finaliser: neighbouring steps get unrelated seeds.
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    rand::rngs::StdRng::seed_from_u64(z ^ (z >> 31))
}

/// Trains from scratch and writes the checkpoint to `opts.out`.
pub fn train(
    opts: &TrainOptions,
    command: &str,
    progress: Progress,
) -> Result<TrainReport, TrainError> {
    opts.validate()?;
    if state::dir(&opts.out).exists() {
        return Err(TrainError::Option(format!(
            "{} holds a run already: continue it with --resume, or choose another --out",
            opts.out.display()
        )));
    }
    let data = Dataset::load(opts)?;
    let (names, shapes, theta) = match &opts.init {
        Some(from) => start_from_checkpoint(opts, from)?,
        None => start_from_random(opts, &data)?,
    };
    let sizes: Vec<usize> = theta.iter().map(Vec::len).collect();
    let run = RunState {
        meta: RunMeta {
            options: opts.clone(),
            step: 0,
            adam_t: 0,
            ema_updates: 0,
            losses: Vec::with_capacity(opts.steps),
            curve: Vec::new(),
            interval: Vec::new(),
            seconds: 0.0,
        },
        adam: AdamW::new(
            AdamParams {
                weight_decay: opts.weight_decay,
                ..AdamParams::default()
            },
            &sizes,
        ),
        ema: (opts.ema_decay > 0.0).then(|| Ema::new(opts.ema_decay, &theta)),
        names,
        shapes,
        theta,
    };
    write_weights(&run, &opts.out)?;
    run_steps(run, data, command, progress)
}

/// Flat parameters in name order: names, shapes, values.
type Parameters = (Vec<String>, Vec<Vec<usize>>, Vec<Vec<f32>>);

fn flatten(weights: &HashMap<String, Tensor>) -> Result<Parameters, TrainError> {
    let mut names: Vec<String> = weights.keys().cloned().collect();
    names.sort();
    let mut theta = Vec::with_capacity(names.len());
    let mut shapes = Vec::with_capacity(names.len());
    for n in &names {
        let w = weights[n].to_dtype(candle_core::DType::F32)?;
        theta.push(w.flatten_all()?.to_vec1::<f32>()?);
        shapes.push(w.dims().to_vec());
    }
    Ok((names, shapes, theta))
}

/// A new model: metadata from the options, normalisation statistics from
/// the data, random weights.
fn start_from_random(opts: &TrainOptions, data: &Dataset) -> Result<Parameters, TrainError> {
    let mut make = MakeOptions::new(opts.preset, opts.seed);
    if opts.policy == crate::model::config::Policy::SmolVla && opts.dims != DimsOverride::default()
    {
        return Err(TrainError::Option(
            "--image-size, --patch-size, --depth and --kv-heads size pi0 and pi0.5; SmolVLA's sizes come from its VLM's configuration (the preset)".into(),
        ));
    }
    make.set_policy(opts.policy, opts.preset)
        .map_err(TrainError::from)?;
    opts.dims.apply(&mut make.dims);
    make.cameras = data.meta.cameras.iter().map(|c| c.name.clone()).collect();
    make.state_dim = data.meta.state_dim;
    make.action_dim = data.meta.action_dim;
    make.chunk = opts.chunk;
    make.history = opts.history.clone();
    // The checkpoint's files first: training reads its spec, tokenizer and
    // normaliser back from them exactly as `fibvla serve` will.
    write_metadata(&make, &opts.out)?;
    let relative = opts.history.relative_actions;
    let targets = data
        .episodes
        .iter()
        .flat_map(|e| (0..e.len()).flat_map(move |t| samples::targets(e, t, opts.chunk, relative)));
    let targets: Vec<Vec<f32>> = targets.collect();
    // Each policy's own normalisation: pi0.5 maps quantiles, the others
    // standardise.
    let stats = |rows: Vec<&Vec<f32>>, dim| {
        if opts.policy == crate::model::config::Policy::Pi05 {
            samples::quantiles(rows.into_iter(), dim)
        } else {
            samples::mean_std(rows.into_iter(), dim)
        }
    };
    write_stats(
        &opts.out,
        &stats(
            data.episodes.iter().flat_map(|e| e.states.iter()).collect(),
            data.meta.state_dim,
        ),
        &stats(targets.iter().collect(), data.meta.action_dim),
    )?;
    let init = random_weights(
        &options_manifest(&make)?,
        &make.dims,
        opts.seed,
        &Device::Cpu,
    )?;
    flatten(&init)
}

/// Fine-tuning: the checkpoint's metadata and normalisation statistics are
/// kept (its weights were trained on those scales, so the new data is
/// normalised the same way), and its weights are the starting point.
fn start_from_checkpoint(opts: &TrainOptions, from: &Path) -> Result<Parameters, TrainError> {
    use crate::model::config::{CONFIG_FILE, DIMS_FILE, HISTORY_FILE, WEIGHTS_FILE};
    use crate::model::normalize::{POSTPROCESSOR_FILE, PREPROCESSOR_FILE};
    use crate::model::smolvla::config::VLM_CONFIG_FILE;
    use crate::model::text::TOKENIZER_FILE;
    let config = crate::model::CheckpointConfig::load(from).map_err(ModelError::from)?;
    if config.history != opts.history {
        return Err(TrainError::Option(format!(
            "--init {}: its history ({}) differs from the run's; leave --history out to keep the checkpoint's",
            from.display(),
            serde_json::to_string(&config.history).unwrap_or_default()
        )));
    }
    if config.pi0.chunk_size != opts.chunk {
        return Err(TrainError::Option(format!(
            "--init {}: its chunk is {}, the run's {}",
            from.display(),
            config.pi0.chunk_size,
            opts.chunk
        )));
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| io(&opts.out, e))?;
    let entries = std::fs::read_dir(from).map_err(|e| io(from, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| io(from, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let stem = |f: &str| f.trim_end_matches(".json").to_string();
        let metadata = [
            CONFIG_FILE,
            DIMS_FILE,
            HISTORY_FILE,
            TOKENIZER_FILE,
            VLM_CONFIG_FILE,
        ]
        .contains(&name.as_str())
            || name.starts_with(&stem(PREPROCESSOR_FILE))
            || name.starts_with(&stem(POSTPROCESSOR_FILE));
        if metadata && entry.path().is_file() {
            let to = opts.out.join(&name);
            std::fs::copy(entry.path(), &to).map_err(|e| io(&to, e))?;
        }
    }
    // The loader's own rules (key names, widened patch embeddings), so a
    // checkpoint of any policy starts the run with the names it is built
    // from.
    let spec = crate::model::ModelSpec::new(config).map_err(ModelError::from)?;
    let weights = crate::model::weights::Weights::load_policy(
        spec.policy,
        &from.join(WEIGHTS_FILE),
        &crate::model::weights::spec_manifest(&spec),
        &Device::Cpu,
    )
    .map_err(ModelError::from)?;
    flatten(&weights.into_map())
}

/// What `--resume` may change: a longer run (its decay moved with it), how
/// often it saves, and the dataset of the steps still to come (a
/// curriculum's next stage: same cameras and dims; the action statistics
/// stay the run's own, fixed in its checkpoint).
#[derive(Debug, Clone, Default)]
pub struct ResumeOverrides {
    /// Replace the dataset for the remaining steps.
    pub data: Option<PathBuf>,
    /// New total number of steps.
    pub steps: Option<usize>,
    /// New length of the final decay, in steps.
    pub decay_steps: Option<usize>,
    /// New save interval, in steps (0: at the end only).
    pub checkpoint_every: Option<usize>,
}

/// Continues the run saved in `out` (see [`state`]).
pub fn resume(
    out: &Path,
    overrides: &ResumeOverrides,
    command: &str,
    progress: Progress,
) -> Result<TrainReport, TrainError> {
    let mut run = RunState::load(out)?;
    let o = &mut run.meta.options;
    // The directory may have moved since the run started.
    o.out = out.to_path_buf();
    if let Some(d) = &overrides.data {
        o.data = d.clone();
    }
    if let Some(s) = overrides.steps {
        o.steps = s;
    }
    if let Some(d) = overrides.decay_steps {
        o.decay_steps = Some(d);
    }
    if let Some(k) = overrides.checkpoint_every {
        o.checkpoint_every = k;
    }
    o.validate()?;
    if run.meta.step > o.steps {
        return Err(TrainError::Option(format!(
            "the run is at step {}, past --steps {}",
            run.meta.step, o.steps
        )));
    }
    let data = Dataset::load(o)?;
    run_steps(run, data, command, progress)
}

/// The episodes of a run, read once.
struct Dataset {
    meta: episodes::DatasetMeta,
    episodes: Vec<episodes::Episode>,
}

impl Dataset {
    fn load(opts: &TrainOptions) -> Result<Self, TrainError> {
        let meta = episodes::read_meta(&opts.data)?;
        let take = opts
            .episodes
            .unwrap_or(meta.episodes.len())
            .min(meta.episodes.len());
        let episodes = meta.episodes[..take]
            .iter()
            .map(|e| episodes::read_episode(&opts.data, &meta, e))
            .collect::<Result<_, _>>()?;
        Ok(Self { meta, episodes })
    }
}

/// Writes what `fibvla serve` loads: the EMA weights when there are any.
fn write_weights(run: &RunState, out: &Path) -> Result<(), TrainError> {
    let weights = run.ema.as_ref().map_or(&run.theta, |e| &e.weights);
    let mut map = HashMap::new();
    for ((n, w), shape) in run.names.iter().zip(weights).zip(&run.shapes) {
        map.insert(
            n.clone(),
            Tensor::from_slice(w, shape.as_slice(), &Device::Cpu)?,
        );
    }
    let path = out.join(crate::model::config::WEIGHTS_FILE);
    candle_core::safetensors::save(&map, &path).map_err(|e| io(&path, e))
}

/// Draws sample indices with the oversampling weights.
struct Sampler {
    cumulative: Vec<f64>,
}

impl Sampler {
    fn new(data: &[Sample], oversample: Option<Oversample>) -> Self {
        let mut total = 0.0;
        let cumulative = data
            .iter()
            .map(|s| {
                total += match oversample {
                    Some(o) if (o.from..=o.to).contains(&s.step) => o.factor,
                    _ => 1.0,
                };
                total
            })
            .collect();
        Self { cumulative }
    }

    fn draw(&self, rng: &mut impl Rng) -> usize {
        let total = *self.cumulative.last().unwrap_or(&0.0);
        let u = rng.random::<f64>() * total;
        self.cumulative
            .partition_point(|&c| c <= u)
            .min(self.cumulative.len() - 1)
    }
}

/// One batch, as the step's random stream draws it.
struct Batch {
    rows: Vec<crate::model::PreparedRow>,
    targets: Vec<f32>,
    times: Vec<f32>,
    steps: Vec<usize>,
}

fn draw_batch(
    data: &[Sample],
    sampler: &Sampler,
    rng: &mut impl Rng,
    batch: usize,
    noise_len: usize,
) -> Batch {
    let mut b = Batch {
        rows: Vec::with_capacity(batch),
        targets: Vec::with_capacity(batch * noise_len),
        times: Vec::with_capacity(batch),
        steps: Vec::with_capacity(batch),
    };
    for _ in 0..batch {
        let s = &data[sampler.draw(rng)];
        let mut row = s.row.clone();
        row.noise = gaussian(rng.random(), noise_len);
        b.rows.push(row);
        b.targets.extend_from_slice(&s.actions);
        b.times.push(sample_time(rng, 1.5, 0.999, 0.001));
        b.steps.push(s.step);
    }
    b
}

/// Forward and backward over `rows[range]` on its own thread: the per-row
/// losses and the gradient of `sum(loss_rows) / batch` per variable.
fn part_gradients(
    model: &Pi0Model,
    vars: &[Var],
    b: &Batch,
    range: std::ops::Range<usize>,
    spec: &ModelSpec,
) -> Result<(Vec<f32>, Vec<Vec<f32>>), TrainError> {
    let n = range.len();
    let (h, pad) = (spec.chunk, spec.action_pad);
    let per = h * pad;
    let actions = Tensor::from_slice(
        &b.targets[range.start * per..range.end * per],
        (n, h, pad),
        model.device(),
    )?;
    let rows = model.flow_loss_rows(&b.rows[range.clone()], &actions, &b.times[range])?;
    let loss = (rows.sum_all()? / b.rows.len() as f64)?;
    let grads = loss.backward()?;
    let mut out = Vec::with_capacity(vars.len());
    for v in vars {
        out.push(match grads.get(v.as_tensor()) {
            Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
            None => vec![0.0; v.elem_count()],
        });
    }
    Ok((rows.to_vec1::<f32>()?, out))
}

fn run_steps(
    mut run: RunState,
    data: Dataset,
    command: &str,
    progress: Progress,
) -> Result<TrainReport, TrainError> {
    let opts = run.meta.options.clone();
    let device = Device::Cpu;
    let ckpt = LoadedCheckpoint::load(&opts.out, &device, Kernels::Autograd)?;
    let spec = ckpt.model.spec().clone();
    drop(ckpt.model);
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
    let mut samples = Vec::new();
    for (i, e) in data.episodes.iter().enumerate() {
        samples.extend(samples::replay(i, e, &ctx, opts.history.execute_steps)?);
    }
    let replay_seconds = replay_started.elapsed().as_secs_f64();
    let (env, episodes) = (data.meta.env.clone(), data.episodes.len());
    drop(data);
    let sampler = Sampler::new(&samples, opts.oversample);
    let buckets = samples.iter().map(|s| s.step).max().unwrap_or(0) / BUCKET_STEPS + 1;
    let parameters = run.theta.iter().map(Vec::len).sum();
    let noise_len = spec.chunk * spec.action_pad;
    let decay_start = opts.decay_start();

    let started = Instant::now();
    let first = run.meta.step;
    let sample_count = samples.len();
    let summary = |rows: f64| Summary {
        env: &env,
        episodes,
        samples: sample_count,
        parameters,
        replay_seconds,
        samples_per_second: rows,
        command,
    };
    let mut interval = std::mem::take(&mut run.meta.interval);
    interval.resize(buckets, (0.0, 0));
    for step in first..opts.steps {
        let lr = optim::learning_rate(
            step,
            opts.warmup,
            decay_start,
            opts.steps,
            opts.lr,
            opts.min_lr,
        );
        let mut rng = step_rng(opts.seed, step);
        let batch = draw_batch(&samples, &sampler, &mut rng, opts.batch, noise_len);
        let vars: Vec<Var> = run
            .theta
            .iter()
            .zip(&run.shapes)
            .map(|(w, s)| Var::from_slice(w, s.as_slice(), &device))
            .collect::<Result<_, _>>()?;
        // The model is rebuilt from the variables each step: construction
        // derives tensors (patch-kernel splits) that must see new values.
        let w = Weights::from_map(
            run.names
                .iter()
                .cloned()
                .zip(vars.iter().map(|v| v.as_tensor().clone()))
                .collect::<HashMap<_, _>>(),
        );
        let model = Pi0Model::new(spec.clone(), &w, Kernels::Autograd, &device)
            .map_err(ModelError::from)?;
        let parts = split(opts.batch, opts.threads);
        let results: Vec<Result<_, TrainError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = parts
                .iter()
                .map(|r| {
                    let (model, vars, batch, spec) = (&model, &vars, &batch, &spec);
                    let r = r.clone();
                    scope.spawn(move || part_gradients(model, vars, batch, r, spec))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(TrainError::Option("a training thread panicked".into()))
                    })
                })
                .collect()
        });
        let mut row_losses = Vec::with_capacity(opts.batch);
        let mut grads: Option<Vec<Vec<f32>>> = None;
        for r in results {
            let (losses, g) = r?;
            row_losses.extend(losses);
            match &mut grads {
                None => grads = Some(g),
                Some(acc) => {
                    for (a, b) in acc.iter_mut().zip(&g) {
                        for (x, y) in a.iter_mut().zip(b) {
                            *x += y;
                        }
                    }
                }
            }
        }
        let mut grads = grads.unwrap_or_default();
        let value = row_losses.iter().map(|&l| l as f64).sum::<f64>() / opts.batch as f64;
        if !value.is_finite() {
            return Err(TrainError::Option(format!(
                "the loss became {value} at step {step}; lower --lr"
            )));
        }
        optim::clip_grad_norm(&mut grads, opts.clip);
        run.adam.step(&mut run.theta, &grads, lr);
        if let Some(e) = &mut run.ema {
            e.update(&run.theta);
        }
        run.meta.losses.push(value);
        for (&l, &t) in row_losses.iter().zip(&batch.steps) {
            let b = &mut interval[t / BUCKET_STEPS];
            b.0 += l as f64;
            b.1 += 1;
        }
        let done = step + 1;
        if done % opts.log_every == 0 || done == opts.steps {
            let from = run.meta.curve.last().map_or(0, |p| p.step).min(done - 1);
            let window = &run.meta.losses[from..];
            run.meta.curve.push(CurvePoint {
                step: done,
                loss: window.iter().sum::<f64>() / window.len() as f64,
                bucket_loss: interval
                    .iter()
                    .map(|&(s, n)| (n > 0).then(|| s / n as f64))
                    .collect(),
                bucket_rows: interval.iter().map(|b| b.1).collect(),
            });
            interval.iter_mut().for_each(|b| *b = (0.0, 0));
        }
        run.meta.step = done;
        let stop = progress(&StepInfo {
            step,
            steps: opts.steps,
            loss: value,
            lr,
        })
        .is_break();
        let save = opts.checkpoint_every > 0 && done % opts.checkpoint_every == 0;
        if save || stop || done == opts.steps {
            run.meta.interval = interval.clone();
            let rate = (done - first) as f64 * opts.batch as f64;
            let report = checkpoint(&mut run, &opts, summary(rate), started)?;
            if stop || done == opts.steps {
                return Ok(report);
            }
        }
    }
    // Resumed at its last step already: nothing to take, report as saved.
    checkpoint(&mut run, &opts, summary(0.0), started)
}

/// Saves the run state, the checkpoint's weights and `training.json`.
/// `s.samples_per_second` holds the rows trained this sitting, divided here.
fn checkpoint(
    run: &mut RunState,
    opts: &TrainOptions,
    mut s: Summary,
    started: Instant,
) -> Result<TrainReport, TrainError> {
    run.meta.adam_t = run.adam.t;
    run.meta.ema_updates = run.ema.as_ref().map_or(0, |e| e.updates);
    let sitting = started.elapsed().as_secs_f64();
    // Saved with this sitting's time added; kept without it, since the
    // next save adds the whole sitting again.
    let before = run.meta.seconds;
    run.meta.seconds += sitting;
    run.save(&opts.out)?;
    write_weights(run, &opts.out)?;
    s.samples_per_second /= sitting.max(1e-9);
    let r = report(run, opts, s);
    run.meta.seconds = before;
    write_report(&r, &opts.out)?;
    Ok(r)
}

/// `n` rows in `k` contiguous parts of (nearly) equal size.
fn split(n: usize, k: usize) -> Vec<std::ops::Range<usize>> {
    (0..k).map(|i| i * n / k..(i + 1) * n / k).collect()
}

struct Summary<'a> {
    env: &'a str,
    episodes: usize,
    samples: usize,
    parameters: usize,
    replay_seconds: f64,
    samples_per_second: f64,
    command: &'a str,
}

fn report(run: &RunState, opts: &TrainOptions, s: Summary) -> TrainReport {
    let losses = &run.meta.losses;
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len().max(1) as f64;
    let tail = (losses.len() / 20).max(1);
    // Loss by bucket over the curve points of the last 10 % of steps.
    let since = losses.len().saturating_sub((losses.len() / 10).max(1));
    let buckets = run.meta.curve.first().map_or(0, |p| p.bucket_rows.len());
    let mut acc = vec![(0f64, 0u64); buckets];
    for p in run.meta.curve.iter().filter(|p| p.step > since) {
        for (a, (l, &n)) in acc.iter_mut().zip(p.bucket_loss.iter().zip(&p.bucket_rows)) {
            if let Some(l) = l {
                a.0 += l * n as f64;
                a.1 += n as u64;
            }
        }
    }
    TrainReport {
        env: s.env.to_string(),
        episodes: s.episodes,
        samples: s.samples,
        parameters: s.parameters,
        seconds: run.meta.seconds,
        samples_per_second: s.samples_per_second,
        replay_seconds: s.replay_seconds,
        steps_done: run.meta.step,
        first_loss: mean(&losses[..tail.min(losses.len())]),
        final_loss: mean(&losses[losses.len().saturating_sub(tail)..]),
        final_bucket_loss: acc
            .iter()
            .enumerate()
            .map(|(i, &(sum, n))| BucketLoss {
                from_step: i * BUCKET_STEPS,
                to_step: (i + 1) * BUCKET_STEPS - 1,
                loss: (n > 0).then(|| sum / n as f64),
                rows: n,
            })
            .collect(),
        weights: if run.ema.is_some() { "ema" } else { "raw" },
        curve: run.meta.curve.clone(),
        options: opts.clone(),
        command: s.command.to_string(),
    }
}

fn write_report(report: &TrainReport, out: &Path) -> Result<(), TrainError> {
    let path = out.join("training.json");
    let text = serde_json::to_string_pretty(report).map_err(|e| io(&path, e))?;
    std::fs::write(&path, text + "\n").map_err(|e| io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::Policy;
    use crate::model::HistoryConfig;
    use std::collections::HashMap;

    /// A dataset in format version 1 (docs/episodes.md): `n` episodes of
    /// `len` steps, one 32 px camera with a moving bright square, 2-D state
    /// and action.
    fn dataset(dir: &Path, n: usize, len: usize) {
        dataset_with_state(dir, n, len, 2);
    }

    fn dataset_with_state(dir: &Path, n: usize, len: usize, state_dim: usize) {
        let episodes = (0..n).map(|e| {
            let mut frames = vec![28u8; len * 32 * 32 * 3];
            let (mut states, mut actions) = (Vec::new(), Vec::new());
            for t in 0..len {
                let x = (e * 5 + t * 3) % 28;
                for y in 10..14 {
                    for dx in 0..4 {
                        let at = ((t * 32 + y) * 32 + x + dx) * 3;
                        frames[at..at + 3].copy_from_slice(&[250, 250, 170]);
                    }
                }
                states.extend([t as f32 * 0.1, e as f32 * 0.2]);
                states.extend((2..state_dim).map(|_| 0.5));
                actions.extend([t as f32 * 0.1 + 0.05, e as f32 * 0.2 - 0.1]);
            }
            let prompt = "touch the place that was marked".to_string();
            TestEpisode {
                frames,
                states,
                actions,
                prompt,
            }
        });
        write_episodes(dir, episodes.collect(), len, state_dim);
    }

    /// One recorded episode: `len` 32 px RGB frames, states, 2-D actions.
    struct TestEpisode {
        frames: Vec<u8>,
        states: Vec<f32>,
        actions: Vec<f32>,
        prompt: String,
    }

    fn write_episodes(dir: &Path, episodes: Vec<TestEpisode>, len: usize, state_dim: usize) {
        let mut entries = Vec::new();
        let n = episodes.len();
        let mut instructions: Vec<String> = Vec::new();
        for (e, ep) in episodes.into_iter().enumerate() {
            let dev = Device::Cpu;
            let map: HashMap<String, Tensor> = [
                (
                    "observation.images.top".to_string(),
                    Tensor::from_vec(ep.frames, (len, 32, 32, 3), &dev).unwrap(),
                ),
                (
                    "observation.state".into(),
                    Tensor::from_vec(ep.states, (len, state_dim), &dev).unwrap(),
                ),
                (
                    "action".into(),
                    Tensor::from_vec(ep.actions, (len, 2), &dev).unwrap(),
                ),
            ]
            .into_iter()
            .collect();
            let file = format!("episode_{e:06}.safetensors");
            candle_core::safetensors::save(&map, dir.join(&file)).unwrap();
            if !instructions.contains(&ep.prompt) {
                instructions.push(ep.prompt.clone());
            }
            entries.push(serde_json::json!({"file": file, "seed": e, "length": len,
                "success": true, "instruction": ep.prompt}));
        }
        let meta = serde_json::json!({
            "format_version": 1, "env": "test", "cameras": [{"name": "top", "width": 32, "height": 32}],
            "width": 32, "height": 32, "state_dim": state_dim, "action_dim": 2, "fps": 10.0,
            "max_steps": len, "episode_count": n, "instructions": instructions,
            "seed": 0, "noise_std": 0.0, "env_options": {}, "episodes": entries,
        });
        std::fs::write(dir.join("meta.json"), meta.to_string()).unwrap();
    }

    /// Episodes that differ only in their prompt and their actions: the
    /// same still frame and state, and actions (+0.5, 0) or (−0.5, 0) by
    /// episode parity; the prompt names the direction when `informative`.
    fn prompted_dataset(dir: &Path, informative: bool) {
        let len = 6;
        let episodes = (0..8).map(|e| {
            let sign = if e % 2 == 0 { 1.0 } else { -1.0 };
            let prompt = match (informative, e % 2) {
                (false, _) => "move",
                (true, 0) => "move right",
                (true, _) => "move left",
            };
            TestEpisode {
                frames: vec![90u8; len * 32 * 32 * 3],
                states: vec![0.0; len * 2],
                actions: (0..len).flat_map(|_| [0.5 * sign, 0.0]).collect(),
                prompt: prompt.into(),
            }
        });
        write_episodes(dir, episodes.collect(), len, 2);
    }

    #[test]
    fn size_overrides_reach_both_streams() {
        let mut dims = crate::model::make::Preset::Tiny.dims();
        let before = dims;
        DimsOverride::default().apply(&mut dims);
        assert_eq!(dims, before, "no override changes nothing");
        DimsOverride {
            depth: Some(3),
            kv_heads: Some(8),
            ..Default::default()
        }
        .apply(&mut dims);
        for g in [&dims.vlm, &dims.expert] {
            assert_eq!((g.depth, g.num_kv_heads), (3, 8));
        }
        assert_eq!(dims.vision, before.vision);
    }

    fn options(data: &Path, out: &Path, steps: usize) -> TrainOptions {
        let mut history = HistoryConfig::preset("fibvla").unwrap();
        history.relative_actions = true;
        TrainOptions {
            data: data.to_path_buf(),
            out: out.to_path_buf(),
            policy: Default::default(),
            preset: Preset::Tiny,
            dims: DimsOverride::default(),
            history,
            chunk: 4,
            steps,
            batch: 4,
            lr: 1e-3,
            min_lr: 1e-5,
            warmup: 2,
            decay_steps: Some(3),
            weight_decay: 1e-4,
            clip: 1.0,
            seed: 7,
            episodes: None,
            ema_decay: 0.99,
            oversample: Some(Oversample {
                from: 3,
                to: 6,
                factor: 3.0,
            }),
            checkpoint_every: 0,
            log_every: 2,
            threads: 2,
            init: None,
        }
    }

    fn bytes(dir: &Path, file: &str) -> Vec<u8> {
        std::fs::read(dir.join(file)).unwrap()
    }

    /// N steps in one run equal N/2 steps, a stop, a resume and N/2 more:
    /// weights, EMA, AdamW moments and the loss curve, bit for bit.
    #[test]
    fn a_resumed_run_equals_an_uninterrupted_one() {
        let data = tempfile::tempdir().unwrap();
        dataset(data.path(), 3, 12);
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let whole = train(&options(data.path(), a.path(), 6), "t", &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(whole.steps_done, 6);
        let half = train(&options(data.path(), b.path(), 6), "t", &mut |s| {
            if s.step + 1 == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
        assert_eq!(half.steps_done, 3);
        assert_ne!(
            bytes(a.path(), "model.safetensors"),
            bytes(b.path(), "model.safetensors"),
            "half a run differs from a whole one"
        );
        let resumed = resume(b.path(), &ResumeOverrides::default(), "t", &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(resumed.steps_done, 6);
        for f in ["model.safetensors", "train-state/tensors.safetensors"] {
            assert!(bytes(a.path(), f) == bytes(b.path(), f), "{f} differs");
        }
        let loss = |r: &TrainReport| r.curve.iter().map(|p| p.loss).collect::<Vec<_>>();
        assert_eq!(loss(&whole), loss(&resumed));
        assert_eq!(whole.final_loss, resumed.final_loss);
        // Starting again over a run is refused rather than overwriting it.
        let again = train(&options(data.path(), a.path(), 6), "t", &mut |_| {
            ControlFlow::Continue(())
        });
        assert!(matches!(again, Err(TrainError::Option(m)) if m.contains("--resume")));
    }

    /// A resumed run may go on with another dataset (a curriculum's next
    /// stage); one the model cannot read is refused with the reason.
    #[test]
    fn a_resumed_run_can_continue_on_the_next_dataset() {
        let (first, next, other) = (
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
        );
        dataset(first.path(), 2, 10);
        dataset(next.path(), 3, 12);
        dataset_with_state(other.path(), 2, 10, 3);
        let out = tempfile::tempdir().unwrap();
        let mut opts = options(first.path(), out.path(), 5);
        opts.checkpoint_every = 3;
        let stop_at_3 = &mut |s: &StepInfo| {
            if s.step + 1 == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        };
        train(&opts, "t", stop_at_3).unwrap();
        let go = &mut |_: &StepInfo| ControlFlow::Continue(());
        let wrong = ResumeOverrides {
            data: Some(other.path().to_path_buf()),
            ..ResumeOverrides::default()
        };
        let err = resume(out.path(), &wrong, "t", go).unwrap_err();
        assert!(err.to_string().contains("state"), "{err}");
        let overrides = ResumeOverrides {
            data: Some(next.path().to_path_buf()),
            ..ResumeOverrides::default()
        };
        let report = resume(out.path(), &overrides, "t", go).unwrap();
        assert_eq!((report.steps_done, report.episodes), (5, 3));
        let saved: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.path().join("training.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(saved["options"]["data"], next.path().to_str().unwrap());
    }

    /// A run started from a checkpoint starts from its weights and keeps its
    /// normalisation (new data is scaled as the weights were trained): with
    /// a vanishing rate the result is the checkpoint it started from (up to
    /// the 1e-30 steps). One
    /// whose chunk differs from the run's is refused by name.
    #[test]
    fn a_fine_tune_starts_from_the_checkpoint_and_keeps_its_normalisation() {
        let (first, next) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        dataset(first.path(), 2, 10);
        dataset(next.path(), 3, 12);
        let (base, tuned) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let go = &mut |_: &StepInfo| ControlFlow::Continue(());
        train(&options(first.path(), base.path(), 4), "t", go).unwrap();
        let mut opts = options(next.path(), tuned.path(), 3);
        opts.init = Some(base.path().to_path_buf());
        (opts.lr, opts.min_lr, opts.weight_decay, opts.ema_decay) = (1e-30, 0.0, 0.0, 0.0);
        train(&opts, "t", go).unwrap();
        let stats = "policy_preprocessor_step_5_normalizer_processor.safetensors";
        assert!(bytes(base.path(), stats) == bytes(tuned.path(), stats));
        let load = |d: &Path| {
            candle_core::safetensors::load(d.join("model.safetensors"), &Device::Cpu).unwrap()
        };
        let (a, b) = (load(base.path()), load(tuned.path()));
        assert_eq!(a.len(), b.len());
        for (name, w) in &a {
            let diff = (w - &b[name]).unwrap().abs().unwrap();
            let max = diff.flatten_all().unwrap().max(0).unwrap();
            assert!(max.to_scalar::<f32>().unwrap() < 1e-20, "{name} moved");
        }
        let other = tempfile::tempdir().unwrap();
        let mut wrong = options(next.path(), other.path(), 3);
        wrong.init = Some(base.path().to_path_buf());
        wrong.chunk = 5;
        let err = train(&wrong, "t", go).unwrap_err();
        assert!(err.to_string().contains("chunk"), "{err}");
    }

    /// [`options`] for `policy` (pi0.5 holds the state in its prompt: no
    /// state history), with a short decay.
    fn policy_options(data: &Path, out: &Path, steps: usize, policy: Policy) -> TrainOptions {
        let mut opts = options(data, out, steps);
        opts.history.state_history = policy != Policy::Pi05;
        opts.decay_steps = Some(20);
        opts
    }

    /// Runs `opts`: the loss must fall below `bound` × its start and the
    /// checkpoint written must be `policy`'s.
    fn check_policy_run(opts: &TrainOptions, policy: Policy, bound: f64) {
        let r = train(opts, "t", &mut |_| ControlFlow::Continue(())).unwrap();
        assert!(
            r.final_loss < bound * r.first_loss,
            "{policy:?}: loss {} → {}",
            r.first_loss,
            r.final_loss
        );
        let ckpt = LoadedCheckpoint::load(&opts.out, &Device::Cpu, Kernels::Fast).unwrap();
        assert_eq!(ckpt.model.spec().policy, policy);
    }

    /// A run from scratch trains the policy it is told: the checkpoint it
    /// writes is that policy's (pi0.5's with quantile statistics), and the
    /// loss falls (from random weights more slowly than in a fine-tune).
    #[test]
    fn a_run_from_scratch_trains_pi05_or_smolvla() {
        let data = tempfile::tempdir().unwrap();
        dataset(data.path(), 3, 12);
        for policy in [Policy::Pi05, Policy::SmolVla] {
            let out = tempfile::tempdir().unwrap();
            let mut opts = policy_options(data.path(), out.path(), 100, policy);
            opts.policy = policy;
            check_policy_run(&opts, policy, 0.75);
        }
        let out = tempfile::tempdir().unwrap();
        let mut opts = options(data.path(), out.path(), 2);
        (opts.policy, opts.dims.image_size) = (Policy::SmolVla, Some(64));
        let err = train(&opts, "t", &mut |_| ControlFlow::Continue(())).unwrap_err();
        assert!(err.to_string().contains("SmolVLA's sizes"), "{err}");
    }

    /// pi0.5 and SmolVLA train too: a fine-tune of a tiny checkpoint of
    /// either lowers its loss, and what it writes loads as that policy.
    #[test]
    fn pi05_and_smolvla_checkpoints_fine_tune() {
        let data = tempfile::tempdir().unwrap();
        dataset(data.path(), 3, 12);
        for policy in [Policy::SmolVla, Policy::Pi05] {
            let (base, out) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
            let mut opts = policy_options(data.path(), out.path(), 60, policy);
            let mut make = MakeOptions::new(Preset::Tiny, 5);
            make.set_policy(policy, Preset::Tiny).unwrap();
            (make.history, make.chunk) = (opts.history.clone(), opts.chunk);
            (make.state_dim, make.action_dim) = (2, 2);
            make.cameras = vec!["top".into()];
            crate::model::make::make_checkpoint(&make, base.path()).unwrap();
            opts.init = Some(base.path().to_path_buf());
            check_policy_run(&opts, policy, 0.6);
        }
    }

    /// The checkpoint records relative actions, its action statistics are
    /// those of the differences, and the per-bucket loss covers the steps.
    #[test]
    fn relative_actions_are_recorded_and_normalised_as_differences() {
        let data = tempfile::tempdir().unwrap();
        dataset(data.path(), 2, 10);
        let out = tempfile::tempdir().unwrap();
        let r = train(&options(data.path(), out.path(), 2), "t", &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let ckpt = LoadedCheckpoint::load(out.path(), &Device::Cpu, Kernels::Fast).unwrap();
        assert!(ckpt.model.spec().config.history.relative_actions);
        // a − s is (0.05 + 0.1·min(j, 9 − t)... ) in dim 0 and −0.1 in dim 1.
        let mut a = vec![0.0f32, -0.1];
        ckpt.normalizer.action.normalize(&mut a);
        assert!(
            a[1].abs() < 1e-3,
            "dim 1 is constant −0.1: normalises to 0, got {}",
            a[1]
        );
        assert_eq!(r.final_bucket_loss.len(), 3, "steps 0..9 in buckets of 4");
        assert!(r.final_bucket_loss.iter().all(|b| b.rows > 0));
        assert_eq!(r.weights, "ema");
    }

    /// The prompt reaches the actions: episodes that differ only in their
    /// prompt and direction are learnt to a loss far below that of the same
    /// episodes under one prompt, where the direction is a coin flip.
    #[test]
    fn the_prompt_decides_the_actions_when_nothing_else_does() {
        let final_loss = |informative: bool| {
            let (data, out) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
            prompted_dataset(data.path(), informative);
            let mut opts = options(data.path(), out.path(), 150);
            opts.history = HistoryConfig::preset("none").unwrap();
            opts.history.execute_steps = 2;
            (opts.oversample, opts.decay_steps, opts.batch, opts.warmup) = (None, Some(30), 8, 10);
            let r = train(&opts, "t", &mut |_| ControlFlow::Continue(())).unwrap();
            r.final_loss
        };
        let (told, guessing) = (final_loss(true), final_loss(false));
        assert!(
            told < 0.5 * guessing,
            "loss with the direction in the prompt {told}, without {guessing}"
        );
    }

    #[test]
    fn oversampling_draws_the_window_by_its_factor() {
        let steps: Vec<usize> = (0..20).collect();
        let cumulative: Vec<f64> = steps
            .iter()
            .scan(0.0, |acc, &t| {
                *acc += if (5..=9).contains(&t) { 4.0 } else { 1.0 };
                Some(*acc)
            })
            .collect();
        let sampler = Sampler { cumulative };
        let mut rng = step_rng(1, 0);
        let n = 40_000;
        let inside = (0..n)
            .filter(|_| (5..=9).contains(&sampler.draw(&mut rng)))
            .count();
        // 5 steps × 4 of 15 + 20 = 20/35 of the draws.
        let want = n as f64 * 20.0 / 35.0;
        assert!(
            (inside as f64 - want).abs() < 0.03 * n as f64,
            "{inside} vs {want}"
        );
    }
}
