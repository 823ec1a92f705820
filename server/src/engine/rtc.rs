//! Real-time chunking per session, done by the server: each session's last
//! chunk is kept (as sent), and a request for step t is steered towards
//! what is left of it from t on, so a client that executes asynchronously
//! gets a chunk that joins the one it is running. The guidance itself is the
//! sampler's ([`crate::model::rtc`]).

use crate::model::normalize::Stats;
use crate::model::relative::to_relative;
use crate::model::rtc::{Leftover, PrefixSchedule, RtcParams};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A real-time chunking setting out of range, in the server config or a
/// session's overrides (the key named as the client or operator wrote it).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RtcSettingError {
    /// The guidance-weight clip β is not finite or not positive.
    #[error("{key} must be finite and > 0, got {value}")]
    GuidanceWeight {
        /// The setting's key (`engine.rtc.max_guidance_weight` or
        /// `rtc.max_guidance_weight`).
        key: &'static str,
        /// The refused value.
        value: f32,
    },
    /// `engine.rtc.latency_percentile` (the value) is outside `0..=100`.
    #[error("engine.rtc.latency_percentile must be within 0..=100, got {0}")]
    Percentile(f64),
    /// The session's control rate (the value, in Hz) is not finite or not positive.
    #[error("control_hz must be finite and > 0, got {0}")]
    ControlHz(f32),
}

/// The `[engine.rtc]` table. Off by default: a synchronous client gains
/// nothing from it, and chunks stay what they were without it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RtcConfig {
    /// Whether real-time chunking is on for sessions that do not say otherwise.
    pub enabled: bool,
    /// How the guidance weight falls over the leftover's steps.
    pub schedule: PrefixSchedule,
    /// β: the clip of the guidance weight.
    pub max_guidance_weight: f32,
    /// Where the soft mask ends, in chunk steps (capped at the leftover's length).
    pub execution_horizon: usize,
    /// Which percentile of the session's recent latencies estimates the
    /// delay when the client does not send it (100: the maximum, as
    /// LeRobot's RTC loop uses).
    pub latency_percentile: f64,
}

impl Default for RtcConfig {
    fn default() -> Self {
        let p = RtcParams::default();
        Self {
            enabled: false,
            schedule: p.schedule,
            max_guidance_weight: p.max_guidance_weight,
            execution_horizon: p.execution_horizon,
            latency_percentile: 100.0,
        }
    }
}

impl RtcConfig {
    /// Checks β and the percentile.
    pub fn validate(&self) -> Result<(), RtcSettingError> {
        check_weight("engine.rtc.max_guidance_weight", self.max_guidance_weight)?;
        if !(self.latency_percentile.is_finite()
            && (0.0..=100.0).contains(&self.latency_percentile))
        {
            return Err(RtcSettingError::Percentile(self.latency_percentile));
        }
        Ok(())
    }

    fn params(&self) -> RtcParams {
        RtcParams {
            schedule: self.schedule,
            max_guidance_weight: self.max_guidance_weight,
            execution_horizon: self.execution_horizon,
        }
    }

    /// A session's settings: the server's with the session's overrides, or
    /// `None` when RTC is off for it.
    pub fn for_session(
        &self,
        overrides: &RtcOverrides,
        control_hz: Option<f32>,
    ) -> Result<Option<SessionRtc>, RtcSettingError> {
        if !overrides.enabled.unwrap_or(self.enabled) {
            return Ok(None);
        }
        let mut params = self.params();
        if let Some(s) = overrides.schedule {
            params.schedule = s;
        }
        if let Some(w) = overrides.max_guidance_weight {
            params.max_guidance_weight = w;
        }
        if let Some(e) = overrides.execution_horizon {
            params.execution_horizon = e;
        }
        check_weight("rtc.max_guidance_weight", params.max_guidance_weight)?;
        if let Some(hz) = control_hz {
            if !(hz.is_finite() && hz > 0.0) {
                return Err(RtcSettingError::ControlHz(hz));
            }
        }
        Ok(Some(SessionRtc {
            params,
            latency_percentile: self.latency_percentile,
            control_hz,
        }))
    }
}

/// The sampler's own rule for β, reported under the key it came from.
fn check_weight(key: &'static str, value: f32) -> Result<(), RtcSettingError> {
    let params = RtcParams {
        max_guidance_weight: value,
        ..RtcParams::default()
    };
    params
        .validate()
        .map_err(|_| RtcSettingError::GuidanceWeight { key, value })
}

/// What a client may set for its session (`OpenSessionRequest.rtc`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RtcOverrides {
    /// Turns real-time chunking on or off for the session.
    pub enabled: Option<bool>,
    /// Replaces [`RtcConfig::schedule`].
    pub schedule: Option<PrefixSchedule>,
    /// Replaces [`RtcConfig::max_guidance_weight`].
    pub max_guidance_weight: Option<f32>,
    /// Replaces [`RtcConfig::execution_horizon`] (chunk steps).
    pub execution_horizon: Option<usize>,
}

/// A session's resolved settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRtc {
    /// The sampler's guidance settings.
    pub params: RtcParams,
    /// The percentile of recent latencies that estimates the delay (0..=100).
    pub latency_percentile: f64,
    /// The client's control rate in Hz, to turn latencies into steps; `None`
    /// when the client declared none.
    pub control_hz: Option<f32>,
}

impl SessionRtc {
    /// The delay in steps: the client's when it sent one, else the
    /// session's latency percentile at its control rate (0 without a
    /// declared rate or any latency yet: nothing is known to be committed).
    pub fn delay(&self, requested: Option<u32>, latencies_ms: &[f64]) -> usize {
        if let Some(d) = requested {
            return d as usize;
        }
        let Some(hz) = self.control_hz else { return 0 };
        let Some(ms) = percentile(latencies_ms, self.latency_percentile) else {
            return 0;
        };
        (ms / 1e3 * hz as f64).ceil() as usize
    }
}

/// The nearest-rank percentile (`p` in 0..=100), `None` for no values.
fn percentile(values: &[f64], p: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    Some(v[rank.clamp(1, v.len()) - 1])
}

/// A session's last chunk as it was sent: unnormalised, absolute.
#[derive(Debug, Clone)]
pub struct SentChunk {
    /// The session episode the chunk belongs to.
    pub episode: u64,
    /// The step of its first action.
    pub start: u64,
    /// Values per action.
    pub action_dim: usize,
    /// Row-major `horizon × action_dim`.
    pub actions: Vec<f32>,
}

/// What a chunk reports of its guidance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct RtcReport {
    /// The delay d in steps: actions before `start_step + d` were steered to
    /// equal the previous chunk's (already committed).
    pub inference_delay: u32,
    /// `start_step + d`: the first action the client should take from the chunk.
    pub first_fresh_step: u64,
    /// Steps of the previous chunk that were left to steer towards.
    pub leftover_steps: u32,
}

impl SentChunk {
    /// The leftover for a request at `step` of `episode`: this chunk from
    /// `step` on, taken back into the model's space (relative to the
    /// request's state `origin` when the model predicts relative actions,
    /// then normalised: the inverse of what the engine does to an answer).
    /// `None` when the chunk is from another episode or does not reach
    /// `step`.
    pub fn leftover(
        &self,
        step: u64,
        episode: u64,
        origin: Option<&[f32]>,
        norm: &Stats,
        delay: usize,
        params: RtcParams,
    ) -> Option<Leftover> {
        let d = self.action_dim.max(1);
        let horizon = (self.actions.len() / d) as u64;
        if self.episode != episode || step < self.start || step >= self.start + horizon {
            return None;
        }
        let mut actions = self.actions[(step - self.start) as usize * d..].to_vec();
        for a in actions.chunks_exact_mut(d) {
            if let Some(o) = origin {
                to_relative(a, o);
            }
            norm.normalize(a);
        }
        Some(Leftover {
            steps: actions.len() / d,
            dims: d,
            actions,
            inference_delay: delay,
            params,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(hz: Option<f32>) -> SessionRtc {
        RtcConfig {
            enabled: true,
            ..RtcConfig::default()
        }
        .for_session(&RtcOverrides::default(), hz)
        .unwrap()
        .unwrap()
    }

    #[test]
    fn the_delay_is_the_clients_else_the_latency_percentile_at_its_rate() {
        let s = session(Some(30.0));
        assert_eq!(s.delay(Some(4), &[500.0]), 4, "the client's own");
        assert_eq!(s.delay(None, &[]), 0, "nothing measured yet");
        // max(40, 100, 70) ms at 30 Hz = 3 steps.
        assert_eq!(s.delay(None, &[40.0, 100.0, 70.0]), 3);
        assert_eq!(session(None).delay(None, &[100.0]), 0, "no rate declared");
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 50.0), Some(2.0));
    }

    #[test]
    fn the_leftover_is_the_sent_chunk_taken_back_to_model_space() {
        let norm = Stats::MeanStd {
            mean: vec![0.5, -1.0],
            std: vec![2.0, 0.25],
        };
        let sent = SentChunk {
            episode: 3,
            start: 10,
            action_dim: 2,
            actions: (0..8).map(|i| i as f32 * 0.7 - 1.0).collect(),
        };
        let origin = [0.25f32, 2.0];
        let params = RtcParams::default();
        let left = sent
            .leftover(12, 3, Some(&origin), &norm, 1, params)
            .unwrap();
        assert_eq!((left.steps, left.dims, left.inference_delay), (2, 2, 1));
        // Undo it as the engine does an answer: unnormalise, add the origin.
        for (k, a) in left.actions.chunks_exact(2).enumerate() {
            let mut a = a.to_vec();
            norm.unnormalize(&mut a);
            crate::model::relative::to_absolute(&mut a, &origin);
            let want = &sent.actions[(2 + k) * 2..(3 + k) * 2];
            assert!(
                a.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-5),
                "{a:?} {want:?}"
            );
        }
        // Another episode, or a step the chunk does not reach: nothing.
        assert!(sent.leftover(12, 4, None, &norm, 1, params).is_none());
        assert!(sent.leftover(14, 3, None, &norm, 1, params).is_none());
        assert!(sent.leftover(9, 3, None, &norm, 1, params).is_none());
    }

    #[test]
    fn overrides_and_bad_settings() {
        let server = RtcConfig::default();
        assert_eq!(
            server.for_session(&RtcOverrides::default(), None).unwrap(),
            None
        );
        let on = RtcOverrides {
            enabled: Some(true),
            schedule: Some(PrefixSchedule::Exp),
            execution_horizon: Some(4),
            ..RtcOverrides::default()
        };
        let s = server.for_session(&on, Some(50.0)).unwrap().unwrap();
        assert_eq!(s.params.schedule, PrefixSchedule::Exp);
        assert_eq!(s.params.execution_horizon, 4);
        let bad = RtcOverrides {
            max_guidance_weight: Some(-1.0),
            ..on.clone()
        };
        assert!(server
            .for_session(&bad, None)
            .unwrap_err()
            .to_string()
            .contains("max_guidance_weight"));
        assert!(server
            .for_session(&on, Some(0.0))
            .unwrap_err()
            .to_string()
            .contains("control_hz"));
        let cfg = RtcConfig {
            latency_percentile: 101.0,
            ..RtcConfig::default()
        };
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("latency_percentile"));
    }
}
