//! The policy bridge: enables the arms, streams camera + state observations
//! to the policy server at `observation_hz`, executes the chunks' actions
//! through the action queue at that rate while re-sending the current target
//! at the arm rate (`control_hz`), and stops cleanly.
//!
//! Every target goes through `Arm::command` (limits, per-command step, NaN
//! held) and every cycle through `Arm::tick` (the silence watchdog); a chunk
//! with a non-finite value is refused whole by the action queue. Time comes
//! from the arms' `Clock` and the server from a [`PolicyLink`], so the tests
//! run this loop in lock-step with the simulated arm.
//!
//! A failing server does not end the run at once: the arms hold where they
//! are while the link re-opens a session (backoff, `reconnect_window_ms`);
//! the run then goes on as a new episode from step 0. Actions planned from
//! an observation older than `max_chunk_age_ms` are not executed (the pose
//! is held). The arms sit in an [`ArmGuard`](super::guard::ArmGuard), so a
//! panic anywhere in the loop still holds and disables them.
//!
//! `config` is the `[bridge]` section, `report` what a run did and `run` the
//! loop. Of the four, only this one reads the whole [`PiperConfig`]: the root
//! config reads `config`, so `config` must not read it back.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use fibvla_proto::v1 as pb;
use thiserror::Error;

use super::arm::ArmError;
use super::bus::CanBus;
use super::camera::{CameraError, CameraSource};
use super::clock::Clock;
use super::config::PiperConfig;
use super::group::ArmGroup;
use super::policy_link::PolicyLink;
use fibvla_client::policy::ClientError;

pub(super) mod config;
mod report;
mod run;

pub use config::BridgeConfig;
pub use report::{ArmReport, BridgeReport, EndReason, SafetyReport};
pub use run::{Bridge, Pacing};

/// Why a bridge run could not start, or ended with an error.
#[derive(Debug, Error)]
pub enum BridgeError {
    /// An arm failed (bus, safety, enable/disable, e-stop).
    #[error(transparent)]
    Arm(#[from] ArmError),
    /// The policy link failed (with `reconnect_window_ms` > 0 the bridge first
    /// tries to reconnect).
    #[error("policy server")]
    Policy(#[source] ClientError),
    /// A camera could not be opened or read.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// The first chunk of an episode did not arrive within `first_chunk_timeout_ms`.
    #[error("no first chunk from the policy server within {0:?}")]
    FirstChunkTimeout(Duration),
    #[error("no chunk for due step {step} within {after:?}")]
    /// The chunk for a due step did not arrive within `chunk_timeout_ms`.
    ChunkTimeout {
        /// The observation step whose action was due.
        step: u64,
        /// How long the bridge waited.
        after: Duration,
    },
    #[error("arm {arm}: feedback is {age:?} old (cable, adapter or power?)")]
    /// An arm's feedback is older than `max_feedback_age_ms`.
    StaleFeedback {
        /// The arm's name.
        arm: String,
        /// Age of its last decoded frame.
        age: Duration,
    },
    #[error("the policy server was lost and not regained within {after:?} ({attempts} attempts)")]
    /// The link was lost and no new session opened within `reconnect_window_ms`.
    ReconnectFailed {
        /// Time spent trying.
        after: Duration,
        /// Reconnect attempts made.
        attempts: u32,
        /// The last attempt's error.
        #[source]
        cause: ClientError,
    },
    /// The served policy's state/action size or cameras do not match the config.
    #[error("the served policy does not fit this robot: {0}")]
    Mismatch(String),
    /// The `[bridge]` section (or the arms given) fails its checks.
    #[error("invalid bridge config: {0}")]
    Config(String),
}

/// The session to open for a config: its instruction, cameras, L and seed.
pub fn open_request(cfg: &PiperConfig) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        instruction: cfg.bridge.instruction.clone(),
        cameras: cfg.cameras.iter().map(|c| c.name.clone()).collect(),
        execute_steps: cfg.bridge.execute_steps,
        seed: cfg.bridge.seed,
        control_hz: Some(cfg.bridge.observation_hz as f32),
        rtc: cfg.bridge.rtc.then(|| pb::RtcOptions {
            enabled: Some(true),
            ..Default::default()
        }),
        ..pb::OpenSessionRequest::default()
    }
}

/// Refuses a policy whose state, action or cameras do not match the robot.
pub fn check_policy(info: &pb::PolicyInfo, cfg: &PiperConfig) -> Result<(), BridgeError> {
    let dim = cfg.state_dim();
    let arms = cfg.arms.len();
    for (what, got) in [("state", info.state_dim), ("action", info.action_dim)] {
        if got as usize != dim {
            return Err(BridgeError::Mismatch(format!(
                "the policy's {what} is {got}-d, {arms} arm(s) make it {dim}-d"
            )));
        }
    }
    for c in &cfg.cameras {
        if !info.cameras.contains(&c.name) {
            return Err(BridgeError::Mismatch(format!(
                "camera {:?} is not one of the policy's cameras {:?}",
                c.name, info.cameras
            )));
        }
    }
    Ok(())
}

impl<B: CanBus, C: Clock + Clone, L: PolicyLink> Bridge<B, C, L> {
    /// [`with_config`](Self::with_config) for a whole Piper config, which
    /// must name as many arms as `arms` holds.
    pub fn new(
        cfg: &PiperConfig,
        arms: ArmGroup<B, C>,
        cameras: Vec<Box<dyn CameraSource>>,
        link: L,
        pacing: Pacing,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, BridgeError> {
        // The same checks in the same order as `with_config`, with the arm
        // count slotted in after "no arm".
        cfg.bridge
            .validate(cfg.control_hz)
            .map_err(BridgeError::Config)?;
        if !arms.arms().is_empty() && arms.state_dim() != cfg.state_dim() {
            return Err(BridgeError::Config(format!(
                "{} arm(s) given, the config has {}",
                arms.arms().len(),
                cfg.arms.len()
            )));
        }
        Self::with_config(
            &cfg.bridge,
            cfg.control_hz,
            arms,
            cameras,
            link,
            pacing,
            stop,
        )
    }
}
