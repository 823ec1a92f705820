//! `[bridge]` in the Piper config: rates, session, timeouts.

use serde::{Deserialize, Serialize};

use crate::camera::ImageEncoding;

/// `[bridge]` in the Piper config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeConfig {
    /// Observation (policy step) rate: one observation per step, and chunk
    /// actions are executed at this rate. The arm is commanded at `control_hz`.
    pub observation_hz: f64,
    /// The task instruction sent when the session opens.
    pub instruction: String,
    /// Override of the server's L (actions executed per chunk).
    pub execute_steps: Option<u32>,
    /// Seed of the server's flow-matching noise (reproducible chunks).
    pub seed: Option<u64>,
    /// How long the first chunk may take (the server's first inference can be
    /// slow); the enabled pose is held meanwhile.
    pub first_chunk_timeout_ms: u64,
    /// Lock-step runs only: how long to wait for each due chunk.
    pub chunk_timeout_ms: u64,
    /// Stop after this many observation steps (`None`: until stopped).
    pub max_steps: Option<u64>,
    /// On stop: command the measured pose this long before disabling.
    pub stop_settle_ms: u64,
    /// Feedback older than this stops the bridge (cable, adapter, power).
    pub max_feedback_age_ms: u64,
    /// How camera frames are encoded for the server (default JPEG).
    pub image_encoding: ImageEncoding,
    /// A chunk action is executed only while the observation it was planned
    /// from is at most this old; otherwise the measured pose is held.
    pub max_chunk_age_ms: u64,
    /// After a policy-server failure: hold the pose and re-open a session for
    /// up to this long before stopping (0: stop at once).
    pub reconnect_window_ms: u64,
    /// Wait after the first failed reconnection attempt; doubles up to 2 s.
    pub reconnect_backoff_ms: u64,
    /// Real-time chunking: the session declares `observation_hz` and asks
    /// the server to steer each chunk towards what is left of the previous
    /// one; a chunk then joins the queue at its first fresh step, so the
    /// arm never jumps where chunks meet.
    pub rtc: bool,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            observation_hz: 30.0,
            instruction: String::new(),
            execute_steps: None,
            seed: None,
            first_chunk_timeout_ms: 30_000,
            chunk_timeout_ms: 30_000,
            max_steps: None,
            stop_settle_ms: 200,
            max_feedback_age_ms: 100,
            image_encoding: ImageEncoding::Jpeg,
            max_chunk_age_ms: 1000,
            reconnect_window_ms: 10_000,
            reconnect_backoff_ms: 100,
            rtc: false,
        }
    }
}

impl BridgeConfig {
    /// Checks 0 < `observation_hz` ≤ `control_hz`, positive timeouts and ages,
    /// and `max_steps`/`execute_steps` ≥ 1 when set.
    pub fn validate(&self, control_hz: f64) -> Result<(), String> {
        let hz = self.observation_hz;
        if !(hz.is_finite() && hz > 0.0 && hz <= control_hz) {
            return Err(format!(
                "bridge: observation_hz = {hz} must be in (0, control_hz = {control_hz}]"
            ));
        }
        for (k, v) in [
            ("first_chunk_timeout_ms", self.first_chunk_timeout_ms),
            ("chunk_timeout_ms", self.chunk_timeout_ms),
            ("max_feedback_age_ms", self.max_feedback_age_ms),
            ("max_chunk_age_ms", self.max_chunk_age_ms),
            ("reconnect_backoff_ms", self.reconnect_backoff_ms),
        ] {
            if v == 0 {
                return Err(format!("bridge: {k} must be > 0"));
            }
        }
        if self.max_steps == Some(0) || self.execute_steps == Some(0) {
            return Err("bridge: max_steps and execute_steps must be >= 1".into());
        }
        Ok(())
    }
}
