//! `fibvla`: the FibVLA policy server and its tools.

mod cli;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(
    name = "fibvla",
    version,
    about = "FibVLA-serve: a history-aware VLA policy server"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the policy over gRPC, Zenoh, the openpi websocket protocol and HTTP.
    Serve(cli::serve::ServeArgs),
    /// Print a sampling scheme's offsets, coincidence counts and reuse plan.
    Sampling(cli::sampling::SamplingArgs),
    /// Write a random checkpoint in LeRobot's layout (tests, benchmarks).
    MakeCheckpoint(cli::model_tools::MakeArgs),
    /// Benchmarks (measurements printed as JSON, never assertions).
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
    /// One inference on a LeRobot-style batch (parity checks).
    Infer(cli::model_tools::InferArgs),
    /// Train a checkpoint on recorded episodes (flow matching, AdamW).
    Train(cli::train::TrainArgs),
}

/// candle asks for the thread count before every matmul, and without
/// `RAYON_NUM_THREADS` that means parsing /proc/cpuinfo each time (a third
/// of a tiny model's inference time). Resolve it once, before any thread
/// exists.
///
/// candle also runs element-wise ops on a second pool of its own, whose
/// workers spin at a barrier between ops and so compete with rayon's (the
/// matmuls, our fused kernels) for the same cores. Measured on 2 cores:
/// `bench model --preset small` vision 100 vs 140 ms with that pool at one
/// thread, a training step 0.10 vs 0.57 s (training splits each batch over
/// its own threads). So it stays at one thread unless the user sets
/// `CANDLE_NUM_THREADS`.
fn pin_thread_count() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = candle_core::utils::get_num_threads().max(1);
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

fn main() -> ExitCode {
    fibvla::allocator::tune();
    pin_thread_count();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(a) => cli::serve::run(a),
        Command::Sampling(a) => cli::sampling::run(a),
        Command::MakeCheckpoint(a) => cli::model_tools::make(a),
        Command::Infer(a) => cli::model_tools::infer(a),
        Command::Train(a) => cli::train::run(a),
        Command::Bench(c) => cli::bench::run(c),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
