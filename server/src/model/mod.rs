//! The pi0 / pi0.5 / SmolVLA / FibVLA model in candle: configuration, weights, the vision
//! tower, the two Gemma streams with joint attention, the flow-matching
//! sampler, tokenisation and normalisation. Knows nothing of sessions or
//! transports: it takes prepared rows and returns action chunks.

pub mod batch_file;
pub mod config;
pub mod flow;
pub mod fused;
pub mod gemma;
pub mod layers;
pub mod lerobot;
pub mod make;
pub mod normalize;
pub mod packed;
pub mod packed_attention;
pub mod pi0;
pub mod pi05;
pub mod relative;
pub mod rtc;
pub mod siglip;
pub mod smolvla;
pub mod text;
pub mod weights;

pub use config::{CheckpointConfig, Fusion, HistoryConfig, ModelDims, Policy};
pub use layers::Kernels;
pub use pi0::{ModelSpec, ModelTiming, Pi0Model, PreparedRow, SlotInput};

use candle_core::Device;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a checkpoint could not be loaded or generated, or a model call failed.
#[derive(Debug, Error)]
pub enum ModelError {
    /// `config.json`, `dims.json`, `fibvla.json` or `vlm_config.json` is unreadable or invalid.
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    /// `model.safetensors` is unreadable or does not match the expected manifest.
    #[error(transparent)]
    Weights(#[from] weights::WeightsError),
    /// The tokenizer could not be loaded, built or run.
    #[error(transparent)]
    Text(#[from] text::TextError),
    /// The normalisation statistics could not be read or do not fit the features.
    #[error(transparent)]
    Normalize(#[from] normalize::NormalizeError),
    /// A tensor operation failed.
    #[error("model computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// A file could not be read or written: the path, then the reason.
    #[error("{0}: {1}")]
    Io(String, String),
    /// A batch or generation request is malformed (missing or misshapen tensors, bad options).
    #[error("invalid input: {0}")]
    Input(String),
}

/// A checkpoint loaded for inference: the model, its tokenizer (if the
/// checkpoint ships one) and its normaliser.
pub struct LoadedCheckpoint {
    /// The network with its weights.
    pub model: Pi0Model,
    /// The prompt tokenizer from `tokenizer.json`; `None` when the checkpoint ships none.
    pub tokenizer: Option<text::PromptTokenizer>,
    /// State / action (un)normalisation with the checkpoint's statistics.
    pub normalizer: normalize::Normalizer,
    /// The checkpoint directory it was loaded from.
    pub dir: PathBuf,
}

impl LoadedCheckpoint {
    /// Loads a LeRobot checkpoint directory; `config.json`'s `type` (pi0,
    /// pi05 or smolvla) picks the model.
    pub fn load(dir: &Path, device: &Device, kernels: Kernels) -> Result<Self, ModelError> {
        let config = CheckpointConfig::load(dir)?;
        let spec = ModelSpec::new(config)?;
        let cfg = &spec.config;
        let expected = weights::spec_manifest(&spec);
        let w = weights::Weights::load_policy(
            spec.policy,
            &dir.join(config::WEIGHTS_FILE),
            &expected,
            device,
        )?;
        let tok_path = dir.join(text::TOKENIZER_FILE);
        let tokenizer = if tok_path.exists() {
            Some(text::PromptTokenizer::load(&tok_path, spec.max_tokens)?.for_policy(spec.policy))
        } else {
            None
        };
        let modes = normalization_modes(&cfg.pi0, spec.policy);
        let normalizer = normalize::Normalizer::load(dir, spec.state_dim, spec.action_dim, modes)?;
        let model = Pi0Model::new(spec, &w, kernels, device)?;
        let mut loaded = Self {
            model,
            tokenizer,
            normalizer,
            dir: dir.to_path_buf(),
        };
        loaded.name_image_marks(&tok_path)?;
        Ok(loaded)
    }

    /// SmolVLA with `add_image_special_tokens`: the marks' ids, looked up by
    /// name in the tokenizer (without one, the model names what it lacks
    /// when it is first asked for actions).
    fn name_image_marks(&mut self, tokenizer_path: &Path) -> Result<(), ModelError> {
        let wants = self
            .model
            .spec()
            .config
            .smol
            .is_some_and(|s| s.image_special_tokens);
        let Some(tok) = self.tokenizer.as_ref().filter(|_| wants) else {
            return Ok(());
        };
        let id = |name: &str| {
            tok.token_id(name).ok_or_else(|| {
                ModelError::Input(format!(
                    "add_image_special_tokens is set but {} has no token {name}",
                    tokenizer_path.display()
                ))
            })
        };
        let [fake, global] = smolvla::config::IMAGE_MARK_TOKENS;
        let (fake, global) = (id(fake)?, id(global)?);
        self.model.set_image_mark_ids(fake, global)?;
        Ok(())
    }
}

impl LoadedCheckpoint {
    /// Replaces the checkpoint's tokenizer (or its absence) by the one in
    /// `path`, with the checkpoint's prompt length and policy.
    pub fn with_tokenizer(mut self, path: &Path) -> Result<Self, ModelError> {
        let spec = self.model.spec();
        let tok = text::PromptTokenizer::load(path, spec.max_tokens)?.for_policy(spec.policy);
        self.tokenizer = Some(tok);
        self.name_image_marks(path)?;
        Ok(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint without its own tokenizer (as LeRobot's SmolVLA ships)
    /// takes one from a path; a path that holds none is named.
    #[test]
    fn a_tokenizer_file_can_stand_in_for_the_checkpoints_own() {
        let dir = tempfile::tempdir().unwrap();
        let opts = make::MakeOptions::new(make::Preset::Tiny, 0);
        make::make_checkpoint(&opts, dir.path()).unwrap();
        let elsewhere = tempfile::tempdir().unwrap();
        let tok = elsewhere.path().join(text::TOKENIZER_FILE);
        std::fs::rename(dir.path().join(text::TOKENIZER_FILE), &tok).unwrap();
        let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
        assert!(ckpt.tokenizer.is_none());
        let ckpt = ckpt.with_tokenizer(&tok).unwrap();
        let ids = ckpt.tokenizer.as_ref().unwrap().encode("pick").unwrap();
        assert_eq!(ids.len(), 6, "BOS, four bytes and the newline: {ids:?}");
        let missing = elsewhere.path().join("none.json");
        let err = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast)
            .unwrap()
            .with_tokenizer(&missing)
            .err()
            .unwrap();
        assert!(err.to_string().contains("none.json"), "{err}");
    }
}

/// (STATE, ACTION) modes from config.json's `normalization_mapping`, else
/// the policy's LeRobot defaults.
fn normalization_modes(cfg: &config::Pi0Config, policy: Policy) -> (&str, &str) {
    let map = cfg.rest.get("normalization_mapping");
    let mode = |k: &str| {
        map.and_then(|m| m.get(k))
            .and_then(|v| v.as_str())
            .unwrap_or(policy.default_normalization())
    };
    (mode("STATE"), mode("ACTION"))
}

#[cfg(test)]
mod parity_pi05_tests;
#[cfg(test)]
mod parity_smolvla_tests;
#[cfg(test)]
mod parity_tests;
