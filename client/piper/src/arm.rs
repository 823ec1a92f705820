//! The arm as the policy bridge sees it: enable, read a 7-d state (six joints
//! in rad + gripper in m), send safety-filtered joint+gripper commands the
//! SDK way, react to silence, shut down cleanly.
//!
//! The bridge loop, at `control_hz`:
//! ```text
//! arm.enable()?;
//! loop {
//!     let state = arm.state()?;            // after tick()/poll()
//!     if let Some(action) = next_action { arm.command(&action)?; }
//!     match arm.tick()? { WatchdogState::Disable => break, _ => {} }
//!     clock.sleep(period);
//! }
//! arm.shutdown()?;
//! ```

use std::time::Duration;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::bus::{BusConfig, BusError, CanBus};
use super::clock::Clock;
use super::command::{Command, GripperCtrl, MotionCtrl2, ALL_MOTORS};
use super::feedback::{ArmStatus, Feedback, GripperFeedback, HighSpeed, LowSpeed};
use super::limits::ARM_DOF;
use super::safety::{
    Filtered, SafetyConfig, SafetyError, SafetyFilter, SafetyStats, Watchdog, WatchdogConfig,
    WatchdogState,
};
use super::units::{
    gripper_units_to_m, joint_units_to_rad, m_to_gripper_units, rad_to_joint_units,
};

/// One `[[arm]]` in the config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// Unique name; it labels logs, errors and reports.
    pub name: String,
    /// The CAN bus the arm is on.
    pub bus: BusConfig,
    /// 0x151 byte 2, percent of the arm's maximum joint speed.
    #[serde(default = "default_speed")]
    pub speed_percent: u8,
    /// Gripper effort sent with every 0x159, 0.001 N·m (1000 = 1 N·m, as the demos).
    #[serde(default = "default_gripper_effort")]
    pub gripper_effort: u16,
    /// How long `Arm::enable`/`disable` retry before giving up.
    #[serde(default = "default_enable_timeout_ms")]
    pub enable_timeout_ms: u64,
    /// Period of the `EnableArm(7)` / `DisableArm(7)` retries.
    #[serde(default = "default_enable_retry_ms")]
    pub enable_retry_ms: u64,
}

fn default_speed() -> u8 {
    100
}
fn default_gripper_effort() -> u16 {
    1000
}
fn default_enable_timeout_ms() -> u64 {
    5000
}
fn default_enable_retry_ms() -> u64 {
    10
}

impl ArmConfig {
    /// An arm on `bus` with every optional field at its default.
    pub fn new(name: &str, bus: BusConfig) -> Self {
        Self {
            name: name.to_string(),
            bus,
            speed_percent: default_speed(),
            gripper_effort: default_gripper_effort(),
            enable_timeout_ms: default_enable_timeout_ms(),
            enable_retry_ms: default_enable_retry_ms(),
        }
    }

    /// This arm's own bounds; names across arms are the config's to check.
    pub fn validate(&self) -> Result<(), String> {
        let name = &self.name;
        if self.speed_percent > 100 {
            return Err(format!(
                "arm {name}: speed_percent = {} > 100",
                self.speed_percent
            ));
        }
        if self.gripper_effort > 5000 {
            return Err(format!(
                "arm {name}: gripper_effort = {} > 5000",
                self.gripper_effort
            ));
        }
        if self.enable_retry_ms == 0 || self.enable_timeout_ms < self.enable_retry_ms {
            return Err(format!(
                "arm {name}: need 0 < enable_retry_ms <= enable_timeout_ms"
            ));
        }
        Ok(())
    }
}

/// Why an [`Arm`] operation failed; every variant names the arm.
#[derive(Debug, Error)]
pub enum ArmError {
    /// The bus failed to send or receive.
    #[error("arm {arm}")]
    Bus {
        /// The arm's name.
        arm: String,
        /// The bus error.
        #[source]
        source: BusError,
    },
    /// The safety filter refused the action.
    #[error("arm {arm}")]
    Safety {
        /// The arm's name.
        arm: String,
        /// The filter's refusal.
        #[source]
        source: SafetyError,
    },
    #[error("arm {arm}: drivers not all enabled after {after:?} (enabled: {enabled:?})")]
    /// `EnableArm` retried for `enable_timeout_ms` without all six drivers enabled
    /// (or without a known state).
    EnableTimeout {
        /// The arm's name.
        arm: String,
        /// Time spent retrying.
        after: Duration,
        /// Which drivers (joint 1..=6) reported enabled at the end.
        enabled: [bool; 6],
    },
    #[error(
        "arm {arm}: drivers still enabled after {after:?} of DisableArm (enabled: {enabled:?})"
    )]
    /// `DisableArm` retried for `enable_timeout_ms` with some driver still enabled.
    DisableTimeout {
        /// The arm's name.
        arm: String,
        /// Time spent retrying.
        after: Duration,
        /// Which drivers (joint 1..=6) still reported enabled.
        enabled: [bool; 6],
    },
    #[error("arm {arm}: no {missing} feedback received yet")]
    /// The state needs feedback that has not arrived yet.
    NoFeedback {
        /// The arm's name.
        arm: String,
        /// Which feedback frames are missing.
        missing: &'static str,
    },
    #[error("arm {arm}: not enabled")]
    /// A command was given before [`Arm::enable`] succeeded (or after a disable).
    NotEnabled {
        /// The arm's name.
        arm: String,
    },
    #[error("arm {arm}: the arm reports an emergency stop; commands are not sent")]
    /// The arm's status reports an emergency stop.
    EmergencyStop {
        /// The arm's name.
        arm: String,
    },
}

/// The latest value of every feedback frame.
#[derive(Debug, Clone, Default)]
pub struct FeedbackState {
    /// Joint angles 1..=6 (0x2A5..=0x2A7), 0.001 °.
    pub joints: [Option<i32>; 6],
    /// End pose (0x2A2..=0x2A4), 0.001 mm / 0.001 °: X, Y, Z, RX, RY, RZ.
    pub end_pose: [Option<i32>; 6],
    /// Latest 0x2A8.
    pub gripper: Option<GripperFeedback>,
    /// Latest 0x2A1.
    pub status: Option<ArmStatus>,
    /// Latest 0x251..=0x256, by motor.
    pub high_speed: [Option<HighSpeed>; 6],
    /// Latest 0x261..=0x266, by motor.
    pub low_speed: [Option<LowSpeed>; 6],
    /// Clock time of the last decoded frame.
    pub last_frame_at: Option<Duration>,
}

impl FeedbackState {
    fn apply(&mut self, fb: Feedback) {
        match fb {
            Feedback::Status(s) => self.status = Some(s),
            Feedback::EndPoseXY { x_axis, y_axis } => {
                self.end_pose[..2].copy_from_slice(&[Some(x_axis), Some(y_axis)])
            }
            Feedback::EndPoseZRX { z_axis, rx_axis } => {
                self.end_pose[2..4].copy_from_slice(&[Some(z_axis), Some(rx_axis)])
            }
            Feedback::EndPoseRYRZ { ry_axis, rz_axis } => {
                self.end_pose[4..].copy_from_slice(&[Some(ry_axis), Some(rz_axis)])
            }
            Feedback::Joint12 { joint_1, joint_2 } => {
                self.joints[..2].copy_from_slice(&[Some(joint_1), Some(joint_2)])
            }
            Feedback::Joint34 { joint_3, joint_4 } => {
                self.joints[2..4].copy_from_slice(&[Some(joint_3), Some(joint_4)])
            }
            Feedback::Joint56 { joint_5, joint_6 } => {
                self.joints[4..].copy_from_slice(&[Some(joint_5), Some(joint_6)])
            }
            Feedback::Gripper(g) => self.gripper = Some(g),
            Feedback::HighSpeed(h) => {
                self.high_speed[usize::from(h.motor.clamp(1, 6) - 1)] = Some(h)
            }
            Feedback::LowSpeed(l) => self.low_speed[usize::from(l.motor.clamp(1, 6) - 1)] = Some(l),
            // Answers to queries and a leader arm's frames are not part of the state.
            _ => {}
        }
    }

    /// `GetArmEnableStatus()`: bit 6 of each driver's low-speed status.
    pub fn driver_enabled(&self) -> [bool; 6] {
        self.low_speed.map(|l| l.is_some_and(|l| l.enabled()))
    }

    /// True once every driver has reported, and none reports enabled.
    pub fn all_drivers_disabled(&self) -> bool {
        self.low_speed
            .iter()
            .all(|l| l.is_some_and(|l| !l.enabled()))
    }
}

/// Counters of one [`Arm`] since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ArmStats {
    /// Frames received.
    pub frames_in: u64,
    /// Frames of other ids/devices on the bus, or malformed ones.
    pub undecodable: u64,
    /// Targets sent (MotionCtrl_2 + JointCtrl + GripperCtrl), holds included.
    pub commands_sent: u64,
    /// Cycles in which the watchdog held the position.
    pub holds_sent: u64,
}

/// Upper bound on frames drained per `poll`, so a flooded bus cannot stall the loop.
const MAX_FRAMES_PER_POLL: usize = 10_000;

/// One Piper arm on a bus: its feedback state, safety filter and watchdog.
/// See the module docs for the control cycle.
pub struct Arm<B: CanBus, C: Clock> {
    name: String,
    bus: B,
    clock: C,
    cfg: ArmConfig,
    fb: FeedbackState,
    filter: SafetyFilter,
    watchdog_cfg: WatchdogConfig,
    watchdog: Watchdog,
    enabled: bool,
    /// An `EnableArm` went out since the last confirmed disable: some
    /// drivers may hold torque even if `enable` never completed.
    enable_sent: bool,
    hold: Option<[f32; ARM_DOF]>,
    /// `request_hold`: hold the measured pose at the next `tick`.
    hold_requested: bool,
    stats: ArmStats,
}

impl<B: CanBus, C: Clock> Arm<B, C> {
    /// A disabled arm on `bus`; nothing is sent until [`enable`](Self::enable).
    pub fn new(
        bus: B,
        clock: C,
        cfg: &ArmConfig,
        safety: &SafetyConfig,
        watchdog: &WatchdogConfig,
    ) -> Self {
        let now = clock.now();
        Self {
            name: cfg.name.clone(),
            bus,
            clock,
            cfg: cfg.clone(),
            fb: FeedbackState::default(),
            filter: SafetyFilter::new(safety),
            watchdog_cfg: *watchdog,
            watchdog: Watchdog::new(watchdog, now),
            enabled: false,
            enable_sent: false,
            hold: None,
            hold_requested: false,
            stats: ArmStats::default(),
        }
    }

    /// The configured name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The clock the arm times itself by.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// The clock, mutably (tests advance a simulated one).
    pub fn clock_mut(&mut self) -> &mut C {
        &mut self.clock
    }

    /// The latest feedback, as of the last poll.
    pub fn feedback(&self) -> &FeedbackState {
        &self.fb
    }

    /// Whether `enable` succeeded and no disable has happened since.
    pub fn is_enabled(&self) -> bool {
        self.enabled
    }

    /// Whether a `DisableArm` is owed: the arm is enabled, or an enable was
    /// attempted and no disable has been confirmed since.
    pub fn needs_disable(&self) -> bool {
        self.enabled || self.enable_sent
    }

    /// The arm's counters.
    pub fn stats(&self) -> ArmStats {
        self.stats
    }

    /// The safety filter's counters.
    pub fn safety_stats(&self) -> SafetyStats {
        self.filter.stats()
    }

    /// The last command that went through the filter (what the arm is tracking).
    pub fn last_command(&self) -> Option<[f32; ARM_DOF]> {
        self.filter.last()
    }

    fn bus_err(&self, source: BusError) -> ArmError {
        ArmError::Bus {
            arm: self.name.clone(),
            source,
        }
    }

    fn send(&mut self, c: Command) -> Result<(), ArmError> {
        let f = c.encode();
        self.bus.send(&f).map_err(|e| self.bus_err(e))
    }

    /// Reads everything that has arrived into the feedback state (at most
    /// 10 000 frames); returns the number of frames read.
    pub fn poll(&mut self) -> Result<usize, ArmError> {
        let mut n = 0;
        while n < MAX_FRAMES_PER_POLL {
            let Some(f) = self
                .bus
                .recv_timeout(Duration::ZERO)
                .map_err(|e| self.bus_err(e))?
            else {
                break;
            };
            n += 1;
            self.stats.frames_in += 1;
            match Feedback::decode(&f) {
                Ok(fb) => {
                    self.fb.apply(fb);
                    self.fb.last_frame_at = Some(self.clock.now());
                }
                Err(_) => self.stats.undecodable += 1,
            }
        }
        Ok(n)
    }

    /// Time since the last decodable frame; `None` before the first. The arm
    /// streams at ~200 Hz, so anything beyond a few tens of ms means the
    /// state is stale (cable, adapter, power).
    pub fn feedback_age(&self) -> Option<Duration> {
        self.fb
            .last_frame_at
            .map(|t| self.clock.now().saturating_sub(t))
    }

    /// Six joints (rad) and the gripper stroke (m), from the latest feedback.
    pub fn state(&self) -> Result<[f32; ARM_DOF], ArmError> {
        let missing = |what| ArmError::NoFeedback {
            arm: self.name.clone(),
            missing: what,
        };
        let mut s = [0f32; ARM_DOF];
        for (j, v) in self.fb.joints.iter().enumerate() {
            s[j] = joint_units_to_rad(v.ok_or_else(|| missing("joint (0x2A5-0x2A7)"))?) as f32;
        }
        s[6] = gripper_units_to_m(
            self.fb
                .gripper
                .ok_or_else(|| missing("gripper (0x2A8)"))?
                .grippers_angle,
        ) as f32;
        Ok(s)
    }

    /// `EnableArm(7)` until all six drivers report enabled and the state is
    /// known, then arms the safety filter at the measured pose.
    pub fn enable(&mut self) -> Result<(), ArmError> {
        self.enable_until(&|| false).map(|_| ())
    }

    /// [`enable`](Self::enable), giving up when `stop()` turns true between
    /// two retries: `Ok(false)`, and the caller owes a `disable` (some
    /// drivers may already be enabled; see [`needs_disable`](Self::needs_disable)).
    pub fn enable_until(&mut self, stop: &dyn Fn() -> bool) -> Result<bool, ArmError> {
        let start = self.clock.now();
        let timeout = Duration::from_millis(self.cfg.enable_timeout_ms);
        let retry = Duration::from_millis(self.cfg.enable_retry_ms);
        loop {
            if stop() {
                return Ok(false);
            }
            self.enable_sent = true;
            self.send(Command::enable(ALL_MOTORS))?;
            self.clock.sleep(retry);
            self.poll()?;
            if self.fb.driver_enabled() == [true; 6] {
                if let Ok(s) = self.state() {
                    self.filter.reset(s);
                    self.watchdog = Watchdog::new(&self.watchdog_cfg, self.clock.now());
                    self.enabled = true;
                    self.hold = None;
                    tracing::info!(arm = %self.name, "enabled");
                    return Ok(true);
                }
            }
            let after = self.clock.now().saturating_sub(start);
            if after >= timeout {
                return Err(ArmError::EnableTimeout {
                    arm: self.name.clone(),
                    after,
                    enabled: self.fb.driver_enabled(),
                });
            }
        }
    }

    /// Restarts the safety filter at the measured pose and returns it: the
    /// target for a deliberate hold (commanded, so the watchdog is fed).
    pub fn hold_here(&mut self) -> Result<[f32; ARM_DOF], ArmError> {
        self.poll()?;
        let here = self.state()?;
        self.filter.reset(here);
        Ok(self.filter.last().unwrap_or(here))
    }

    /// Holds the measured pose at the next `tick` instead of the last target,
    /// without feeding the watchdog: for a cycle whose action is not executed.
    pub fn request_hold(&mut self) {
        self.hold_requested = true;
    }

    /// The SDK demos' cycle: `MotionCtrl_2(0x01, 0x01, speed, 0x00)`, `JointCtrl`,
    /// `GripperCtrl(stroke, effort, 0x01, 0)`.
    fn send_target(&mut self, t: &[f32; ARM_DOF]) -> Result<(), ArmError> {
        let joints: [i32; 6] = std::array::from_fn(|j| rad_to_joint_units(f64::from(t[j])));
        self.send(Command::MotionCtrl2(MotionCtrl2::can_joint(
            self.cfg.speed_percent,
        )))?;
        for c in Command::joint_ctrl(joints) {
            self.send(c)?;
        }
        self.send(Command::GripperCtrl(GripperCtrl {
            grippers_angle: m_to_gripper_units(f64::from(t[6])),
            grippers_effort: self.cfg.gripper_effort,
            status_code: 0x01,
            set_zero: 0x00,
        }))?;
        self.stats.commands_sent += 1;
        Ok(())
    }

    /// Sends one action (6 joints rad + gripper m) through the safety filter.
    /// A non-finite action is not sent: the last safe command is repeated and
    /// the watchdog is *not* fed, so a policy emitting NaN ends up disabled.
    pub fn command(&mut self, action: &[f32]) -> Result<Filtered, ArmError> {
        if !self.enabled {
            return Err(ArmError::NotEnabled {
                arm: self.name.clone(),
            });
        }
        if self.fb.status.is_some_and(|s| s.is_emergency_stop()) {
            return Err(ArmError::EmergencyStop {
                arm: self.name.clone(),
            });
        }
        let out = self
            .filter
            .apply(action)
            .map_err(|source| ArmError::Safety {
                arm: self.name.clone(),
                source,
            })?;
        if !out.held {
            self.watchdog.feed(self.clock.now());
            self.hold = None;
        }
        self.send_target(&out.command)?;
        Ok(out)
    }

    /// Call once per control cycle: reads feedback and applies the watchdog —
    /// holds the measured pose after `hold_after_ms` of silence, disables
    /// after `disable_after_ms`.
    pub fn tick(&mut self) -> Result<WatchdogState, ArmError> {
        self.poll()?;
        if !self.enabled {
            return Ok(WatchdogState::Disable);
        }
        let state = self.watchdog.tick(self.clock.now());
        let requested = std::mem::take(&mut self.hold_requested);
        match state {
            WatchdogState::Active if !requested => {}
            WatchdogState::Active | WatchdogState::Hold => {
                let target = match self.hold {
                    Some(t) => t,
                    None => {
                        // Hold where the arm *is*, not where it was heading.
                        let here = self.state()?;
                        self.filter.reset(here);
                        let t = self.filter.last().unwrap_or(here);
                        self.hold = Some(t);
                        tracing::warn!(arm = %self.name, "no fresh action: holding position");
                        t
                    }
                };
                self.send_target(&target)?;
                self.stats.holds_sent += 1;
            }
            WatchdogState::Disable => {
                tracing::warn!(arm = %self.name, "no fresh action: disabling");
                self.disable()?;
            }
        }
        Ok(state)
    }

    /// `DisableArm(7)` until every driver reports disabled.
    pub fn disable(&mut self) -> Result<(), ArmError> {
        let start = self.clock.now();
        let timeout = Duration::from_millis(self.cfg.enable_timeout_ms);
        let retry = Duration::from_millis(self.cfg.enable_retry_ms);
        self.enabled = false;
        self.hold = None;
        loop {
            self.send(Command::disable(ALL_MOTORS))?;
            self.clock.sleep(retry);
            self.poll()?;
            if self.fb.all_drivers_disabled() {
                self.enable_sent = false;
                tracing::info!(arm = %self.name, "disabled");
                return Ok(());
            }
            let after = self.clock.now().saturating_sub(start);
            if after >= timeout {
                return Err(ArmError::DisableTimeout {
                    arm: self.name.clone(),
                    after,
                    enabled: self.fb.driver_enabled(),
                });
            }
        }
    }

    /// Stops motion (commands the measured pose for `settle`), then disables.
    /// Note: a disabled Piper holds no torque — park it in a safe pose first.
    pub fn shutdown(&mut self, settle: Duration) -> Result<(), ArmError> {
        if self.enabled {
            self.poll()?;
            if let Ok(here) = self.state() {
                self.filter.reset(here);
                let t = self.filter.last().unwrap_or(here);
                let start = self.clock.now();
                let period = Duration::from_millis(self.cfg.enable_retry_ms);
                while self.clock.now().saturating_sub(start) < settle {
                    self.send_target(&t)?;
                    self.clock.sleep(period);
                    self.poll()?;
                }
            }
        }
        self.disable()
    }
}
