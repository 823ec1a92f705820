//! `fibvla-sim`: run simulated episodes closed-loop through a FibVLA server,
//! record expert demonstrations, evaluate a checkpoint end to end, or probe
//! it open-loop on the shell-game memory task.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use fibvla_client::link::Link;
use fibvla_client::Merge;
use fibvla_proto::v1 as pb;
use fibvla_sim::clocked::{run_clocked, ClockOptions, ClockedReport, Execution};
use fibvla_sim::probe::{probe, ProbeOptions, ProbeReport};
use fibvla_sim::runner::{run_episodes, RunOptions, RunReport};
use fibvla_sim::{
    env_names, make_env, make_shell_game, record_episodes_with, EnvOptions, Environment,
    Perturbations, RecordOptions,
};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(
    name = "fibvla-sim",
    version,
    about = "Simulated episodes through a FibVLA server"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run episodes against a running server.
    Run(RunArgs),
    /// Start `fibvla serve` on a checkpoint and run episodes against it.
    Eval(EvalArgs),
    /// Record scripted expert demonstrations (the training data format).
    Record(RecordArgs),
    /// Open-loop gates for the shell-game memory task (docs/probe.md):
    /// serve a checkpoint, stream the expert's episodes, score the chunks at
    /// the decision and hold steps and under a cue swap.
    Probe(ProbeArgs),
    /// List the built-in environments.
    Envs,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum TransportArg {
    Grpc,
    Zenoh,
}

#[derive(Debug, Args, Clone)]
struct EpisodeArgs {
    /// The environment (see `fibvla-sim envs`).
    #[arg(long, default_value = "shell-game")]
    env: String,
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Episode i uses seed + i (evaluations use seeds unseen in training).
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    #[arg(long)]
    max_steps: Option<usize>,
    /// Put each episode's states and executed actions in the JSON report
    /// (lockstep only).
    #[arg(long)]
    trace: bool,
    /// lockstep: the world waits for every due chunk (results do not depend
    /// on the machine's speed). sync / async: a virtual clock at --hz, where
    /// a chunk that takes X ms arrives X·hz steps after its observation;
    /// sync holds the arm meanwhile, async executes its queue.
    #[arg(long, value_enum, default_value = "lockstep")]
    execution: ExecutionArg,
    /// Shorthand for --execution async.
    #[arg(long = "async", conflicts_with = "execution")]
    asynchronous: bool,
    /// How an arriving chunk joins the queue (async): index, rtc (the
    /// session turns on server-side real-time chunking), weighted_average,
    /// latest_only, average or conservative.
    #[arg(long, default_value = "index")]
    merge: Merge,
    /// With --merge rtc: the chunk step where the guidance ends (the
    /// session's override of the server's `[rtc] execution_horizon`).
    #[arg(long)]
    rtc_execution_horizon: Option<u32>,
    /// With --merge rtc: how the guidance fades after the delay (zeros,
    /// ones, linear or exp; the server's `[rtc] schedule` otherwise).
    #[arg(long)]
    rtc_schedule: Option<String>,
    /// The virtual clock's control rate (default: the environment's).
    #[arg(long)]
    hz: Option<f64>,
    #[command(flatten)]
    sim: SimArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ExecutionArg {
    Lockstep,
    Sync,
    Async,
}

/// What every command that plays episodes against a server shares.
#[derive(Debug, Args, Clone)]
struct SimArgs {
    /// Image side rendered by the environment.
    #[arg(long)]
    image_size: Option<u32>,
    /// A partial env config, e.g. '{"cue_steps": 10}', or @FILE holding one.
    #[arg(long, value_name = "JSON|@FILE")]
    env_config: Option<String>,
    /// Seconds to wait for a due chunk.
    #[arg(long, default_value_t = 30.0)]
    chunk_timeout: f64,
    /// Print one JSON object (the report) instead of text.
    #[arg(long)]
    json: bool,
    /// A progress bar on stderr.
    #[arg(long)]
    progress: bool,
}

#[derive(Debug, Args)]
struct RunArgs {
    /// gRPC URL (http://HOST:PORT) or, with --transport zenoh, a Zenoh endpoint (tcp/HOST:PORT).
    #[arg(long, env = "FIBVLA_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    #[arg(long, value_enum, default_value = "grpc")]
    transport: TransportArg,
    #[arg(long, default_value = "fibvla")]
    zenoh_prefix: String,
    #[arg(long, env = "FIBVLA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    #[command(flatten)]
    episodes: EpisodeArgs,
}

/// A checkpoint, served by a child `fibvla serve` unless a server is named.
#[derive(Debug, Args)]
struct ServedArgs {
    /// The checkpoint to serve.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Use this running server instead of starting one.
    #[arg(long)]
    server: Option<String>,
    /// The `fibvla` binary (default: next to this one, else on PATH).
    #[arg(long)]
    fibvla: Option<PathBuf>,
    /// Hold every answer of the started server back to at least this many
    /// ms: a GPU-size model's latency with a small one.
    #[arg(long)]
    inject_latency_ms: Option<f64>,
    /// The started server's starting-noise scale (`fibvla serve
    /// --noise-scale`; 0: deterministic chunks).
    #[arg(long, conflicts_with = "server")]
    noise_scale: Option<f32>,
}

#[derive(Debug, Args)]
struct EvalArgs {
    #[command(flatten)]
    served: ServedArgs,
    #[command(flatten)]
    episodes: EpisodeArgs,
}

#[derive(Debug, Args)]
struct RecordArgs {
    #[arg(long, default_value = "shell-game")]
    env: String,
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
    /// Std of the noise injected into executed actions (recorded actions
    /// stay the expert's).
    #[arg(long, default_value_t = 0.0)]
    noise_std: f32,
    /// Chance per step that a push starts: an offset added to the executed
    /// actions for --push-steps steps (recorded actions stay the expert's).
    #[arg(long, default_value_t = 0.0)]
    push_prob: f32,
    /// Std of a push's offset, per action dim.
    #[arg(long, default_value_t = 0.25)]
    push_std: f32,
    #[arg(long, default_value_t = 2)]
    push_steps: usize,
    /// Chance per step that a hold starts: the previous executed action is
    /// repeated for --hold-steps steps (the arm stands still).
    #[arg(long, default_value_t = 0.0)]
    hold_prob: f32,
    #[arg(long, default_value_t = 4)]
    hold_steps: usize,
    #[arg(long)]
    image_size: Option<u32>,
    /// A partial env config, e.g. '{"cue_steps": 10}', or @FILE holding one
    /// (written to meta.json's env_options.config).
    #[arg(long, value_name = "JSON|@FILE")]
    env_config: Option<String>,
    #[arg(long)]
    overwrite: bool,
}

#[derive(Debug, Args)]
struct ProbeArgs {
    #[command(flatten)]
    served: ServedArgs,
    #[arg(long, default_value_t = 120)]
    episodes: usize,
    /// Episode i uses seed + i (use seeds unseen in training).
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// The step whose chunk must stay at the cued place.
    #[arg(long, default_value_t = 30)]
    hold_step: u64,
    #[command(flatten)]
    sim: SimArgs,
}

/// `--env-config`: inline JSON or `@path`; must be an object (the env
/// rejects unknown fields when it is built).
fn parse_env_config(arg: Option<&str>) -> Result<Option<serde_json::Value>> {
    let Some(arg) = arg else { return Ok(None) };
    let (text, what) = match arg.strip_prefix('@') {
        Some(path) => (
            std::fs::read_to_string(path)
                .with_context(|| format!("reading --env-config {path}"))?,
            path.to_string(),
        ),
        None => (arg.to_string(), "--env-config".to_string()),
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{what} is not valid JSON"))?;
    if !v.is_object() {
        bail!("{what} must be a JSON object, e.g. '{{\"cue_steps\": 10}}'");
    }
    Ok(Some(v))
}

fn env_options(size: Option<u32>, config: Option<&str>) -> Result<EnvOptions> {
    Ok(EnvOptions {
        width: size,
        height: size,
        config: parse_env_config(config)?,
        ..EnvOptions::default()
    })
}

/// `--chunk-timeout`: `Duration::from_secs_f64` panics on a negative value.
fn seconds(s: f64) -> Result<Duration> {
    Duration::try_from_secs_f64(s).with_context(|| format!("--chunk-timeout {s}: not a duration"))
}

impl EpisodeArgs {
    fn env_options(&self) -> Result<EnvOptions> {
        env_options(self.sim.image_size, self.sim.env_config.as_deref())
    }

    /// The first episode's instruction, to open the session with (each
    /// episode's t = 0 prompt then replaces it: reach's varies per seed).
    fn first_instruction(&self) -> Result<String> {
        let mut env = make_env(&self.env, &self.env_options()?)?;
        env.reset(self.seed);
        Ok(env.spec().instruction)
    }

    /// The virtual clock, `None` for lockstep.
    fn clock(&self) -> Result<Option<ClockOptions>> {
        let execution = match (self.asynchronous, self.execution) {
            (true, _) | (false, ExecutionArg::Async) => Execution::Async(self.merge),
            (false, ExecutionArg::Sync) => Execution::Sync,
            (false, ExecutionArg::Lockstep) => return Ok(None),
        };
        let hz = match self.hz {
            Some(hz) => hz,
            None => f64::from(make_env(&self.env, &self.env_options()?)?.spec().control_hz),
        };
        if !(hz.is_finite() && hz > 0.0) {
            bail!("--hz {hz}: must be a positive rate");
        }
        Ok(Some(ClockOptions { hz, execution }))
    }

    /// The session to open: seeded, with the control rate on a virtual
    /// clock and real-time chunking for `--merge rtc`.
    fn open_request(&self) -> Result<pb::OpenSessionRequest> {
        let clock = self.clock()?;
        let rtc = matches!(
            clock.map(|c| c.execution),
            Some(Execution::Async(Merge::Rtc))
        );
        if !rtc && (self.rtc_execution_horizon.is_some() || self.rtc_schedule.is_some()) {
            bail!("--rtc-execution-horizon and --rtc-schedule need --execution async --merge rtc");
        }
        Ok(pb::OpenSessionRequest {
            instruction: self.first_instruction()?,
            seed: Some(0),
            control_hz: clock.map(|c| c.hz as f32),
            rtc: rtc.then(|| pb::RtcOptions {
                enabled: Some(true),
                execution_horizon: self.rtc_execution_horizon,
                schedule: self.rtc_schedule.clone(),
                ..Default::default()
            }),
            ..Default::default()
        })
    }
}

fn bar(n: usize, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(n as u64);
    b.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {msg} ({eta} left)",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    b
}

/// Either report, printed by [`print`].
enum Report {
    Lockstep(RunReport),
    Clocked(ClockedReport),
}

async fn run_against(link: &mut Link, info: &pb::PolicyInfo, args: &EpisodeArgs) -> Result<Report> {
    let mut env = make_env(&args.env, &args.env_options()?)?;
    let opts = RunOptions {
        episodes: args.episodes,
        seed: args.seed,
        max_steps: args.max_steps,
        chunk_timeout: seconds(args.sim.chunk_timeout)?,
        trace: args.trace,
    };
    let pb = bar(args.episodes, args.sim.progress);
    pb.set_prefix(args.env.clone());
    let (mut done, mut ok) = (0usize, 0usize);
    let mut progress = |success: bool| {
        done += 1;
        ok += success as usize;
        pb.set_message(format!("success {ok}/{done}"));
        pb.inc(1);
    };
    let report = match args.clock()? {
        None => Report::Lockstep(
            run_episodes(link, env.as_mut(), &opts, |e| progress(e.success)).await?,
        ),
        Some(clock) => Report::Clocked(
            run_clocked(link, env.as_mut(), &opts, &clock, info.execute_steps, |e| {
                progress(e.success)
            })
            .await?,
        ),
    };
    pb.finish_and_clear();
    Ok(report)
}

fn print(report: &Report, json: bool) -> Result<()> {
    match report {
        Report::Lockstep(r) => print_lockstep(r, json),
        Report::Clocked(r) => print_clocked(r, json),
    }
}

fn print_clocked(r: &ClockedReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(r)?);
        return Ok(());
    }
    println!(
        "{} {} at {} Hz: {}/{} successes ({:.1} %, 95 % CI {:.1}–{:.1} %), paused {:.1} steps per episode ({:.1} %), latency p50 {:.1} ms (d = {} steps), {} chunks, {} superseded",
        r.env,
        r.execution,
        r.hz,
        r.successes,
        r.episodes,
        r.success_rate * 100.0,
        r.success_ci95[0] * 100.0,
        r.success_ci95[1] * 100.0,
        r.paused_steps_per_episode,
        r.paused_fraction * 100.0,
        r.latency_ms.p50,
        r.delay_steps.p50,
        r.chunks,
        r.superseded
    );
    let b = &r.boundary;
    println!(
        "chunk boundaries: {}, |Δa| mean {:.4} p99 {:.4}, jerk mean {:.4} p99 {:.4}",
        b.boundaries, b.delta_mean, b.delta_p99, b.jerk_mean, b.jerk_p99
    );
    Ok(())
}

fn print_lockstep(report: &RunReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(report)?);
    } else {
        println!(
            "{}: {}/{} successes ({:.1} %, 95 % CI {:.1}–{:.1} %), {} steps, {} chunks, latency p50 {:.1} ms p99 {:.1} ms, {:.1} steps/s",
            report.env,
            report.successes,
            report.episodes,
            report.success_rate * 100.0,
            report.success_ci95[0] * 100.0,
            report.success_ci95[1] * 100.0,
            report.steps,
            report.chunks,
            report.latency_ms.p50,
            report.latency_ms.p99,
            report.control_loop_hz
        );
        if report.reopens > 0 {
            println!(
                "  {} session(s) lost and opened again (each restarted its episode)",
                report.reopens
            );
        }
        if let Some(m) = &report.misses {
            let median = m
                .right_target_median_distance
                .map_or(String::new(), |d| format!(" (median distance {d:.2})"));
            println!(
                "misses: {} at another target, {} at the right one but outside it{median}",
                m.wrong_target, m.right_target_outside
            );
        }
    }
    Ok(())
}

async fn open_link(
    server: &str,
    transport: TransportArg,
    prefix: &str,
    api_key: Option<String>,
    open: pb::OpenSessionRequest,
) -> Result<(Link, pb::PolicyInfo)> {
    Ok(match transport {
        TransportArg::Grpc => Link::grpc(server, api_key, open).await?,
        TransportArg::Zenoh => Link::zenoh(server, prefix, api_key, open).await?,
    })
}

/// A seeded session for `instruction`.
fn seeded(instruction: String) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        instruction,
        seed: Some(0),
        ..Default::default()
    }
}

fn fibvla_binary(explicit: Option<PathBuf>) -> PathBuf {
    if let Some(p) = explicit {
        return p;
    }
    if let Ok(me) = std::env::current_exe() {
        let sibling = me.with_file_name("fibvla");
        if sibling.exists() {
            return sibling;
        }
    }
    PathBuf::from("fibvla")
}

/// A `fibvla serve` child process, killed on drop.
struct Served(Child);

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `url` if given, else a `fibvla serve` of `checkpoint` started here.
fn server_for(served: &ServedArgs) -> Result<(Option<Served>, String)> {
    let checkpoint = &served.checkpoint;
    if !checkpoint.join("config.json").exists() {
        bail!(
            "{} is not a checkpoint directory (no config.json)",
            checkpoint.display()
        );
    }
    Ok(match &served.server {
        Some(url) => (None, url.clone()),
        None => {
            let bin = fibvla_binary(served.fibvla.clone());
            let (s, url) = serve(&bin, served)?;
            (Some(s), url)
        }
    })
}

fn print_probe(r: &ProbeReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string(r)?);
        return Ok(());
    }
    let pc = |rate: f64, ci: [f64; 2]| {
        format!(
            "{:.1} % [{:.1}, {:.1}]",
            rate * 100.0,
            ci[0] * 100.0,
            ci[1] * 100.0
        )
    };
    println!(
        "{} probe of {}: {} episodes (seeds {}..{}), decision at step {}, hold at step {}, radius {}",
        r.env,
        r.checkpoint.as_deref().unwrap_or("?"),
        r.n,
        r.seed,
        r.seed.wrapping_add(r.n as u64),
        r.decide_step,
        r.hold_step,
        r.success_radius
    );
    println!(
        "  decision: nearest is cued {}, within a place {}, within the cued {}; median distance to the nearest place {:.3}, to the centroid {:.3}",
        pc(r.decision_nearest_cued, r.decision_nearest_cued_ci95),
        pc(r.decision_within, r.decision_within_ci95),
        pc(r.decision_within_cued, r.decision_within_cued_ci95),
        r.decision_dist_nearest_median,
        r.decision_dist_centroid_median
    );
    println!(
        "  cue swap ({} replays): follows the new cue {}, shift median {:.3} mean {:.3}",
        r.swaps,
        pc(r.swap_follow_rate, r.swap_follow_rate_ci95),
        r.swap_shift_median,
        r.swap_shift_mean
    );
    println!(
        "  hold: within the cued place {}",
        pc(r.hold_within_cued, r.hold_within_cued_ci95)
    );
    println!("  {} chunks in {:.1} s", r.chunks, r.wall_s);
    Ok(())
}

fn serve(bin: &std::path::Path, served: &ServedArgs) -> Result<(Served, String)> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let mut command = Command::new(bin);
    command
        .args(["serve", "--checkpoint"])
        .arg(&served.checkpoint);
    if let Some(ms) = served.inject_latency_ms {
        command.arg("--inject-latency-ms").arg(ms.to_string());
    }
    if let Some(scale) = served.noise_scale {
        command.arg("--noise-scale").arg(scale.to_string());
    }
    let child = command
        .args([
            "--grpc-addr",
            &format!("127.0.0.1:{port}"),
            "--http-addr",
            "",
            "--openpi-addr",
            "",
            "--no-zenoh",
            "--log-level",
            "warn",
        ])
        .stdout(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {} (build it, or pass --fibvla)", bin.display()))?;
    Ok((Served(child), format!("http://127.0.0.1:{port}")))
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Cmd::Envs => {
            for name in env_names() {
                let env = make_env(name, &EnvOptions::default())?;
                let s = env.spec();
                println!(
                    "{name}: {:?} — state {}, action {}, {} steps max: {}",
                    s.cameras.iter().map(|c| &c.name).collect::<Vec<_>>(),
                    s.state_dim,
                    s.action_dim,
                    s.max_steps,
                    s.instruction
                );
            }
        }
        Cmd::Run(a) => {
            let open = a.episodes.open_request()?;
            let (mut link, info) = open_link(
                &a.server,
                a.transport,
                &a.zenoh_prefix,
                a.api_key.clone(),
                open,
            )
            .await?;
            let report = run_against(&mut link, &info, &a.episodes).await;
            link.close().await;
            print(&report?, a.episodes.sim.json)?;
        }
        Cmd::Eval(a) => {
            // Fail on a bad --env-config before starting a server.
            let open = a.episodes.open_request()?;
            let (_served, url) = server_for(&a.served)?;
            let (mut link, info) =
                open_link(&url, TransportArg::Grpc, "fibvla", None, open).await?;
            let report = run_against(&mut link, &info, &a.episodes).await;
            link.close().await;
            print(&report?, a.episodes.sim.json)?;
        }
        Cmd::Record(a) => {
            let opts = RecordOptions {
                env: env_options(a.image_size, a.env_config.as_deref())?,
                noise_std: a.noise_std,
                perturbations: Perturbations {
                    push_prob: a.push_prob,
                    push_std: a.push_std,
                    push_steps: a.push_steps,
                    hold_prob: a.hold_prob,
                    hold_steps: a.hold_steps,
                },
                overwrite: a.overwrite,
            };
            let pb = bar(a.episodes, true);
            pb.set_prefix(a.env.clone());
            let mut env = make_env(&a.env, &opts.env)?;
            let summary = record_episodes_with(
                env.as_mut(),
                a.episodes,
                a.seed,
                &a.out,
                &opts,
                &mut |_, _| pb.inc(1),
            )?;
            pb.finish_and_clear();
            println!(
                "recorded {} {} episodes ({} frames, expert success {:.1} %) to {}",
                summary.episodes,
                a.env,
                summary.frames,
                summary.success_rate() * 100.0,
                a.out.display()
            );
        }
        Cmd::Probe(a) => {
            let mut env =
                make_shell_game(&env_options(a.sim.image_size, a.sim.env_config.as_deref())?)?;
            let opts = ProbeOptions {
                episodes: a.episodes,
                seed: a.seed,
                hold_step: a.hold_step,
                chunk_timeout: seconds(a.sim.chunk_timeout)?,
            };
            let (_served, url) = server_for(&a.served)?;
            let instruction = env.spec().instruction;
            let (mut link, _) = open_link(
                &url,
                TransportArg::Grpc,
                "fibvla",
                None,
                seeded(instruction),
            )
            .await?;
            let pb = bar(a.episodes, a.sim.progress);
            pb.set_prefix("probe");
            let report = probe(&mut link, &mut env, &opts, |_| pb.inc(1)).await;
            pb.finish_and_clear();
            link.close().await;
            let mut report = report?;
            report.checkpoint = Some(a.served.checkpoint.display().to_string());
            print_probe(&report, a.sim.json)?;
        }
    }
    Ok(())
}
