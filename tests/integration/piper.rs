//! The Piper bridge end to end: a real server on a tiny random checkpoint
//! over loopback gRPC, the bridge loop in lock-step with a simulated arm on
//! an in-process bus, and every command on that bus audited against the
//! safety limits and the per-command step.

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

use fibvla_client::ConnectOptions;
use fibvla_piper::audit::AuditBus;
use fibvla_piper::bridge::{check_policy, open_request};
use fibvla_piper::bus::MemoryHub;
use fibvla_piper::camera::{open_cameras, test_patterns, ImageEncoding};
use fibvla_piper::command::Command;
use fibvla_piper::twin::{PiperTwin, TwinClock};
use fibvla_piper::{Arm, ArmGroup, Bridge, EndReason, GrpcPolicyLink, Pacing, PiperConfig};
use fibvla_tests::{checkpoint, repo_root, test_config, CkptSpec, TestServer};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bridge_drives_the_simulated_arm_through_a_served_episode() {
    let mut cfg = PiperConfig::load(&repo_root().join("configs/piper.toml")).expect("piper.toml");
    // The shipped config names V4L2 cameras; this machine has none.
    cfg.cameras = test_patterns(&cfg.cameras);
    for c in &mut cfg.cameras {
        (c.width, c.height) = (64, 48);
    }
    cfg.bridge.max_steps = Some(45);
    cfg.bridge.seed = Some(7);
    cfg.bridge.image_encoding = ImageEncoding::Jpeg;
    let spec = CkptSpec {
        history: "fibvla".into(),
        cameras: cfg.cameras.iter().map(|c| c.name.clone()).collect(),
        state_dim: 7,
        action_dim: 7,
        chunk: 50,
    };
    let server = TestServer::start(test_config(&checkpoint(&spec))).await;
    let link = GrpcPolicyLink::open(
        &server.grpc_url,
        ConnectOptions::default(),
        open_request(&cfg),
    )
    .await
    .expect("session opens");
    check_policy(link.info(), &cfg).expect("the policy fits one Piper");
    let l = u64::from(link.info().execute_steps);

    // One simulated arm, its bus audited; simulated time only moves when the
    // loop sleeps, so waiting for the server never looks like silence.
    let hub = MemoryHub::new();
    let sim = Arc::new(Mutex::new(PiperTwin::new(hub.endpoint(), cfg.sim.clone())));
    let clock = TwinClock::new(vec![sim]);
    let (bus, audit) = AuditBus::new(hub.endpoint(), &cfg.safety);
    let arm = Arm::new(bus, clock.clone(), &cfg.arms[0], &cfg.safety, &cfg.watchdog);
    let cameras = open_cameras(&cfg.cameras).expect("cameras");
    let stop = Arc::new(AtomicBool::new(false));
    let run_cfg = cfg.clone();
    let (end, report, link) = tokio::task::spawn_blocking(move || {
        let arms = ArmGroup::new(vec![arm]);
        let mut b =
            Bridge::new(&run_cfg, arms, cameras, link, Pacing::Lockstep, stop).expect("bridge");
        let end = b.run();
        let report = b.report();
        (end, report, b.into_link())
    })
    .await
    .expect("control thread");
    link.close().await;
    server.stop().await;

    eprintln!(
        "bridge report: {}",
        serde_json::to_string(&report).unwrap_or_default()
    );
    assert_eq!(end.expect("the episode runs"), EndReason::Finished);
    assert_eq!((report.steps, report.observations_sent), (45, 45));
    assert_eq!(report.chunks_received, 45u64.div_ceil(l), "{report:?}");
    assert_eq!(report.chunks_rejected, 0);
    assert_eq!((report.hold_ticks, report.stale_ticks), (0, 0));
    assert_eq!((report.episodes, report.reconnects), (1, 0));
    assert_eq!(
        report.action_ticks, report.ticks,
        "a chunk action every cycle"
    );
    assert!(report.ticks >= 45 * 200 / 30 - 2, "{} cycles", report.ticks);
    let a = audit.report();
    assert_eq!(a.violation_count, 0, "unsafe commands: {:?}", a.violations);
    assert!(a.commands >= report.ticks);
    assert!(
        a.targets.iter().any(|t| *t != a.targets[0]),
        "the served actions never moved the arm"
    );
    assert_eq!(a.last_sent, Some(Command::disable(7)));
    assert_eq!(clock.sim(0).motor_enabled(), [false; 6]);
}
