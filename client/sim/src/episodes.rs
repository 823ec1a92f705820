//! Expert demonstrations as a dataset directory (format: `docs/episodes.md`).
//!
//! - `record`: run an environment with its expert (optionally DART-style
//!   noisy execution) and write a dataset.
//! - `format`: one episode ⇄ one safetensors file, and `meta.json`.

mod format;
mod record;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::env::{CameraSpec, EnvError};
use super::registry::EnvOptions;

pub use format::{episode_file_name, read_episode, read_meta, write_episode};
pub use record::{record_episode, record_episodes, record_episodes_with};

/// Bumped on any change a reader must know about.
pub const FORMAT_VERSION: u32 = 1;
pub const META_FILE: &str = "meta.json";
pub const IMAGE_PREFIX: &str = "observation.images.";
pub const STATE_TENSOR: &str = "observation.state";
pub const ACTION_TENSOR: &str = "action";

/// One camera's frames, `[T, H, W, 3]` row-major RGB.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrames {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl CameraFrames {
    /// Frame `t` as an image, if `t` is in range.
    pub fn frame(&self, t: usize) -> Option<image::RgbImage> {
        let n = self.width as usize * self.height as usize * 3;
        let bytes = self.data.get(t * n..(t + 1) * n)?;
        image::RgbImage::from_raw(self.width, self.height, bytes.to_vec())
    }
}

/// One recorded episode: row `t` holds the observation at step `t` and the
/// expert's (clean) action for it.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub env: String,
    pub instruction: String,
    pub seed: u64,
    pub success: bool,
    /// Number of steps `T`.
    pub len: usize,
    /// Sorted by camera name.
    pub cameras: Vec<CameraFrames>,
    pub state_dim: usize,
    /// `[T, state_dim]` row-major.
    pub state: Vec<f32>,
    pub action_dim: usize,
    /// `[T, action_dim]` row-major.
    pub action: Vec<f32>,
}

impl Episode {
    pub fn state_at(&self, t: usize) -> Option<&[f32]> {
        self.state.get(t * self.state_dim..(t + 1) * self.state_dim)
    }

    pub fn action_at(&self, t: usize) -> Option<&[f32]> {
        self.action
            .get(t * self.action_dim..(t + 1) * self.action_dim)
    }
}

/// `meta.json`: what a trainer needs before opening any episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format_version: u32,
    pub env: String,
    pub cameras: Vec<CameraSpec>,
    /// Shared by every camera.
    pub width: u32,
    pub height: u32,
    pub state_dim: usize,
    pub action_dim: usize,
    pub fps: f32,
    pub max_steps: usize,
    pub episode_count: usize,
    /// Distinct instructions, in first-seen order.
    pub instructions: Vec<String>,
    /// Episode `i` was recorded with seed `seed + i` (wrapping).
    pub seed: u64,
    pub noise_std: f32,
    /// Pushes and holds while recording (absent in older datasets: none).
    #[serde(default)]
    pub perturbations: Perturbations,
    /// The options the environment was built with, to re-record exactly.
    pub env_options: EnvOptions,
    pub episodes: Vec<EpisodeEntry>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    /// File name relative to the dataset directory.
    pub file: String,
    pub seed: u64,
    pub length: usize,
    pub success: bool,
    pub instruction: String,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordOptions {
    pub env: EnvOptions,
    /// Std of Gaussian noise added to each executed action (DART): the
    /// expert then demonstrates recovery from its own drift. Recorded
    /// actions stay the expert's clean ones. 0 disables it.
    pub noise_std: f32,
    pub perturbations: Perturbations,
    /// Replace an existing dataset in the output directory.
    pub overwrite: bool,
}

/// Rare large perturbations of the executed actions while recording: with
/// chance `push_prob` per step (when none is under way) a push starts, an
/// offset drawn once (std `push_std` per action dim) and added for
/// `push_steps` steps. DART's small noise keeps the arm near the expert's course; a push
/// throws it far off at any time, holds included, so the data shows the
/// expert coming back from where a drifting policy ends up. Recorded
/// actions stay the clean ones. `push_prob` 0 (default) disables pushes.
///
/// A hold (chance `hold_prob` per step) repeats the previous executed
/// action for `hold_steps` steps: the arm stands still wherever it is, so
/// the data also shows the expert setting off again from a standstill short
/// of its goal, the state a policy that stopped early is in (its history
/// says "not moving", which in clean data only ever means "arrived").
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Perturbations {
    pub push_prob: f32,
    pub push_std: f32,
    pub push_steps: usize,
    pub hold_prob: f32,
    pub hold_steps: usize,
}

impl Perturbations {
    pub fn validate(&self) -> Result<(), EpisodeError> {
        check_chance("push", self.push_prob, self.push_steps)?;
        check_std("push std", self.push_std)?;
        check_chance("hold", self.hold_prob, self.hold_steps)
    }
}

/// A perturbation's chance per step, and its length when it can happen.
fn check_chance(what: &str, prob: f32, steps: usize) -> Result<(), EpisodeError> {
    if !(0.0..=1.0).contains(&prob) {
        return Err(EpisodeError::InvalidOptions(format!(
            "{what} prob {prob} must be within [0, 1]"
        )));
    }
    if prob > 0.0 && steps == 0 {
        return Err(EpisodeError::InvalidOptions(format!(
            "{what} steps must be >= 1 when {what} prob > 0"
        )));
    }
    Ok(())
}

/// A noise scale: finite and not negative.
pub(crate) fn check_std(what: &str, std: f32) -> Result<(), EpisodeError> {
    if !std.is_finite() || std < 0.0 {
        return Err(EpisodeError::InvalidOptions(format!(
            "{what} {std} must be finite and >= 0"
        )));
    }
    Ok(())
}

#[derive(Debug, Clone, PartialEq)]
pub struct RecordSummary {
    pub out_dir: PathBuf,
    pub episodes: usize,
    pub successes: usize,
    pub frames: usize,
}

impl RecordSummary {
    pub fn success_rate(&self) -> f64 {
        if self.episodes == 0 {
            0.0
        } else {
            self.successes as f64 / self.episodes as f64
        }
    }
}

#[derive(Debug, Error)]
pub enum EpisodeError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("{}: not a valid safetensors episode: {source}", path.display())]
    SafeTensors {
        path: PathBuf,
        #[source]
        source: safetensors::SafeTensorError,
    },
    #[error("{}: missing tensor {name:?}", path.display())]
    MissingTensor { path: PathBuf, name: String },
    #[error("{}: tensor {name:?} is {found}, expected {expected}", path.display())]
    Dtype {
        path: PathBuf,
        name: String,
        expected: &'static str,
        found: String,
    },
    #[error("{}: tensor {name:?} has shape {shape:?}: {reason}", path.display())]
    Shape {
        path: PathBuf,
        name: String,
        shape: Vec<usize>,
        reason: String,
    },
    #[error("{}: metadata {key:?}: {reason}", path.display())]
    Metadata {
        path: PathBuf,
        key: String,
        reason: String,
    },
    #[error("{}: invalid meta.json: {source}", path.display())]
    Meta {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: format version {found} is not supported (this reader: {FORMAT_VERSION})", path.display())]
    Version { path: PathBuf, found: String },
    #[error("{} already holds a dataset; set overwrite to replace it", path.display())]
    DatasetExists { path: PathBuf },
    #[error("invalid recording options: {0}")]
    InvalidOptions(String),
    #[error("environment {env:?} broke its own spec: {reason}")]
    EnvContract { env: String, reason: String },
}
