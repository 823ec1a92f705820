//! A simulated Piper on a bus endpoint: what the arm's controller does with
//! the frames we send, and the feedback it streams back, at the real rates.
//!
//! Modelled: joint targets (0x155–0x157) followed by a velocity-capped
//! first-order lag, only in CAN-command mode + MOVE J (0x151 `01 01`), only
//! for enabled motors (0x471), clamped to the SDK joint limits (the
//! angle-limit bit of 0x2A1 is raised for a clamped joint); the gripper
//! (0x159: code bit 0 enables, stroke 0…70 mm); emergency stop (0x150 `01`:
//! motion stops, arm_status = e-stop, motion commands ignored) and resume
//! (`02`: e-stop cleared and — as on the real arm — power cut, so every motor
//! reports disabled); 0x472 limit queries (answers 0x473/0x47C). Not
//! modelled (counted in `TwinStats::unmodelled`): end-pose/MOVE C/MIT control,
//! linkage config, firmware read. Feedback positions for the high-speed
//! frames use 0.001 rad (the real unit is undocumented).
//!
//! Time only moves in [`PiperTwin::advance`]: tests drive it by hand (or via
//! [`TwinClock`]); [`spawn_realtime`] drives it from the wall clock.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::bus::{BusError, CanBus, MemoryBus, MemoryHub};
use super::clock::Clock;
use super::command::{Command, DISABLE_FLAG, ENABLE_FLAG};
use super::feedback::{
    ArmStatus, Feedback, GripperFeedback, HighSpeed, LowSpeed, MotorAngleLimitMaxSpd,
    ARM_STATUS_EMERGENCY_STOP, ARM_STATUS_NORMAL, DRIVER_ENABLED_BIT,
};
use super::kinematics;
use super::limits::{SDK_GRIPPER_MAX_M, SDK_JOINT_MAX_DEG, SDK_JOINT_MIN_DEG};
use super::units::{m_to_gripper_units, GRIPPER_UNITS_PER_M};

/// `[sim]` in the config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TwinConfig {
    /// Joint speed cap at 100 % (0x151 byte 2 scales it).
    pub max_joint_speed_deg_s: f64,
    /// First-order lag of the joint position loop.
    pub time_constant_ms: f64,
    /// Gripper stroke speed cap, m/s.
    pub gripper_speed_m_s: f64,
    /// Status, end pose, joints, gripper, high-speed driver frames.
    pub fast_feedback_hz: f64,
    /// Low-speed driver frames (voltage, temperatures, enable bits).
    pub low_speed_hz: f64,
    /// Integration step.
    pub step_ms: f64,
    /// Joint angles at power-on, deg (within the SDK limits).
    pub initial_joints_deg: [f64; 6],
    /// Gripper stroke at power-on, m (0..=0.07).
    pub initial_gripper_m: f64,
}

impl Default for TwinConfig {
    fn default() -> Self {
        Self {
            max_joint_speed_deg_s: 180.0,
            time_constant_ms: 50.0,
            gripper_speed_m_s: 0.1,
            fast_feedback_hz: 200.0,
            low_speed_hz: 40.0,
            step_ms: 1.0,
            initial_joints_deg: [0.0; 6],
            initial_gripper_m: 0.0,
        }
    }
}

impl TwinConfig {
    /// Checks that rates, times and speeds are positive and the initial pose within the limits.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |k: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("sim: {k} must be > 0"))
            }
        };
        pos("max_joint_speed_deg_s", self.max_joint_speed_deg_s)?;
        pos("time_constant_ms", self.time_constant_ms)?;
        pos("gripper_speed_m_s", self.gripper_speed_m_s)?;
        pos("fast_feedback_hz", self.fast_feedback_hz)?;
        pos("low_speed_hz", self.low_speed_hz)?;
        pos("step_ms", self.step_ms)?;
        for j in 0..6 {
            let q = self.initial_joints_deg[j];
            if !(SDK_JOINT_MIN_DEG[j] <= q && q <= SDK_JOINT_MAX_DEG[j]) {
                return Err(format!(
                    "sim: initial_joints_deg[{j}] = {q} is outside the joint limits"
                ));
            }
        }
        if !(0.0..=SDK_GRIPPER_MAX_M).contains(&self.initial_gripper_m) {
            return Err("sim: initial_gripper_m outside 0..=0.07".into());
        }
        Ok(())
    }
}

/// Counters of a [`PiperTwin`] since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TwinStats {
    /// Frames received.
    pub frames_in: u64,
    /// Feedback frames sent.
    pub frames_out: u64,
    /// Frames that are not commands, or carry an invalid enable flag.
    pub undecodable: u64,
    /// Joint targets for a motor that is not enabled.
    pub ignored_disabled: u64,
    /// Joint and gripper targets during an emergency stop.
    pub ignored_estop: u64,
    /// Joint commands outside CAN-command mode + MOVE J.
    pub ignored_mode: u64,
    /// Commands the simulation does not model (see the module docs).
    pub unmodelled: u64,
}

/// Period of a rate, rounded to whole nanoseconds so that 200 Hz is exactly 5 ms.
fn period(hz: f64) -> Duration {
    Duration::from_nanos((1e9 / hz).round() as u64)
}

/// The simulated arm: reads commands from, and streams feedback onto, its bus
/// endpoint as [`advance`](Self::advance) moves its time on.
pub struct PiperTwin<B: CanBus> {
    bus: B,
    cfg: TwinConfig,
    now: Duration,
    lo: [f64; 6],
    hi: [f64; 6],
    q: [f64; 6],
    vel: [f64; 6],
    target: [f64; 6],
    gripper: f64,
    gripper_target: f64,
    gripper_enabled: bool,
    motor_enabled: [bool; 6],
    ctrl_mode: u8,
    move_mode: u8,
    speed_percent: u8,
    estop: bool,
    /// Bits 8..=13 of err_code: joint target clamped at a limit.
    angle_limit_bits: u16,
    next_fast: Duration,
    next_low: Duration,
    stats: TwinStats,
}

impl<B: CanBus> PiperTwin<B> {
    /// Powered on, motors disabled, standby mode, at `cfg.initial_*`.
    pub fn new(bus: B, cfg: TwinConfig) -> Self {
        let q = cfg.initial_joints_deg.map(f64::to_radians);
        Self {
            bus,
            lo: SDK_JOINT_MIN_DEG.map(f64::to_radians),
            hi: SDK_JOINT_MAX_DEG.map(f64::to_radians),
            q,
            vel: [0.0; 6],
            target: q,
            gripper: cfg.initial_gripper_m,
            gripper_target: cfg.initial_gripper_m,
            gripper_enabled: false,
            motor_enabled: [false; 6],
            ctrl_mode: 0x00,
            move_mode: 0x01,
            speed_percent: 0,
            estop: false,
            angle_limit_bits: 0,
            now: Duration::ZERO,
            next_fast: Duration::ZERO,
            next_low: Duration::ZERO,
            stats: TwinStats::default(),
            cfg,
        }
    }

    /// Simulated time since power-on.
    pub fn now(&self) -> Duration {
        self.now
    }

    /// Current joint angles, rad.
    pub fn joints_rad(&self) -> [f64; 6] {
        self.q
    }

    /// Current joint targets (clamped to the limits), rad.
    pub fn targets_rad(&self) -> [f64; 6] {
        self.target
    }

    /// Current gripper stroke, m.
    pub fn gripper_m(&self) -> f64 {
        self.gripper
    }

    /// Which joint motors (1..=6) are enabled.
    pub fn motor_enabled(&self) -> [bool; 6] {
        self.motor_enabled
    }

    /// Whether the gripper is enabled: bit 0 of the last 0x159 status code,
    /// cleared by a resume.
    pub fn gripper_enabled(&self) -> bool {
        self.gripper_enabled
    }

    /// Whether an emergency stop is in force.
    pub fn is_estopped(&self) -> bool {
        self.estop
    }

    /// The simulation's counters.
    pub fn stats(&self) -> TwinStats {
        self.stats
    }

    /// Runs the simulation for `d`: reads what arrived, integrates, emits
    /// feedback when due.
    pub fn advance(&mut self, d: Duration) -> Result<(), BusError> {
        let end = self.now + d;
        let step = Duration::from_nanos((self.cfg.step_ms * 1e6).round().max(1.0) as u64);
        loop {
            self.read_input()?;
            let next = (self.now + step)
                .min(self.next_fast)
                .min(self.next_low)
                .min(end);
            if next > self.now {
                self.integrate((next - self.now).as_secs_f64());
                self.now = next;
            }
            if self.now >= self.next_fast {
                self.emit_fast()?;
                self.next_fast =
                    due_after(self.next_fast, period(self.cfg.fast_feedback_hz), self.now);
            }
            if self.now >= self.next_low {
                self.emit_low()?;
                self.next_low = due_after(self.next_low, period(self.cfg.low_speed_hz), self.now);
            }
            if self.now >= end {
                return Ok(());
            }
        }
    }

    fn read_input(&mut self) -> Result<(), BusError> {
        while let Some(f) = self.bus.recv_timeout(Duration::ZERO)? {
            self.stats.frames_in += 1;
            match Command::decode(&f) {
                Ok(c) => self.handle(c)?,
                Err(_) => self.stats.undecodable += 1,
            }
        }
        Ok(())
    }

    fn stop_motion(&mut self) {
        self.target = self.q;
        self.vel = [0.0; 6];
        self.gripper_target = self.gripper;
    }

    fn handle(&mut self, c: Command) -> Result<(), BusError> {
        match c {
            Command::MotionCtrl1(m) => match m.emergency_stop {
                0x01 => {
                    self.estop = true;
                    self.stop_motion();
                }
                0x02 => {
                    // Resume cuts power on the real arm ("falls down"): clear
                    // the e-stop and report every motor disabled.
                    self.estop = false;
                    self.motor_enabled = [false; 6];
                    self.gripper_enabled = false;
                    self.stop_motion();
                }
                _ => self.stats.unmodelled += 1,
            },
            Command::MotionCtrl2(m) => {
                self.ctrl_mode = m.ctrl_mode;
                self.move_mode = m.move_mode;
                self.speed_percent = m.move_spd_rate_ctrl.min(100);
            }
            Command::JointCtrl12 { joint_1, joint_2 } => self.joint_targets(0, joint_1, joint_2),
            Command::JointCtrl34 { joint_3, joint_4 } => self.joint_targets(2, joint_3, joint_4),
            Command::JointCtrl56 { joint_5, joint_6 } => self.joint_targets(4, joint_5, joint_6),
            Command::GripperCtrl(g) => {
                self.gripper_enabled = g.status_code & 0x01 != 0;
                if self.estop {
                    self.stats.ignored_estop += 1;
                } else if self.gripper_enabled {
                    self.gripper_target = (f64::from(g.grippers_angle) / GRIPPER_UNITS_PER_M)
                        .clamp(0.0, SDK_GRIPPER_MAX_M);
                } else {
                    self.gripper_target = self.gripper;
                }
            }
            Command::MotorEnable {
                motor_num,
                enable_flag,
            } => {
                let on = match enable_flag {
                    ENABLE_FLAG => true,
                    DISABLE_FLAG => false,
                    _ => {
                        self.stats.undecodable += 1;
                        return Ok(());
                    }
                };
                let motors: Vec<usize> = match motor_num {
                    1..=6 => vec![usize::from(motor_num - 1)],
                    7 | 0xFF => (0..6).collect(),
                    _ => vec![],
                };
                for m in motors {
                    self.motor_enabled[m] = on;
                    // (Re)enabling must not jump to a stale target.
                    self.target[m] = self.q[m];
                    self.vel[m] = 0.0;
                }
            }
            Command::SearchMotorLimits {
                motor_num,
                search_content,
            } => {
                let motors: Vec<u8> = if motor_num == 7 {
                    (1..=6).collect()
                } else {
                    vec![motor_num]
                };
                for m in motors.into_iter().filter(|m| (1..=6).contains(m)) {
                    let j = usize::from(m - 1);
                    let fb = if search_content == 1 {
                        Feedback::MotorAngleLimitMaxSpd(MotorAngleLimitMaxSpd {
                            motor_num: m,
                            max_angle_limit: (SDK_JOINT_MAX_DEG[j] * 10.0) as i16,
                            min_angle_limit: (SDK_JOINT_MIN_DEG[j] * 10.0) as i16,
                            max_joint_spd: (self.cfg.max_joint_speed_deg_s.to_radians() * 1000.0)
                                as u16,
                        })
                    } else {
                        Feedback::MotorMaxAccLimit {
                            joint_motor_num: m,
                            max_joint_acc: 500,
                        }
                    };
                    self.send(fb)?;
                }
            }
            Command::EndPoseXY { .. }
            | Command::EndPoseZRX { .. }
            | Command::EndPoseRYRZ { .. }
            | Command::MoveCPoint { .. }
            | Command::JointMit(_)
            | Command::MasterSlaveConfig(_)
            | Command::FirmwareRequest => self.stats.unmodelled += 1,
        }
        Ok(())
    }

    fn joint_targets(&mut self, first: usize, a: i32, b: i32) {
        if self.estop {
            self.stats.ignored_estop += 1;
            return;
        }
        if self.ctrl_mode != 0x01 || self.move_mode != 0x01 {
            self.stats.ignored_mode += 1;
            return;
        }
        for (j, units) in [(first, a), (first + 1, b)] {
            if !self.motor_enabled[j] {
                self.stats.ignored_disabled += 1;
                continue;
            }
            let want = (f64::from(units) / 1000.0).to_radians();
            let got = want.clamp(self.lo[j], self.hi[j]);
            let bit = 1u16 << (8 + j);
            if got == want {
                self.angle_limit_bits &= !bit;
            } else {
                self.angle_limit_bits |= bit;
            }
            self.target[j] = got;
        }
    }

    fn integrate(&mut self, dt: f64) {
        let tau = self.cfg.time_constant_ms / 1000.0;
        let alpha = 1.0 - (-dt / tau).exp();
        let vmax =
            self.cfg.max_joint_speed_deg_s.to_radians() * f64::from(self.speed_percent) / 100.0;
        for j in 0..6 {
            if self.motor_enabled[j] && !self.estop {
                let dq = ((self.target[j] - self.q[j]) * alpha).clamp(-vmax * dt, vmax * dt);
                self.q[j] = (self.q[j] + dq).clamp(self.lo[j], self.hi[j]);
                self.vel[j] = if dt > 0.0 { dq / dt } else { 0.0 };
            } else {
                self.vel[j] = 0.0;
            }
        }
        if self.gripper_enabled && !self.estop {
            let max = self.cfg.gripper_speed_m_s * dt;
            self.gripper += (self.gripper_target - self.gripper).clamp(-max, max);
        }
    }

    fn moving(&self) -> bool {
        (0..6).any(|j| self.motor_enabled[j] && (self.target[j] - self.q[j]).abs() > 1e-4)
    }

    fn send(&mut self, fb: Feedback) -> Result<(), BusError> {
        self.stats.frames_out += 1;
        self.bus.send(&fb.encode())
    }

    fn emit_fast(&mut self) -> Result<(), BusError> {
        let status = ArmStatus {
            ctrl_mode: self.ctrl_mode,
            arm_status: if self.estop {
                ARM_STATUS_EMERGENCY_STOP
            } else {
                ARM_STATUS_NORMAL
            },
            mode_feed: self.move_mode,
            teach_status: 0,
            motion_status: u8::from(self.moving()),
            trajectory_num: 0,
            err_code: self.angle_limit_bits,
        };
        let p = kinematics::forward(&self.q).map(|v| (v * 1000.0).round() as i32);
        let j = self.q.map(|r| (r.to_degrees() * 1000.0).round() as i32);
        let mut frames = vec![
            Feedback::Status(status),
            Feedback::EndPoseXY {
                x_axis: p[0],
                y_axis: p[1],
            },
            Feedback::EndPoseZRX {
                z_axis: p[2],
                rx_axis: p[3],
            },
            Feedback::EndPoseRYRZ {
                ry_axis: p[4],
                rz_axis: p[5],
            },
            Feedback::Joint12 {
                joint_1: j[0],
                joint_2: j[1],
            },
            Feedback::Joint34 {
                joint_3: j[2],
                joint_4: j[3],
            },
            Feedback::Joint56 {
                joint_5: j[4],
                joint_6: j[5],
            },
            Feedback::Gripper(GripperFeedback {
                grippers_angle: m_to_gripper_units(self.gripper),
                grippers_effort: 0,
                status_code: if self.gripper_enabled {
                    DRIVER_ENABLED_BIT
                } else {
                    0
                },
            }),
        ];
        for m in 0..6 {
            frames.push(Feedback::HighSpeed(HighSpeed {
                motor: m as u8 + 1,
                motor_speed: (self.vel[m] * 1000.0).round() as i16,
                current: 0,
                pos: (self.q[m] * 1000.0).round() as i32,
            }));
        }
        frames.into_iter().try_for_each(|f| self.send(f))
    }

    fn emit_low(&mut self) -> Result<(), BusError> {
        for m in 0..6 {
            let fb = Feedback::LowSpeed(LowSpeed {
                motor: m as u8 + 1,
                vol: 240,
                foc_temp: 30,
                motor_temp: 28,
                foc_status_code: if self.motor_enabled[m] {
                    DRIVER_ENABLED_BIT
                } else {
                    0
                },
                bus_current: 0,
            });
            self.send(fb)?;
        }
        Ok(())
    }

    /// For tests that need to inject a frame "from the arm" into its own bus.
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }
}

/// Next deadline of a periodic emitter; skips missed periods instead of bursting.
fn due_after(prev: Duration, period: Duration, now: Duration) -> Duration {
    let next = prev + period;
    if next > now {
        next
    } else {
        now + period
    }
}

/// A simulated arm shared between a clock and the test that inspects it.
pub type SharedTwin = Arc<Mutex<PiperTwin<MemoryBus>>>;

fn lock(s: &SharedTwin) -> MutexGuard<'_, PiperTwin<MemoryBus>> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// A simulated arm on a fresh in-process bus, and the endpoint to talk to it.
pub fn twin_on_new_bus(cfg: TwinConfig) -> (SharedTwin, MemoryBus) {
    let hub = MemoryHub::new();
    let sim = PiperTwin::new(hub.endpoint(), cfg);
    (Arc::new(Mutex::new(sim)), hub.endpoint())
}

/// Deterministic time for tests: `sleep(d)` advances every simulated arm by
/// `d`; `now()` is simulated time. Clones share the same arms.
#[derive(Clone)]
pub struct TwinClock {
    sims: Vec<SharedTwin>,
}

impl TwinClock {
    /// `sims` must not be empty; they are advanced together.
    pub fn new(sims: Vec<SharedTwin>) -> Self {
        assert!(
            !sims.is_empty(),
            "TwinClock needs at least one simulated arm"
        );
        Self { sims }
    }

    /// Locks the `i`-th simulated arm for inspection.
    pub fn sim(&self, i: usize) -> MutexGuard<'_, PiperTwin<MemoryBus>> {
        lock(&self.sims[i])
    }
}

impl Clock for TwinClock {
    fn now(&self) -> Duration {
        lock(&self.sims[0]).now()
    }

    fn sleep(&mut self, d: Duration) {
        for s in &self.sims {
            // An in-process bus never fails to send; nothing to report here.
            let _ = lock(s).advance(d);
        }
    }
}

/// A simulated arm running against the wall clock on its own thread
/// (`fibvla-piper sim`, `--sim` bridges). Stops when dropped.
pub struct TwinThread {
    sim: SharedTwin,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl TwinThread {
    /// Locks the simulated arm for inspection (the thread waits meanwhile).
    pub fn sim(&self) -> MutexGuard<'_, PiperTwin<MemoryBus>> {
        lock(&self.sim)
    }
}

impl Drop for TwinThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Starts `sim` in real time; it advances by the elapsed wall time every millisecond.
pub fn spawn_realtime(sim: SharedTwin) -> TwinThread {
    let stop = Arc::new(AtomicBool::new(false));
    let (s, flag) = (sim.clone(), stop.clone());
    let handle = std::thread::spawn(move || {
        let mut last = Instant::now();
        while !flag.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(1));
            let now = Instant::now();
            if lock(&s).advance(now - last).is_err() {
                break;
            }
            last = now;
        }
    });
    TwinThread {
        sim,
        stop,
        handle: Some(handle),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::command::{GripperCtrl, MotionCtrl1, MotionCtrl2};
    use crate::units::rad_to_joint_units;

    const MS: Duration = Duration::from_millis(1);

    struct Rig {
        sim: SharedTwin,
        host: MemoryBus,
    }

    impl Rig {
        fn new() -> Self {
            let (sim, host) = twin_on_new_bus(TwinConfig::default());
            Self { sim, host }
        }
        fn send(&mut self, c: Command) {
            self.host.send(&c.encode()).unwrap();
        }
        fn run(&mut self, d: Duration) {
            lock(&self.sim).advance(d).unwrap();
        }
        fn drain(&mut self) -> Vec<Feedback> {
            let mut v = vec![];
            while let Some(f) = self.host.recv_timeout(Duration::ZERO).unwrap() {
                v.push(Feedback::decode(&f).unwrap());
            }
            v
        }
        fn enable_and_move(&mut self, joints_rad: [f64; 6]) {
            self.send(Command::enable(7));
            self.send(Command::MotionCtrl2(MotionCtrl2::can_joint(100)));
            for c in Command::joint_ctrl(joints_rad.map(rad_to_joint_units)) {
                self.send(c);
            }
        }
    }

    #[test]
    fn feedback_rates_match_the_config() {
        let mut r = Rig::new();
        r.run(Duration::from_secs(1));
        let fb = r.drain();
        let count = |f: &dyn Fn(&Feedback) -> bool| fb.iter().filter(|x| f(x)).count();
        // t = 0 … 1 s inclusive of both ends: 201 fast frames, 41 low-speed frames.
        assert_eq!(count(&|x| matches!(x, Feedback::Status(_))), 201);
        assert_eq!(count(&|x| matches!(x, Feedback::Joint34 { .. })), 201);
        assert_eq!(
            count(&|x| matches!(x, Feedback::HighSpeed(h) if h.motor == 6)),
            201
        );
        assert_eq!(
            count(&|x| matches!(x, Feedback::LowSpeed(l) if l.motor == 1)),
            41
        );
    }

    #[test]
    fn follows_joint_commands_only_when_enabled_in_can_joint_mode() {
        let mut r = Rig::new();
        let goal = [0.3, 0.5, -0.4, 0.2, -0.1, 0.6];
        // Disabled: ignored.
        r.send(Command::MotionCtrl2(MotionCtrl2::can_joint(100)));
        for c in Command::joint_ctrl(goal.map(rad_to_joint_units)) {
            r.send(c);
        }
        r.run(Duration::from_millis(500));
        assert_eq!(lock(&r.sim).joints_rad(), [0.0; 6]);
        assert_eq!(lock(&r.sim).stats().ignored_disabled, 6);
        // Enabled: converges.
        r.enable_and_move(goal);
        r.run(Duration::from_secs(2));
        let q = lock(&r.sim).joints_rad();
        for j in 0..6 {
            assert!(
                (q[j] - goal[j]).abs() < 1e-3,
                "joint {j}: {} vs {}",
                q[j],
                goal[j]
            );
        }
        // The joint feedback reports it.
        r.drain();
        r.run(5 * MS);
        let fb = r.drain();
        assert!(fb.iter().any(
            |f| matches!(f, Feedback::Joint12 { joint_1, .. } if (joint_1 - 17189).abs() <= 60)
        ));
    }

    #[test]
    fn joint_speed_is_capped_by_the_speed_percent() {
        let mut r = Rig::new();
        r.send(Command::enable(7));
        r.send(Command::MotionCtrl2(MotionCtrl2::can_joint(10)));
        for c in Command::joint_ctrl([rad_to_joint_units(1.0), 0, 0, 0, 0, 0]) {
            r.send(c);
        }
        r.run(Duration::from_millis(100));
        // 10 % of 180 °/s for 0.1 s = 1.8 ° = 0.0314 rad at most.
        let q1 = lock(&r.sim).joints_rad()[0];
        assert!(q1 > 0.0 && q1 <= 0.0315, "{q1}");
    }

    #[test]
    fn targets_are_clamped_and_flagged() {
        let mut r = Rig::new();
        r.enable_and_move([0.0, 0.0, 0.5, 0.0, 0.0, 0.0]); // J3 must be <= 0
        r.run(Duration::from_millis(300));
        assert_eq!(lock(&r.sim).targets_rad()[2], 0.0);
        let fb = r.drain();
        let st = fb
            .iter()
            .rev()
            .find_map(|f| {
                if let Feedback::Status(s) = f {
                    Some(*s)
                } else {
                    None
                }
            })
            .unwrap();
        assert!(st.joint_angle_limit(3) && !st.joint_angle_limit(1));
    }

    #[test]
    fn emergency_stop_freezes_and_resume_cuts_power() {
        let mut r = Rig::new();
        r.enable_and_move([1.0, 1.0, -1.0, 0.0, 0.0, 0.0]);
        r.run(Duration::from_millis(50));
        r.send(Command::MotionCtrl1(MotionCtrl1 {
            emergency_stop: 1,
            ..Default::default()
        }));
        r.run(MS);
        let frozen = lock(&r.sim).joints_rad();
        // Commands during the e-stop are ignored, the arm does not move.
        r.enable_and_move([0.0, 0.5, -0.5, 0.0, 0.0, 0.0]);
        r.run(Duration::from_millis(300));
        assert_eq!(lock(&r.sim).joints_rad(), frozen);
        assert!(lock(&r.sim).stats().ignored_estop >= 3);
        let fb = r.drain();
        assert!(fb
            .iter()
            .any(|f| matches!(f, Feedback::Status(s) if s.is_emergency_stop())));
        r.send(Command::MotionCtrl1(MotionCtrl1 {
            emergency_stop: 2,
            ..Default::default()
        }));
        r.run(Duration::from_millis(30));
        assert!(!lock(&r.sim).is_estopped());
        assert_eq!(lock(&r.sim).motor_enabled(), [false; 6]);
        let fb = r.drain();
        let last_low = fb
            .iter()
            .rev()
            .find_map(|f| {
                if let Feedback::LowSpeed(l) = f {
                    Some(*l)
                } else {
                    None
                }
            })
            .unwrap();
        assert!(!last_low.enabled());
    }

    #[test]
    fn gripper_follows_when_enabled() {
        let mut r = Rig::new();
        let g = |angle, code| {
            Command::GripperCtrl(GripperCtrl {
                grippers_angle: angle,
                grippers_effort: 1000,
                status_code: code,
                set_zero: 0,
            })
        };
        r.send(g(50_000, 0x00));
        r.run(Duration::from_millis(500));
        assert_eq!(lock(&r.sim).gripper_m(), 0.0);
        r.send(g(90_000, 0x01)); // beyond 70 mm: clamped
        r.run(Duration::from_secs(1));
        assert!((lock(&r.sim).gripper_m() - 0.07).abs() < 1e-9);
        assert!(lock(&r.sim).gripper_enabled());
    }

    #[test]
    fn answers_limit_queries() {
        let mut r = Rig::new();
        r.send(Command::SearchMotorLimits {
            motor_num: 2,
            search_content: 1,
        });
        r.run(MS);
        let fb = r.drain();
        assert!(fb
            .iter()
            .any(|f| matches!(f, Feedback::MotorAngleLimitMaxSpd(a)
            if a.motor_num == 2 && a.max_angle_limit == 1800 && a.min_angle_limit == 0)));
    }
}
