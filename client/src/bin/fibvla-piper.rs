//! fibvla-piper: Agilex Piper CAN tooling — encode SDK calls to frames,
//! decode frames, talk to a bus, run the simulated arm. See docs/piper.md.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use fibvla_client::piper::config::BusConfig;
use fibvla_client::piper::group::{connect, open_bus};
use fibvla_client::piper::sim::SimConfig;
use fibvla_client::piper::{decode_any, sdk, CanFrame, PiperConfig};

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
    /// Stream camera + state to the policy server and execute its actions
    /// (wired by the gRPC client; `--sim` swaps every arm for a simulated one).
    Bridge {
        #[arg(long, default_value = "configs/piper.toml")]
        config: PathBuf,
        #[arg(long)]
        sim: bool,
    },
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
    let (mut b, _sim) = open_bus(bus, &SimConfig::default())?;
    for f in &frames {
        b.send(f)?;
        println!("{f}");
    }
    Ok(())
}

fn monitor(bus: &BusConfig, count: Option<u64>, seconds: Option<f64>) -> Result<()> {
    let (mut b, _sim) = open_bus(bus, &SimConfig::default())?;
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
        Cmd::Bridge { config, sim } => {
            let cfg = PiperConfig::load(&config)?;
            bail!(
                "bridge is not wired to the policy server yet ({} arm(s), {}-d state, sim = {sim})",
                cfg.arms.len(),
                cfg.state_dim()
            )
        }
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
