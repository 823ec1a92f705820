//! A training run's resumable state, `train-state/` inside the output
//! directory: the weights, the EMA, AdamW's moments (`tensors.safetensors`)
//! and everything else that decides the following steps (`state.json`: the
//! options, the next step, the losses so far). The data order and every
//! random draw are derived from `(seed, step)` (see `super::step_rng`), so
//! the step number is the whole random state.

use super::optim::{AdamParams, AdamW, Ema};
use super::{CurvePoint, TrainError, TrainOptions};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Name of the directory, inside a run's output directory, that holds its
/// saved state.
pub const STATE_DIR: &str = "train-state";
const TENSORS: &str = "tensors.safetensors";
const JSON: &str = "state.json";

/// What `state.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunMeta {
    /// The options the run was started (or last resumed) with.
    pub options: TrainOptions,
    /// The next step to take.
    pub step: usize,
    /// AdamW's update count `t`.
    pub adam_t: u64,
    /// The EMA's update count.
    pub ema_updates: u64,
    /// The loss of every step taken so far.
    pub losses: Vec<f64>,
    /// The loss curve so far.
    pub curve: Vec<CurvePoint>,
    /// Per-bucket (loss sum, rows) since the last curve point.
    #[serde(default)]
    pub interval: Vec<(f64, u32)>,
    /// Seconds spent training before this save (over all sittings).
    pub seconds: f64,
}

/// Everything a run needs to take its next step.
pub struct RunState {
    /// Step, options and history.
    pub meta: RunMeta,
    /// Parameter names, in the order of `theta`.
    pub names: Vec<String>,
    /// Each parameter's tensor shape.
    pub shapes: Vec<Vec<usize>>,
    /// The parameters, flattened, one buffer per name.
    pub theta: Vec<Vec<f32>>,
    /// The optimiser and its moments.
    pub adam: AdamW,
    /// The weight average; `None` when the run keeps none (EMA decay 0).
    pub ema: Option<Ema>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    }
}

/// The state directory of the run whose output directory is `out`.
pub fn dir(out: &Path) -> PathBuf {
    out.join(STATE_DIR)
}

fn tensor(data: &[f32], shape: &[usize]) -> Result<Tensor, TrainError> {
    Ok(Tensor::from_slice(data, shape, &Device::Cpu)?)
}

impl RunState {
    /// Writes the state into `out/train-state/`, replacing an older one
    /// only once the new one is complete (a run killed mid-save keeps the
    /// previous state).
    pub fn save(&self, out: &Path) -> Result<(), TrainError> {
        let final_dir = dir(out);
        let tmp = out.join(format!("{STATE_DIR}.tmp"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        let mut map = HashMap::new();
        for (i, (name, shape)) in self.names.iter().zip(&self.shapes).enumerate() {
            map.insert(format!("param/{name}"), tensor(&self.theta[i], shape)?);
            map.insert(format!("adam_m/{name}"), tensor(&self.adam.m[i], shape)?);
            map.insert(format!("adam_v/{name}"), tensor(&self.adam.v[i], shape)?);
            if let Some(e) = &self.ema {
                map.insert(format!("ema/{name}"), tensor(&e.weights[i], shape)?);
            }
        }
        candle_core::safetensors::save(&map, tmp.join(TENSORS))?;
        let path = tmp.join(JSON);
        let text = serde_json::to_string(&self.meta).map_err(|e| io(&path, e))?;
        std::fs::write(&path, text).map_err(|e| io(&path, e))?;
        if final_dir.exists() {
            std::fs::remove_dir_all(&final_dir).map_err(|e| io(&final_dir, e))?;
        }
        std::fs::rename(&tmp, &final_dir).map_err(|e| io(&final_dir, e))
    }

    /// Reads the state a run saved into `out`.
    pub fn load(out: &Path) -> Result<Self, TrainError> {
        let d = dir(out);
        let path = d.join(JSON);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            io(
                &path,
                format!(
                    "{e} (is {} a run started by `fibvla train`?)",
                    out.display()
                ),
            )
        })?;
        let meta: RunMeta = serde_json::from_str(&text).map_err(|e| io(&path, e))?;
        let path = d.join(TENSORS);
        let map = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| io(&path, e))?;
        let mut names: Vec<String> = map
            .keys()
            .filter_map(|k| k.strip_prefix("param/").map(str::to_string))
            .collect();
        names.sort();
        let get = |kind: &str, name: &str| -> Result<(Vec<f32>, Vec<usize>), TrainError> {
            let key = format!("{kind}/{name}");
            let t = map
                .get(&key)
                .ok_or_else(|| io(&path, format!("missing tensor {key}")))?;
            Ok((t.flatten_all()?.to_vec1::<f32>()?, t.dims().to_vec()))
        };
        let with_ema = meta.options.ema_decay > 0.0;
        let (mut theta, mut shapes, mut m, mut v, mut ema) =
            (vec![], vec![], vec![], vec![], vec![]);
        for n in &names {
            let (w, shape) = get("param", n)?;
            theta.push(w);
            shapes.push(shape);
            m.push(get("adam_m", n)?.0);
            v.push(get("adam_v", n)?.0);
            if with_ema {
                ema.push(get("ema", n)?.0);
            }
        }
        let adam = AdamW {
            params: AdamParams {
                weight_decay: meta.options.weight_decay,
                ..AdamParams::default()
            },
            t: meta.adam_t,
            m,
            v,
        };
        let ema = with_ema.then_some(Ema {
            max_decay: meta.options.ema_decay,
            updates: meta.ema_updates,
            weights: ema,
        });
        Ok(Self {
            meta,
            names,
            shapes,
            theta,
            adam,
            ema,
        })
    }
}
