//! The bridge loop against simulated arms on in-process buses, in lock-step
//! simulated time, with a scripted policy in place of the server. Every bus
//! is audited (`AuditBus`): each test also checks that nothing sent left the
//! limits or moved more than one step. All thresholds are simulated time or
//! counts, never wall time.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use fibvla_proto::v1 as pb;

use super::arm::{Arm, ArmConfig};
use super::audit::{AuditBus, AuditHandle, AuditReport};
use super::bridge::{check_policy, open_request, Bridge, BridgeError, EndReason, Pacing};
use super::bus::{BusConfig, BusError, CanBus, MemoryBus, MemoryHub};
use super::camera::{open_cameras, CameraConfig, ImageEncoding};
use super::clock::Clock;
use super::command::Command;
use super::config::PiperConfig;
use super::frame::CanFrame;
use super::group::ArmGroup;
use super::policy_link::ReconnectError;
use super::twin::{PiperTwin, TwinClock};
use super::units::{m_to_gripper_units, rad_to_joint_units};
use fibvla_client::policy::ClientError;

const HORIZON: u32 = 50;
const L: u64 = 3;

/// A chunk's actions for a start step (`HORIZON × dim`); `None`: no answer.
type MakeChunk = Box<dyn FnMut(u64) -> Option<Vec<f32>> + Send>;

/// The server's schedule (a chunk at 0, L, 2L, …) with a scripted policy.
struct FakePolicy {
    make: MakeChunk,
    /// A chunk is handed out after this many empty polls (≈ control cycles).
    delay_polls: u32,
    due: u64,
    pending: VecDeque<(u32, pb::ActionChunk)>,
    seen: Arc<Mutex<Vec<pb::Observation>>>,
    /// Raise this flag once this step has been observed.
    trigger: Option<(u64, Arc<AtomicBool>)>,
    /// The server dies when the first session's observation of this step
    /// is sent (that one and everything after fails).
    fail_at: Option<u64>,
    failed: bool,
    /// Outcome of each reconnection attempt in turn; once used up, they fail.
    reconnects: VecDeque<bool>,
    /// Polls before an attempt's outcome is known.
    attempt_polls: u32,
    /// The attempt in flight: polls so far.
    attempt: Option<u32>,
    session: u32,
    /// Simulated time of each `start_reconnect`.
    attempts_at: Arc<Mutex<Vec<Duration>>>,
    clock: Option<TwinClock>,
}

impl FakePolicy {
    fn new(make: MakeChunk) -> Self {
        Self {
            make,
            delay_polls: 0,
            due: 0,
            pending: VecDeque::new(),
            seen: Arc::new(Mutex::new(Vec::new())),
            trigger: None,
            fail_at: None,
            failed: false,
            reconnects: VecDeque::new(),
            attempt_polls: 4,
            attempt: None,
            session: 0,
            attempts_at: Arc::new(Mutex::new(Vec::new())),
            clock: None,
        }
    }

    fn check_alive(&self) -> Result<(), ClientError> {
        if self.failed {
            Err(ClientError::Closed)
        } else {
            Ok(())
        }
    }

    fn ready(&mut self) -> Option<pb::ActionChunk> {
        match self.pending.front() {
            Some((age, _)) if *age >= self.delay_polls => self.pending.pop_front().map(|p| p.1),
            _ => None,
        }
    }
}

impl super::policy_link::PolicyLink for FakePolicy {
    fn send(&mut self, mut obs: pb::Observation) -> Result<bool, ClientError> {
        let step = obs.step;
        if self.session == 0 && self.fail_at.is_some_and(|f| step >= f) {
            self.failed = true;
        }
        self.check_alive()?;
        obs.session_id = format!("s{}", self.session);
        self.seen.lock().unwrap().push(obs);
        if let Some((at, flag)) = &self.trigger {
            if step >= *at {
                flag.store(true, Ordering::Relaxed);
            }
        }
        if step >= self.due {
            self.due = step + L;
            if let Some(actions) = (self.make)(step) {
                let dim = actions.len() as u32 / HORIZON;
                self.pending.push_back((
                    0,
                    pb::ActionChunk {
                        start_step: step,
                        horizon: HORIZON,
                        action_dim: dim,
                        execute_steps: L as u32,
                        actions,
                        aligned: true,
                        next_step: step + L,
                        ..Default::default()
                    },
                ));
            }
        }
        Ok(true)
    }

    fn try_recv(&mut self) -> Result<Option<pb::ActionChunk>, ClientError> {
        self.check_alive()?;
        if let Some(c) = self.ready() {
            return Ok(Some(c));
        }
        for p in &mut self.pending {
            p.0 += 1;
        }
        Ok(self.ready())
    }

    /// Waiting delivers what is pending (the server took its time).
    fn recv_timeout(&mut self, _: Duration) -> Result<Option<pb::ActionChunk>, ClientError> {
        self.check_alive()?;
        Ok(self.pending.pop_front().map(|p| p.1))
    }

    fn start_reconnect(&mut self) {
        if let Some(c) = &self.clock {
            self.attempts_at.lock().unwrap().push(c.now());
        }
        self.attempt = Some(0);
    }

    fn poll_reconnect(&mut self) -> Option<Result<String, ReconnectError>> {
        let polls = self.attempt.as_mut()?;
        *polls += 1;
        if *polls < self.attempt_polls {
            return None;
        }
        self.attempt = None;
        if !self.reconnects.pop_front().unwrap_or(false) {
            return Some(Err(ClientError::Closed.into()));
        }
        // A fresh server session: its own schedule, nothing pending.
        self.session += 1;
        self.failed = false;
        self.due = 0;
        self.pending.clear();
        Some(Ok(format!("s{}", self.session)))
    }
}

/// Every chunk action is `pose`.
fn constant(pose: Vec<f32>) -> MakeChunk {
    Box::new(move |_| Some((0..HORIZON).flat_map(|_| pose.clone()).collect()))
}

/// J1 = `rate × step` (an absolute-step ramp), the rest of `pose` fixed.
fn ramp(pose: [f32; 7], rate: f32) -> MakeChunk {
    Box::new(move |start| {
        Some(
            (0..u64::from(HORIZON))
                .flat_map(|i| {
                    let mut a = pose;
                    a[0] = rate * (start + i) as f32;
                    a
                })
                .collect(),
        )
    })
}

/// A bus whose received frames vanish once `mute` is raised (a pulled
/// cable), and that raises `stop` as an `EnableArm` goes out while
/// `stop_on_enable` is set (Ctrl-C while enabling).
struct MuteBus {
    inner: MemoryBus,
    mute: Arc<AtomicBool>,
    stop_on_enable: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
}

impl CanBus for MuteBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        if self.stop_on_enable.load(Ordering::Relaxed)
            && matches!(Command::decode(frame), Ok(c) if c == Command::enable(7))
        {
            self.stop.store(true, Ordering::Relaxed);
        }
        self.inner.send(frame)
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let f = self.inner.recv_timeout(timeout)?;
        Ok(f.filter(|_| !self.mute.load(Ordering::Relaxed)))
    }
}

type TestArms = ArmGroup<AuditBus<MuteBus>, TwinClock>;

struct Rig {
    clock: TwinClock,
    audits: Vec<AuditHandle>,
    mute: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    stop_on_enable: Arc<AtomicBool>,
}

impl Rig {
    fn audit(&self, arm: usize) -> AuditReport {
        let r = self.audits[arm].report();
        assert_eq!(r.violation_count, 0, "unsafe commands: {:?}", r.violations);
        r
    }

    fn joints_units(&self, arm: usize) -> [i32; 6] {
        self.clock.sim(arm).joints_rad().map(rad_to_joint_units)
    }

    fn disabled(&self, arm: usize) -> bool {
        let s = self.clock.sim(arm);
        s.motor_enabled() == [false; 6]
    }
}

/// One or two simulated arms, 200 Hz commands, 30 Hz observations, one small camera.
fn config(arms: usize) -> PiperConfig {
    let mut cfg = PiperConfig::single_sim();
    cfg.arms = (0..arms)
        .map(|i| ArmConfig::new(&format!("arm{i}"), BusConfig::Sim))
        .collect();
    cfg.cameras = vec![CameraConfig::test_pattern("cam_high", 16, 12)];
    cfg.bridge.image_encoding = ImageEncoding::Raw;
    cfg.bridge.max_steps = Some(60);
    cfg.bridge.first_chunk_timeout_ms = 500;
    cfg.validate().expect("test config");
    cfg
}

fn rig(cfg: &PiperConfig) -> (TestArms, Rig) {
    let mute = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let stop_on_enable = Arc::new(AtomicBool::new(false));
    let mut sims = vec![];
    let mut buses = vec![];
    for _ in &cfg.arms {
        let hub = MemoryHub::new();
        sims.push(Arc::new(Mutex::new(PiperTwin::new(
            hub.endpoint(),
            cfg.sim.clone(),
        ))));
        buses.push(hub.endpoint());
    }
    let clock = TwinClock::new(sims);
    let mut audits = vec![];
    let arms = cfg
        .arms
        .iter()
        .zip(buses)
        .map(|(a, bus)| {
            // Only the first arm's bus stops the run.
            let muted = MuteBus {
                inner: bus,
                mute: mute.clone(),
                stop_on_enable: if audits.is_empty() {
                    stop_on_enable.clone()
                } else {
                    Arc::new(AtomicBool::new(false))
                },
                stop: stop.clone(),
            };
            let (bus, audit) = AuditBus::new(muted, &cfg.safety);
            audits.push(audit);
            Arm::new(bus, clock.clone(), a, &cfg.safety, &cfg.watchdog)
        })
        .collect();
    let rig = Rig {
        clock,
        audits,
        mute,
        stop,
        stop_on_enable,
    };
    (ArmGroup::new(arms), rig)
}

fn bridge(
    cfg: &PiperConfig,
    policy: FakePolicy,
    pacing: Pacing,
) -> (Bridge<AuditBus<MuteBus>, TwinClock, FakePolicy>, Rig) {
    let (arms, rig) = rig(cfg);
    let cams = open_cameras(&cfg.cameras).unwrap();
    let b = Bridge::new(cfg, arms, cams, policy, pacing, rig.stop.clone()).unwrap();
    (b, rig)
}

fn joint_units(pose: &[f32]) -> Vec<i32> {
    let mut u: Vec<i32> = pose[..6]
        .iter()
        .map(|q| rad_to_joint_units(f64::from(*q)))
        .collect();
    u.push(m_to_gripper_units(f64::from(pose[6])));
    u
}

const POSE: [f32; 7] = [0.3, 0.4, -0.3, 0.1, -0.1, 0.2, 0.03];

#[test]
fn observes_at_the_observation_rate_and_commands_at_the_arm_rate() {
    let cfg = config(1);
    let policy = FakePolicy::new(constant(POSE.to_vec()));
    let seen = policy.seen.clone();
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let r = b.report();
    // 60 steps at 30 Hz = 2 s of simulated time, commanded at 200 Hz.
    assert_eq!((r.steps, r.observations_sent, r.steps_skipped), (60, 60, 0));
    assert!((398..=402).contains(&r.ticks), "{} cycles", r.ticks);
    assert_eq!(r.action_ticks, r.ticks);
    assert_eq!((r.chunks_received, r.chunks_rejected), (20, 0));
    let seen = seen.lock().unwrap();
    let steps: Vec<u64> = seen.iter().map(|o| o.step).collect();
    assert_eq!(steps, (0..60).collect::<Vec<_>>());
    for o in seen.iter() {
        assert_eq!(o.state.len(), 7);
        assert_eq!(o.images.len(), 1);
        assert_eq!(o.images[0].camera, "cam_high");
    }
    // The arm got there, and the observations report it.
    let last = &seen[59].state;
    for i in 0..7 {
        assert!((last[i] - POSE[i]).abs() < 2e-3, "axis {i}: {last:?}");
    }
    let audit = rig.audit(0);
    // One target per cycle (+ the shutdown's settle targets).
    assert!(
        audit.commands >= r.ticks,
        "{} < {}",
        audit.commands,
        r.ticks
    );
    assert_eq!(audit.last_sent, Some(Command::disable(7)));
    assert!(rig.disabled(0));
}

#[test]
fn late_chunks_are_joined_at_the_current_step() {
    let cfg = config(1);
    let rate = 0.002;
    let mut policy = FakePolicy::new(ramp(POSE, rate));
    // ≈ 75 ms: every chunk arrives two to three steps after its start.
    policy.delay_polls = 15;
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let r = b.report();
    assert!(r.chunks_late >= 19, "{r:?}");
    // J1 targets follow the absolute step: joining a late chunk at its index
    // 0 would step back in time.
    let unit = f64::from(rate) * super::units::JOINT_UNITS_PER_RAD;
    let ks: Vec<i64> = rig
        .audit(0)
        .targets
        .iter()
        .take(r.ticks as usize)
        .map(|t| (f64::from(t[0]) / unit).round() as i64)
        .collect();
    let mut distinct = ks.clone();
    distinct.dedup();
    assert!(
        distinct.windows(2).all(|w| w[1] == w[0] + 1),
        "J1 steps: {distinct:?}"
    );
    assert_eq!(distinct.last(), Some(&59), "{distinct:?}");
}

#[test]
fn limits_clamp_every_command() {
    let mut cfg = config(1);
    cfg.safety.joint_min_deg[0] = -10.0;
    cfg.safety.joint_max_deg[0] = 10.0;
    cfg.safety.gripper_max_m = 0.05;
    cfg.validate().unwrap();
    // J1 and the gripper far above, J2 below, J3 above their limits.
    let wild = vec![2.0f32, -1.0, 1.0, 0.0, 0.0, 0.0, 0.5];
    let (mut b, rig) = bridge(&cfg, FakePolicy::new(constant(wild)), Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let audit = rig.audit(0); // no target outside the limits
    let max_j1 = audit.targets.iter().map(|t| t[0]).max().unwrap();
    assert!((max_j1 - 10_000).abs() <= 2, "J1 reached {max_j1}");
    assert!(audit.targets.iter().all(|t| t[1] >= 0 && t[2] <= 0));
    let max_g = audit.targets.iter().map(|t| t[6]).max().unwrap();
    assert!((max_g - 50_000).abs() <= 1, "gripper reached {max_g}");
    assert!((rig.joints_units(0)[0] - 10_000).abs() < 60);
    let safety = &b.report().arms[0].safety;
    assert!(safety.clamped >= b.report().action_ticks);
}

#[test]
fn a_chunk_with_nan_is_never_sent() {
    let mut cfg = config(1);
    // The arm starts at POSE, so a NaN that became a 0 target would show.
    for (q, p) in cfg.sim.initial_joints_deg.iter_mut().zip(POSE) {
        *q = f64::from(p).to_degrees();
    }
    cfg.sim.initial_gripper_m = f64::from(POSE[6]);
    let good = constant(POSE.to_vec());
    let mut make = good;
    let policy = FakePolicy::new(Box::new(move |start| {
        let mut a = make(start)?;
        if start >= 30 {
            a[2 + 7 * 10] = f32::NAN; // J3 of the chunk's 11th action
        }
        Some(a)
    }));
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let r = b.report();
    assert_eq!((r.chunks_received, r.chunks_rejected), (10, 10));
    let want = joint_units(&POSE);
    let audit = rig.audit(0);
    assert!(audit.commands > 400);
    for (n, t) in audit.targets.iter().enumerate() {
        for i in 0..7 {
            assert!(
                (t[i] - want[i]).abs() <= 60,
                "command {n} axis {i}: {t:?} vs {want:?}"
            );
        }
    }
    assert_eq!(r.arms[0].safety.nonfinite_held, 0, "NaN reached the filter");
}

#[test]
fn a_policy_sending_only_nan_ends_disabled_by_the_watchdog() {
    let mut cfg = config(1);
    cfg.bridge.max_steps = None;
    let policy = FakePolicy::new(Box::new(|_| Some(vec![f32::NAN; 7 * HORIZON as usize])));
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::WatchdogDisabled);
    let r = b.report();
    assert_eq!(r.chunks_received, 0);
    assert!(r.chunks_rejected > 10);
    assert!(r.hold_ticks > 300, "{r:?}");
    assert!(rig.disabled(0));
    // Nothing but the pose it was enabled at (all zeros) was ever commanded.
    assert!(rig.audit(0).targets.iter().all(|t| *t == [0; 7]));
}

#[test]
fn silence_holds_the_measured_pose_then_disables() {
    let mut cfg = config(1);
    cfg.bridge.max_steps = None;
    let mut moving = ramp(POSE, 0.004);
    // The server answers up to step 20, then falls silent.
    let policy = FakePolicy::new(Box::new(move |s| if s <= 20 { moving(s) } else { None }));
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::WatchdogDisabled);
    let r = b.report();
    // The last chunk (step 18) covers steps 18..68; then 200 ms of silence
    // until the hold and 2000 ms until the disable, at 5 ms per cycle.
    let silent = r.ticks - r.action_ticks;
    assert!((398..=402).contains(&silent), "{silent} silent cycles");
    assert!(
        (358..=362).contains(&r.hold_ticks),
        "{} hold cycles",
        r.hold_ticks
    );
    let audit = rig.audit(0);
    let held = &audit.targets[audit.targets.len() - r.hold_ticks as usize..];
    assert!(
        held.windows(2).all(|w| w[0] == w[1]),
        "the hold target moved"
    );
    let here = rig.joints_units(0);
    for j in 0..6 {
        assert!(
            (here[j] - held[0][j]).abs() < 60,
            "joint {j} drifted from the hold"
        );
    }
    // It held a pose the arm had reached, well past the start.
    assert!(held[0][0] > rad_to_joint_units(0.1), "{:?}", held[0]);
    assert!(rig.disabled(0));
    assert_eq!(audit.last_sent, Some(Command::disable(7)));
}

#[test]
fn the_stop_flag_stops_motion_and_disables() {
    let cfg = config(1);
    let mut policy = FakePolicy::new(ramp(POSE, 0.01));
    let (arms, rig) = rig(&cfg);
    policy.trigger = Some((40, rig.stop.clone()));
    let cams = open_cameras(&cfg.cameras).unwrap();
    let mut b = Bridge::new(&cfg, arms, cams, policy, Pacing::RealTime, rig.stop.clone()).unwrap();
    assert_eq!(b.run().unwrap(), EndReason::Stopped);
    assert_eq!(b.report().steps, 41);
    let audit = rig.audit(0);
    assert_eq!(audit.last_sent, Some(Command::disable(7)));
    assert!(rig.disabled(0));
    // stop_settle_ms = 200 at the 10 ms retry period: the measured pose, held.
    let settle = &audit.targets[audit.targets.len() - 20..];
    assert!(settle.windows(2).all(|w| w[0] == w[1]), "{settle:?}");
    let here = rig.joints_units(0);
    assert!(
        (here[0] - settle[0][0]).abs() < 60,
        "{here:?} vs {:?}",
        settle[0]
    );
    assert!(
        settle[0][0] > rad_to_joint_units(0.3),
        "it was moving: {:?}",
        settle[0]
    );
}

#[test]
fn no_first_chunk_holds_the_enabled_pose_then_fails_and_disables() {
    let cfg = config(1);
    let (mut b, rig) = bridge(&cfg, FakePolicy::new(Box::new(|_| None)), Pacing::RealTime);
    match b.run() {
        Err(BridgeError::FirstChunkTimeout(t)) => assert_eq!(t, Duration::from_millis(500)),
        other => panic!("{other:?}"),
    }
    let r = b.report();
    assert!((99..=101).contains(&r.ticks), "{}", r.ticks);
    assert_eq!(r.hold_ticks, 0);
    assert!(rig.disabled(0));
    assert!(rig.audit(0).targets.iter().all(|t| *t == [0; 7]));
    assert!(rig.clock.now() >= Duration::from_millis(500));
}

#[test]
fn stale_feedback_stops_the_bridge() {
    let mut cfg = config(1);
    cfg.arms[0].enable_timeout_ms = 100; // the disable cannot be confirmed either
    let mut policy = FakePolicy::new(constant(POSE.to_vec()));
    let (arms, rig) = rig(&cfg);
    policy.trigger = Some((20, rig.mute.clone()));
    let cams = open_cameras(&cfg.cameras).unwrap();
    let mut b = Bridge::new(&cfg, arms, cams, policy, Pacing::RealTime, rig.stop.clone()).unwrap();
    match b.run() {
        Err(BridgeError::StaleFeedback { age, .. }) => {
            assert!(age > Duration::from_millis(100), "{age:?}")
        }
        other => panic!("{other:?}"),
    }
    assert!(b.report().steps <= 25);
    // DisableArm still reached the arm.
    assert!(rig.disabled(0));
}

#[test]
fn lockstep_waits_for_every_due_chunk() {
    let cfg = config(1);
    let mut policy = FakePolicy::new(ramp(POSE, 0.002));
    policy.delay_polls = 1000; // never in time for a real-time loop
    let (mut b, rig) = bridge(&cfg, policy, Pacing::Lockstep);
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let r = b.report();
    assert_eq!((r.chunks_received, r.chunks_late, r.hold_ticks), (20, 0, 0));
    assert_eq!(r.action_ticks, r.ticks);
    rig.audit(0);
}

#[test]
fn two_arms_make_14_d_observations_and_split_the_actions() {
    let cfg = config(2);
    let mut action = vec![0.0f32; 14];
    action[0] = 0.2; // left J1
    action[7 + 1] = 0.3; // right J2
    let policy = FakePolicy::new(constant(action));
    let seen = policy.seen.clone();
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let seen = seen.lock().unwrap();
    assert!(seen.iter().all(|o| o.state.len() == 14));
    let s = &seen[59].state;
    assert!((s[0] - 0.2).abs() < 2e-3 && s[1].abs() < 2e-3, "{s:?}");
    assert!((s[8] - 0.3).abs() < 2e-3 && s[7].abs() < 2e-3, "{s:?}");
    for arm in 0..2 {
        rig.audit(arm);
        assert!(rig.disabled(arm));
    }
}

#[test]
fn a_policy_that_does_not_fit_is_refused() {
    let cfg = config(1);
    let info = pb::PolicyInfo {
        cameras: vec!["cam_high".into(), "cam_wrist".into()],
        state_dim: 7,
        action_dim: 7,
        ..Default::default()
    };
    check_policy(&info, &cfg).unwrap();
    let req = open_request(&cfg);
    assert_eq!(req.cameras, ["cam_high"]);
    assert_eq!((req.control_hz, req.rtc), (Some(30.0), None));
    let mut rtc = cfg.clone();
    rtc.bridge.rtc = true;
    let req = open_request(&rtc);
    assert_eq!(req.rtc.and_then(|r| r.enabled), Some(true));
    for bad in [
        pb::PolicyInfo {
            state_dim: 8,
            ..info.clone()
        },
        pb::PolicyInfo {
            action_dim: 14,
            ..info.clone()
        },
        pb::PolicyInfo {
            cameras: vec!["image".into()],
            ..info.clone()
        },
    ] {
        assert!(
            matches!(check_policy(&bad, &cfg), Err(BridgeError::Mismatch(_))),
            "{bad:?}"
        );
    }
    let (arms, rig) = rig(&cfg);
    let no_cameras = Bridge::new(
        &cfg,
        arms,
        vec![],
        FakePolicy::new(Box::new(|_| None)),
        Pacing::RealTime,
        rig.stop.clone(),
    );
    assert!(matches!(no_cameras, Err(BridgeError::Config(_))));
    // `new` checks the arms against the whole config; `with_config` takes
    // the width from the arms.
    let (two_arms, rig2) = self::rig(&config(2));
    let cams = open_cameras(&cfg.cameras).unwrap();
    let policy = || FakePolicy::new(Box::new(|_| None));
    let stop = rig2.stop.clone();
    let wrong_count = Bridge::new(&cfg, two_arms, cams, policy(), Pacing::RealTime, stop);
    assert!(matches!(wrong_count, Err(BridgeError::Config(m)) if m.contains("2 arm(s)")));
    let (two_arms, rig2) = self::rig(&config(2));
    let cams = open_cameras(&cfg.cameras).unwrap();
    let b = Bridge::with_config(
        &cfg.bridge,
        cfg.control_hz,
        two_arms,
        cams,
        policy(),
        Pacing::RealTime,
        rig2.stop.clone(),
    )
    .unwrap();
    assert_eq!(b.arms().state_dim(), 14);
}

/// The longest run of identical consecutive targets.
fn longest_hold(targets: &[[i32; 7]]) -> usize {
    let mut best = 0;
    let mut run = 0;
    for (i, t) in targets.iter().enumerate() {
        run = if i > 0 && *t == targets[i - 1] {
            run + 1
        } else {
            1
        };
        best = best.max(run);
    }
    best
}

#[test]
fn a_lost_server_is_held_through_and_reconnected_as_a_new_episode() {
    let mut cfg = config(1);
    cfg.bridge.max_steps = Some(30); // per episode
    let mut policy = FakePolicy::new(ramp(POSE, 0.004));
    policy.fail_at = Some(20);
    policy.reconnects = VecDeque::from([false, false, true]);
    let (arms, rig) = rig(&cfg);
    policy.clock = Some(rig.clock.clone());
    let seen = policy.seen.clone();
    let attempts = policy.attempts_at.clone();
    let cams = open_cameras(&cfg.cameras).unwrap();
    let mut b = Bridge::new(&cfg, arms, cams, policy, Pacing::RealTime, rig.stop.clone()).unwrap();
    assert_eq!(b.run().unwrap(), EndReason::Finished);
    let r = b.report();
    // Episode 1 reached step 20 (its observation failed), episode 2 ran 30.
    assert_eq!((r.episodes, r.reconnects, r.steps), (2, 1, 51), "{r:?}");
    let seen = seen.lock().unwrap();
    let by_session = |id: &str| -> Vec<u64> {
        seen.iter()
            .filter(|o| o.session_id == id)
            .map(|o| o.step)
            .collect()
    };
    assert_eq!(by_session("s0"), (0..20).collect::<Vec<_>>());
    assert_eq!(by_session("s1"), (0..30).collect::<Vec<_>>());
    assert_eq!(seen.len(), 50);
    // Backoff: each failure (known 4 cycles = 20 ms after the attempt)
    // waits 100 ms, then 200 ms, before the next attempt.
    let at = attempts.lock().unwrap();
    assert_eq!(at.len(), 3);
    let gaps: Vec<u128> = at.windows(2).map(|w| (w[1] - w[0]).as_millis()).collect();
    assert!(
        (115..=125).contains(&gaps[0]) && (215..=225).contains(&gaps[1]),
        "{gaps:?}"
    );
    // 120 + 220 + 20 ms of reconnecting, the arm held (fed: no watchdog hold).
    assert!(
        (70..=74).contains(&r.reconnect_ticks),
        "{}",
        r.reconnect_ticks
    );
    assert_eq!(r.hold_ticks, 0);
    let audit = rig.audit(0);
    assert!(
        longest_hold(&audit.targets) as u64 >= r.reconnect_ticks,
        "the pose was not held while reconnecting"
    );
    assert!(rig.disabled(0));
    assert_eq!(audit.last_sent, Some(Command::disable(7)));
}

#[test]
fn reconnecting_gives_up_after_the_window_and_disables() {
    for window in [1000, 0] {
        let mut cfg = config(1);
        cfg.bridge.max_steps = None;
        cfg.bridge.reconnect_window_ms = window;
        let mut policy = FakePolicy::new(ramp(POSE, 0.004));
        policy.fail_at = Some(20); // and every attempt fails
        let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
        let r = b.run();
        let report = b.report();
        if window == 0 {
            assert!(
                matches!(r, Err(BridgeError::Policy(ClientError::Closed))),
                "{r:?}"
            );
            assert_eq!(report.reconnect_ticks, 0);
        } else {
            match r {
                // Attempts at 0, 120, 340 and 760 ms; the next would be at 1580.
                Err(BridgeError::ReconnectFailed {
                    after,
                    attempts,
                    cause,
                }) => {
                    assert_eq!((after, attempts), (Duration::from_millis(1000), 4));
                    assert!(matches!(cause, ClientError::Closed));
                }
                other => panic!("{other:?}"),
            }
            assert!((198..=202).contains(&report.reconnect_ticks), "{report:?}");
            assert!(longest_hold(&rig.audit(0).targets) >= 198);
        }
        assert_eq!(report.episodes, 1);
        assert!(rig.disabled(0), "window {window}");
        assert_eq!(rig.audit(0).last_sent, Some(Command::disable(7)));
    }
}

#[test]
fn actions_of_a_chunk_older_than_max_chunk_age_are_held_not_executed() {
    let mut cfg = config(1);
    cfg.bridge.max_steps = None;
    cfg.bridge.max_chunk_age_ms = 300;
    let rate = 0.004;
    let mut moving = ramp(POSE, rate);
    // Chunks for steps 0, 3, …, 18, then silence; each covers 50 steps.
    let policy = FakePolicy::new(Box::new(move |s| if s <= 20 { moving(s) } else { None }));
    let (mut b, rig) = bridge(&cfg, policy, Pacing::RealTime);
    assert_eq!(b.run().unwrap(), EndReason::WatchdogDisabled);
    let r = b.report();
    // Chunk 18 was observed at 600 ms: executed up to 900 ms (step 27),
    // held from there until its last step (67, ending at 2266 ms).
    assert!((270..=275).contains(&r.stale_ticks), "{r:?}");
    let audit = rig.audit(0);
    let max_j1 = audit.targets.iter().map(|t| t[0]).max().unwrap();
    let unit = |step: f64| rad_to_joint_units(rate as f64 * step);
    assert!(
        (unit(26.0)..=unit(27.0) + 3).contains(&max_j1),
        "J1 reached {max_j1}, step 27 is {}",
        unit(27.0)
    );
    let held = &audit.targets[r.action_ticks as usize..];
    assert!(held.len() > 300 && held.windows(2).all(|w| w[0] == w[1]));
    // Stale actions do not feed the watchdog: 2 s after the last fresh one.
    let silent = r.ticks - r.action_ticks;
    assert!((398..=402).contains(&silent), "{silent} silent cycles");
    assert!(rig.disabled(0));
}

#[test]
fn a_stop_while_enabling_disables_without_any_motion() {
    let cfg = config(2);
    let policy = FakePolicy::new(constant(vec![0.1; 14]));
    let seen = policy.seen.clone();
    let (arms, rig) = rig(&cfg);
    rig.stop_on_enable.store(true, Ordering::Relaxed);
    let cams = open_cameras(&cfg.cameras).unwrap();
    let mut b = Bridge::new(&cfg, arms, cams, policy, Pacing::RealTime, rig.stop.clone()).unwrap();
    assert_eq!(b.run().unwrap(), EndReason::Stopped);
    assert_eq!(b.report().end, Some(EndReason::Stopped));
    assert_eq!(b.report().ticks, 0);
    assert!(seen.lock().unwrap().is_empty(), "no session step may start");
    let first = rig.audit(0);
    assert_eq!(first.commands, 0, "a target was sent");
    assert!(
        first.enables_sent >= 1 && first.disables_sent >= 1,
        "{first:?}"
    );
    assert_eq!(first.last_sent, Some(Command::disable(7)));
    assert!(rig.disabled(0));
    // The second arm was never enabled, so it is left alone.
    let second = rig.audit(1);
    assert_eq!(
        (second.enables_sent, second.disables_sent, second.commands),
        (0, 0, 0)
    );
}

/// A camera that panics from step `at` on.
struct PanickingCamera {
    inner: super::camera::TestPattern,
    at: u64,
}

impl super::camera::CameraSource for PanickingCamera {
    fn name(&self) -> &str {
        "cam_high"
    }

    fn grab(&mut self, step: u64) -> Result<image::RgbImage, super::camera::CameraError> {
        assert!(step < self.at, "camera driver bug");
        self.inner.grab(step)
    }
}

/// Runs a bridge that panics, then drops it: the guard must hold and disable.
fn panics_then_guard_disables(
    cfg: &PiperConfig,
    policy: FakePolicy,
    cams: Vec<Box<dyn super::camera::CameraSource>>,
) {
    let (arms, rig) = rig(cfg);
    let mut b = Bridge::new(cfg, arms, cams, policy, Pacing::RealTime, rig.stop.clone()).unwrap();
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| b.run()));
    assert!(r.is_err(), "the run did not panic");
    assert!(
        !rig.disabled(0),
        "still enabled: only the guard can disable it now"
    );
    let moving = rig.audit(0).commands;
    drop(b);
    let audit = rig.audit(0);
    assert!(rig.disabled(0));
    assert_eq!(audit.last_sent, Some(Command::disable(7)));
    // stop_settle_ms = 200 at the 10 ms retry period: the measured pose, held.
    assert_eq!(audit.commands, moving + 20);
    let settle = &audit.targets[audit.targets.len() - 20..];
    assert!(settle.windows(2).all(|w| w[0] == w[1]), "{settle:?}");
    let here = rig.joints_units(0);
    assert!(
        (here[0] - settle[0][0]).abs() < 60,
        "{here:?} vs {:?}",
        settle[0]
    );
    assert!(
        settle[0][0] > rad_to_joint_units(0.1),
        "it was moving: {:?}",
        settle[0]
    );
}

#[test]
fn a_panicking_camera_leaves_the_arm_held_then_disabled() {
    let cfg = config(1);
    let cam = PanickingCamera {
        inner: super::camera::TestPattern::new("cam_high", 16, 12, 0),
        at: 30,
    };
    let policy = FakePolicy::new(ramp(POSE, 0.01));
    panics_then_guard_disables(&cfg, policy, vec![Box::new(cam)]);
}

#[test]
fn a_panicking_policy_link_leaves_the_arm_held_then_disabled() {
    let cfg = config(1);
    let mut moving = ramp(POSE, 0.01);
    let policy = FakePolicy::new(Box::new(move |s| {
        assert!(s < 30, "policy link bug");
        moving(s)
    }));
    let cams = open_cameras(&cfg.cameras).unwrap();
    panics_then_guard_disables(&cfg, policy, cams);
}
