//! What stands between a policy's action and the motors: a per-command
//! `SafetyFilter` and a silence `Watchdog`. Both are pure (time is passed in),
//! so they are tested without an arm; `arm.rs` applies them to every command.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::limits::{ARM_DOF, SDK_GRIPPER_MAX_M, SDK_JOINT_MAX_DEG, SDK_JOINT_MIN_DEG};

/// `[safety]` in the config. Angles in degrees for people; the filter works in rad.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyConfig {
    /// Per-joint lower limit; must lie within the SDK limits.
    pub joint_min_deg: [f64; 6],
    /// Per-joint upper limit; must lie within the SDK limits.
    pub joint_max_deg: [f64; 6],
    /// Lowest gripper stroke target, m (≥ 0).
    pub gripper_min_m: f64,
    /// Highest gripper stroke target, m (≤ the SDK's 0.07).
    pub gripper_max_m: f64,
    /// Largest change of any joint target from one command to the next
    /// (0.5° per command at 200 Hz = 100°/s).
    pub max_joint_step_deg: f64,
    /// Largest change of the gripper target per command.
    pub max_gripper_step_m: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            joint_min_deg: SDK_JOINT_MIN_DEG,
            joint_max_deg: SDK_JOINT_MAX_DEG,
            gripper_min_m: 0.0,
            gripper_max_m: SDK_GRIPPER_MAX_M,
            max_joint_step_deg: 0.5,
            max_gripper_step_m: 0.002,
        }
    }
}

impl SafetyConfig {
    /// Checks that the limits are ordered and within the SDK's, and the steps positive.
    pub fn validate(&self) -> Result<(), String> {
        for j in 0..6 {
            let (lo, hi) = (self.joint_min_deg[j], self.joint_max_deg[j]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!(
                    "safety: joint {} needs joint_min_deg < joint_max_deg",
                    j + 1
                ));
            }
            if lo < SDK_JOINT_MIN_DEG[j] || hi > SDK_JOINT_MAX_DEG[j] {
                return Err(format!(
                    "safety: joint {} limits [{lo}, {hi}]° exceed the arm's [{}, {}]°",
                    j + 1,
                    SDK_JOINT_MIN_DEG[j],
                    SDK_JOINT_MAX_DEG[j]
                ));
            }
        }
        let (g0, g1) = (self.gripper_min_m, self.gripper_max_m);
        if !(0.0 <= g0 && g0 < g1 && g1 <= SDK_GRIPPER_MAX_M) {
            return Err(format!(
                "safety: need 0 <= gripper_min_m < gripper_max_m <= {SDK_GRIPPER_MAX_M}"
            ));
        }
        for (k, v) in [
            ("max_joint_step_deg", self.max_joint_step_deg),
            ("max_gripper_step_m", self.max_gripper_step_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("safety: {k} must be > 0"));
            }
        }
        Ok(())
    }
}

/// Why the filter could not produce a command.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SafetyError {
    /// The action does not have [`ARM_DOF`] values.
    #[error("action has {got} values, the arm takes {want} (6 joints in rad + gripper in m)")]
    WrongLength {
        /// Values in the action.
        got: usize,
        /// [`ARM_DOF`].
        want: usize,
    },
    /// No [`SafetyFilter::reset`] yet, so there is no pose to limit the step from.
    #[error("the safety filter has no reference pose yet (enable the arm first)")]
    NotInitialised,
}

/// Counters the bridge can export.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SafetyStats {
    /// Finite actions filtered and passed on (clamped or not).
    pub accepted: u64,
    /// Actions with NaN/inf: never sent, the last safe command was repeated.
    pub nonfinite_held: u64,
    /// Accepted actions with some value outside the limits.
    pub clamped: u64,
    /// Accepted actions with some value moved back to within one step of the last command.
    pub rate_limited: u64,
}

/// One filtered command and what the filter did to it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Filtered {
    /// What is sent: six joints (rad) then the gripper (m).
    pub command: [f32; ARM_DOF],
    /// The action was not finite: `command` is the previous safe command.
    pub held: bool,
    /// Some value was clamped into the limits.
    pub clamped: bool,
    /// Some value was limited to one step from the last command.
    pub rate_limited: bool,
}

/// The per-command filter: finite values only, within the configured
/// limits, at most one step (per joint / gripper) from the previous command.
pub struct SafetyFilter {
    lo: [f32; ARM_DOF],
    hi: [f32; ARM_DOF],
    step: [f32; ARM_DOF],
    last: Option<[f32; ARM_DOF]>,
    stats: SafetyStats,
}

impl SafetyFilter {
    /// A filter with `cfg`'s limits, converted to rad; it needs a
    /// [`reset`](Self::reset) before its first command.
    pub fn new(cfg: &SafetyConfig) -> Self {
        let mut lo = [0f32; ARM_DOF];
        let mut hi = [0f32; ARM_DOF];
        let mut step = [0f32; ARM_DOF];
        for j in 0..6 {
            lo[j] = cfg.joint_min_deg[j].to_radians() as f32;
            hi[j] = cfg.joint_max_deg[j].to_radians() as f32;
            step[j] = cfg.max_joint_step_deg.to_radians() as f32;
        }
        lo[6] = cfg.gripper_min_m as f32;
        hi[6] = cfg.gripper_max_m as f32;
        step[6] = cfg.max_gripper_step_m as f32;
        Self {
            lo,
            hi,
            step,
            last: None,
            stats: SafetyStats::default(),
        }
    }

    /// Restarts from a measured pose (clamped into the limits): the next
    /// command may move at most one step away from it.
    pub fn reset(&mut self, measured: [f32; ARM_DOF]) {
        let mut m = measured;
        for (i, x) in m.iter_mut().enumerate() {
            // A non-finite measurement cannot be a reference; use the nearest limit-safe value.
            *x = if x.is_finite() {
                x.clamp(self.lo[i], self.hi[i])
            } else {
                self.lo[i].max(0.0).min(self.hi[i])
            };
        }
        self.last = Some(m);
    }

    /// The reference for the next step: the last command, or the reset pose.
    pub fn last(&self) -> Option<[f32; ARM_DOF]> {
        self.last
    }

    /// The filter's counters.
    pub fn stats(&self) -> SafetyStats {
        self.stats
    }

    /// Non-finite → hold the last safe command; else clamp to the limits,
    /// then limit the change from the last command.
    pub fn apply(&mut self, action: &[f32]) -> Result<Filtered, SafetyError> {
        if action.len() != ARM_DOF {
            return Err(SafetyError::WrongLength {
                got: action.len(),
                want: ARM_DOF,
            });
        }
        let last = self.last.ok_or(SafetyError::NotInitialised)?;
        if action.iter().any(|x| !x.is_finite()) {
            self.stats.nonfinite_held += 1;
            return Ok(Filtered {
                command: last,
                held: true,
                clamped: false,
                rate_limited: false,
            });
        }
        let mut out = [0f32; ARM_DOF];
        let (mut clamped, mut limited) = (false, false);
        for i in 0..ARM_DOF {
            let c = action[i].clamp(self.lo[i], self.hi[i]);
            clamped |= c != action[i];
            let r = c.clamp(last[i] - self.step[i], last[i] + self.step[i]);
            limited |= r != c;
            out[i] = r;
        }
        self.stats.accepted += 1;
        self.stats.clamped += u64::from(clamped);
        self.stats.rate_limited += u64::from(limited);
        self.last = Some(out);
        Ok(Filtered {
            command: out,
            held: false,
            clamped,
            rate_limited: limited,
        })
    }
}

/// `[watchdog]` in the config: silence handling (see [`Watchdog`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WatchdogConfig {
    /// No fresh action for this long: hold the current position.
    pub hold_after_ms: u64,
    /// No fresh action for this long: disable the motors.
    pub disable_after_ms: u64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            hold_after_ms: 200,
            disable_after_ms: 2000,
        }
    }
}

impl WatchdogConfig {
    /// Checks 0 < `hold_after_ms` < `disable_after_ms`.
    pub fn validate(&self) -> Result<(), String> {
        if self.hold_after_ms == 0 || self.disable_after_ms <= self.hold_after_ms {
            return Err("watchdog: need 0 < hold_after_ms < disable_after_ms".into());
        }
        Ok(())
    }
}

/// What silence calls for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogState {
    /// Fresh actions are arriving.
    Active,
    /// Silent for `hold_after`: keep the arm where it is.
    Hold,
    /// Silent for `disable_after`: disable the motors.
    Disable,
}

/// Tracks the time since the last fresh action. Time is passed in.
#[derive(Debug, Clone)]
pub struct Watchdog {
    hold_after: Duration,
    disable_after: Duration,
    last_fresh: Duration,
}

impl Watchdog {
    /// A watchdog whose silence starts at `now`.
    pub fn new(cfg: &WatchdogConfig, now: Duration) -> Self {
        Self {
            hold_after: Duration::from_millis(cfg.hold_after_ms),
            disable_after: Duration::from_millis(cfg.disable_after_ms),
            last_fresh: now,
        }
    }

    /// A fresh, usable action arrived at `now`.
    pub fn feed(&mut self, now: Duration) {
        self.last_fresh = self.last_fresh.max(now);
    }

    /// Time since the last fresh action (zero if `now` is earlier).
    pub fn silence(&self, now: Duration) -> Duration {
        now.saturating_sub(self.last_fresh)
    }

    /// The state the silence at `now` calls for.
    pub fn tick(&self, now: Duration) -> WatchdogState {
        let s = self.silence(now);
        if s >= self.disable_after {
            WatchdogState::Disable
        } else if s >= self.hold_after {
            WatchdogState::Hold
        } else {
            WatchdogState::Active
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn filter() -> SafetyFilter {
        let mut f = SafetyFilter::new(&SafetyConfig::default());
        f.reset([0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.03]);
        f
    }

    #[test]
    fn refuses_wrong_length_and_uninitialised() {
        let mut f = SafetyFilter::new(&SafetyConfig::default());
        assert_eq!(f.apply(&[0.0; 7]), Err(SafetyError::NotInitialised));
        assert_eq!(
            filter().apply(&[0.0; 6]),
            Err(SafetyError::WrongLength { got: 6, want: 7 })
        );
    }

    #[test]
    fn nonfinite_actions_hold_the_last_safe_command() {
        let mut f = filter();
        let ok = f.apply(&[0.001, 1.0, -1.0, 0.0, 0.0, 0.0, 0.03]).unwrap();
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut a = [0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.03];
            a[3] = bad;
            let r = f.apply(&a).unwrap();
            assert!(r.held);
            assert_eq!(r.command, ok.command);
        }
        assert_eq!(f.stats().nonfinite_held, 3);
        assert_eq!(f.last(), Some(ok.command));
    }

    proptest! {
        #[test]
        fn output_is_always_within_limits_and_one_step(
            actions in proptest::collection::vec(proptest::array::uniform7(-10f32..10.0), 1..50)
        ) {
            let cfg = SafetyConfig::default();
            let mut f = filter();
            let mut prev = f.last().unwrap();
            for a in actions {
                let out = f.apply(&a).unwrap().command;
                for i in 0..7 {
                    let (lo, hi, step) = if i < 6 {
                        (cfg.joint_min_deg[i].to_radians() as f32, cfg.joint_max_deg[i].to_radians() as f32,
                         cfg.max_joint_step_deg.to_radians() as f32)
                    } else {
                        (cfg.gripper_min_m as f32, cfg.gripper_max_m as f32, cfg.max_gripper_step_m as f32)
                    };
                    prop_assert!(lo <= out[i] && out[i] <= hi, "axis {} = {} outside [{}, {}]", i, out[i], lo, hi);
                    prop_assert!((out[i] - prev[i]).abs() <= step * 1.0001, "axis {} jumped {}", i, out[i] - prev[i]);
                }
                prev = out;
            }
        }
    }

    #[test]
    fn watchdog_holds_then_disables() {
        let cfg = WatchdogConfig {
            hold_after_ms: 100,
            disable_after_ms: 1000,
        };
        let ms = Duration::from_millis;
        let mut w = Watchdog::new(&cfg, ms(0));
        assert_eq!(w.tick(ms(99)), WatchdogState::Active);
        assert_eq!(w.tick(ms(100)), WatchdogState::Hold);
        w.feed(ms(150));
        assert_eq!(w.tick(ms(200)), WatchdogState::Active);
        assert_eq!(w.tick(ms(1149)), WatchdogState::Hold);
        assert_eq!(w.tick(ms(1150)), WatchdogState::Disable);
        // Time going backwards (a reset clock) is not silence.
        assert_eq!(w.tick(ms(10)), WatchdogState::Active);
    }

    #[test]
    fn config_rejects_limits_wider_than_the_arm() {
        let mut c = SafetyConfig::default();
        assert!(c.validate().is_ok());
        c.joint_min_deg[1] = -5.0;
        assert!(c.validate().is_err());
        let c = SafetyConfig {
            gripper_max_m: 0.08,
            ..Default::default()
        };
        assert!(c.validate().is_err());
    }
}
