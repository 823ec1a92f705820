//! fibvla-piper: Agilex Piper CAN tooling — encode SDK calls to frames,
//! decode frames, talk to a bus, run the simulated arm, and bridge the arm
//! to a FibVLA policy server. See docs/piper.md.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use fibvla_client::ConnectOptions;
use fibvla_piper::bridge::{check_policy, open_request};
use fibvla_piper::bus::BusConfig;
use fibvla_piper::camera::{open_cameras, test_patterns};
use fibvla_piper::connect::{connect, open_bus, Connected};
use fibvla_piper::twin::TwinConfig;
use fibvla_piper::{
    decode_any, sdk, Bridge, BridgeError, CanFrame, EndReason, GrpcPolicyLink, Pacing, PiperConfig,
};

#[derive(Parser)]
#[command(
    name = "fibvla-piper",
    version,
    about = "Agilex Piper CAN tooling for FibVLA"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the CAN frames an SDK call sends, one `ID#DATA` per line (SDK integer units).
    #[command(after_help = frames_help())]
    Frames {
        /// SDK method in kebab case, e.g. joint-ctrl, gripper-ctrl, enable-arm.
        command: String,
        /// Values in SDK integer units (decimal or 0x hex; floats for joint-mit-ctrl).
        #[arg(allow_hyphen_values = true, num_args = 0..)]
        values: Vec<String>,
    },
    /// Decode frames (`ID#DATA`, candump form) to one JSON object each.
    Decode {
        #[arg(required = true, num_args = 1..)]
        frames: Vec<String>,
    },
    /// Send the frames of an SDK call on a bus, e.g. `send --bus socketcan:can0 enable-arm 7`.
    Send {
        #[arg(long)]
        bus: BusConfig,
        command: String,
        #[arg(allow_hyphen_values = true, num_args = 0..)]
        values: Vec<String>,
    },
    /// Print what arrives on a bus as JSON lines (bring-up; like candump | decode).
    Monitor {
        #[arg(long)]
        bus: BusConfig,
        /// Stop after this many frames.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Run the simulated arm on an in-process bus and drive it through the
    /// safety + arm layer with a small demo trajectory, printing the state.
    Sim {
        /// Arms, limits and simulator settings (default: one simulated arm).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// State lines printed per second.
        #[arg(long, default_value_t = 10.0)]
        print_hz: f64,
    },
    /// Stream camera + state to the policy server over gRPC and execute its
    /// action chunks on the arm(s); Ctrl-C / SIGTERM holds the pose and
    /// disables. `--sim` swaps every arm for a simulated one.
    Bridge(BridgeArgs),
}

#[derive(clap::Args)]
struct BridgeArgs {
    #[arg(long, default_value = "configs/piper.toml")]
    config: PathBuf,
    /// The policy server's gRPC URL.
    #[arg(long, env = "FIBVLA_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    #[arg(long, env = "FIBVLA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Simulated arm(s) on in-process buses instead of the configured ones.
    #[arg(long)]
    sim: bool,
    /// Send the synthetic test pattern instead of every configured camera.
    #[arg(long)]
    test_pattern: bool,
    /// Stop after this many observation steps (overrides [bridge] max_steps).
    #[arg(long)]
    steps: Option<u64>,
    /// The task instruction (overrides [bridge] instruction).
    #[arg(long)]
    instruction: Option<String>,
    /// Print the run's report as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn frames_help() -> String {
    let mut s = String::from("Commands (piper_sdk method names in kebab case):\n");
    for c in sdk::CALLS {
        let alias = if c.aliases.is_empty() {
            String::new()
        } else {
            format!(" (alias: {})", c.aliases.join(", "))
        };
        s.push_str(&format!("  {:<60} {}{alias}\n", c.usage(), c.help));
    }
    s
}

fn print_frames(frames: &[CanFrame]) -> Result<()> {
    let mut out = std::io::stdout().lock();
    for f in frames {
        writeln!(out, "{f}")?;
    }
    Ok(())
}

fn decode(frames: &[String]) -> Result<()> {
    let mut out = std::io::stdout().lock();
    for text in frames {
        let f: CanFrame = text.parse()?;
        let msg = decode_any(&f).with_context(|| format!("decoding {f}"))?;
        writeln!(out, "{}", serde_json::to_string(&msg.to_json())?)?;
    }
    Ok(())
}

fn send(bus: &BusConfig, command: &str, values: &[String]) -> Result<()> {
    if *bus == BusConfig::Sim {
        bail!("`send` needs a real bus (socketcan:IFACE or slcan:DEVICE)");
    }
    let frames = sdk::frames(command, values)?;
    let (mut b, _sim) = open_bus(bus, &TwinConfig::default())?;
    for f in &frames {
        b.send(f)?;
        println!("{f}");
    }
    Ok(())
}

fn monitor(bus: &BusConfig, count: Option<u64>, seconds: Option<f64>) -> Result<()> {
    let (mut b, _sim) = open_bus(bus, &TwinConfig::default())?;
    let deadline = match seconds {
        Some(s) if s.is_finite() && s > 0.0 && s < 1e9 => {
            Some(Instant::now() + Duration::from_secs_f64(s))
        }
        Some(s) => bail!("--seconds {s} must be in (0, 1e9)"),
        None => None,
    };
    let mut n = 0u64;
    let mut out = std::io::stdout().lock();
    while count.is_none_or(|c| n < c) && deadline.is_none_or(|d| Instant::now() < d) {
        let Some(f) = b.recv_timeout(Duration::from_millis(200))? else {
            continue;
        };
        n += 1;
        let line = match decode_any(&f) {
            Ok(m) => serde_json::to_string(&m.to_json())?,
            Err(e) => {
                serde_json::json!({"frame": f.to_string(), "error": e.to_string()}).to_string()
            }
        };
        writeln!(out, "{line}")?;
    }
    Ok(())
}

fn sim(config: Option<PathBuf>, seconds: f64, print_hz: f64) -> Result<()> {
    if !(seconds.is_finite() && seconds > 0.0 && print_hz.is_finite() && print_hz > 0.0) {
        bail!("--seconds and --print-hz must be > 0");
    }
    let cfg = match config {
        Some(p) => PiperConfig::load(&p)?,
        None => PiperConfig::single_sim(),
    };
    let mut c = connect(&cfg, true)?;
    c.arms.enable()?;
    let home = c.arms.state()?;
    let period = Duration::from_secs_f64(1.0 / cfg.control_hz);
    let print_every = (cfg.control_hz / print_hz).round().max(1.0) as u64;
    let start = Instant::now();
    let mut until_print = 0u64;
    let result = (|| -> Result<()> {
        while start.elapsed().as_secs_f64() < seconds {
            let cycle = Instant::now();
            let t = start.elapsed().as_secs_f64();
            // Demo: J1 swings ±0.3 rad, J2 lifts, the gripper opens and closes.
            let mut action = home.clone();
            for arm in action.chunks_mut(7) {
                arm[0] += 0.3 * (t * 1.5).sin() as f32;
                arm[1] += 0.2 * (1.0 - (t * 1.5).cos()) as f32;
                arm[6] = (0.035 * (1.0 - (t * 2.0).cos())) as f32;
            }
            c.arms.command(&action)?;
            c.arms.tick()?;
            if until_print == 0 {
                until_print = print_every;
                let state = c.arms.state()?;
                println!(
                    "{}",
                    serde_json::json!({"t": (t * 1000.0).round() / 1000.0, "state": state})
                );
            }
            until_print -= 1;
            std::thread::sleep(period.saturating_sub(cycle.elapsed()));
        }
        Ok(())
    })();
    // Stop and disable whatever happened above.
    let shut = c.arms.shutdown(Duration::from_millis(100));
    for (a, s) in c.arms.arms().iter().zip(&c.sims) {
        eprintln!(
            "{}: {:?}; sim {:?}",
            a.name(),
            a.safety_stats(),
            s.sim().stats()
        );
    }
    result?;
    shut?;
    Ok(())
}

fn bridge(args: BridgeArgs) -> Result<()> {
    let mut cfg = PiperConfig::load(&args.config)?;
    if let Some(n) = args.steps {
        cfg.bridge.max_steps = Some(n);
    }
    if let Some(i) = args.instruction.clone() {
        cfg.bridge.instruction = i;
    }
    if args.test_pattern {
        cfg.cameras = test_patterns(&cfg.cameras);
    }
    cfg.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(run_bridge(cfg, args))
}

/// The gRPC side runs on the runtime; the control loop on a blocking thread
/// of its own, so network hiccups never delay a command. Ctrl-C / SIGTERM is
/// watched from the start: during the connection it ends the run before
/// anything is enabled, during enabling it disables what was enabled, later
/// it holds the pose and disables.
async fn run_bridge(cfg: PiperConfig, args: BridgeArgs) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let signals = tokio::spawn(stop_on_signal(stop.clone()));
    // Buses first: a missing adapter should not cost a server session.
    let Connected { arms, sims } = connect(&cfg, args.sim)?;
    let cameras = open_cameras(&cfg.cameras)?;
    let opts = ConnectOptions {
        api_key: args.api_key.clone(),
        ..ConnectOptions::default()
    };
    let opened = GrpcPolicyLink::open_unless_stopped(&args.server, opts, open_request(&cfg), &stop)
        .await
        .with_context(|| format!("policy server {}", args.server))?;
    let Some(link) = opened else {
        signals.abort();
        eprintln!("fibvla-piper: stopped before a session was open; nothing was enabled");
        return Ok(());
    };
    if let Err(e) = check_policy(link.info(), &cfg) {
        link.close().await;
        return Err(e.into());
    }
    tracing::info!(session = link.session_id(), "session open");
    let fits = cfg.clone();
    let link = link.with_check(Arc::new(move |info: &fibvla_proto::v1::PolicyInfo| {
        check_policy(info, &fits).map_err(|e| e.to_string())
    }));
    let control = tokio::task::spawn_blocking(move || {
        let mut b = Bridge::new(&cfg, arms, cameras, link, Pacing::RealTime, stop)?;
        let result = b.run();
        let report = b.report();
        // The arms are disabled by now (the bridge's guard sees to it even
        // on a panic); the simulators stop only after that.
        let link = b.into_link();
        drop(sims);
        Ok::<_, BridgeError>((report, result, link))
    });
    let joined = control.await;
    signals.abort();
    let (report, result, link) = joined.context("the control thread panicked")??;
    link.close().await;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        eprintln!(
            "fibvla-piper: {} steps in {} episode(s), {} chunks ({} refused, {} late), {} cycles ({} holding, {} stale, {} reconnecting, {} overruns), latency p50 {:.1} ms p99 {:.1} ms",
            report.steps,
            report.episodes,
            report.chunks_received,
            report.chunks_rejected,
            report.chunks_late,
            report.ticks,
            report.hold_ticks,
            report.stale_ticks,
            report.reconnect_ticks,
            report.overruns,
            report.latency_ms.p50,
            report.latency_ms.p99
        );
    }
    match result? {
        EndReason::Finished | EndReason::Stopped => Ok(()),
        EndReason::WatchdogDisabled => {
            bail!("no fresh action for the watchdog's disable_after_ms: the arm(s) were disabled")
        }
    }
}

/// Raises `stop` on Ctrl-C or SIGTERM; the bridge then holds and disables.
async fn stop_on_signal(stop: Arc<AtomicBool>) {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    eprintln!("fibvla-piper: stopping: enabled arms hold their pose, then are disabled");
    stop.store(true, Ordering::Relaxed);
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Frames { command, values } => print_frames(&sdk::frames(&command, &values)?),
        Cmd::Decode { frames } => decode(&frames),
        Cmd::Send {
            bus,
            command,
            values,
        } => send(&bus, &command, &values),
        Cmd::Monitor {
            bus,
            count,
            seconds,
        } => monitor(&bus, count, seconds),
        Cmd::Sim {
            config,
            seconds,
            print_hz,
        } => sim(config, seconds, print_hz),
        Cmd::Bridge(args) => bridge(args),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line with the cause chain; no backtrace for input errors.
            eprintln!("fibvla-piper: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
