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
    /// One inference on a LeRobot-style batch (parity checks).
    Infer(cli::model_tools::InferArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(a) => cli::serve::run(a),
        Command::Sampling(a) => cli::sampling::run(a),
        Command::MakeCheckpoint(a) => cli::model_tools::make(a),
        Command::Infer(a) => cli::model_tools::infer(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
