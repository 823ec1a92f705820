//! The plug-in API every simulator implements.

use super::geom::Vec2;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// One camera of an environment.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Camera name, e.g. `top` or `wrist`; also names its image tensor in
    /// recorded episodes.
    pub name: String,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

/// Static facts about an environment (plus the current instruction).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Registry name, e.g. `shell-game`.
    pub name: String,
    /// The current episode's instruction. It may change on `reset` (reach
    /// names a different colour per episode), so read it after `reset`.
    pub instruction: String,
    /// Cameras in the order `Frame::images` lists them.
    pub cameras: Vec<CameraSpec>,
    /// Length of [`Frame::state`].
    pub state_dim: usize,
    /// Number of values `step` expects in an action.
    pub action_dim: usize,
    /// Steps after which an episode is `done` at the latest.
    pub max_steps: usize,
    /// Control rate (Hz): also the fps of recorded episodes.
    pub control_hz: f32,
}

/// An observation: one image per camera (in `EnvSpec::cameras` order) and
/// the proprioceptive state.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// `(camera name, image)` pairs, one per camera.
    pub images: Vec<(String, RgbImage)>,
    /// Proprioceptive state, `EnvSpec::state_dim` values (layout per
    /// environment; see its docs).
    pub state: Vec<f32>,
}

impl Frame {
    /// The image of the camera named `camera`, if the frame has one.
    pub fn image(&self, camera: &str) -> Option<&RgbImage> {
        self.images
            .iter()
            .find_map(|(name, img)| (name == camera).then_some(img))
    }
}

/// The result of one `step`.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The observation after the action.
    pub frame: Frame,
    /// The step's reward (the built-in environments: 1 when `success`,
    /// else 0).
    pub reward: f32,
    /// The episode is over; further `step`s fail until `reset`.
    pub done: bool,
    /// The task is solved. Meaningful when `done` (some envs only judge at
    /// the end); never true while a later step could still fail the task.
    pub success: bool,
}

/// Why an environment could not be built or could not take a step.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EnvError {
    /// The action has the wrong number of values.
    #[error("action has {got} values, the environment expects {expected}")]
    ActionLength {
        /// `EnvSpec::action_dim`.
        expected: usize,
        /// The action's length.
        got: usize,
    },
    /// An action value is NaN or infinite.
    #[error("action value {index} is not finite ({value})")]
    NonFiniteAction {
        /// Position of the first non-finite value.
        index: usize,
        /// That value.
        value: f32,
    },
    /// `step` was called after the episode ended; `reset` first.
    #[error("the episode is over (after {steps} steps); call reset")]
    EpisodeOver {
        /// Steps the episode ran.
        steps: usize,
    },
    /// No environment is registered under this name.
    #[error("unknown environment {name:?}; known: {known}")]
    UnknownEnv {
        /// The name asked for.
        name: String,
        /// The registered names, comma-separated.
        known: String,
    },
    /// The options or configuration for an environment are invalid.
    #[error("invalid {env} configuration: {reason}")]
    InvalidConfig {
        /// The environment's name.
        env: String,
        /// What is wrong.
        reason: String,
    },
}

/// A simulator the policy server can be tested and trained on.
///
/// Contract: a freshly constructed environment is already reset (seed 0);
/// `reset` is deterministic given the seed; `step` validates its input and
/// returns an error rather than panicking; `expert_action` reads privileged
/// state (it may know what the observation hides) and does not advance the
/// episode.
pub trait Environment: Send {
    /// The environment's static facts and the current instruction.
    fn spec(&self) -> EnvSpec;
    /// Starts a new episode; returns its first observation (step 0).
    fn reset(&mut self, seed: u64) -> Frame;
    /// Applies one action; returns the next observation.
    fn step(&mut self, action: &[f32]) -> Result<StepOutcome, EnvError>;
    /// The scripted expert's action for the current observation.
    fn expert_action(&self) -> Vec<f32>;
    /// The action that keeps the arm where it is (what a robot does while
    /// it waits for a chunk).
    fn hold_action(&self) -> Vec<f32>;
    /// How far the episode is from its goal now, for evaluation reports
    /// (privileged, like `expert_action`); `None` where there is no goal.
    fn goal_gap(&self) -> Option<GoalGap> {
        None
    }
}

/// Where an episode stands against its goal: what tells a policy that chose
/// the wrong target from one that aimed right and fell short.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GoalGap {
    /// End-effector distance to the goal, in workspace units.
    pub distance: f32,
    /// Whether the goal is the nearest of the candidate targets.
    pub nearest_is_goal: bool,
}

impl GoalGap {
    /// The gap of an end-effector at `ee` to `targets[goal]`.
    pub fn among(ee: Vec2, targets: &[Vec2], goal: usize) -> Option<Self> {
        let nearest = (0..targets.len())
            .min_by(|&a, &b| ee.dist(targets[a]).total_cmp(&ee.dist(targets[b])))?;
        Some(Self {
            distance: ee.dist(*targets.get(goal)?),
            nearest_is_goal: nearest == goal,
        })
    }
}

/// Checks length and finiteness: the common part of every `step`.
pub fn check_action(action: &[f32], expected: usize) -> Result<(), EnvError> {
    if action.len() != expected {
        return Err(EnvError::ActionLength {
            expected,
            got: action.len(),
        });
    }
    match action.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFiniteAction {
            index,
            value: action[index],
        }),
        None => Ok(()),
    }
}
