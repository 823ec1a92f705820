//! The FibVLA simulator client: simulated environments the policy server is
//! tested and trained on, expert-episode recording (see
//! `docs/environments.md`, `docs/episodes.md`), and the closed-loop runs
//! through a server over `fibvla_client::link::Link`.
//!
//! - [`env`](mod@env): the [`Environment`] trait every simulator implements.
//! - [`reach`], [`shell_game`]: the built-in tasks; [`registry`] names them.
//! - [`episodes`]: recording expert demonstrations to a dataset and reading
//!   them back.
//! - `arm`, `geom`, `layout`, `render`, `rng`, `scene`: shared machinery.
//! - [`runner`]: closed-loop episodes and evaluation; [`clocked`]: the same
//!   on a virtual clock (synchronous or asynchronous execution); [`probe`]:
//!   the open-loop memory probe.

pub mod arm;
pub mod clocked;
pub mod env;
pub mod episodes;
pub mod geom;
pub mod layout;
pub mod probe;
pub mod reach;
pub mod registry;
pub mod render;
pub mod rng;
pub mod runner;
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
