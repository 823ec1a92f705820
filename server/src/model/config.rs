//! Checkpoint configuration: LeRobot's `config.json` (PI0Config), the
//! optional `dims.json` for non-standard sizes, and `fibvla.json` for the
//! history extensions (absent in a plain pi0 checkpoint).

use crate::temporal::{CteConfig, SamplingScheme, SamplingSet};
use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::path::Path;
use thiserror::Error;

/// Why a checkpoint's configuration files could not be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// A configuration file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file's path.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A configuration file is not valid JSON for its schema.
    #[error("cannot parse {path}: {source}")]
    Parse {
        /// The file's path.
        path: String,
        /// serde_json's error (with line and column).
        source: serde_json::Error,
    },
    /// A configuration value is out of range or inconsistent.
    #[error("{file}: {message}")]
    Invalid {
        /// The file at fault (`config.json`, `dims.json`, …).
        file: &'static str,
        /// What is wrong.
        message: String,
    },
}

fn invalid(file: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        file,
        message: message.into(),
    }
}

pub(crate) fn invalid_config(file: &'static str, message: impl Into<String>) -> ConfigError {
    invalid(file, message)
}

/// One Gemma stack's geometry (the VLM or the action expert).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GemmaDims {
    /// Hidden size of the residual stream.
    pub width: usize,
    /// Number of decoder layers.
    pub depth: usize,
    /// Hidden size of the gated MLP.
    pub mlp_dim: usize,
    /// Query heads per layer.
    pub num_heads: usize,
    /// Key/value heads per layer (grouped-query attention; divides `num_heads`).
    pub num_kv_heads: usize,
    /// Width of one attention head (even, for RoPE).
    pub head_dim: usize,
}

impl GemmaDims {
    /// LeRobot's `get_gemma_config` variants.
    pub fn variant(name: &str) -> Option<Self> {
        match name {
            "gemma_2b" => Some(Self {
                width: 2048,
                depth: 18,
                mlp_dim: 16384,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            }),
            "gemma_300m" => Some(Self {
                width: 1024,
                depth: 18,
                mlp_dim: 4096,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            }),
            _ => None,
        }
    }
}

/// The SigLIP tower's geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionDims {
    /// Width of the tower's tokens.
    pub hidden_size: usize,
    /// Hidden size of each layer's MLP.
    pub intermediate_size: usize,
    /// Number of encoder layers.
    pub num_hidden_layers: usize,
    /// Attention heads per layer (divides `hidden_size`).
    pub num_attention_heads: usize,
    /// Side of a square patch, in pixels.
    pub patch_size: usize,
}

impl VisionDims {
    /// SigLIP So400m/14 as PaliGemma-3B-224 uses it.
    pub fn so400m() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            patch_size: 14,
        }
    }
}

/// `dims.json`: every size of the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelDims {
    /// The language model (the prefix stream).
    pub vlm: GemmaDims,
    /// The action expert (the suffix stream).
    pub expert: GemmaDims,
    /// The vision tower.
    pub vision: VisionDims,
    /// Rows of the token embedding table.
    pub vocab_size: usize,
    /// Side of the square model input image, in pixels (a multiple of the patch size).
    pub image_size: usize,
}

impl ModelDims {
    /// The real pi0 sizes.
    pub fn pi0() -> Self {
        Self {
            vlm: GemmaDims::variant("gemma_2b").expect("known variant"),
            expert: GemmaDims::variant("gemma_300m").expect("known variant"),
            vision: VisionDims::so400m(),
            vocab_size: 257152,
            image_size: 224,
        }
    }

    /// Vision tokens per image before any connector: `(image_size / patch_size)²`.
    pub fn patches_per_image(&self) -> usize {
        let side = self.image_size / self.vision.patch_size;
        side * side
    }

    /// Checks that the sizes can be built and the two streams attend jointly
    /// (an expert layer per VLM layer).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_with_stride(1)
    }

    /// [`Self::validate`] for an expert with one layer per `stride` VLM
    /// layers (SmolVLA's `num_expert_layers`; pi0's expert has one per VLM
    /// layer).
    pub fn validate_with_stride(&self, stride: usize) -> Result<(), ConfigError> {
        let (v, e) = (&self.vlm, &self.expert);
        let check = |ok: bool, msg: String| {
            if ok {
                Ok(())
            } else {
                Err(invalid("dims.json", msg))
            }
        };
        check(
            v.depth == e.depth * stride && v.num_heads == e.num_heads && v.num_kv_heads == e.num_kv_heads && v.head_dim == e.head_dim,
            format!("vlm and expert must share depth (one expert layer per {stride} VLM layers), heads, kv heads and head_dim to attend jointly (vlm {v:?}, expert {e:?})"),
        )?;
        for (name, g) in [("vlm", v), ("expert", e)] {
            check(
                g.width > 0
                    && g.depth > 0
                    && g.mlp_dim > 0
                    && g.head_dim > 0
                    && g.head_dim % 2 == 0,
                format!("{name}: sizes must be positive and head_dim even, got {g:?}"),
            )?;
            check(
                g.num_kv_heads > 0 && g.num_heads % g.num_kv_heads == 0,
                format!(
                    "{name}: num_heads {} must be a multiple of num_kv_heads {}",
                    g.num_heads, g.num_kv_heads
                ),
            )?;
        }
        let vis = &self.vision;
        check(
            vis.hidden_size > 0
                && vis.num_attention_heads > 0
                && vis.hidden_size.is_multiple_of(vis.num_attention_heads),
            format!(
                "vision.hidden_size {} must be a positive multiple of num_attention_heads {}",
                vis.hidden_size, vis.num_attention_heads
            ),
        )?;
        check(
            vis.patch_size > 0 && self.image_size.is_multiple_of(vis.patch_size),
            format!(
                "image_size {} must be a multiple of patch_size {}",
                self.image_size, vis.patch_size
            ),
        )?;
        check(self.vocab_size > 0, "vocab_size must be positive".into())
    }
}

/// The kind of an input or output feature (LeRobot `FeatureType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum FeatureType {
    /// A camera image.
    Visual,
    /// The robot's proprioceptive state.
    State,
    /// The action the policy outputs.
    Action,
    /// An environment state vector.
    Env,
    /// Language input.
    Language,
    /// Any type this crate does not know (kept, otherwise ignored).
    #[serde(other)]
    Other,
}

/// One `input_features` / `output_features` entry: what a feature is and its shape.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Feature {
    /// What the feature holds (`type` in the JSON).
    #[serde(rename = "type")]
    pub kind: FeatureType,
    /// Its shape: `[dim]` for vectors, `[C, H, W]` for images.
    pub shape: Vec<usize>,
}

/// A JSON object kept in document order (camera slot order is the order of
/// `input_features` in config.json).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OrderedFeatures(pub Vec<(String, Feature)>);

impl<'de> Deserialize<'de> for OrderedFeatures {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = OrderedFeatures;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map of feature name to {type, shape}")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, Feature>()? {
                    out.push((k, v));
                }
                Ok(OrderedFeatures(out))
            }
        }
        d.deserialize_map(V)
    }
}

impl Serialize for OrderedFeatures {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

/// The policy a checkpoint holds, from `config.json`'s `type`: both share
/// SigLIP, the Gemma prefix, joint attention and the Euler loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    /// LeRobot `policies/pi0`: a state token, time mixed into the action
    /// tokens.
    #[default]
    Pi0,
    /// LeRobot `policies/pi05`: no state token (the state is discretised
    /// into the prompt), the time embedding conditions the expert's norms
    /// (adaRMS).
    Pi05,
    /// LeRobot `policies/smolvla`: SmolVLM2's vision tower and first decoder
    /// layers, the state as the prefix's last token, an expert that
    /// cross-attends to the prefix K/V in every other layer.
    #[serde(rename = "smolvla")]
    #[value(name = "smolvla")]
    SmolVla,
}

impl Policy {
    /// The policy a `config.json` `type` names; an error for any other.
    pub fn from_type(kind: &str) -> Result<Self, ConfigError> {
        match kind {
            "pi0" => Ok(Self::Pi0),
            "pi05" => Ok(Self::Pi05),
            "smolvla" => Ok(Self::SmolVla),
            other => Err(invalid(
                CONFIG_FILE,
                format!(
                    "type is {other:?}; supported policies are \"pi0\", \"pi05\" and \"smolvla\""
                ),
            )),
        }
    }

    /// LeRobot's `type` string.
    pub fn name(self) -> &'static str {
        match self {
            Self::Pi0 => "pi0",
            Self::Pi05 => "pi05",
            Self::SmolVla => "smolvla",
        }
    }

    /// Whether the state is a token of its own (pi0's expert token, SmolVLA's
    /// last prefix token) or rides in the prompt (pi0.5).
    pub fn has_state_token(self) -> bool {
        self != Self::Pi05
    }

    /// LeRobot's default `tokenizer_max_length`.
    pub fn default_max_tokens(self) -> usize {
        match self {
            Self::Pi0 | Self::SmolVla => 48,
            Self::Pi05 => 200,
        }
    }

    /// LeRobot's default STATE / ACTION normalisation mode.
    pub fn default_normalization(self) -> &'static str {
        match self {
            Self::Pi0 | Self::SmolVla => "MEAN_STD",
            Self::Pi05 => "QUANTILES",
        }
    }
}

/// The fields of LeRobot's PI0Config that inference depends on. Unknown
/// fields are kept so a checkpoint written back stays LeRobot-loadable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pi0Config {
    /// The policy type: `pi0`, `pi05` or `smolvla` (`type` in the JSON).
    #[serde(rename = "type", default = "default_type")]
    pub kind: String,
    /// Observation features, in document order (the camera slot order).
    #[serde(default)]
    pub input_features: OrderedFeatures,
    /// Output features (the action).
    #[serde(default)]
    pub output_features: OrderedFeatures,
    /// Gemma variant of the VLM (`gemma_2b`), when no `dims.json` gives the sizes.
    #[serde(default = "default_variant_vlm")]
    pub paligemma_variant: String,
    /// Gemma variant of the action expert (`gemma_300m`), when no `dims.json` gives the sizes.
    #[serde(default = "default_variant_expert")]
    pub action_expert_variant: String,
    /// Actions per predicted chunk, in control steps.
    #[serde(default = "default_chunk")]
    pub chunk_size: usize,
    /// Actions LeRobot executes per chunk (kept for LeRobot; serving uses its own horizon).
    #[serde(default = "default_chunk")]
    pub n_action_steps: usize,
    /// Width the state is zero-padded to.
    #[serde(default = "default_pad_dim")]
    pub max_state_dim: usize,
    /// Width the action is zero-padded to (the model's action width).
    #[serde(default = "default_pad_dim")]
    pub max_action_dim: usize,
    /// Euler steps of the flow-matching sampler.
    #[serde(default = "default_steps")]
    pub num_inference_steps: usize,
    /// Shortest period of the sinusoidal time embedding.
    #[serde(default = "default_min_period")]
    pub min_period: f64,
    /// Longest period of the sinusoidal time embedding.
    #[serde(default = "default_max_period")]
    pub max_period: f64,
    /// Model input resolution `[height, width]` in pixels; must be square.
    #[serde(default = "default_resolution")]
    pub image_resolution: Vec<usize>,
    /// Extra camera slots LeRobot adds, always missing (masked).
    #[serde(default)]
    pub empty_cameras: usize,
    /// Most prompt tokens kept; longer prompts are truncated.
    #[serde(default = "default_tokens")]
    pub tokenizer_max_length: usize,
    /// Every other field, kept verbatim so the file round-trips.
    #[serde(flatten)]
    pub rest: serde_json::Map<String, serde_json::Value>,
}

fn default_type() -> String {
    "pi0".into()
}
fn default_variant_vlm() -> String {
    "gemma_2b".into()
}
fn default_variant_expert() -> String {
    "gemma_300m".into()
}
fn default_chunk() -> usize {
    50
}
fn default_pad_dim() -> usize {
    32
}
fn default_steps() -> usize {
    10
}
fn default_min_period() -> f64 {
    4e-3
}
fn default_max_period() -> f64 {
    4.0
}
fn default_resolution() -> Vec<usize> {
    vec![224, 224]
}
fn default_tokens() -> usize {
    48
}

/// Prefix of camera feature names in `input_features`.
pub const IMAGE_FEATURE_PREFIX: &str = "observation.images.";
/// Name of the state feature.
pub const STATE_FEATURE: &str = "observation.state";
/// Name of the action feature.
pub const ACTION_FEATURE: &str = "action";

impl Pi0Config {
    /// Camera names (without `observation.images.`) in slot order, plus the
    /// `empty_camera_{i}` slots LeRobot adds.
    pub fn cameras(&self) -> Vec<String> {
        let mut cams: Vec<String> = self
            .input_features
            .0
            .iter()
            .filter(|(_, f)| f.kind == FeatureType::Visual)
            .map(|(k, _)| {
                k.strip_prefix(IMAGE_FEATURE_PREFIX)
                    .unwrap_or(k)
                    .to_string()
            })
            .collect();
        cams.extend((0..self.empty_cameras).map(|i| format!("empty_camera_{i}")));
        cams
    }

    /// The state's width from the STATE feature's shape, else `max_state_dim`.
    pub fn state_dim(&self) -> usize {
        self.feature_dim(&self.input_features, FeatureType::State)
            .unwrap_or(self.max_state_dim)
    }

    /// The action's width from the ACTION feature's shape, else `max_action_dim`.
    pub fn action_dim(&self) -> usize {
        self.feature_dim(&self.output_features, FeatureType::Action)
            .unwrap_or(self.max_action_dim)
    }

    fn feature_dim(&self, features: &OrderedFeatures, kind: FeatureType) -> Option<usize> {
        features
            .0
            .iter()
            .find(|(_, f)| f.kind == kind)
            .and_then(|(_, f)| f.shape.first().copied())
    }

    /// Which policy `type` names (pi0 or pi05).
    pub fn policy(&self) -> Result<Policy, ConfigError> {
        Policy::from_type(&self.kind)
    }

    /// Checks the policy type, a square resolution, positive chunk, steps and
    /// token limit, state / action widths within their pads, and at least one camera.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = "config.json";
        self.policy()?;
        if self.image_resolution.len() != 2 || self.image_resolution[0] != self.image_resolution[1]
        {
            return Err(invalid(
                f,
                format!(
                    "image_resolution must be square, got {:?}",
                    self.image_resolution
                ),
            ));
        }
        if self.chunk_size == 0 || self.num_inference_steps == 0 || self.tokenizer_max_length == 0 {
            return Err(invalid(
                f,
                "chunk_size, num_inference_steps and tokenizer_max_length must be positive",
            ));
        }
        if self.state_dim() > self.max_state_dim || self.action_dim() > self.max_action_dim {
            return Err(invalid(
                f,
                format!(
                    "state dim {} / action dim {} exceed max_state_dim {} / max_action_dim {}",
                    self.state_dim(),
                    self.action_dim(),
                    self.max_state_dim,
                    self.max_action_dim
                ),
            ));
        }
        if self.cameras().is_empty() {
            return Err(invalid(f, "input_features has no VISUAL camera"));
        }
        Ok(())
    }
}

/// How the hindsight image reaches the vision encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Fusion {
    /// No hindsight image (plain pi0).
    #[default]
    None,
    /// A 6-channel patch embedding: RGB + hindsight RGB.
    Channels,
    /// The hindsight image as an extra image slot per camera.
    Slot,
    /// No CTE: every sampled frame is its own image slot (frame stacking,
    /// the TraceVLA / HiF-VLA baseline).
    Stack,
}

impl Fusion {
    /// The `fusion` value in `fibvla.json`.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Channels => "channels",
            Self::Slot => "slot",
            Self::Stack => "stack",
        }
    }

    /// Whether the hindsight image (the CTE) is fed to the model (channel or slot fusion).
    pub fn uses_cte(self) -> bool {
        matches!(self, Self::Channels | Self::Slot)
    }
}

/// `fibvla.json`: the temporal extensions a checkpoint was trained with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryConfig {
    /// Which past frames (offsets) each request uses.
    pub sampling: SamplingScheme,
    /// How the hindsight image reaches the vision encoder.
    #[serde(default)]
    pub fusion: Fusion,
    /// One state token per offset of K' (else pi0's single state token).
    #[serde(default)]
    pub state_history: bool,
    /// How the hindsight image is built from the sampled frames.
    #[serde(default)]
    pub cte: CteConfig,
    /// The execute horizon L the checkpoint was trained for (a Fibonacci
    /// number of K for exact reuse).
    #[serde(default = "default_execute")]
    pub execute_steps: u32,
    /// Actions are targets relative to the current state (openpi's delta
    /// actions, LeRobot's relative actions): the model predicts
    /// `a[t + j] − s[t]` in the first `min(state_dim, action_dim)` dims and
    /// the engine adds the request's state back after unnormalising. The
    /// action statistics are those of the differences.
    #[serde(default)]
    pub relative_actions: bool,
    /// The scale of the sampler's starting noise this checkpoint is served
    /// with: 1 draws from the standard normal the flow was trained from; 0
    /// integrates the flow from the origin, one deterministic chunk that
    /// sits between the modes the noise would pick from. A serving choice,
    /// not a training one (`[engine] noise_scale` overrides it).
    #[serde(default = "unit_noise", skip_serializing_if = "is_unit_noise")]
    pub noise_scale: f32,
}

fn default_execute() -> u32 {
    3
}

fn unit_noise() -> f32 {
    1.0
}

fn is_unit_noise(scale: &f32) -> bool {
    *scale == 1.0
}

/// Whether a starting-noise scale can be served: finite, within
/// `0..=MAX_NOISE_SCALE`.
pub fn noise_scale_ok(scale: f32) -> bool {
    scale.is_finite() && (0.0..=MAX_NOISE_SCALE).contains(&scale)
}

/// Far past any useful temperature; a bound so a typo cannot blow the
/// sampler up.
pub const MAX_NOISE_SCALE: f32 = 4.0;

impl Default for HistoryConfig {
    /// Plain pi0.
    fn default() -> Self {
        Self {
            sampling: SamplingScheme::None,
            fusion: Fusion::None,
            state_history: false,
            cte: CteConfig::default(),
            execute_steps: 5,
            relative_actions: false,
            noise_scale: 1.0,
        }
    }
}

/// Named history configurations: FibVLA and the paper's ablations and
/// baselines, all with N = 8 offsets except the 10-frame stacking baseline.
pub const HISTORY_PRESETS: &[&str] = &[
    "none",
    "fibvla",
    "fibvla-slot",
    "wo-cte",
    "wo-sampling",
    "logarithmic",
    "long-short",
    "dense10",
];

impl HistoryConfig {
    /// A named configuration (see [`HISTORY_PRESETS`]).
    pub fn preset(name: &str) -> Option<Self> {
        let fib = SamplingScheme::Fibonacci { n: 8 };
        let with = |sampling, fusion, state_history| Self {
            sampling,
            fusion,
            state_history,
            cte: CteConfig::default(),
            execute_steps: 3,
            relative_actions: false,
            noise_scale: 1.0,
        };
        Some(match name {
            "none" | "pi0" => Self::default(),
            "fibvla" | "fibvla-channels" => with(fib, Fusion::Channels, true),
            "fibvla-slot" => with(fib, Fusion::Slot, true),
            "wo-cte" => with(fib, Fusion::None, true),
            "wo-sampling" => with(SamplingScheme::Dense { window: 8 }, Fusion::Channels, true),
            "logarithmic" => with(
                SamplingScheme::Logarithmic {
                    q_min: 1.0,
                    r: 1.7,
                    n: 8,
                    allow_violation: false,
                },
                Fusion::Channels,
                true,
            ),
            "long-short" => with(
                SamplingScheme::LongShort {
                    short: 4,
                    stride: 8,
                    long: 4,
                },
                Fusion::Channels,
                true,
            ),
            "dense10" => with(SamplingScheme::Dense { window: 10 }, Fusion::Stack, false),
            _ => return None,
        })
    }

    /// The offsets `sampling` describes; an error when its parameters are invalid.
    pub fn sampling_set(&self) -> Result<SamplingSet, ConfigError> {
        self.sampling
            .build()
            .map_err(|e| invalid("fibvla.json", e.to_string()))
    }

    /// Whether any history is used at all (else the model is exactly pi0).
    pub fn is_plain_pi0(&self) -> bool {
        self.fusion == Fusion::None && !self.state_history
    }

    /// State tokens per request.
    pub fn state_tokens(&self, set: &SamplingSet) -> usize {
        if self.state_history {
            set.with_zero().len()
        } else {
            1
        }
    }

    /// Checks the sampling scheme, the CTE, `execute_steps >= 1` and the noise scale.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.sampling_set()?;
        self.cte
            .validate()
            .map_err(|e| invalid("fibvla.json", e.to_string()))?;
        if self.execute_steps == 0 {
            return Err(invalid("fibvla.json", "execute_steps must be >= 1"));
        }
        if !noise_scale_ok(self.noise_scale) {
            return Err(invalid(
                "fibvla.json",
                format!(
                    "noise_scale must be within 0..={MAX_NOISE_SCALE}, got {}",
                    self.noise_scale
                ),
            ));
        }
        Ok(())
    }
}

/// Everything a checkpoint directory says about the model.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointConfig {
    /// LeRobot's `config.json`.
    pub pi0: Pi0Config,
    /// The network's sizes (`dims.json`, or derived from the Gemma variants).
    pub dims: ModelDims,
    /// The history extensions (`fibvla.json`; plain pi0 when absent).
    pub history: HistoryConfig,
    /// Whether dims came from dims.json (else from the variants).
    pub custom_dims: bool,
    /// SmolVLA's sizes beyond `dims` (from `vlm_config.json` and
    /// config.json); `None` for pi0 and pi0.5.
    pub smol: Option<super::smolvla::SmolDims>,
}

/// LeRobot's policy configuration.
pub const CONFIG_FILE: &str = "config.json";
/// Non-standard network sizes (optional).
pub const DIMS_FILE: &str = "dims.json";
/// FibVLA's history extensions (optional).
pub const HISTORY_FILE: &str = "fibvla.json";
/// The policy's weights.
pub const WEIGHTS_FILE: &str = "model.safetensors";

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| ConfigError::Parse {
        path: path.display().to_string(),
        source,
    })
}

impl CheckpointConfig {
    /// Reads `config.json`, `dims.json` (if present) and `fibvla.json` (if present).
    pub fn load(dir: &Path) -> Result<Self, ConfigError> {
        let path = dir.join(CONFIG_FILE);
        let raw: serde_json::Value = read_json(&path)?;
        let mut pi0: Pi0Config =
            serde_json::from_value(raw.clone()).map_err(|source| ConfigError::Parse {
                path: path.display().to_string(),
                source,
            })?;
        // The serde default is pi0's; an absent field takes the policy's own.
        if raw.get("tokenizer_max_length").is_none() {
            pi0.tokenizer_max_length = pi0.policy()?.default_max_tokens();
        }
        let smol = if pi0.policy()? == Policy::SmolVla {
            Some(super::smolvla::config::load(dir, &raw, &mut pi0)?)
        } else {
            None
        };
        pi0.validate()?;
        let dims_path = dir.join(DIMS_FILE);
        let (dims, custom_dims) = if let Some((dims, _)) = &smol {
            (*dims, false)
        } else if dims_path.exists() {
            (read_json::<ModelDims>(&dims_path)?, true)
        } else {
            let vlm = GemmaDims::variant(&pi0.paligemma_variant).ok_or_else(|| {
                invalid(
                    CONFIG_FILE,
                    format!(
                        "unknown paligemma_variant {:?} (gemma_2b, or give dims.json)",
                        pi0.paligemma_variant
                    ),
                )
            })?;
            let expert = GemmaDims::variant(&pi0.action_expert_variant).ok_or_else(|| {
                invalid(
                    CONFIG_FILE,
                    format!(
                        "unknown action_expert_variant {:?} (gemma_300m, or give dims.json)",
                        pi0.action_expert_variant
                    ),
                )
            })?;
            (
                ModelDims {
                    vlm,
                    expert,
                    image_size: pi0.image_resolution[0],
                    ..ModelDims::pi0()
                },
                false,
            )
        };
        match &smol {
            // Its own load checked the dims with its expert's stride.
            Some(_) => {}
            None => dims.validate()?,
        }
        if dims.image_size != pi0.image_resolution[0] {
            return Err(invalid(
                DIMS_FILE,
                format!(
                    "image_size {} differs from config.json image_resolution {:?}",
                    dims.image_size, pi0.image_resolution
                ),
            ));
        }
        let history_path = dir.join(HISTORY_FILE);
        let history = if history_path.exists() {
            read_json::<HistoryConfig>(&history_path)?
        } else {
            HistoryConfig::default()
        };
        history.validate()?;
        Ok(Self {
            pi0,
            dims,
            history,
            custom_dims,
            smol: smol.map(|(_, s)| s),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn features_keep_document_order() {
        let json = r#"{"type":"pi0","input_features":{
            "observation.images.z":{"type":"VISUAL","shape":[3,224,224]},
            "observation.state":{"type":"STATE","shape":[8]},
            "observation.images.a":{"type":"VISUAL","shape":[3,224,224]}},
            "output_features":{"action":{"type":"ACTION","shape":[7]}},
            "empty_cameras":1, "some_future_field": 3}"#;
        let c: Pi0Config = serde_json::from_str(json).unwrap();
        assert_eq!(c.cameras(), vec!["z", "a", "empty_camera_0"]);
        assert_eq!((c.state_dim(), c.action_dim()), (8, 7));
        assert_eq!(c.rest.get("some_future_field"), Some(&serde_json::json!(3)));
        let back = serde_json::to_string(&c).unwrap();
        assert!(back.find("observation.images.z") < back.find("observation.images.a"));
        c.validate().unwrap();
    }

    #[test]
    fn type_picks_the_policy_and_an_unknown_type_is_named() {
        let parse = |t: &str| -> Pi0Config {
            serde_json::from_str(&format!(
                r#"{{"type":"{t}","input_features":{{"observation.images.a":{{"type":"VISUAL","shape":[3,224,224]}}}}}}"#
            ))
            .unwrap()
        };
        assert_eq!(parse("pi0").policy().unwrap(), Policy::Pi0);
        assert_eq!(parse("pi05").policy().unwrap(), Policy::Pi05);
        assert_eq!(parse("smolvla").policy().unwrap(), Policy::SmolVla);
        parse("pi05").validate().unwrap();
        let err = parse("groot").validate().unwrap_err().to_string();
        assert!(
            err.contains("\"groot\"") && err.contains("pi05") && err.contains("smolvla"),
            "{err}"
        );
    }

    #[test]
    fn an_absent_tokenizer_length_is_the_policys_default() {
        for (kind, want) in [("pi0", 48), ("pi05", 200)] {
            let dir = tempfile::tempdir().unwrap();
            std::fs::write(
                dir.path().join(CONFIG_FILE),
                format!(
                    r#"{{"type":"{kind}","input_features":{{"observation.images.a":{{"type":"VISUAL","shape":[3,224,224]}}}}}}"#
                ),
            )
            .unwrap();
            let c = CheckpointConfig::load(dir.path()).unwrap();
            assert_eq!(c.pi0.tokenizer_max_length, want, "{kind}");
        }
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(CONFIG_FILE), r#"{"type":"act"}"#).unwrap();
        let err = CheckpointConfig::load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("\"act\""), "{err}");
    }

    #[test]
    fn dims_validation_names_the_problem() {
        let mut d = ModelDims::pi0();
        d.validate().unwrap();
        assert_eq!(d.patches_per_image(), 256);
        d.expert.depth = 3;
        assert!(d.validate().unwrap_err().to_string().contains("depth"));
        let mut d = ModelDims::pi0();
        d.image_size = 225;
        assert!(d.validate().unwrap_err().to_string().contains("patch_size"));
    }

    #[test]
    fn history_config_parses() {
        let h: HistoryConfig = serde_json::from_str(
            r#"{"sampling":{"scheme":"fibonacci","n":8},"fusion":"channels","state_history":true,"execute_steps":3}"#,
        )
        .unwrap();
        h.validate().unwrap();
        assert_eq!(h.state_tokens(&h.sampling_set().unwrap()), 9);
        assert!(!h.is_plain_pi0());
        assert!(HistoryConfig::default().is_plain_pi0());
        let bad: HistoryConfig = serde_json::from_str(
            r#"{"sampling":{"scheme":"logarithmic","q_min":1.0,"r":1.5,"n":8}}"#,
        )
        .unwrap();
        assert!(bad.validate().unwrap_err().to_string().contains("i = 5"));
    }

    #[test]
    fn every_preset_is_valid() {
        for name in HISTORY_PRESETS {
            let h = HistoryConfig::preset(name).unwrap();
            h.validate().unwrap();
            let n = h.sampling_set().unwrap().len();
            assert!(
                n == 8 || *name == "none" || *name == "dense10",
                "{name}: N = {n}"
            );
        }
        assert!(HistoryConfig::preset("nope").is_none());
    }
}
