//! `fibvla-client`: opens a session and streams synthetic observations for
//! N steps, printing each chunk's step and latency.

use anyhow::{Context, Result};
use clap::Parser;
use fibvla_client::synthetic::{observation, Encoding};
use fibvla_client::{ConnectOptions, PolicyClient};
use fibvla_proto::v1 as pb;
use std::time::{Duration, Instant};

#[derive(Debug, Parser)]
#[command(
    name = "fibvla-client",
    version,
    about = "Stream synthetic observations to a FibVLA server"
)]
struct Args {
    /// Server URL.
    #[arg(long, env = "FIBVLA_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Control steps to stream.
    #[arg(long, default_value_t = 30)]
    steps: u64,
    #[arg(long, default_value = "pick up the cube")]
    instruction: String,
    /// Image size sent (the server resizes with padding).
    #[arg(long, default_value_t = 64)]
    width: u32,
    #[arg(long, default_value_t = 48)]
    height: u32,
    #[arg(long, value_enum, default_value = "jpeg")]
    encoding: Encoding,
    /// Control rate; 0 streams as fast as possible.
    #[arg(long, default_value_t = 0.0)]
    hz: f64,
    /// Use unary Infer at every aligned step instead of the stream.
    #[arg(long)]
    unary: bool,
    #[arg(long, env = "FIBVLA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Print one JSON line per chunk and a summary object.
    #[arg(long)]
    json: bool,
}

fn report(json: bool, c: &pb::ActionChunk, rtt_ms: f64) {
    let t = c.timing.unwrap_or_default();
    if json {
        println!(
            "{}",
            serde_json::json!({"start_step": c.start_step, "horizon": c.horizon, "execute_steps": c.execute_steps,
                "aligned": c.aligned, "server_ms": t.total_ms, "round_trip_ms": rtt_ms, "first_action": &c.actions[..c.action_dim as usize]})
        );
    } else {
        println!(
            "chunk at step {:>4}: {} x {} actions, execute {}, server {:.1} ms, round trip {:.1} ms",
            c.start_step, c.horizon, c.action_dim, c.execute_steps, t.total_ms, rtt_ms
        );
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    let args = Args::parse();
    let mut client = PolicyClient::connect(
        &args.server,
        ConnectOptions {
            api_key: args.api_key.clone(),
            ..ConnectOptions::default()
        },
    )
    .await?;
    let session = client
        .open_session(pb::OpenSessionRequest {
            instruction: args.instruction.clone(),
            ..Default::default()
        })
        .await
        .context("opening a session")?;
    let info = session.info.clone();
    if !args.json {
        println!(
            "session {} on {} (cameras {:?}, state {}, action {}, chunk {}, L = {}, K = {:?})",
            session.id,
            args.server,
            info.cameras,
            info.state_dim,
            info.action_dim,
            info.chunk_length,
            info.execute_steps,
            info.offsets
        );
    }
    let period = (args.hz > 0.0).then(|| Duration::from_secs_f64(1.0 / args.hz));
    let size = (args.width, args.height);
    let mut latencies = Vec::new();
    if args.unary {
        for step in 0..args.steps {
            if step % info.execute_steps.max(1) as u64 == 0 {
                let sent = Instant::now();
                let obs = observation(
                    &session.id,
                    step,
                    &info.cameras,
                    info.state_dim as usize,
                    size,
                    args.encoding,
                );
                let c = client.infer(obs).await?;
                let rtt = sent.elapsed().as_secs_f64() * 1e3;
                latencies.push(rtt);
                report(args.json, &c, rtt);
            }
            if let Some(p) = period {
                tokio::time::sleep(p).await;
            }
        }
    } else {
        let (tx, mut rx) = client.stream_session(&session.id).await?;
        let (stamp_tx, mut stamp_rx) = tokio::sync::mpsc::unbounded_channel::<(u64, Instant)>();
        let json = args.json;
        let printer = tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut sent_at = std::collections::HashMap::new();
            while let Some(c) = rx.next().await? {
                while let Ok((s, t)) = stamp_rx.try_recv() {
                    sent_at.insert(s, t);
                }
                let rtt = sent_at
                    .get(&c.start_step)
                    .map_or(0.0, |t: &Instant| t.elapsed().as_secs_f64() * 1e3);
                lat.push(rtt);
                report(json, &c, rtt);
            }
            Ok::<Vec<f64>, anyhow::Error>(lat)
        });
        for step in 0..args.steps {
            let obs = observation(
                &session.id,
                step,
                &info.cameras,
                info.state_dim as usize,
                size,
                args.encoding,
            );
            let _ = stamp_tx.send((step, Instant::now()));
            tx.send(obs).await?;
            if let Some(p) = period {
                tokio::time::sleep(p).await;
            }
        }
        drop(tx);
        latencies = printer.await??;
    }
    client.close(&session.id).await.ok();
    latencies.sort_by(|a, b| a.total_cmp(b));
    let pct = |q: f64| {
        latencies
            .get(((q * latencies.len() as f64).ceil() as usize).saturating_sub(1))
            .copied()
            .unwrap_or(0.0)
    };
    if args.json {
        println!(
            "{}",
            serde_json::json!({"session_id": session.id, "steps": args.steps, "chunks": latencies.len(),
            "round_trip_ms": {"p50": pct(0.5), "p90": pct(0.9), "p99": pct(0.99)}})
        );
    } else {
        println!(
            "{} chunks over {} steps; round trip p50 {:.1} ms, p99 {:.1} ms",
            latencies.len(),
            args.steps,
            pct(0.5),
            pct(0.99)
        );
    }
    Ok(())
}
