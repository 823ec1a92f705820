//! SmolVLA's sizes. LeRobot's `config.json` names the VLM only by
//! `vlm_model_name` and takes its configuration from the hub; here it is
//! `vlm_config.json` beside `config.json` (transformers'
//! `SmolVLMConfig.to_dict()`, the hub repository's own `config.json`), or,
//! when that file is absent and the name is SmolVLM2-500M-Video-Instruct,
//! that model's published configuration built in below.

use super::super::config::{
    invalid_config as invalid, ConfigError, GemmaDims, ModelDims, Pi0Config, VisionDims,
    CONFIG_FILE,
};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The VLM's configuration file beside `config.json`.
pub const VLM_CONFIG_FILE: &str = "vlm_config.json";
/// LeRobot's default `vlm_model_name`, whose configuration is built in.
pub const SMOLVLM2_500M: &str = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct";

/// The parts of transformers' `SmolVLMConfig` the model depends on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmConfig {
    /// Pixel-shuffle factor of the connector (2 when absent).
    #[serde(default = "default_scale")]
    pub scale_factor: usize,
    /// The vision tower's configuration.
    pub vision_config: VisionConfig,
    /// The text decoder's configuration.
    pub text_config: TextConfig,
    /// Every other field, kept verbatim so the file round-trips.
    #[serde(flatten)]
    pub rest: serde_json::Map<String, serde_json::Value>,
}

fn default_scale() -> usize {
    2
}

/// The SigLIP-style vision tower's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    /// Width of the tower's tokens.
    pub hidden_size: usize,
    /// Hidden size of each layer's MLP.
    pub intermediate_size: usize,
    /// Number of encoder layers.
    pub num_hidden_layers: usize,
    /// Attention heads per layer.
    pub num_attention_heads: usize,
    /// Input channels; only 3 is supported.
    #[serde(default = "default_channels")]
    pub num_channels: usize,
    /// The tower's input resolution, in pixels.
    pub image_size: usize,
    /// Side of a square patch, in pixels.
    pub patch_size: usize,
    /// MLP activation; only `gelu_pytorch_tanh` is supported.
    #[serde(default = "default_gelu")]
    pub hidden_act: String,
    /// Epsilon of the tower's LayerNorms.
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
    /// Every other field, kept verbatim so the file round-trips.
    #[serde(flatten)]
    pub rest: serde_json::Map<String, serde_json::Value>,
}

fn default_channels() -> usize {
    3
}
fn default_gelu() -> String {
    "gelu_pytorch_tanh".into()
}
fn default_ln_eps() -> f64 {
    1e-6
}

/// The SmolLM2 (Llama) decoder's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    /// Width of the residual stream.
    pub hidden_size: usize,
    /// Hidden size of the gated MLP.
    pub intermediate_size: usize,
    /// Decoder layers in the full VLM (the policy keeps the first `num_vlm_layers`).
    pub num_hidden_layers: usize,
    /// Query heads per layer.
    pub num_attention_heads: usize,
    /// Key/value heads per layer (grouped-query attention).
    pub num_key_value_heads: usize,
    /// Width of one head; `hidden_size / num_attention_heads` when absent.
    #[serde(default)]
    pub head_dim: Option<usize>,
    /// Rows of the token embedding table.
    pub vocab_size: usize,
    /// Epsilon of the RMSNorms.
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
    /// MLP activation; only `silu` is supported.
    #[serde(default = "default_silu")]
    pub hidden_act: String,
    /// Whether the attention projections have biases; must be false.
    #[serde(default)]
    pub attention_bias: bool,
    /// Whether the MLP projections have biases; must be false.
    #[serde(default)]
    pub mlp_bias: bool,
    /// Every other field, kept verbatim so the file round-trips.
    #[serde(flatten)]
    pub rest: serde_json::Map<String, serde_json::Value>,
}

fn default_rms_eps() -> f64 {
    1e-6
}
fn default_silu() -> String {
    "silu".into()
}

impl VlmConfig {
    /// SmolVLM2-500M-Video-Instruct as published on the Hugging Face hub
    /// (`HuggingFaceTB/SmolVLM2-500M-Video-Instruct`, `config.json`): a
    /// SigLIP tower of 12 layers, width 768, 16-px patches at 512 px; a
    /// pixel shuffle of 4 (so 64 tokens per image, as the SmolVLA paper,
    /// arXiv 2506.01844, reports); a SmolLM2 decoder of 32 layers, width
    /// 960, MLP 2560, 15 heads over 5 K/V heads of 64, vocabulary 49280,
    /// RMS eps 1e-5. With `num_vlm_layers = 16` and an expert at 0.75 width
    /// this gives smolvla_base's 450,046,176 parameters.
    pub fn smolvlm2_500m() -> Self {
        Self {
            scale_factor: 4,
            vision_config: VisionConfig {
                hidden_size: 768,
                intermediate_size: 3072,
                num_hidden_layers: 12,
                num_attention_heads: 12,
                num_channels: 3,
                image_size: 512,
                patch_size: 16,
                hidden_act: default_gelu(),
                layer_norm_eps: 1e-6,
                rest: Default::default(),
            },
            text_config: TextConfig {
                hidden_size: 960,
                intermediate_size: 2560,
                num_hidden_layers: 32,
                num_attention_heads: 15,
                num_key_value_heads: 5,
                head_dim: Some(64),
                vocab_size: 49280,
                rms_norm_eps: 1e-5,
                hidden_act: default_silu(),
                attention_bias: false,
                mlp_bias: false,
                rest: Default::default(),
            },
            rest: Default::default(),
        }
    }

    /// A JSON document transformers' `SmolVLMConfig(**doc)` accepts.
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).unwrap_or_default();
        if let Some(o) = v.as_object_mut() {
            o.entry("model_type").or_insert("smolvlm".into());
            if let Some(t) = o.get_mut("text_config").and_then(|t| t.as_object_mut()) {
                t.entry("model_type").or_insert("llama".into());
            }
            if let Some(t) = o.get_mut("vision_config").and_then(|t| t.as_object_mut()) {
                t.entry("model_type").or_insert("smolvlm_vision".into());
            }
        }
        v
    }
}

/// SmolVLA's sizes beyond [`ModelDims`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmolDims {
    /// Pixel-shuffle factor of the connector.
    pub scale_factor: usize,
    /// The vision tower's own resolution: its position grid is
    /// `(vision_image_size / patch)²`.
    pub vision_image_size: usize,
    /// Epsilon of the vision tower's LayerNorms.
    pub vision_eps: f32,
    /// Epsilon of the decoders' RMSNorms (VLM and expert).
    pub rms_eps: f32,
    /// Layers `i % n == 0` self-attend; the others cross-attend to the
    /// prefix K/V. `None`: every layer self-attends (`attention_mode`
    /// without "cross").
    pub self_attn_every: Option<usize>,
    /// VLM layers per expert layer (`num_vlm_layers / num_expert_layers`,
    /// 1 for an expert as deep as the VLM): expert layer `e` runs beside
    /// VLM layer `e · n`; beside the others the action tokens pass through.
    pub vlm_layers_per_expert: usize,
    /// LeRobot's `add_image_special_tokens`: each image's tokens between
    /// `<fake_token_around_image><global-img>` and `<fake_token_around_image>`
    /// (their ids come from the tokenizer, see [`IMAGE_MARK_TOKENS`]).
    pub image_special_tokens: bool,
}

/// The tokens that open (both) and close (the first) each image when
/// `add_image_special_tokens` is set: SmolVLM2's tokenizer names them so.
pub const IMAGE_MARK_TOKENS: [&str; 2] = ["<fake_token_around_image>", "<global-img>"];

impl SmolDims {
    /// Whether layer `i` attends jointly (else cross-attends). LeRobot asks
    /// it of the VLM layer's index when it runs a layer and of the expert
    /// layer's index when it shapes that layer's k/v projections.
    pub fn is_self_attn(&self, i: usize) -> bool {
        match self.self_attn_every {
            None => true,
            Some(0) => false,
            Some(n) => i.is_multiple_of(n),
        }
    }

    /// The expert layer that runs beside VLM layer `i`, if any (LeRobot's
    /// `get_model_layers`).
    pub fn expert_layer(&self, i: usize) -> Option<usize> {
        let n = self.vlm_layers_per_expert.max(1);
        i.is_multiple_of(n).then_some(i / n)
    }
}

/// LeRobot's `get_intermediate_size`: ⅔·4·width rounded up to 256.
pub fn expert_mlp_dim(width: usize) -> usize {
    let h = 2 * width / 3;
    let h = 4 * h;
    256 * h.div_ceil(256)
}

fn int_field(raw: &serde_json::Value, key: &str, default: i64) -> Result<i64, ConfigError> {
    match raw.get(key) {
        None | Some(serde_json::Value::Null) => Ok(default),
        Some(v) => v
            .as_i64()
            .ok_or_else(|| invalid(CONFIG_FILE, format!("{key} must be an integer, got {v}"))),
    }
}

/// Reads the VLM's configuration for `config.json` `raw`.
pub fn vlm_config(dir: &Path, raw: &serde_json::Value) -> Result<VlmConfig, ConfigError> {
    let path = dir.join(VLM_CONFIG_FILE);
    if path.exists() {
        let text = std::fs::read_to_string(&path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        return serde_json::from_str(&text).map_err(|source| ConfigError::Parse {
            path: path.display().to_string(),
            source,
        });
    }
    let name = raw
        .get("vlm_model_name")
        .and_then(|v| v.as_str())
        .unwrap_or(SMOLVLM2_500M);
    if name == SMOLVLM2_500M {
        Ok(VlmConfig::smolvlm2_500m())
    } else {
        Err(invalid(
            VLM_CONFIG_FILE,
            format!(
                "missing in {}: vlm_model_name is {name:?}, whose configuration is not built in \
                 (only {SMOLVLM2_500M:?} is); save its config.json there as {VLM_CONFIG_FILE}",
                dir.display()
            ),
        ))
    }
}

/// SmolVLA's sizes from `vlm_config.json` and `config.json` (`raw`), and
/// LeRobot's SmolVLA field names (`num_steps`, `resize_imgs_with_padding`)
/// carried into `pi0`.
pub fn load(
    dir: &Path,
    raw: &serde_json::Value,
    pi0: &mut Pi0Config,
) -> Result<(ModelDims, SmolDims), ConfigError> {
    let vlm = vlm_config(dir, raw)?;
    dims_for(&vlm, raw, pi0)
}

/// [`load`] with the VLM configuration given.
pub fn dims_for(
    vlm: &VlmConfig,
    raw: &serde_json::Value,
    pi0: &mut Pi0Config,
) -> Result<(ModelDims, SmolDims), ConfigError> {
    let f = CONFIG_FILE;
    pi0.num_inference_steps = int_field(raw, "num_steps", 10)?.max(0) as usize;
    let size = match raw.get("resize_imgs_with_padding") {
        Some(serde_json::Value::Array(a)) if a.len() == 2 => {
            let w = a[0].as_u64().unwrap_or(0) as usize;
            let h = a[1].as_u64().unwrap_or(0) as usize;
            if w != h || w == 0 {
                return Err(invalid(
                    f,
                    format!("resize_imgs_with_padding must be square, got {a:?}"),
                ));
            }
            w
        }
        None => 512,
        Some(other) => {
            return Err(invalid(
                f,
                format!("resize_imgs_with_padding must be [width, height], got {other}"),
            ))
        }
    };
    pi0.image_resolution = vec![size, size];
    let image_special_tokens = match raw.get("add_image_special_tokens") {
        None | Some(serde_json::Value::Null) => false,
        Some(v) => v.as_bool().ok_or_else(|| {
            invalid(
                f,
                format!("add_image_special_tokens must be true or false, got {v}"),
            )
        })?,
    };
    let t = &vlm.text_config;
    let v = &vlm.vision_config;
    let vf = VLM_CONFIG_FILE;
    if t.hidden_act != "silu" || t.attention_bias || t.mlp_bias {
        return Err(invalid(
            vf,
            "text_config must be a Llama decoder with silu MLPs and no biases",
        ));
    }
    if v.hidden_act != "gelu_pytorch_tanh" || v.num_channels != 3 {
        return Err(invalid(
            vf,
            "vision_config must use gelu_pytorch_tanh over 3 channels",
        ));
    }
    // LeRobot's default keeps 16 layers; zero or less keeps them all.
    let layers = match int_field(raw, "num_vlm_layers", 16)? {
        n if n > 0 => n as usize,
        _ => t.num_hidden_layers,
    };
    if layers > t.num_hidden_layers {
        return Err(invalid(
            f,
            format!(
                "num_vlm_layers {layers} exceeds the VLM's {} layers",
                t.num_hidden_layers
            ),
        ));
    }
    // Zero or less: as deep as the VLM.
    let expert_layers = match int_field(raw, "num_expert_layers", -1)? {
        n if n > 0 => n as usize,
        _ => layers,
    };
    if !layers.is_multiple_of(expert_layers) {
        return Err(invalid(
            f,
            format!("num_expert_layers {expert_layers} must divide num_vlm_layers {layers}"),
        ));
    }
    let mult = raw
        .get("expert_width_multiplier")
        .and_then(|v| v.as_f64())
        .unwrap_or(0.75);
    let mode = raw
        .get("attention_mode")
        .and_then(|v| v.as_str())
        .unwrap_or("cross_attn");
    let every = int_field(raw, "self_attn_every_n_layers", 2)?;
    let head_dim = t
        .head_dim
        .unwrap_or(t.hidden_size / t.num_attention_heads.max(1));
    let vlm_dims = GemmaDims {
        width: t.hidden_size,
        depth: layers,
        mlp_dim: t.intermediate_size,
        num_heads: t.num_attention_heads,
        num_kv_heads: t.num_key_value_heads,
        head_dim,
    };
    let we = (t.hidden_size as f64 * mult) as usize;
    let dims = ModelDims {
        vlm: vlm_dims,
        expert: GemmaDims {
            width: we,
            depth: expert_layers,
            mlp_dim: expert_mlp_dim(we),
            ..vlm_dims
        },
        vision: VisionDims {
            hidden_size: v.hidden_size,
            intermediate_size: v.intermediate_size,
            num_hidden_layers: v.num_hidden_layers,
            num_attention_heads: v.num_attention_heads,
            patch_size: v.patch_size,
        },
        vocab_size: t.vocab_size,
        image_size: size,
    };
    dims.validate_with_stride(layers / expert_layers)?;
    let side = size / v.patch_size;
    if vlm.scale_factor == 0 || !side.is_multiple_of(vlm.scale_factor) {
        return Err(invalid(
            vf,
            format!(
                "scale_factor {} must divide the {side} patches per side of a {size}px image",
                vlm.scale_factor
            ),
        ));
    }
    if v.patch_size == 0 || v.image_size < v.patch_size {
        return Err(invalid(vf, "vision_config image_size / patch_size"));
    }
    let smol = SmolDims {
        scale_factor: vlm.scale_factor,
        vision_image_size: v.image_size,
        vision_eps: v.layer_norm_eps as f32,
        rms_eps: t.rms_norm_eps as f32,
        self_attn_every: mode.contains("cross").then_some(every.max(0) as usize),
        vlm_layers_per_expert: layers / expert_layers,
        image_special_tokens,
    };
    // An expert layer shaped for one kind of attention but run beside a VLM
    // layer of the other: its k/v projections take the wrong input (LeRobot
    // fails at its first forward) unless the two widths happen to agree.
    let vlm_kv = vlm_dims.num_kv_heads * vlm_dims.head_dim;
    for i in 0..layers {
        let Some(e) = smol.expert_layer(i) else {
            // LeRobot's denoising step has nothing to attend with there.
            if smol.is_self_attn(i) {
                return Err(invalid(
                    f,
                    format!(
                        "VLM layer {i} self-attends but no expert layer runs beside it \
                         (num_expert_layers {expert_layers}, self_attn_every_n_layers {every}); \
                         LeRobot cannot sample such a policy"
                    ),
                ));
            }
            continue;
        };
        if smol.is_self_attn(i) != smol.is_self_attn(e) && vlm_kv != we {
            return Err(invalid(
                f,
                format!(
                    "expert layer {e} is shaped for {} attention but runs beside VLM layer {i}, which uses {} \
                     (num_expert_layers {expert_layers}, self_attn_every_n_layers {every})",
                    if smol.is_self_attn(e) { "self" } else { "cross" },
                    if smol.is_self_attn(i) { "self" } else { "cross" },
                ),
            ));
        }
    }
    Ok((dims, smol))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_sizes_follow_lerobot() {
        // smolvla_base: 960 · 0.75 = 720 → 2048.
        assert_eq!(expert_mlp_dim(720), 2048);
        assert_eq!(expert_mlp_dim(48), 256);
        let d = SmolDims {
            scale_factor: 4,
            vision_image_size: 512,
            vision_eps: 1e-6,
            rms_eps: 1e-5,
            self_attn_every: Some(2),
            vlm_layers_per_expert: 1,
            image_special_tokens: false,
        };
        assert!(d.is_self_attn(0) && !d.is_self_attn(1) && d.is_self_attn(2));
        assert_eq!(d.expert_layer(3), Some(3));
        let half = SmolDims {
            vlm_layers_per_expert: 2,
            ..d
        };
        let at: Vec<_> = (0..4).map(|i| half.expert_layer(i)).collect();
        assert_eq!(at, [Some(0), None, Some(1), None]);
    }

    #[test]
    fn an_unknown_vlm_without_its_config_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let raw = serde_json::json!({"vlm_model_name": "someone/other-vlm"});
        let err = vlm_config(dir.path(), &raw).unwrap_err().to_string();
        assert!(
            err.contains("someone/other-vlm") && err.contains(VLM_CONFIG_FILE),
            "{err}"
        );
        let raw = serde_json::json!({});
        assert_eq!(
            vlm_config(dir.path(), &raw).unwrap(),
            VlmConfig::smolvlm2_500m()
        );
    }
}
