//! Simulated environments the policy server is tested and trained on, and
//! expert-episode recording (see `docs/environments.md`, `docs/episodes.md`).
//!
//! - [`env`]: the [`Environment`] trait every simulator implements.
//! - [`reach`], [`shell_game`]: the built-in tasks; [`registry`] names them.
//! - [`episodes`]: recording expert demonstrations to a dataset and reading
//!   them back.
//! - `arm`, `geom`, `layout`, `render`, `rng`, `scene`: shared machinery.

pub mod arm;
pub mod env;
pub mod episodes;
pub mod geom;
pub mod layout;
pub mod reach;
pub mod registry;
pub mod render;
pub mod rng;
pub mod scene;
pub mod shell_game;

pub use env::{
    check_action, CameraSpec, EnvError, EnvSpec, Environment, Frame, GoalGap, StepOutcome,
};
pub use episodes::{
    read_episode, read_meta, record_episode, record_episodes, record_episodes_with, write_episode,
    CameraFrames, DatasetMeta, Episode, EpisodeEntry, EpisodeError, Perturbations, RecordOptions,
    RecordSummary,
};
pub use reach::{ReachConfig, ReachEnv};
pub use registry::{env_names, make_env, make_shell_game, EnvOptions};
pub use shell_game::{ShellGameConfig, ShellGameEnv, ShellLayout};
