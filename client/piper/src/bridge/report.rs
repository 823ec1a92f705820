//! What a run did: the loop's counters and the report made of them.

use serde::Serialize;

use crate::arm::ArmStats;
use crate::safety::SafetyStats;
use fibvla_client::stats::Percentiles;

/// Why a run ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// `max_steps` observation steps were executed.
    Finished,
    /// The stop flag was raised (Ctrl-C / SIGTERM).
    Stopped,
    /// No fresh action for `disable_after_ms`: the watchdog disabled the arms.
    WatchdogDisabled,
}

/// One arm's part of a [`BridgeReport`].
#[derive(Debug, Clone, Serialize)]
pub struct ArmReport {
    /// The arm's name.
    pub name: String,
    /// Targets sent, holds included ([`ArmStats::commands_sent`]).
    pub commands_sent: u64,
    /// Cycles the watchdog held the position.
    pub holds_sent: u64,
    /// Frames received from the arm's bus.
    pub frames_in: u64,
    /// What the safety filter did.
    pub safety: SafetyReport,
}

/// The safety filter's counters ([`SafetyStats`]) in a report.
#[derive(Debug, Clone, Serialize)]
pub struct SafetyReport {
    /// Finite actions passed on.
    pub accepted: u64,
    /// Non-finite actions: not sent, the last safe command repeated.
    pub nonfinite_held: u64,
    /// Accepted actions clamped into the limits.
    pub clamped: u64,
    /// Accepted actions limited to one step from the last command.
    pub rate_limited: u64,
}

impl ArmReport {
    pub(super) fn new(name: &str, stats: ArmStats, safety: SafetyStats) -> Self {
        Self {
            name: name.to_string(),
            commands_sent: stats.commands_sent,
            holds_sent: stats.holds_sent,
            frames_in: stats.frames_in,
            safety: SafetyReport {
                accepted: safety.accepted,
                nonfinite_held: safety.nonfinite_held,
                clamped: safety.clamped,
                rate_limited: safety.rate_limited,
            },
        }
    }
}

/// What a run did; also available after an error.
#[derive(Debug, Clone, Serialize)]
pub struct BridgeReport {
    /// Why the run ended; `None` if it ended with an error.
    pub end: Option<EndReason>,
    /// Observation steps reached (the last executed step + 1), summed over episodes.
    pub steps: u64,
    /// Sessions run: 1 + successful reconnections.
    pub episodes: u64,
    /// Successful reconnections to the policy server.
    pub reconnects: u64,
    /// Control cycles spent holding while reconnecting.
    pub reconnect_ticks: u64,
    /// Control cycles whose action was older than `max_chunk_age_ms`: held instead.
    pub stale_ticks: u64,
    /// Observations handed to the transport.
    pub observations_sent: u64,
    /// Observations the transport had no room for.
    pub observations_dropped: u64,
    /// Steps the loop fell behind and skipped.
    pub steps_skipped: u64,
    /// Action chunks received from the server.
    pub chunks_received: u64,
    /// Chunks the action queue refused (non-finite, wrong shape): never executed.
    pub chunks_rejected: u64,
    /// Chunks that arrived after their start step (joined mid-chunk).
    pub chunks_late: u64,
    /// Control cycles.
    pub ticks: u64,
    /// Control cycles that commanded a chunk action.
    pub action_ticks: u64,
    /// Control cycles in which some arm's watchdog held the position.
    pub hold_ticks: u64,
    /// Cycles that started more than one period late.
    pub overruns: u64,
    /// Wall time from the first observation to the first chunk.
    pub first_chunk_ms: Option<f64>,
    /// Wall time from an observation to its chunk.
    pub latency_ms: Percentiles,
    /// Clock time from enabling to the end of the shutdown.
    pub duration_s: f64,
    /// Per-arm counters, in config order.
    pub arms: Vec<ArmReport>,
}

#[derive(Debug, Clone, Copy, Default)]
/// The loop's tallies, from which [`BridgeReport`] is made.
pub(super) struct Counters {
    /// Steps of the episodes before the current one.
    pub(super) prior_steps: u64,
    pub(super) steps: u64,
    pub(super) episodes: u64,
    pub(super) reconnects: u64,
    pub(super) reconnect_ticks: u64,
    pub(super) stale_ticks: u64,
    pub(super) observations_sent: u64,
    pub(super) observations_dropped: u64,
    pub(super) steps_skipped: u64,
    pub(super) chunks_received: u64,
    pub(super) chunks_rejected: u64,
    pub(super) chunks_late: u64,
    pub(super) ticks: u64,
    pub(super) action_ticks: u64,
    pub(super) hold_ticks: u64,
    pub(super) overruns: u64,
}
