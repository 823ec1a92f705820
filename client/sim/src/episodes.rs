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
/// The dataset index's file name inside a dataset directory, written last.
pub const META_FILE: &str = "meta.json";
/// Prefix of each camera's image tensor name; the camera name follows it.
pub const IMAGE_PREFIX: &str = "observation.images.";
/// Name of the `[T, state_dim]` f32 state tensor in an episode file.
pub const STATE_TENSOR: &str = "observation.state";
/// Name of the `[T, action_dim]` f32 tensor of the expert's clean actions.
pub const ACTION_TENSOR: &str = "action";

/// One camera's frames, `[T, H, W, 3]` row-major RGB.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrames {
    /// Camera name, as in the environment's [`CameraSpec`].
    pub name: String,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// All `T` frames back to back, `T * height * width * 3` bytes.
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
    /// Name of the environment the episode was recorded in.
    pub env: String,
    /// The episode's language instruction.
    pub instruction: String,
    /// Seed the environment was reset with; `reset(seed)` replays the episode.
    pub seed: u64,
    /// The environment's verdict at the end of the episode.
    pub success: bool,
    /// Number of steps `T`.
    pub len: usize,
    /// Sorted by camera name.
    pub cameras: Vec<CameraFrames>,
    /// Length `S` of one state row.
    pub state_dim: usize,
    /// `[T, state_dim]` row-major.
    pub state: Vec<f32>,
    /// Length `A` of one action row.
    pub action_dim: usize,
    /// `[T, action_dim]` row-major.
    pub action: Vec<f32>,
}

impl Episode {
    /// The state row of step `t`, if `t` is in range.
    pub fn state_at(&self, t: usize) -> Option<&[f32]> {
        self.state.get(t * self.state_dim..(t + 1) * self.state_dim)
    }

    /// The action row of step `t`, if `t` is in range.
    pub fn action_at(&self, t: usize) -> Option<&[f32]> {
        self.action
            .get(t * self.action_dim..(t + 1) * self.action_dim)
    }
}

/// `meta.json`: what a trainer needs before opening any episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// [`FORMAT_VERSION`] of the writer; readers reject any other.
    pub format_version: u32,
    /// Environment name, e.g. `"shell-game"`.
    pub env: String,
    /// The environment's cameras, in its order.
    pub cameras: Vec<CameraSpec>,
    /// Shared by every camera.
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Length `S` of a state row.
    pub state_dim: usize,
    /// Length `A` of an action row.
    pub action_dim: usize,
    /// Control rate in Hz: one row per control step.
    pub fps: f32,
    /// The environment's episode limit, in steps.
    pub max_steps: usize,
    /// Number of episode files.
    pub episode_count: usize,
    /// Distinct instructions, in first-seen order.
    pub instructions: Vec<String>,
    /// Episode `i` was recorded with seed `seed + i` (wrapping).
    pub seed: u64,
    /// Std of the DART execution noise the dataset was recorded with (0: none).
    pub noise_std: f32,
    /// Pushes and holds while recording (absent in older datasets: none).
    #[serde(default)]
    pub perturbations: Perturbations,
    /// The options the environment was built with, to re-record exactly.
    pub env_options: EnvOptions,
    /// One entry per episode, in index order.
    pub episodes: Vec<EpisodeEntry>,
}

/// The index entry of one episode in `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEntry {
    /// File name relative to the dataset directory.
    pub file: String,
    /// Seed the episode was recorded with.
    pub seed: u64,
    /// Number of steps `T` in the episode.
    pub length: usize,
    /// The environment's verdict at the end of the episode.
    pub success: bool,
    /// The episode's language instruction.
    pub instruction: String,
}

/// How [`record_episodes`] records a dataset.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordOptions {
    /// Options the environment is built with.
    pub env: EnvOptions,
    /// Std of Gaussian noise added to each executed action (DART): the
    /// expert then demonstrates recovery from its own drift. Recorded
    /// actions stay the expert's clean ones. 0 disables it.
    pub noise_std: f32,
    /// Pushes and holds of the executed actions (default: none).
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
    /// Chance per step that a push starts when none is under way, in `[0, 1]`.
    pub push_prob: f32,
    /// Std of a push's offset per action dimension, in action (workspace) units.
    pub push_std: f32,
    /// How many steps a push lasts; at least 1 when `push_prob > 0`.
    pub push_steps: usize,
    /// Chance per step that a hold starts when none is under way, in `[0, 1]`.
    pub hold_prob: f32,
    /// How many steps a hold repeats the previous executed action; at least 1
    /// when `hold_prob > 0`.
    pub hold_steps: usize,
}

impl Perturbations {
    /// Checks that the chances are in `[0, 1]`, each possible perturbation lasts
    /// at least one step and `push_std` is finite and not negative
    /// ([`EpisodeError::InvalidOptions`] otherwise).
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

/// What a recording run wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSummary {
    /// The dataset directory.
    pub out_dir: PathBuf,
    /// Number of episodes recorded.
    pub episodes: usize,
    /// How many of them the environment judged a success.
    pub successes: usize,
    /// Total steps over all episodes (rows written per tensor).
    pub frames: usize,
}

impl RecordSummary {
    /// `successes / episodes`, 0 for an empty run.
    pub fn success_rate(&self) -> f64 {
        if self.episodes == 0 {
            0.0
        } else {
            self.successes as f64 / self.episodes as f64
        }
    }
}

/// Why recording, writing or reading a dataset failed.
#[derive(Debug, Error)]
pub enum EpisodeError {
    /// Reading or writing a file or directory failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// Building or running the environment failed.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The file is not valid safetensors (bad header, offsets not matching
    /// shapes), or serializing an episode failed.
    #[error("{}: not a valid safetensors episode: {source}", path.display())]
    SafeTensors {
        /// The episode file.
        path: PathBuf,
        /// The safetensors error.
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// A required tensor (state, action, or any camera image) is absent.
    #[error("{}: missing tensor {name:?}", path.display())]
    MissingTensor {
        /// The episode file.
        path: PathBuf,
        /// Name of the missing tensor.
        name: String,
    },
    /// A tensor has the wrong element type.
    #[error("{}: tensor {name:?} is {found}, expected {expected}", path.display())]
    Dtype {
        /// The episode file.
        path: PathBuf,
        /// Name of the tensor.
        name: String,
        /// The dtype the format requires (`U8` or `F32`).
        expected: &'static str,
        /// The dtype in the file.
        found: String,
    },
    /// A tensor's shape is wrong: rank, `T = 0`, `T` differing between
    /// tensors, a last image dimension other than 3, or an empty camera name.
    #[error("{}: tensor {name:?} has shape {shape:?}: {reason}", path.display())]
    Shape {
        /// The episode file.
        path: PathBuf,
        /// Name of the tensor.
        name: String,
        /// The shape in the file.
        shape: Vec<usize>,
        /// What is wrong with it.
        reason: String,
    },
    /// A `__metadata__` entry of an episode file is missing or unparsable.
    #[error("{}: metadata {key:?}: {reason}", path.display())]
    Metadata {
        /// The episode file.
        path: PathBuf,
        /// The metadata key (`env`, `instruction`, `seed`, `success`).
        key: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `meta.json` is not valid JSON or does not match [`DatasetMeta`].
    #[error("{}: invalid meta.json: {source}", path.display())]
    Meta {
        /// The `meta.json` file.
        path: PathBuf,
        /// The JSON error.
        #[source]
        source: serde_json::Error,
    },
    /// The file declares a format version other than [`FORMAT_VERSION`].
    #[error("{}: format version {found} is not supported (this reader: {FORMAT_VERSION})", path.display())]
    Version {
        /// The episode file or `meta.json`.
        path: PathBuf,
        /// The version the file declares.
        found: String,
    },
    /// The output directory already holds a dataset's files (`meta.json` or
    /// episode files) and [`RecordOptions::overwrite`] is not set.
    #[error("{} already holds a dataset; set overwrite to replace it", path.display())]
    DatasetExists {
        /// The output directory.
        path: PathBuf,
    },
    /// The recording options are out of range; the message says which.
    #[error("invalid recording options: {0}")]
    InvalidOptions(String),
    /// The environment produced a frame or action that contradicts its own
    /// [`crate::EnvSpec`] (e.g. no cameras, a zero step limit, images or
    /// states that do not match the spec).
    #[error("environment {env:?} broke its own spec: {reason}")]
    EnvContract {
        /// The environment's name.
        env: String,
        /// What did not match.
        reason: String,
    },
}
