//! Parameter names, the expected manifest for given dims, and loading a
//! LeRobot `model.safetensors` by its own parameter names.

use super::config::{Fusion, HistoryConfig, ModelDims, Policy};
use super::pi0::ModelSpec;
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use thiserror::Error;

/// Parameter prefix of PaliGemma's SigLIP vision tower.
pub const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
/// Parameter prefix of PaliGemma's projector from vision to language width.
pub const PROJECTOR: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear";
/// Parameter prefix of PaliGemma's Gemma language model (the VLM stream).
pub const LANGUAGE: &str = "paligemma_with_expert.paligemma.model.language_model";
/// Parameter prefix of the Gemma action expert.
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
/// PaliGemma's language-model head: skipped on load, except that it stands in
/// for the (tied) token embedding when a checkpoint lacks that.
pub const VLM_LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
/// The expert's language-model head: skipped on load.
pub const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";
/// PaliGemma's token embedding table.
pub const EMBED_TOKENS: &str =
    "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
/// FibVLA: one learned embedding per offset of K', added to the state tokens.
pub const STATE_OFFSET_EMBEDDING: &str = "state_offset_embedding.weight";
/// SigLIP's patch embedding (`[hidden, C, p, p]`; C = 6 with channel fusion).
pub const PATCH_EMBEDDING: &str =
    "paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight";

/// Why a checkpoint's weights could not be loaded.
#[derive(Debug, Error)]
pub enum WeightsError {
    /// The safetensors file could not be read or parsed.
    #[error("cannot read weights {path}: {reason}")]
    Read {
        /// The file's path.
        path: String,
        /// Why it failed.
        reason: String,
    },
    /// A parameter the model needs is not in the file.
    #[error("missing tensor {name} (expected shape {expected:?})")]
    Missing {
        /// The parameter's name.
        name: String,
        /// Its expected shape (empty when not known).
        expected: Vec<usize>,
    },
    /// A tensor's shape differs from the one the model's dims require.
    #[error("tensor {name} has shape {actual:?} but the model expects {expected:?}")]
    Shape {
        /// The parameter's name.
        name: String,
        /// The shape the model expects.
        expected: Vec<usize>,
        /// The shape the file holds.
        actual: Vec<usize>,
    },
    /// The file holds a tensor that is no parameter of this policy and dims.
    #[error("unexpected tensor {name} {shape:?}: not a parameter of this policy (config.json type) and dims")]
    Unexpected {
        /// The tensor's name.
        name: String,
        /// Its shape.
        shape: Vec<usize>,
    },
    /// More than one of the problems above, all reported at once.
    #[error("{count} problems loading the checkpoint:\n  {}", .problems.join("\n  "))]
    Many {
        /// How many problems.
        count: usize,
        /// Each problem's message.
        problems: Vec<String>,
    },
    /// A tensor operation (dtype conversion, widening) failed.
    #[error("tensor op failed while loading {name}: {source}")]
    Candle {
        /// The parameter's name.
        name: String,
        /// candle's error.
        source: candle_core::Error,
    },
}

/// One expected parameter.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct ParamSpec {
    /// The parameter's name as LeRobot's state dict spells it.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
}

fn push(out: &mut Vec<ParamSpec>, name: String, shape: &[usize]) {
    out.push(ParamSpec {
        name,
        shape: shape.to_vec(),
    });
}

/// Input channels of the patch embedding: 6 with channel fusion (RGB +
/// hindsight RGB), else 3.
pub fn patch_channels(history: &HistoryConfig) -> usize {
    if history.fusion == Fusion::Channels {
        6
    } else {
        3
    }
}

/// Every parameter pi0 reads, by its LeRobot name and with its shape,
/// plus the FibVLA extensions the history config enables. `pad` is
/// max_state_dim / max_action_dim (32).
pub fn manifest(
    dims: &ModelDims,
    history: &HistoryConfig,
    state_tokens: usize,
    pad: (usize, usize),
) -> Vec<ParamSpec> {
    policy_manifest(Policy::Pi0, dims, history, state_tokens, pad)
}

/// [`manifest`] for either policy. pi0.5 (LeRobot `policies/pi05`) has no
/// `state_proj`, names its time MLP `time_mlp_{in,out}` (width → width),
/// and each expert norm is an adaRMS `dense` layer (width → 3·width:
/// scale, shift, gate) instead of a weight.
pub fn policy_manifest(
    policy: Policy,
    dims: &ModelDims,
    history: &HistoryConfig,
    state_tokens: usize,
    pad: (usize, usize),
) -> Vec<ParamSpec> {
    let mut out = Vec::new();
    let norm = |out: &mut Vec<ParamSpec>, stream: &str, name: String, w: usize| {
        if policy == Policy::Pi05 && stream == EXPERT {
            push(out, format!("{name}.dense.weight"), &[3 * w, w]);
            push(out, format!("{name}.dense.bias"), &[3 * w]);
        } else {
            push(out, format!("{name}.weight"), &[w]);
        }
    };
    let vis = &dims.vision;
    let (h, f) = (vis.hidden_size, vis.intermediate_size);
    let p = vis.patch_size;
    push(
        &mut out,
        format!("{VISION}.embeddings.patch_embedding.weight"),
        &[h, patch_channels(history), p, p],
    );
    push(
        &mut out,
        format!("{VISION}.embeddings.patch_embedding.bias"),
        &[h],
    );
    push(
        &mut out,
        format!("{VISION}.embeddings.position_embedding.weight"),
        &[dims.patches_per_image(), h],
    );
    for i in 0..vis.num_hidden_layers {
        let l = format!("{VISION}.encoder.layers.{i}");
        for n in ["layer_norm1", "layer_norm2"] {
            push(&mut out, format!("{l}.{n}.weight"), &[h]);
            push(&mut out, format!("{l}.{n}.bias"), &[h]);
        }
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            push(&mut out, format!("{l}.self_attn.{n}.weight"), &[h, h]);
            push(&mut out, format!("{l}.self_attn.{n}.bias"), &[h]);
        }
        push(&mut out, format!("{l}.mlp.fc1.weight"), &[f, h]);
        push(&mut out, format!("{l}.mlp.fc1.bias"), &[f]);
        push(&mut out, format!("{l}.mlp.fc2.weight"), &[h, f]);
        push(&mut out, format!("{l}.mlp.fc2.bias"), &[h]);
    }
    push(&mut out, format!("{VISION}.post_layernorm.weight"), &[h]);
    push(&mut out, format!("{VISION}.post_layernorm.bias"), &[h]);
    push(
        &mut out,
        format!("{PROJECTOR}.weight"),
        &[dims.vlm.width, h],
    );
    push(&mut out, format!("{PROJECTOR}.bias"), &[dims.vlm.width]);
    push(
        &mut out,
        EMBED_TOKENS.to_string(),
        &[dims.vocab_size, dims.vlm.width],
    );
    for (prefix, g) in [(LANGUAGE, &dims.vlm), (EXPERT, &dims.expert)] {
        let w = g.width;
        for i in 0..g.depth {
            let l = format!("{prefix}.layers.{i}");
            norm(&mut out, prefix, format!("{l}.input_layernorm"), w);
            norm(&mut out, prefix, format!("{l}.post_attention_layernorm"), w);
            push(
                &mut out,
                format!("{l}.self_attn.q_proj.weight"),
                &[g.num_heads * g.head_dim, w],
            );
            push(
                &mut out,
                format!("{l}.self_attn.k_proj.weight"),
                &[g.num_kv_heads * g.head_dim, w],
            );
            push(
                &mut out,
                format!("{l}.self_attn.v_proj.weight"),
                &[g.num_kv_heads * g.head_dim, w],
            );
            push(
                &mut out,
                format!("{l}.self_attn.o_proj.weight"),
                &[w, g.num_heads * g.head_dim],
            );
            push(
                &mut out,
                format!("{l}.mlp.gate_proj.weight"),
                &[g.mlp_dim, w],
            );
            push(&mut out, format!("{l}.mlp.up_proj.weight"), &[g.mlp_dim, w]);
            push(
                &mut out,
                format!("{l}.mlp.down_proj.weight"),
                &[w, g.mlp_dim],
            );
        }
        norm(&mut out, prefix, format!("{prefix}.norm"), w);
    }
    let we = dims.expert.width;
    let (state_pad, action_pad) = pad;
    let heads: &[(&str, usize, usize)] = match policy {
        Policy::Pi0 | Policy::SmolVla => &[
            ("state_proj", we, state_pad),
            ("action_in_proj", we, action_pad),
            ("action_time_mlp_in", we, 2 * we),
            ("action_time_mlp_out", we, we),
            ("action_out_proj", action_pad, we),
        ],
        Policy::Pi05 => &[
            ("action_in_proj", we, action_pad),
            ("time_mlp_in", we, we),
            ("time_mlp_out", we, we),
            ("action_out_proj", action_pad, we),
        ],
    };
    for &(name, o, i) in heads {
        push(&mut out, format!("{name}.weight"), &[o, i]);
        push(&mut out, format!("{name}.bias"), &[o]);
    }
    // pi0.5's past states are prompt text: no learned offset embedding.
    if history.state_history && policy.has_state_token() {
        push(
            &mut out,
            STATE_OFFSET_EMBEDDING.to_string(),
            &[state_tokens, we],
        );
    }
    out
}

/// The manifest of the model `spec` describes (any policy).
pub fn spec_manifest(spec: &ModelSpec) -> Vec<ParamSpec> {
    let cfg = &spec.config;
    let pad = (spec.state_pad, spec.action_pad);
    match (&cfg.smol, spec.policy) {
        (Some(smol), Policy::SmolVla) => {
            super::smolvla::manifest(&cfg.dims, smol, &cfg.history, spec.state_tokens, pad)
        }
        _ => policy_manifest(spec.policy, &cfg.dims, &cfg.history, spec.state_tokens, pad),
    }
}

/// Parameters LeRobot checkpoints carry that pi0 never reads.
pub fn is_unused(name: &str) -> bool {
    name == VLM_LM_HEAD || name == EXPERT_LM_HEAD
}

/// [`is_unused`] for either policy. pi0.5 also skips what LeRobot's
/// `_fix_pytorch_state_dict_keys` skips in a pi0-shaped file: `state_proj`
/// and the expert's plain norm weights (its norms are adaRMS).
pub fn policy_unused(policy: Policy, name: &str) -> bool {
    if policy == Policy::SmolVla {
        return name == super::smolvla::LM_HEAD;
    }
    if is_unused(name) {
        return true;
    }
    policy == Policy::Pi05
        && (name.starts_with("state_proj.")
            || (name.starts_with(EXPERT)
                && (name.ends_with("layernorm.weight") || name == format!("{EXPERT}.norm.weight"))))
}

/// LeRobot's key rules: optional leading `model.`, legacy `time_mlp_*`
/// names.
pub fn canonical_name(raw: &str) -> String {
    policy_name(Policy::Pi0, raw)
}

/// [`canonical_name`] for either policy: pi0 reads `time_mlp_*` as
/// `action_time_mlp_*`, pi0.5 the other way round (as LeRobot's loaders do).
pub fn policy_name(policy: Policy, raw: &str) -> String {
    let name = raw.strip_prefix("model.").unwrap_or(raw);
    let (from, to) = match policy {
        Policy::Pi0 => ("time_mlp_", "action_time_mlp_"),
        Policy::Pi05 => ("action_time_mlp_", "time_mlp_"),
        Policy::SmolVla => return name.to_string(),
    };
    match name.strip_prefix(from) {
        Some(rest) => format!("{to}{rest}"),
        None => name.to_string(),
    }
}

/// Named f32 tensors the model is built from.
#[derive(Debug, Default, Clone)]
pub struct Weights {
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    /// Weights from named tensors, without checks.
    pub fn from_map(tensors: HashMap<String, Tensor>) -> Self {
        Self { tensors }
    }

    /// The tensor `name`; [`WeightsError::Missing`] (with no expected shape) when absent.
    pub fn get(&self, name: &str) -> Result<Tensor, WeightsError> {
        self.tensors
            .get(name)
            .cloned()
            .ok_or_else(|| WeightsError::Missing {
                name: name.to_string(),
                expected: vec![],
            })
    }

    /// Whether a tensor `name` is held.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Adds or replaces the tensor `name`.
    pub fn insert(&mut self, name: impl Into<String>, t: Tensor) {
        self.tensors.insert(name.into(), t);
    }

    /// The names of all tensors held, in no particular order.
    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.tensors.keys()
    }

    /// The named tensors.
    pub fn into_map(self) -> HashMap<String, Tensor> {
        self.tensors
    }

    /// Loads `model.safetensors`, applies the loader rules and checks the
    /// result against `expected`, reporting every missing, mis-shaped or
    /// unexpected tensor at once. A 3-channel patch embedding loads into a
    /// channel-fusion model with zero weights for the hindsight channels
    /// (so a pi0 checkpoint gives pi0's actions).
    pub fn load(
        path: &Path,
        expected: &[ParamSpec],
        device: &Device,
    ) -> Result<Self, WeightsError> {
        Self::load_policy(Policy::Pi0, path, expected, device)
    }

    /// [`Self::load`] with `policy`'s key rules.
    pub fn load_policy(
        policy: Policy,
        path: &Path,
        expected: &[ParamSpec],
        device: &Device,
    ) -> Result<Self, WeightsError> {
        let raw = candle_core::safetensors::load(path, device).map_err(|e| WeightsError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let mut tensors: HashMap<String, Tensor> = HashMap::with_capacity(raw.len());
        for (name, t) in raw {
            let name = policy_name(policy, &name);
            if policy_unused(policy, &name) && name != VLM_LM_HEAD {
                continue;
            }
            tensors.insert(name, t);
        }
        // Hub checkpoints converted from openpi hold only the (tied) lm_head.
        if !tensors.contains_key(EMBED_TOKENS) {
            if let Some(head) = tensors.remove(VLM_LM_HEAD) {
                tensors.insert(EMBED_TOKENS.to_string(), head);
            }
        }
        tensors.remove(VLM_LM_HEAD);
        let mut problems = Vec::new();
        let mut out = HashMap::with_capacity(expected.len());
        for spec in expected {
            let Some(t) = tensors.remove(&spec.name) else {
                problems.push(WeightsError::Missing {
                    name: spec.name.clone(),
                    expected: spec.shape.clone(),
                });
                continue;
            };
            let t = match widen_patch_embedding(&spec.name, t, &spec.shape) {
                Ok(t) => t,
                Err(e) => {
                    problems.push(e);
                    continue;
                }
            };
            if t.dims() != spec.shape.as_slice() {
                problems.push(WeightsError::Shape {
                    name: spec.name.clone(),
                    expected: spec.shape.clone(),
                    actual: t.dims().to_vec(),
                });
                continue;
            }
            let t = t
                .to_dtype(DType::F32)
                .map_err(|source| WeightsError::Candle {
                    name: spec.name.clone(),
                    source,
                })?;
            out.insert(spec.name.clone(), t);
        }
        let mut leftovers: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        for (name, t) in tensors {
            leftovers.insert(name, t.dims().to_vec());
        }
        for (name, shape) in leftovers {
            problems.push(WeightsError::Unexpected { name, shape });
        }
        match problems.len() {
            0 => Ok(Self { tensors: out }),
            1 => Err(problems.remove(0)),
            count => Err(WeightsError::Many {
                count,
                problems: problems.iter().map(|p| p.to_string()).collect(),
            }),
        }
    }
}

/// A 3-input-channel patch embedding where 6 are expected: append zero
/// weights for the hindsight channels.
fn widen_patch_embedding(
    name: &str,
    t: Tensor,
    expected: &[usize],
) -> Result<Tensor, WeightsError> {
    let patch = name == PATCH_EMBEDDING
        || name
            == format!(
                "{}.embeddings.patch_embedding.weight",
                super::smolvla::VISION
            );
    if !patch || expected.get(1) != Some(&6) || t.dims().get(1) != Some(&3) {
        return Ok(t);
    }
    let zeros = t.zeros_like();
    zeros
        .and_then(|z| Tensor::cat(&[&t, &z], 1))
        .map_err(|source| WeightsError::Candle {
            name: name.to_string(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_names() {
        assert_eq!(
            canonical_name("model.state_proj.weight"),
            "state_proj.weight"
        );
        assert_eq!(canonical_name("state_proj.weight"), "state_proj.weight");
        assert_eq!(
            canonical_name("model.time_mlp_in.bias"),
            "action_time_mlp_in.bias"
        );
    }

    #[test]
    fn full_manifest_count_matches_lerobot() {
        let m = manifest(&ModelDims::pi0(), &HistoryConfig::default(), 1, (32, 32));
        // 778 in LeRobot's state dict, of which the two lm_heads are unused.
        assert_eq!(m.len(), 776);
    }

    #[test]
    fn pi05_names() {
        assert_eq!(
            policy_name(Policy::Pi05, "model.action_time_mlp_in.bias"),
            "time_mlp_in.bias"
        );
        assert!(policy_unused(Policy::Pi05, "state_proj.weight"));
        assert!(policy_unused(
            Policy::Pi05,
            &format!("{EXPERT}.layers.3.input_layernorm.weight")
        ));
        assert!(!policy_unused(
            Policy::Pi05,
            &format!("{EXPERT}.layers.3.input_layernorm.dense.weight")
        ));
        assert!(!policy_unused(
            Policy::Pi05,
            &format!("{LANGUAGE}.layers.3.input_layernorm.weight")
        ));
        assert!(!policy_unused(Policy::Pi0, "state_proj.weight"));
    }
}
