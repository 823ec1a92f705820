//! The arm layer against the simulated arm over the in-process bus, in
//! lock-step simulated time (TwinClock): every assertion is about simulated
//! time and frames, never about how fast this machine runs.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::arm::{Arm, ArmConfig, ArmError};
use super::bus::{BusConfig, CanBus, MemoryBus, MemoryHub};
use super::clock::Clock;
use super::command::{Command, MotionCtrl1};
use super::group::ArmGroup;
use super::safety::{SafetyConfig, WatchdogConfig, WatchdogState};
use super::twin::{PiperTwin, TwinClock, TwinConfig};
use super::units::JOINT_UNITS_PER_RAD;

const PERIOD: Duration = Duration::from_millis(5);

struct Rig {
    arm: Arm<MemoryBus, TwinClock>,
    clock: TwinClock,
    /// Sees what the arm sends (and what the simulator sends).
    sniffer: MemoryBus,
}

fn watchdog() -> WatchdogConfig {
    WatchdogConfig {
        hold_after_ms: 100,
        disable_after_ms: 1000,
    }
}

fn rig_with(safety: SafetyConfig, sim_cfg: TwinConfig) -> Rig {
    let hub = MemoryHub::new();
    let sim = Arc::new(Mutex::new(PiperTwin::new(hub.endpoint(), sim_cfg)));
    let clock = TwinClock::new(vec![sim]);
    let arm_cfg = ArmConfig::new("test", BusConfig::Sim);
    let arm = Arm::new(
        hub.endpoint(),
        clock.clone(),
        &arm_cfg,
        &safety,
        &watchdog(),
    );
    Rig {
        arm,
        clock,
        sniffer: hub.endpoint(),
    }
}

fn rig() -> Rig {
    rig_with(SafetyConfig::default(), TwinConfig::default())
}

impl Rig {
    /// One control cycle: optional action, watchdog tick, wait one period.
    fn cycle(&mut self, action: Option<&[f32]>) -> WatchdogState {
        if let Some(a) = action {
            self.arm.command(a).expect("command");
        }
        let s = self.arm.tick().expect("tick");
        self.clock.sleep(PERIOD);
        s
    }

    /// Commands the sniffer saw since the last call (feedback filtered out).
    fn sent(&mut self) -> Vec<Command> {
        let mut v = vec![];
        while let Some(f) = self.sniffer.recv_timeout(Duration::ZERO).unwrap() {
            if let Ok(c) = Command::decode(&f) {
                v.push(c);
            }
        }
        v
    }

    fn sim_q(&self) -> [f64; 6] {
        self.clock.sim(0).joints_rad()
    }
}

fn joint_targets(cmds: &[Command]) -> Vec<[i32; 6]> {
    let mut out = vec![];
    let mut cur = [0i32; 6];
    for c in cmds {
        match *c {
            Command::JointCtrl12 { joint_1, joint_2 } => (cur[0], cur[1]) = (joint_1, joint_2),
            Command::JointCtrl34 { joint_3, joint_4 } => (cur[2], cur[3]) = (joint_3, joint_4),
            Command::JointCtrl56 { joint_5, joint_6 } => {
                (cur[4], cur[5]) = (joint_5, joint_6);
                out.push(cur);
            }
            _ => {}
        }
    }
    out
}

#[test]
fn enable_repeats_enable_arm_until_all_drivers_report_enabled() {
    let mut r = rig();
    assert!(matches!(
        r.arm.command(&[0.0; 7]),
        Err(ArmError::NotEnabled { .. })
    ));
    r.arm.enable().unwrap();
    assert!(r.arm.is_enabled());
    assert_eq!(r.clock.sim(0).motor_enabled(), [true; 6]);
    assert_eq!(r.arm.feedback().driver_enabled(), [true; 6]);
    let sent = r.sent();
    assert!(!sent.is_empty());
    assert!(sent.iter().all(|c| *c == Command::enable(7)), "{sent:?}");
    let s = r.arm.state().unwrap();
    assert_eq!(s, [0.0; 7]);
}

#[test]
fn enable_times_out_without_an_arm() {
    // The simulated arm is on another bus: nobody answers.
    let lonely = MemoryHub::new();
    let sim = Arc::new(Mutex::new(PiperTwin::new(
        MemoryHub::new().endpoint(),
        TwinConfig::default(),
    )));
    let clock = TwinClock::new(vec![sim]);
    let mut cfg = ArmConfig::new("nobody", BusConfig::Sim);
    cfg.enable_timeout_ms = 300;
    let mut arm = Arm::new(
        lonely.endpoint(),
        clock.clone(),
        &cfg,
        &SafetyConfig::default(),
        &watchdog(),
    );
    match arm.enable() {
        Err(ArmError::EnableTimeout { after, enabled, .. }) => {
            assert!(after >= Duration::from_millis(300), "{after:?}");
            assert_eq!(enabled, [false; 6]);
        }
        other => panic!("expected a timeout, got {other:?}"),
    }
    assert!(clock.now() >= Duration::from_millis(300));
}

#[test]
fn commands_go_out_the_sdk_way_and_the_arm_follows() {
    let mut r = rig();
    r.arm.enable().unwrap();
    r.sent();
    let goal = [0.2f32, 0.3, -0.25, 0.1, -0.1, 0.4, 0.05];
    r.cycle(Some(&goal));
    let sent = r.sent();
    // 0x151 01 01 SPEED 00, then 0x155, 0x156, 0x157, then 0x159 with code 0x01.
    let ids: Vec<u16> = sent.iter().map(Command::id).collect();
    assert_eq!(ids, [0x151, 0x155, 0x156, 0x157, 0x159]);
    assert_eq!(sent[0].encode().to_string(), "151#0101640000000000");
    match sent[4] {
        Command::GripperCtrl(g) => assert_eq!(
            (g.grippers_effort, g.status_code, g.set_zero),
            (1000, 0x01, 0)
        ),
        ref other => panic!("{other:?}"),
    }
    for _ in 0..600 {
        r.cycle(Some(&goal));
    }
    let s = r.arm.state().unwrap();
    for i in 0..7 {
        assert!(
            (s[i] - goal[i]).abs() < 2e-3,
            "axis {i}: {} vs {}",
            s[i],
            goal[i]
        );
    }
    assert_eq!(r.arm.stats().holds_sent, 0);
}

#[test]
fn rate_limit_bounds_each_step() {
    let mut r = rig();
    r.arm.enable().unwrap();
    r.sent();
    let far = [1.0f32, 1.0, -1.0, 1.0, 1.0, 1.0, 0.06];
    for _ in 0..10 {
        r.cycle(Some(&far));
    }
    let targets = joint_targets(&r.sent());
    assert_eq!(targets.len(), 10);
    // Default max_joint_step_deg = 0.5°: 500 units per command from 0.
    let step = 500;
    for (k, t) in targets.iter().enumerate() {
        let want = step * (k as i32 + 1);
        assert!(
            (t[0] - want).abs() <= 1,
            "command {k}: J1 = {} want {want}",
            t[0]
        );
        assert!((t[2] + want).abs() <= 1, "command {k}: J3 = {}", t[2]);
    }
    assert_eq!(r.arm.safety_stats().rate_limited, 10);
}

#[test]
fn limits_clamp_what_reaches_the_arm() {
    let mut safety = SafetyConfig::default();
    safety.joint_min_deg[0] = -10.0;
    safety.joint_max_deg[0] = 10.0;
    safety.max_joint_step_deg = 5.0;
    let mut r = rig_with(safety, TwinConfig::default());
    r.arm.enable().unwrap();
    r.sent();
    let beyond = [2.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5];
    for _ in 0..400 {
        r.cycle(Some(&beyond));
    }
    let targets = joint_targets(&r.sent());
    let j1_max = targets.iter().map(|t| t[0]).max().unwrap();
    let ten_deg = (10f64.to_radians() * JOINT_UNITS_PER_RAD).round() as i32;
    assert!(
        (j1_max - ten_deg).abs() <= 1,
        "J1 reached {j1_max}, limit {ten_deg}"
    );
    assert!((r.sim_q()[0] - 10f64.to_radians()).abs() < 1e-3);
    // The gripper was asked for 0.5 m: clamped to 0.07.
    assert!((r.arm.state().unwrap()[6] - 0.07).abs() < 1e-4);
    assert!(r.arm.safety_stats().clamped >= 400);
}

#[test]
fn nan_actions_are_never_sent_and_the_last_safe_command_is_held() {
    let mut r = rig();
    r.arm.enable().unwrap();
    let ok = [0.01f32, 0.01, -0.01, 0.0, 0.0, 0.0, 0.01];
    r.cycle(Some(&ok));
    let before = joint_targets(&r.sent());
    let mut bad = ok;
    bad[2] = f32::NAN;
    let out = r.arm.command(&bad).unwrap();
    assert!(out.held);
    let after = joint_targets(&r.sent());
    assert_eq!(
        after.last(),
        before.last(),
        "the NaN action changed the target"
    );
    assert_eq!(r.arm.safety_stats().nonfinite_held, 1);
}

#[test]
fn a_nan_stream_does_not_feed_the_watchdog() {
    let mut r = rig();
    r.arm.enable().unwrap();
    let nan = [f32::NAN; 7];
    let mut states = vec![];
    for _ in 0..250 {
        states.push(r.cycle(Some(&nan)));
        if !r.arm.is_enabled() {
            break;
        }
    }
    assert_eq!(states.last(), Some(&WatchdogState::Disable));
    assert!(states.contains(&WatchdogState::Hold));
    assert_eq!(r.clock.sim(0).motor_enabled(), [false; 6]);
}

#[test]
fn silence_holds_position_then_disables() {
    let safety = SafetyConfig {
        max_joint_step_deg: 30.0, // let the target run far ahead of the arm
        ..Default::default()
    };
    let mut r = rig_with(safety, TwinConfig::default());
    r.arm.enable().unwrap();
    let far = [1.2f32, 1.2, -1.2, 0.0, 0.0, 0.0, 0.0];
    for _ in 0..4 {
        assert_eq!(r.cycle(Some(&far)), WatchdogState::Active);
    }
    let start = r.clock.now();
    let mut first_hold = None;
    let mut state = WatchdogState::Active;
    while state != WatchdogState::Disable {
        state = r.cycle(None);
        if state == WatchdogState::Hold && first_hold.is_none() {
            first_hold = Some((r.clock.now() - start, r.sim_q()));
        }
        assert!(
            r.clock.now() - start < Duration::from_secs(2),
            "never disabled"
        );
    }
    let (t_hold, q_hold) = first_hold.expect("held before disabling");
    // hold_after_ms = 100: the first Hold comes after ≥ 100 ms of silence (+ one period of slack).
    assert!(
        t_hold >= Duration::from_millis(95) && t_hold <= Duration::from_millis(110),
        "{t_hold:?}"
    );
    // The arm was still far from its target when the hold began, and stopped there.
    assert!(q_hold[0] < 1.1, "{q_hold:?}");
    let t_disable = r.clock.now() - start;
    assert!(t_disable >= Duration::from_millis(1000), "{t_disable:?}");
    let q_end = r.sim_q();
    for j in 0..6 {
        // Position hold: the arm decelerates over ~one time constant, then stays.
        assert!(
            (q_end[j] - q_hold[j]).abs() < 0.1,
            "joint {j} drifted {} → {}",
            q_hold[j],
            q_end[j]
        );
    }
    assert_eq!(r.clock.sim(0).motor_enabled(), [false; 6]);
    assert!(r.arm.stats().holds_sent > 100);
    // A fresh action after the watchdog disabled the arm is refused.
    assert!(matches!(
        r.arm.command(&far),
        Err(ArmError::NotEnabled { .. })
    ));
}

#[test]
fn fresh_actions_after_a_hold_resume_from_where_the_arm_stopped() {
    let mut r = rig();
    r.arm.enable().unwrap();
    let goal = [0.3f32, 0.3, -0.3, 0.0, 0.0, 0.0, 0.0];
    for _ in 0..20 {
        r.cycle(Some(&goal));
    }
    for _ in 0..30 {
        r.cycle(None);
    }
    let here = r.arm.state().unwrap();
    r.sent();
    r.cycle(Some(&goal));
    let t = joint_targets(&r.sent());
    let first = t.first().expect("a command");
    let from_here = (f64::from(here[0]) * JOINT_UNITS_PER_RAD).round() as i32;
    assert!(
        (first[0] - from_here).abs() <= 501,
        "resumed at {} from {from_here}",
        first[0]
    );
}

#[test]
fn emergency_stop_blocks_commands() {
    let mut r = rig();
    r.arm.enable().unwrap();
    r.cycle(Some(&[0.0; 7]));
    // Someone presses the e-stop (0x150 01 from another node).
    let stop = Command::MotionCtrl1(MotionCtrl1 {
        emergency_stop: 1,
        ..Default::default()
    });
    r.sniffer.send(&stop.encode()).unwrap();
    r.clock.sleep(PERIOD * 2);
    r.arm.poll().unwrap();
    assert!(matches!(
        r.arm.command(&[0.0; 7]),
        Err(ArmError::EmergencyStop { .. })
    ));
}

#[test]
fn shutdown_stops_and_disables() {
    let mut r = rig();
    r.arm.enable().unwrap();
    for _ in 0..10 {
        r.cycle(Some(&[0.5, 0.5, -0.5, 0.0, 0.0, 0.0, 0.02]));
    }
    r.arm.shutdown(Duration::from_millis(100)).unwrap();
    assert!(!r.arm.is_enabled());
    assert_eq!(r.clock.sim(0).motor_enabled(), [false; 6]);
    let sent = r.sent();
    assert_eq!(sent.last(), Some(&Command::disable(7)));
}

#[test]
fn two_arms_make_a_14_d_state() {
    let mut hubs = vec![];
    let mut sims = vec![];
    for _ in 0..2 {
        let hub = MemoryHub::new();
        sims.push(Arc::new(Mutex::new(PiperTwin::new(
            hub.endpoint(),
            TwinConfig::default(),
        ))));
        hubs.push(hub);
    }
    let clock = TwinClock::new(sims);
    let arms = hubs
        .iter()
        .enumerate()
        .map(|(i, h)| {
            let cfg = ArmConfig::new(&format!("arm{i}"), BusConfig::Sim);
            Arm::new(
                h.endpoint(),
                clock.clone(),
                &cfg,
                &SafetyConfig::default(),
                &watchdog(),
            )
        })
        .collect();
    let mut group = ArmGroup::new(arms);
    group.enable().unwrap();
    assert_eq!(group.state().unwrap().len(), 14);
    assert!(group.command(&[0.0; 7]).is_err());
    let mut action = [0.0f32; 14];
    action[0] = 0.2; // left J1
    action[7 + 1] = 0.3; // right J2
    let mut c = clock.clone();
    for _ in 0..600 {
        group.command(&action).unwrap();
        group.tick().unwrap();
        c.sleep(PERIOD);
    }
    let s = group.state().unwrap();
    assert!((s[0] - 0.2).abs() < 2e-3 && s[1].abs() < 2e-3, "{s:?}");
    assert!((s[8] - 0.3).abs() < 2e-3 && s[7].abs() < 2e-3, "{s:?}");
    group.shutdown(Duration::from_millis(20)).unwrap();
    assert_eq!(clock.sim(1).motor_enabled(), [false; 6]);
}
