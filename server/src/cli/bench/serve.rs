//! `fibvla bench serve`: the server's overhead over each transport. A
//! server per batching mode runs in this process on loopback; for every
//! (batching, transport, sessions) configuration, that many clients open
//! sessions at once and stream observations, each waiting for its chunk
//! before sending the next. Overhead per request is the client's round
//! trip minus the engine's own time the reply reports. Configurations
//! take turns in short slices (rounds) so machine drift hits all alike.

use super::clients::{zenoh_peer, Client, Endpoints, Payloads, Reply, Transport};
use super::{bench_checkpoint, environment, mean, print, stats, CAMERAS};
use anyhow::{anyhow, Context, Result};
use clap::Args;
use fibvla::config::ServerConfig;
use fibvla::engine::metrics::Event;
use fibvla::model::make::Preset;
use fibvla::serve::RunningServer;
use fibvla::transport::zenoh::api as zenoh;
use serde_json::json;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Batching {
    /// The default engine: up to `max_batch` requests per model call,
    /// waiting `batch_wait_ms` for company.
    On,
    /// One request per model call, no waiting.
    Off,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Model size of the generated checkpoint.
    #[arg(long, value_enum, default_value = "tiny")]
    pub preset: Preset,
    /// History preset of the generated checkpoint.
    #[arg(long, default_value = "fibvla")]
    pub history: String,
    /// Concurrent sessions (comma-separated), one client each.
    #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
    pub sessions: Vec<usize>,
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "grpc,zenoh,openpi"
    )]
    pub transports: Vec<Transport>,
    #[arg(long, value_enum, value_delimiter = ',', default_value = "on,off")]
    pub batching: Vec<Batching>,
    /// Timed requests per configuration, split over its sessions and rounds
    /// (at least one per session and round).
    #[arg(long, default_value_t = 192)]
    pub requests: usize,
    /// Slices per configuration, interleaved with the other configurations.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Side of the raw RGB frames (two cameras) every client sends.
    #[arg(long, default_value_t = 224)]
    pub frame_size: u32,
    /// `max_batch` with batching on.
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    #[arg(long, default_value_t = 2.0)]
    pub batch_wait_ms: f64,
    #[arg(long, default_value = "target/bench-checkpoints")]
    pub dir: PathBuf,
    #[arg(long)]
    pub json: bool,
}

/// One configuration's samples.
struct Cell {
    batching: Batching,
    transport: Transport,
    sessions: usize,
    replies: Vec<Reply>,
    batch_sizes: Vec<u32>,
    chunks: usize,
    wall_s: f64,
}

/// Timed requests per session in one slice.
pub fn per_session(requests: usize, sessions: usize, rounds: usize) -> usize {
    requests.div_ceil(sessions.max(1) * rounds.max(1)).max(1)
}

fn server_config(ckpt: &std::path::Path, batching: Batching, args: &ServeArgs) -> ServerConfig {
    let mut c = ServerConfig::default();
    c.model.checkpoint = ckpt.display().to_string();
    c.grpc.listen = "127.0.0.1:0".into();
    c.http.listen = String::new();
    c.openpi.listen = "127.0.0.1:0".into();
    c.zenoh.listen = vec!["tcp/127.0.0.1:0".into()];
    c.zenoh.multicast_scouting = false;
    c.engine.max_sessions = 1024;
    c.engine.max_sessions_per_client = 1024;
    match batching {
        Batching::On => {
            c.engine.max_batch = args.max_batch;
            c.engine.batch_wait_ms = args.batch_wait_ms;
        }
        Batching::Off => {
            c.engine.max_batch = 1;
            c.engine.batch_wait_ms = 0.0;
        }
    }
    c
}

/// Batch sizes of the chunks the engine completed since `since`.
fn batch_sizes_since(server: &RunningServer, since: Instant) -> Vec<u32> {
    server
        .engine
        .metrics()
        .recent
        .snapshot()
        .into_iter()
        .filter_map(|e| match e {
            Event::Chunk { at, timing, .. } if at >= since => Some(timing.batch_size),
            _ => None,
        })
        .collect()
}

/// One slice: `sessions` clients open at once, then each sends `n + 1`
/// observations (the first, which fills no history and opens the
/// stream, is not timed). Returns the timed replies, chunks and wall time.
async fn slice(
    transport: Transport,
    at: &Endpoints,
    peers: &[zenoh::Session],
    sessions: usize,
    n: usize,
    tag: &str,
    payloads: &std::sync::Arc<Payloads>,
) -> Result<(Vec<Reply>, usize, f64)> {
    let opens = (0..sessions).map(|i| {
        let name = format!("bench-{tag}-{i}");
        let peer = peers.get(i % peers.len().max(1));
        async move { Client::open(transport, at, peer, &name, i as u64).await }
    });
    let clients: Vec<Client> = futures::future::try_join_all(opens).await?;
    let started = Instant::now();
    let tasks: Vec<_> = clients
        .into_iter()
        .map(|mut c| {
            let p = payloads.clone();
            tokio::spawn(async move {
                let mut out = Vec::with_capacity(n);
                for step in 0..=n as u64 {
                    let r = c.request(step, &p).await?;
                    if step > 0 {
                        out.push(r);
                    }
                }
                Ok::<_, anyhow::Error>((c, out))
            })
        })
        .collect();
    let mut replies = Vec::new();
    let mut clients = Vec::new();
    for t in tasks {
        let (c, r) = t.await.map_err(|e| anyhow!("client task: {e}"))??;
        replies.extend(r);
        clients.push(c);
    }
    let wall = started.elapsed().as_secs_f64();
    for c in clients {
        c.close().await;
    }
    Ok((replies, sessions * (n + 1), wall))
}

fn histogram(sizes: &[u32]) -> serde_json::Value {
    let mut counts = std::collections::BTreeMap::new();
    for s in sizes {
        *counts.entry(s.to_string()).or_insert(0usize) += 1;
    }
    json!(counts)
}

fn report(c: &Cell, args: &ServeArgs) -> serde_json::Value {
    let rt: Vec<f64> = c.replies.iter().map(|r| r.round_trip_ms).collect();
    let engine: Vec<f64> = c.replies.iter().map(|r| r.engine_ms).collect();
    let overhead: Vec<f64> = c.replies.iter().map(Reply::overhead_ms).collect();
    let sizes: Vec<f64> = c.batch_sizes.iter().map(|&b| b as f64).collect();
    let (max_batch, wait) = match c.batching {
        Batching::On => (args.max_batch, args.batch_wait_ms),
        Batching::Off => (1, 0.0),
    };
    json!({
        "transport": c.transport.name(),
        "sessions": c.sessions,
        "batching": matches!(c.batching, Batching::On),
        "max_batch": max_batch,
        "batch_wait_ms": wait,
        "round_trip": stats(&rt),
        "engine": stats(&engine),
        "overhead": stats(&overhead),
        "throughput_chunks_per_s": c.chunks as f64 / c.wall_s.max(1e-9),
        "chunks": c.chunks,
        "wall_s": c.wall_s,
        "batch_size": {
            "mean_per_request": mean(&sizes),
            "max": c.batch_sizes.iter().max(),
            "requests_by_batch_size": histogram(&c.batch_sizes),
        },
    })
}

pub fn run(args: ServeArgs) -> Result<()> {
    let history = super::super::model_tools::history_from_arg(&args.history)?;
    let ckpt = bench_checkpoint(&args.dir, args.preset, &history, &args.history, &CAMERAS)?;
    let server_rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    // Clients get a runtime of their own, as a separate process would.
    let client_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let mut servers = Vec::new();
    for &b in &args.batching {
        let server = server_rt
            .block_on(RunningServer::start(server_config(&ckpt, b, &args)))
            .context("starting the server")?;
        if !server_rt.block_on(server.wait_ready(Duration::from_secs(120))) {
            anyhow::bail!("the server never became ready");
        }
        let addr = |a: Option<std::net::SocketAddr>| a.map(|a| a.to_string()).unwrap_or_default();
        let at = Endpoints {
            grpc: format!("http://{}", addr(server.grpc)),
            openpi: format!("ws://{}", addr(server.openpi)),
            zenoh: server.zenoh.first().cloned().unwrap_or_default(),
            zenoh_prefix: "fibvla".into(),
        };
        // One peer (one link) per client, as each robot is its own.
        let zenoh_clients = if args.transports.contains(&Transport::Zenoh) {
            args.sessions.iter().copied().max().unwrap_or(1)
        } else {
            0
        };
        let peers = client_rt.block_on(futures::future::try_join_all(
            (0..zenoh_clients).map(|_| zenoh_peer(&at.zenoh)),
        ))?;
        servers.push((b, server, at, peers));
    }
    let info = servers
        .first()
        .map(|(_, s, _, _)| s.engine.info().clone())
        .ok_or_else(|| anyhow!("--batching names no mode"))?;
    let payloads = std::sync::Arc::new(Payloads::new(
        args.frame_size,
        8,
        CAMERAS.len(),
        info.state_dim as usize,
    ));

    // Warm-up: every server and transport once, not recorded.
    for (b, _, at, peers) in &servers {
        for &t in &args.transports {
            let tag = format!("warm-{b:?}-{}", t.name()).to_lowercase();
            client_rt.block_on(slice(t, at, peers, 1, 3, &tag, &payloads))?;
        }
    }

    let mut cells: Vec<Cell> = Vec::new();
    for &batching in &args.batching {
        for &transport in &args.transports {
            for &sessions in &args.sessions {
                cells.push(Cell {
                    batching,
                    transport,
                    sessions,
                    replies: vec![],
                    batch_sizes: vec![],
                    chunks: 0,
                    wall_s: 0.0,
                });
            }
        }
    }
    for round in 0..args.rounds {
        for (i, cell) in cells.iter_mut().enumerate() {
            let (_, server, at, peers) = servers
                .iter()
                .find(|(b, ..)| *b == cell.batching)
                .ok_or_else(|| anyhow!("no server for {:?}", cell.batching))?;
            let n = per_session(args.requests, cell.sessions, args.rounds);
            let tag = format!("r{round}-c{i}");
            let since = Instant::now();
            let (replies, chunks, wall) = client_rt.block_on(slice(
                cell.transport,
                at,
                peers,
                cell.sessions,
                n,
                &tag,
                &payloads,
            ))?;
            cell.batch_sizes.extend(batch_sizes_since(server, since));
            cell.replies.extend(replies);
            cell.chunks += chunks;
            cell.wall_s += wall;
            eprintln!(
                "round {round} {:?} {} x{}: {} chunks in {wall:.2} s",
                cell.batching,
                cell.transport.name(),
                cell.sessions,
                chunks
            );
        }
    }
    for (_, server, _, peers) in servers {
        for peer in peers {
            let _ = client_rt.block_on(async { peer.close().await });
        }
        server_rt.block_on(server.shutdown());
    }
    let out = json!({
        "bench": "serve",
        "preset": format!("{:?}", args.preset).to_lowercase(),
        "history": args.history,
        "checkpoint": ckpt.display().to_string(),
        "frame_size": args.frame_size,
        "cameras": CAMERAS.len(),
        "image_encoding": "raw_rgb (gRPC, Zenoh) / uint8 ndarray (openpi)",
        "observation_image_bytes": payloads.observation_bytes(),
        "execute_steps": 1,
        "requests_per_configuration": args.requests,
        "rounds": args.rounds,
        "environment": environment(),
        "results": cells.iter().map(|c| report(c, &args)).collect::<Vec<_>>(),
    });
    print(&out, args.json)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_split_over_sessions_and_rounds() {
        assert_eq!(per_session(192, 1, 3), 64);
        assert_eq!(per_session(192, 8, 3), 8);
        // 192 / 96 = 2; rounding up never gives fewer requests than asked.
        assert_eq!(per_session(192, 32, 3), 2);
        assert_eq!(per_session(100, 32, 3), 2);
        assert_eq!(per_session(1, 32, 3), 1);
        assert_eq!(per_session(10, 0, 0), 10);
    }

    #[test]
    fn batch_histogram_counts_requests() {
        let h = histogram(&[1, 2, 2, 8]);
        assert_eq!(h["1"], 1);
        assert_eq!(h["2"], 2);
        assert_eq!(h["8"], 1);
        assert!(h.get("4").is_none());
    }
}
