//! State and action normalisation with a checkpoint's statistics, read from
//! LeRobot's processor files (`policy_preprocessor.json` names the
//! normalizer step's safetensors `state_file` holding `observation.state.*`
//! and `action.*`).

use candle_core::{Device, Tensor};
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// LeRobot's preprocessor pipeline; its normalizer step names the statistics file.
pub const PREPROCESSOR_FILE: &str = "policy_preprocessor.json";
/// LeRobot's postprocessor pipeline (the action's unnormaliser).
pub const POSTPROCESSOR_FILE: &str = "policy_postprocessor.json";
/// LeRobot's epsilon in `(x − mean) / (std + eps)`.
pub const EPS: f32 = 1e-8;

/// Why the normalisation statistics could not be used.
#[derive(Debug, Error)]
pub enum NormalizeError {
    /// The statistics file (or the processor file naming it) could not be read or parsed.
    #[error("cannot read normalisation stats {path}: {reason}")]
    Read {
        /// The file (or directory searched).
        path: String,
        /// Why it failed.
        reason: String,
    },
    /// The statistics are malformed or do not fit the feature's width.
    #[error("normalisation stats: {0}")]
    Invalid(String),
}

/// Per-dimension statistics of one feature.
#[derive(Debug, Clone, PartialEq)]
pub enum Stats {
    /// No normalisation (LeRobot IDENTITY).
    Identity,
    /// LeRobot MEAN_STD: `(x − mean) / (std + EPS)`.
    MeanStd {
        /// Per-dimension mean.
        mean: Vec<f32>,
        /// Per-dimension standard deviation.
        std: Vec<f32>,
    },
    /// LeRobot MIN_MAX: `[min, max]` maps to `[−1, 1]` (`EPS` added to the range).
    MinMax {
        /// Per-dimension minimum.
        min: Vec<f32>,
        /// Per-dimension maximum.
        max: Vec<f32>,
    },
    /// LeRobot QUANTILES (pi0.5's default): the 1st and 99th percentiles map
    /// to −1 and 1; a zero range divides by `EPS` instead.
    Quantiles {
        /// Per-dimension 1st percentile.
        q01: Vec<f32>,
        /// Per-dimension 99th percentile.
        q99: Vec<f32>,
    },
}

impl Stats {
    /// MEAN_STD with mean 0 and std 1: the identity, in LeRobot's format.
    pub fn identity(dim: usize) -> Self {
        Self::MeanStd {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Normalises `x` in place, dimension by dimension (extra values past the
    /// statistics are left as they are).
    pub fn normalize(&self, x: &mut [f32]) {
        match self {
            Self::Quantiles { q01, q99 } => {
                for ((v, lo), hi) in x.iter_mut().zip(q01).zip(q99) {
                    *v = 2.0 * (*v - lo) / quantile_range(*lo, *hi) - 1.0;
                }
            }
            Self::Identity => {}
            Self::MeanStd { mean, std } => {
                for ((v, m), s) in x.iter_mut().zip(mean).zip(std) {
                    *v = (*v - m) / (s + EPS);
                }
            }
            Self::MinMax { min, max } => {
                for ((v, lo), hi) in x.iter_mut().zip(min).zip(max) {
                    *v = (*v - lo) / (hi - lo + EPS) * 2.0 - 1.0;
                }
            }
        }
    }

    /// The inverse of [`Self::normalize`], in place.
    pub fn unnormalize(&self, x: &mut [f32]) {
        match self {
            Self::Quantiles { q01, q99 } => {
                for ((v, lo), hi) in x.iter_mut().zip(q01).zip(q99) {
                    *v = (*v + 1.0) * quantile_range(*lo, *hi) / 2.0 + lo;
                }
            }
            Self::Identity => {}
            Self::MeanStd { mean, std } => {
                for ((v, m), s) in x.iter_mut().zip(mean).zip(std) {
                    *v = *v * s + m;
                }
            }
            Self::MinMax { min, max } => {
                for ((v, lo), hi) in x.iter_mut().zip(min).zip(max) {
                    *v = (*v + 1.0) / 2.0 * (hi - lo + EPS) + lo;
                }
            }
        }
    }

    fn check_dim(&self, name: &str, dim: usize) -> Result<(), NormalizeError> {
        let len = match self {
            Self::Identity => return Ok(()),
            Self::MeanStd { mean, std } => (mean.len(), std.len()),
            Self::MinMax { min, max } => (min.len(), max.len()),
            Self::Quantiles { q01, q99 } => (q01.len(), q99.len()),
        };
        if len.0 != dim || len.1 != dim {
            return Err(NormalizeError::Invalid(format!(
                "{name} statistics have {} / {} values, the feature has {dim}",
                len.0, len.1
            )));
        }
        Ok(())
    }
}

/// `q99 − q01`, or `EPS` where the quantiles coincide (LeRobot's guard).
fn quantile_range(q01: f32, q99: f32) -> f32 {
    let d = q99 - q01;
    if d == 0.0 {
        EPS
    } else {
        d
    }
}

/// The checkpoint's normaliser for the state and the action.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    /// Statistics of `observation.state`.
    pub state: Stats,
    /// Statistics of `action`.
    pub action: Stats,
}

impl Normalizer {
    /// No normalisation of either feature.
    pub fn identity() -> Self {
        Self {
            state: Stats::Identity,
            action: Stats::Identity,
        }
    }

    /// Reads the stats named by `policy_preprocessor.json` (or, failing
    /// that, any `*normalizer_processor.safetensors`); identity when the
    /// checkpoint has none. `modes` are the feature modes from config.json's
    /// `normalization_mapping` (STATE, ACTION).
    pub fn load(
        dir: &Path,
        state_dim: usize,
        action_dim: usize,
        modes: (&str, &str),
    ) -> Result<Self, NormalizeError> {
        let Some(file) = stats_file(dir)? else {
            return Ok(Self::identity());
        };
        let tensors = candle_core::safetensors::load(&file, &Device::Cpu).map_err(|e| {
            NormalizeError::Read {
                path: file.display().to_string(),
                reason: e.to_string(),
            }
        })?;
        let state = read_stats(&tensors, "observation.state", modes.0)?;
        let action = read_stats(&tensors, "action", modes.1)?;
        state.check_dim("observation.state", state_dim)?;
        action.check_dim("action", action_dim)?;
        Ok(Self { state, action })
    }
}

fn stats_file(dir: &Path) -> Result<Option<PathBuf>, NormalizeError> {
    let pre = dir.join(PREPROCESSOR_FILE);
    if let Ok(text) = std::fs::read_to_string(&pre) {
        let json: Value = serde_json::from_str(&text).map_err(|e| NormalizeError::Read {
            path: pre.display().to_string(),
            reason: e.to_string(),
        })?;
        let steps = json
            .get("steps")
            .and_then(Value::as_array)
            .cloned()
            .unwrap_or_default();
        for step in steps {
            let is_norm = step
                .get("registry_name")
                .and_then(Value::as_str)
                .is_some_and(|n| n.contains("normalizer"));
            if let (true, Some(file)) = (is_norm, step.get("state_file").and_then(Value::as_str)) {
                return Ok(Some(dir.join(file)));
            }
        }
    }
    let entries = std::fs::read_dir(dir).map_err(|e| NormalizeError::Read {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })?;
    let mut found: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with("policy_preprocessor")
                    && n.ends_with("normalizer_processor.safetensors")
            })
        })
        .collect();
    found.sort();
    Ok(found.into_iter().next())
}

fn vec_of(
    tensors: &HashMap<String, Tensor>,
    key: &str,
) -> Result<Option<Vec<f32>>, NormalizeError> {
    let Some(t) = tensors.get(key) else {
        return Ok(None);
    };
    t.to_dtype(candle_core::DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f32>())
        .map(Some)
        .map_err(|e| NormalizeError::Invalid(format!("{key}: {e}")))
}

fn read_stats(
    tensors: &HashMap<String, Tensor>,
    feature: &str,
    mode: &str,
) -> Result<Stats, NormalizeError> {
    let get = |s: &str| vec_of(tensors, &format!("{feature}.{s}"));
    match mode {
        "IDENTITY" => Ok(Stats::Identity),
        "MEAN_STD" => match (get("mean")?, get("std")?) {
            (Some(mean), Some(std)) => Ok(Stats::MeanStd { mean, std }),
            _ => Err(NormalizeError::Invalid(format!(
                "{feature}: MEAN_STD needs {feature}.mean and {feature}.std"
            ))),
        },
        "MIN_MAX" => match (get("min")?, get("max")?) {
            (Some(min), Some(max)) => Ok(Stats::MinMax { min, max }),
            _ => Err(NormalizeError::Invalid(format!(
                "{feature}: MIN_MAX needs {feature}.min and {feature}.max"
            ))),
        },
        "QUANTILES" => match (get("q01")?, get("q99")?) {
            (Some(q01), Some(q99)) => Ok(Stats::Quantiles { q01, q99 }),
            _ => Err(NormalizeError::Invalid(format!(
                "{feature}: QUANTILES needs {feature}.q01 and {feature}.q99"
            ))),
        },
        other => Err(NormalizeError::Invalid(format!(
            "{feature}: normalisation mode {other} is not supported (IDENTITY, MEAN_STD, MIN_MAX, QUANTILES)"
        ))),
    }
}

/// Writes stats in LeRobot's processor layout (MEAN_STD; identity as
/// mean 0, std 1).
pub fn write_stats(dir: &Path, state: &Stats, action: &Stats) -> Result<(), super::ModelError> {
    let file = "policy_preprocessor_step_5_normalizer_processor.safetensors";
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (name, stats) in [("observation.state", state), ("action", action)] {
        let pairs = match stats {
            Stats::MeanStd { mean, std } => [("mean", mean), ("std", std)],
            Stats::Quantiles { q01, q99 } => [("q01", q01), ("q99", q99)],
            _ => continue,
        };
        for (key, values) in pairs {
            tensors.insert(
                format!("{name}.{key}"),
                Tensor::from_vec(values.clone(), values.len(), &Device::Cpu)?,
            );
        }
    }
    if !tensors.is_empty() {
        candle_core::safetensors::save(&tensors, dir.join(file))?;
    }
    let steps = serde_json::json!({
        "name": "policy_preprocessor",
        "steps": [{"registry_name": "normalizer_processor", "config": {"eps": EPS}, "state_file": file}]
    });
    let path = dir.join(PREPROCESSOR_FILE);
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&steps).unwrap_or_default(),
    )
    .map_err(|e| super::ModelError::Io(path.display().to_string(), e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_round_trip() {
        let s = Stats::MeanStd {
            mean: vec![1.0, -2.0],
            std: vec![2.0, 0.5],
        };
        let mut x = [3.0, -1.0];
        s.normalize(&mut x);
        assert!((x[0] - 1.0).abs() < 1e-6 && (x[1] - 2.0).abs() < 1e-6);
        s.unnormalize(&mut x);
        assert!((x[0] - 3.0).abs() < 1e-5 && (x[1] + 1.0).abs() < 1e-5);
    }

    #[test]
    fn quantiles_round_trip_and_guard_a_zero_range() {
        let s = Stats::Quantiles {
            q01: vec![-2.0, 1.0],
            q99: vec![2.0, 1.0],
        };
        let mut x = [1.0, 1.0];
        s.normalize(&mut x);
        assert_eq!(x, [0.5, -1.0]);
        s.unnormalize(&mut x);
        assert_eq!(x, [1.0, 1.0]);
        let dir = tempfile::tempdir().unwrap();
        write_stats(dir.path(), &s, &s).unwrap();
        let n = Normalizer::load(dir.path(), 2, 2, ("QUANTILES", "QUANTILES")).unwrap();
        assert_eq!(n.state, s);
        let err = Normalizer::load(dir.path(), 2, 2, ("MEAN_STD", "QUANTILES")).unwrap_err();
        assert!(err.to_string().contains("observation.state.mean"), "{err}");
    }

    #[test]
    fn writes_and_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let state = Stats::MeanStd {
            mean: vec![0.5; 3],
            std: vec![2.0; 3],
        };
        write_stats(dir.path(), &state, &Stats::Identity).unwrap();
        let n = Normalizer::load(dir.path(), 3, 2, ("MEAN_STD", "IDENTITY")).unwrap();
        assert_eq!(n.state, state);
        assert!(Normalizer::load(dir.path(), 4, 2, ("MEAN_STD", "IDENTITY")).is_err());
    }
}
