//! Generated checkpoints in LeRobot's layout, for tests, benchmarks and as
//! training initialisation: `config.json`, `model.safetensors`, `dims.json`
//! (non-standard sizes; SmolVLA: `vlm_config.json`), `fibvla.json`
//! (history extensions), `tokenizer.json` and identity normalisation
//! statistics.

use super::config::{
    Feature, FeatureType, GemmaDims, HistoryConfig, ModelDims, OrderedFeatures, Pi0Config, Policy,
    VisionDims, ACTION_FEATURE, CONFIG_FILE, DIMS_FILE, HISTORY_FILE, IMAGE_FEATURE_PREFIX,
    STATE_FEATURE, WEIGHTS_FILE,
};
use super::flow::gaussian;
use super::normalize::{write_stats, Stats};
use super::smolvla::{self, VlmConfig, SMOLVLM2_500M, VLM_CONFIG_FILE};
use super::text::{byte_level_tokenizer_json, TOKENIZER_FILE};
use super::weights::{policy_manifest, ParamSpec};
use super::ModelError;
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// Model sizes for generated checkpoints.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Tests: a forward pass in milliseconds.
    Tiny,
    /// Benchmarks: pi0's head geometry (8 query heads, 1 KV head, head_dim
    /// 256) and 224 px images, few layers; ~0.1–1 s per CPU inference.
    Small,
    /// Real pi0 size (3.3 B parameters, 13 GB in f32).
    Full,
}

impl Preset {
    /// The network sizes of this preset.
    pub fn dims(self) -> ModelDims {
        match self {
            Self::Tiny => ModelDims {
                vlm: GemmaDims {
                    width: 64,
                    depth: 2,
                    mlp_dim: 96,
                    num_heads: 8,
                    num_kv_heads: 1,
                    head_dim: 8,
                },
                expert: GemmaDims {
                    width: 32,
                    depth: 2,
                    mlp_dim: 80,
                    num_heads: 8,
                    num_kv_heads: 1,
                    head_dim: 8,
                },
                vision: VisionDims {
                    hidden_size: 48,
                    intermediate_size: 56,
                    num_hidden_layers: 2,
                    num_attention_heads: 4,
                    patch_size: 8,
                },
                vocab_size: 1024,
                image_size: 32,
            },
            Self::Small => ModelDims {
                vlm: GemmaDims {
                    width: 512,
                    depth: 4,
                    mlp_dim: 2048,
                    num_heads: 8,
                    num_kv_heads: 1,
                    head_dim: 256,
                },
                expert: GemmaDims {
                    width: 256,
                    depth: 4,
                    mlp_dim: 1024,
                    num_heads: 8,
                    num_kv_heads: 1,
                    head_dim: 256,
                },
                vision: VisionDims {
                    hidden_size: 384,
                    intermediate_size: 1536,
                    num_hidden_layers: 6,
                    num_attention_heads: 6,
                    patch_size: 14,
                },
                vocab_size: 1024,
                image_size: 224,
            },
            Self::Full => ModelDims::pi0(),
        }
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct MakeOptions {
    /// The network's sizes; [`Self::set_policy`] replaces them for SmolVLA
    /// with those its VLM's configuration gives.
    pub dims: ModelDims,
    /// Seed of the random weights (each tensor's own stream derives from it and its name).
    pub seed: u64,
    /// Camera names (without `observation.images.`), in slot order.
    pub cameras: Vec<String>,
    /// Width of the state feature.
    pub state_dim: usize,
    /// Width of the action feature.
    pub action_dim: usize,
    /// Actions per chunk (`chunk_size`), in control steps.
    pub chunk: usize,
    /// The history extensions written to `fibvla.json`.
    pub history: HistoryConfig,
    /// Write dims.json even for the standard sizes.
    pub standard_dims: bool,
    /// pi0, pi0.5 or SmolVLA (config.json `type`, weights and processor
    /// defaults); set with [`Self::set_policy`] for SmolVLA, whose sizes
    /// come from its VLM's configuration.
    pub policy: Policy,
    /// SmolVLA: the VLM's configuration (`vlm_config.json`) and how many of
    /// its decoder layers the policy keeps.
    pub smolvla: Option<(VlmConfig, usize)>,
}

/// SmolVLA's VLM per preset: tiny for tests, SmolVLM2-500M's geometry with
/// few layers for benchmarks, and SmolVLM2-500M itself (16 of 32 layers,
/// smolvla_base) for the real size.
pub fn smolvla_vlm(preset: Preset) -> (VlmConfig, usize) {
    let mut vlm = VlmConfig::smolvlm2_500m();
    match preset {
        Preset::Tiny => {
            let (v, t) = (&mut vlm.vision_config, &mut vlm.text_config);
            (v.hidden_size, v.intermediate_size, v.num_hidden_layers) = (48, 56, 2);
            (v.num_attention_heads, v.image_size, v.patch_size) = (4, 32, 8);
            (t.hidden_size, t.intermediate_size, t.num_hidden_layers) = (64, 96, 4);
            (t.num_attention_heads, t.num_key_value_heads, t.head_dim) = (4, 2, Some(16));
            t.vocab_size = 1024;
            vlm.scale_factor = 2;
            (vlm, 4)
        }
        Preset::Small => {
            let (v, t) = (&mut vlm.vision_config, &mut vlm.text_config);
            (v.num_hidden_layers, t.num_hidden_layers, t.vocab_size) = (4, 4, 1024);
            (vlm, 4)
        }
        Preset::Full => (vlm, 16),
    }
}

impl MakeOptions {
    /// A pi0 checkpoint of `preset`'s sizes: two cameras (`image`, `wrist_image`),
    /// an 8-dim state, a 7-dim action, 50-step chunks, no history.
    pub fn new(preset: Preset, seed: u64) -> Self {
        Self {
            dims: preset.dims(),
            seed,
            cameras: vec!["image".into(), "wrist_image".into()],
            state_dim: 8,
            action_dim: 7,
            chunk: 50,
            history: HistoryConfig::default(),
            standard_dims: preset == Preset::Full,
            policy: Policy::Pi0,
            smolvla: None,
        }
    }

    /// Sets the policy; SmolVLA also takes `preset`'s VLM and its sizes.
    pub fn set_policy(&mut self, policy: Policy, preset: Preset) -> Result<(), ModelError> {
        self.policy = policy;
        self.smolvla = None;
        if policy == Policy::SmolVla {
            let (vlm, layers) = smolvla_vlm(preset);
            self.smolvla = Some((vlm, layers));
            self.dims = self.smolvla_dims()?.0;
        }
        Ok(())
    }

    fn smolvla_dims(&self) -> Result<(ModelDims, smolvla::SmolDims), ModelError> {
        let Some((vlm, _)) = &self.smolvla else {
            return Err(ModelError::Input(
                "a SmolVLA checkpoint needs its VLM's configuration (MakeOptions::set_policy)"
                    .into(),
            ));
        };
        let raw = self.smolvla_config()?;
        let mut pi0: Pi0Config = serde_json::from_value(raw.clone())
            .map_err(|e| ModelError::Input(format!("smolvla config: {e}")))?;
        Ok(smolvla::config::dims_for(vlm, &raw, &mut pi0)?)
    }

    /// LeRobot's SmolVLAConfig (its own field names) for these options.
    pub fn smolvla_config(&self) -> Result<serde_json::Value, ModelError> {
        let Some((vlm, layers)) = &self.smolvla else {
            return Err(ModelError::Input("not a SmolVLA checkpoint".into()));
        };
        let p = self.pi0_config();
        let s = vlm.vision_config.image_size;
        let mut inputs = p.input_features.clone();
        for (_, f) in inputs.0.iter_mut() {
            if f.kind == FeatureType::Visual {
                f.shape = vec![3, s, s];
            }
        }
        let name = if *vlm == VlmConfig::smolvlm2_500m() {
            SMOLVLM2_500M.to_string()
        } else {
            format!("fibvla/smolvlm2-{}x{}", vlm.text_config.hidden_size, layers)
        };
        Ok(serde_json::json!({
            "type": "smolvla",
            "n_obs_steps": 1,
            "input_features": inputs,
            "output_features": p.output_features,
            "chunk_size": self.chunk,
            "n_action_steps": self.chunk,
            "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
            "max_state_dim": 32,
            "max_action_dim": 32,
            "resize_imgs_with_padding": [s, s],
            "empty_cameras": 0,
            "tokenizer_max_length": Policy::SmolVla.default_max_tokens(),
            "num_steps": 10,
            "use_cache": true,
            "vlm_model_name": name,
            "load_vlm_weights": false,
            "add_image_special_tokens": false,
            "attention_mode": "cross_attn",
            "prefix_length": -1,
            "pad_language_to": "longest",
            "num_expert_layers": -1,
            "num_vlm_layers": layers,
            "self_attn_every_n_layers": 2,
            "expert_width_multiplier": 0.75,
            "min_period": 4e-3,
            "max_period": 4.0,
        }))
    }

    /// LeRobot's PI0Config (or PI05Config) for these options.
    pub fn pi0_config(&self) -> Pi0Config {
        let s = self.dims.image_size;
        let mut inputs: Vec<(String, Feature)> = self
            .cameras
            .iter()
            .map(|c| {
                (
                    format!("{IMAGE_FEATURE_PREFIX}{c}"),
                    Feature {
                        kind: FeatureType::Visual,
                        shape: vec![3, s, s],
                    },
                )
            })
            .collect();
        inputs.push((
            STATE_FEATURE.into(),
            Feature {
                kind: FeatureType::State,
                shape: vec![self.state_dim],
            },
        ));
        let outputs = vec![(
            ACTION_FEATURE.into(),
            Feature {
                kind: FeatureType::Action,
                shape: vec![self.action_dim],
            },
        )];
        let mut rest = serde_json::Map::new();
        rest.insert("n_obs_steps".into(), 1.into());
        rest.insert("dtype".into(), "float32".into());
        let norm = self.policy.default_normalization();
        rest.insert(
            "normalization_mapping".into(),
            serde_json::json!({"VISUAL": "IDENTITY", "STATE": norm, "ACTION": norm}),
        );
        Pi0Config {
            kind: self.policy.name().into(),
            input_features: OrderedFeatures(inputs),
            output_features: OrderedFeatures(outputs),
            paligemma_variant: "gemma_2b".into(),
            action_expert_variant: "gemma_300m".into(),
            chunk_size: self.chunk,
            n_action_steps: self.chunk,
            max_state_dim: 32,
            max_action_dim: 32,
            num_inference_steps: 10,
            min_period: 4e-3,
            max_period: 4.0,
            image_resolution: vec![s, s],
            empty_cameras: 0,
            tokenizer_max_length: self.max_tokens(),
            rest,
        }
    }
}

impl MakeOptions {
    /// LeRobot's prompt budget, plus, for pi0.5 with state history, room
    /// for the past states its prompt spells out (at most ", State -kkk: "
    /// and four bytes per value with the byte-level tokenizer).
    fn max_tokens(&self) -> usize {
        let base = self.policy.default_max_tokens();
        if self.policy != Policy::Pi05 || !self.history.state_history {
            return base;
        }
        let past = self
            .history
            .sampling_set()
            .map_or(0, |set| set.offsets().len());
        base + past * (14 + 4 * self.state_dim)
    }
}

/// FNV-1a of a name: a per-tensor seed independent of iteration order.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Initial value of one parameter: norms at identity, biases zero, weights
/// `N(0, 1/fan_in)`, embeddings scaled so `embedding · √width` is O(1).
fn init(spec: &ParamSpec, seed: u64, dims: &ModelDims) -> Vec<f32> {
    let n: usize = spec.shape.iter().product();
    let name = spec.name.as_str();
    // SmolLM2's RMSNorms scale by their weight (Gemma's by 1 + weight).
    let llama_norm = name.starts_with(smolvla::TEXT) || name.starts_with(smolvla::EXPERT);
    let is_layer_norm = name.contains("layer_norm") || name.contains("post_layernorm");
    let is_rms_norm = name.ends_with("input_layernorm.weight")
        || name.ends_with("post_attention_layernorm.weight")
        || name.ends_with(".norm.weight");
    if is_layer_norm {
        return vec![if name.ends_with(".weight") { 1.0 } else { 0.0 }; n];
    }
    if is_rms_norm && llama_norm {
        return vec![1.0; n];
    }
    if is_rms_norm || name.ends_with(".bias") {
        return vec![0.0; n];
    }
    let std = if name.ends_with("embed_tokens.weight") {
        1.0 / (dims.vlm.width as f64).sqrt()
    } else if name.ends_with("position_embedding.weight")
        || name.ends_with("state_offset_embedding.weight")
    {
        0.02
    } else {
        let fan_in: usize = spec.shape[1..].iter().product::<usize>().max(1);
        1.0 / (fan_in as f64).sqrt()
    };
    gaussian(seed ^ name_hash(name), n)
        .into_iter()
        .map(|v| (v as f64 * std) as f32)
        .collect()
}

/// Seeded random tensors for every parameter of `manifest`.
pub fn random_weights(
    specs: &[ParamSpec],
    dims: &ModelDims,
    seed: u64,
    device: &Device,
) -> Result<HashMap<String, Tensor>, ModelError> {
    specs
        .iter()
        .map(|spec| {
            let t = Tensor::from_vec(init(spec, seed, dims), spec.shape.as_slice(), device)?;
            Ok((spec.name.clone(), t))
        })
        .collect()
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| ModelError::Io(path.display().to_string(), e.to_string()))?;
    std::fs::write(path, text + "\n")
        .map_err(|e| ModelError::Io(path.display().to_string(), e.to_string()))
}

/// The manifest of a checkpoint made with these options.
pub fn options_manifest(opts: &MakeOptions) -> Result<Vec<ParamSpec>, ModelError> {
    let set = opts.history.sampling_set()?;
    if opts.policy == Policy::SmolVla {
        let (dims, smol) = opts.smolvla_dims()?;
        return Ok(smolvla::manifest(
            &dims,
            &smol,
            &opts.history,
            opts.history.state_tokens(&set),
            (32, 32),
        ));
    }
    Ok(policy_manifest(
        opts.policy,
        &opts.dims,
        &opts.history,
        opts.history.state_tokens(&set),
        (32, 32),
    ))
}

/// Writes config files, tokenizer and identity statistics (no weights).
pub fn write_metadata(opts: &MakeOptions, dir: &Path) -> Result<(), ModelError> {
    opts.dims.validate()?;
    opts.history.validate()?;
    std::fs::create_dir_all(dir)
        .map_err(|e| ModelError::Io(dir.display().to_string(), e.to_string()))?;
    if let Some((vlm, _)) = &opts.smolvla {
        write_json(&dir.join(CONFIG_FILE), &opts.smolvla_config()?)?;
        write_json(&dir.join(VLM_CONFIG_FILE), &vlm.to_json())?;
    } else {
        write_json(&dir.join(CONFIG_FILE), &opts.pi0_config())?;
        if !(opts.standard_dims && opts.dims == ModelDims::pi0()) {
            write_json(&dir.join(DIMS_FILE), &opts.dims)?;
        }
    }
    // Plain pi0 needs no fibvla.json, unless its execute horizon differs
    // from the default (the file is where L lives).
    if !opts.history.is_plain_pi0()
        || opts.history.execute_steps != HistoryConfig::default().execute_steps
    {
        write_json(&dir.join(HISTORY_FILE), &opts.history)?;
    }
    let tok = dir.join(TOKENIZER_FILE);
    std::fs::write(&tok, byte_level_tokenizer_json())
        .map_err(|e| ModelError::Io(tok.display().to_string(), e.to_string()))?;
    // Identity statistics in the policy's own mode.
    let identity = |dim: usize| match opts.policy {
        Policy::Pi0 | Policy::SmolVla => Stats::identity(dim),
        Policy::Pi05 => Stats::Quantiles {
            q01: vec![-1.0; dim],
            q99: vec![1.0; dim],
        },
    };
    write_stats(dir, &identity(opts.state_dim), &identity(opts.action_dim))
}

/// Writes a complete random checkpoint.
pub fn make_checkpoint(opts: &MakeOptions, dir: &Path) -> Result<(), ModelError> {
    write_metadata(opts, dir)?;
    let specs = options_manifest(opts)?;
    let mut weights = random_weights(&specs, &opts.dims, opts.seed, &Device::Cpu)?;
    if opts.policy == Policy::SmolVla {
        // LeRobot's SmolVLAPolicy state dict: `model.` names, the lm_head
        // its VLM keeps (never read).
        let w = opts.dims.vlm.width;
        let head = Tensor::zeros(
            (opts.dims.vocab_size, w),
            candle_core::DType::F32,
            &Device::Cpu,
        )?;
        weights.insert(smolvla::LM_HEAD.to_string(), head);
        weights = weights
            .into_iter()
            .map(|(k, v)| (format!("model.{k}"), v))
            .collect();
    }
    let path = dir.join(WEIGHTS_FILE);
    candle_core::safetensors::save(&weights, &path)?;
    Ok(())
}
