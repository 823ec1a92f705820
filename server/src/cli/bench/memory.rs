//! `fibvla bench memory`: resident memory of a server process holding N
//! idle sessions (opened, no frames) and N active ones (streamed past the
//! longest offset, so every frame store is full), and the bytes the engine
//! says each session holds against what the retention rule predicts.
//!
//! Each N is measured in a child process of its own: the allocator keeps
//! what a bigger run touched, so one process for all N would report the
//! largest N's high-water mark for every later one.

use super::{bench_checkpoint, environment, mean, moving_frame, moving_rgb, print, CAMERAS};
use anyhow::{anyhow, bail, Context, Result};
use bytes::Bytes;
use clap::{Args, ValueEnum};
use fibvla::config::ServerConfig;
use fibvla::engine::{luma_bytes, ChunkWhen, Engine, ImageInput, Observation, OpenSession};
use fibvla::imaging::ImageFormat;
use fibvla::model::make::Preset;
use fibvla::serve::RunningServer;
use fibvla::temporal::{SamplingSet, Schedule};
use serde_json::json;
use std::collections::BTreeSet;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Encoding {
    Jpeg,
    Raw,
}

#[derive(Debug, Args)]
pub struct MemoryArgs {
    #[arg(long, value_enum, default_value = "tiny")]
    pub preset: Preset,
    #[arg(long, default_value = "fibvla")]
    pub history: String,
    /// Session counts (comma-separated), one child process each.
    #[arg(long, value_delimiter = ',', default_value = "1,32,128")]
    pub sessions: Vec<usize>,
    /// Side of the frames (two cameras) every session receives.
    #[arg(long, default_value_t = 224)]
    pub frame_size: u32,
    /// How frames arrive (the engine keeps them as received).
    #[arg(long, value_enum, default_value = "jpeg")]
    pub encoding: Encoding,
    #[arg(long, default_value = "target/bench-checkpoints")]
    pub dir: PathBuf,
    #[arg(long)]
    pub json: bool,
    /// Internal: measure this many sessions in this process and print one
    /// JSON line (what the parent runs per session count).
    #[arg(long, hide = true)]
    pub child: Option<usize>,
}

/// What the retention rule keeps of one camera after a frame at every step
/// `episode_start..=last`, caches on: the frames inside the history window,
/// raw unless `stands_in` says the prepared luma replaces the raw frame
/// (then the luma stays while the window holds the frame); prepared (luma)
/// frames some later aligned request samples; pixels of the current frame
/// only; and the motion masks between those that earlier aligned requests
/// computed. Frame stacking (which keeps pixels until tokens exist) is not
/// modelled.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Retained {
    pub window: Vec<u64>,
    pub raw: Vec<u64>,
    pub prepared: Vec<u64>,
    pub pixels: Vec<u64>,
    pub pairs: Vec<(u64, u64)>,
    /// The next request's hindsight image, folded ahead at `last` (the
    /// step before a due one).
    pub ahead: bool,
}

pub fn predict_retained(
    schedule: &Schedule,
    last: u64,
    motion_masks: bool,
    stands_in: impl Fn(u64) -> bool,
) -> Retained {
    let start = schedule.episode_start();
    let hold = |s: u64| (s < last).then_some(s + 1);
    // After step `last` the next chunk is due at the first aligned step after it.
    let next_due = schedule.next_aligned(last + 1);
    let window: Vec<u64> = (start..=last)
        .filter(|&s| schedule.in_window(hold(s), last + 1))
        .collect();
    let decoded = |s: u64| {
        stands_in(s) || schedule.is_aligned(s) || schedule.last_needed(s, Some(s + 1)).is_some()
    };
    let needed = |s: u64| {
        decoded(s)
            && schedule
                .last_needed(s, hold(s))
                .is_some_and(|l| l >= next_due)
    };
    let raw = window.iter().copied().filter(|&s| !stands_in(s)).collect();
    let prepared: Vec<u64> = window
        .iter()
        .copied()
        .filter(|&s| stands_in(s) || needed(s))
        .collect();
    let pixels = prepared.iter().copied().filter(|&s| s == last).collect();
    let mut pairs = BTreeSet::new();
    // At the step before a due one the session folds that request's
    // hindsight image over its older pairs (all but the newest).
    let ahead = motion_masks && next_due == last + 1 && !schedule.is_aligned(last);
    if motion_masks {
        let kept: BTreeSet<u64> = window.iter().copied().filter(|&s| needed(s)).collect();
        let ks = schedule.set().with_zero();
        let mut keep_pairs = |t: u64, ks: &[u32]| {
            for w in ks.windows(2) {
                let (newer, older) = (schedule.clamp(t, w[0]), schedule.clamp(t, w[1]));
                if newer != older && kept.contains(&newer) && kept.contains(&older) {
                    pairs.insert((newer, older));
                }
            }
        };
        let mut t = schedule.origin();
        while t <= last {
            keep_pairs(t, ks);
            t += schedule.execute_steps() as u64;
        }
        if ahead {
            keep_pairs(last + 1, &ks[1..]);
        }
    }
    Retained {
        window,
        raw,
        prepared,
        pixels,
        pairs: pairs.into_iter().collect(),
        ahead,
    }
}

/// Bytes of one camera's retained frames: raw as received, luma as f32,
/// pixels as 3 f32 planes, masks one byte per pixel (model resolution).
pub fn retained_bytes(r: &Retained, raw_len: impl Fn(u64) -> usize, image_size: usize) -> usize {
    let px = image_size * image_size;
    r.raw.iter().map(|&s| raw_len(s)).sum::<usize>()
        + r.prepared.len() * px * 4
        + r.pixels.len() * px * 3 * 4
        + r.pairs.len() * px
        + usize::from(r.ahead) * px * 3 * 4
}

/// This process's resident set, in KiB (`VmRSS` of /proc/self/status).
fn vm_rss_kib() -> Result<u64> {
    let status = std::fs::read_to_string("/proc/self/status").context("/proc/self/status")?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .ok_or_else(|| anyhow!("no VmRSS in /proc/self/status"))
}

pub fn run(args: MemoryArgs) -> Result<()> {
    let history = super::super::model_tools::history_from_arg(&args.history)?;
    let ckpt = bench_checkpoint(&args.dir, args.preset, &history, &args.history, &CAMERAS)?;
    if let Some(n) = args.child {
        let out = measure(&args, &ckpt, n)?;
        return print(&out, true);
    }
    let exe = std::env::current_exe().context("locating this executable")?;
    let name = |v: &dyn Fn() -> Option<clap::builder::PossibleValue>| {
        v().map(|p| p.get_name().to_string()).unwrap_or_default()
    };
    let preset = name(&|| args.preset.to_possible_value());
    let encoding = name(&|| args.encoding.to_possible_value());
    let mut results = Vec::new();
    for &n in &args.sessions {
        let out = std::process::Command::new(&exe)
            .args(["bench", "memory", "--child", &n.to_string()])
            .args(["--preset", &preset, "--history", &args.history])
            .args(["--frame-size", &args.frame_size.to_string()])
            .args(["--encoding", &encoding])
            .arg("--dir")
            .arg(&args.dir)
            .stderr(std::process::Stdio::inherit())
            .output()
            .context("running the measuring child")?;
        if !out.status.success() {
            bail!("the child for {n} sessions failed ({})", out.status);
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text
            .lines()
            .last()
            .ok_or_else(|| anyhow!("child printed nothing"))?;
        results.push(serde_json::from_str::<serde_json::Value>(line)?);
        eprintln!("{n} sessions measured");
    }
    let out = json!({
        "bench": "memory",
        "preset": preset,
        "history": args.history,
        "frame_size": args.frame_size,
        "cameras": CAMERAS.len(),
        "encoding": encoding,
        "environment": environment(),
        "results": results,
    });
    print(&out, args.json)
}

/// Feeds step `step` to every session, 32 at a time (the engine's queue
/// holds 64), waiting for the chunks that are due.
async fn feed(
    engine: &Engine,
    ids: &[String],
    step: u64,
    frames: &[Bytes],
    raw: Option<u32>,
) -> Result<()> {
    let info = engine.info();
    for group in ids.chunks(32) {
        let calls = group.iter().map(|id| {
            let obs = Observation {
                session_id: id.clone(),
                step,
                images: info
                    .cameras
                    .iter()
                    .zip(frames)
                    .map(|(c, f)| ImageInput {
                        camera: c.clone(),
                        format: if raw.is_some() {
                            ImageFormat::RawRgb
                        } else {
                            ImageFormat::Jpeg
                        },
                        width: raw.unwrap_or(0),
                        height: raw.unwrap_or(0),
                        // A copy per session, as a transport decodes each
                        // message into its own buffer: shared bytes would
                        // hide the frames from the resident set.
                        data: Bytes::copy_from_slice(f),
                    })
                    .collect(),
                state: vec![0.1; info.state_dim as usize],
                prompt: None,
                rtc_delay: None,
                resent: false,
            };
            async move {
                if let Some(ticket) = engine.observe(obs, ChunkWhen::Due).await? {
                    ticket.wait().await?;
                }
                Ok::<_, anyhow::Error>(())
            }
        });
        futures::future::try_join_all(calls).await?;
    }
    Ok(())
}

/// Per-session accounting summed over the engine's sessions.
fn held(engine: &Engine) -> (Vec<f64>, Vec<f64>) {
    let s = engine.list_sessions();
    (
        s.iter().map(|x| x.bytes_held as f64).collect(),
        s.iter().map(|x| x.frames_held as f64).collect(),
    )
}

fn measure(args: &MemoryArgs, ckpt: &std::path::Path, n: usize) -> Result<serde_json::Value> {
    let rss_start = vm_rss_kib()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let mut c = ServerConfig::default();
    c.model.checkpoint = ckpt.display().to_string();
    c.grpc.listen = "127.0.0.1:0".into();
    c.http.listen = String::new();
    c.openpi.listen = "127.0.0.1:0".into();
    c.zenoh.listen = vec!["tcp/127.0.0.1:0".into()];
    c.zenoh.multicast_scouting = false;
    c.engine.max_sessions = n.max(1);
    c.engine.max_sessions_per_client = n.max(1);
    let server = rt.block_on(RunningServer::start(c))?;
    if !rt.block_on(server.wait_ready(Duration::from_secs(120))) {
        bail!("the server never became ready");
    }
    let engine = server.engine.clone();
    let info = engine.info().clone();
    let rss_server = vm_rss_kib()?;

    let ids: Vec<String> = rt.block_on(async {
        let mut ids = Vec::with_capacity(n);
        for i in 0..n {
            let opened = engine
                .open_session(OpenSession {
                    instruction: "put the bowl on the plate".into(),
                    seed: Some(i as u64),
                    client: "bench".into(),
                    ..OpenSession::default()
                })
                .await?;
            ids.push(opened.session_id);
        }
        Ok::<_, anyhow::Error>(ids)
    })?;
    let rss_idle = vm_rss_kib()?;
    let (idle_bytes, _) = held(&engine);

    let l = info.execute_steps.max(1);
    let max_offset = info.offsets.iter().copied().max().unwrap_or(0) as u64;
    let last = max_offset + 2 * l as u64;
    let size = args.frame_size;
    let raw = (args.encoding == Encoding::Raw).then_some(size);
    let frames: Vec<Vec<Bytes>> = (0..=last)
        .map(|step| {
            (0..CAMERAS.len() as u32)
                .map(|cam| match args.encoding {
                    Encoding::Jpeg => Bytes::from(moving_frame(step, size, cam)),
                    Encoding::Raw => Bytes::from(moving_rgb(step, size, cam).into_raw()),
                })
                .collect()
        })
        .collect();
    for (step, f) in frames.iter().enumerate() {
        rt.block_on(feed(&engine, &ids, step as u64, f, raw))?;
    }
    let rss_active = vm_rss_kib()?;
    let (bytes, frames_held) = held(&engine);

    let set = SamplingSet::new(info.offsets.clone()).map_err(|e| anyhow!("{e}"))?;
    let schedule = Schedule::new(set, l, 0);
    let image_size = info.image_width as usize;
    let prediction = (info.fusion != "stack").then(|| {
        let per_camera: Vec<(Retained, usize)> = (0..CAMERAS.len())
            .map(|cam| {
                let raw_len = |s: u64| frames[s as usize][cam].len();
                let stands_in = |s: u64| luma_bytes(image_size) < raw_len(s);
                let masks = !matches!(info.fusion.as_str(), "none");
                let r = predict_retained(&schedule, last, masks, stands_in);
                let bytes = retained_bytes(&r, raw_len, image_size);
                (r, bytes)
            })
            .collect();
        let (r, _) = &per_camera[0];
        json!({
            "bytes": per_camera.iter().map(|(_, b)| b).sum::<usize>(),
            "per_camera": {
                "window_frames": r.window.len(),
                "raw_frames": r.raw.len(),
                "prepared_frames": r.prepared.len(),
                "pixel_frames": r.pixels.len(),
                "motion_masks": r.pairs.len(),
            },
            "frames": per_camera.iter().map(|(r, _)| r.window.len()).sum::<usize>(),
        })
    });
    // The last hindsight image per camera (3 f32 planes) stays with the
    // session for the dashboard; the engine's accounting leaves it out.
    let hindsight = if matches!(info.fusion.as_str(), "channels" | "slot") {
        CAMERAS.len() * 3 * image_size * image_size * 4
    } else {
        0
    };
    let kib = |v: u64| v as f64;
    let per_session = |rss: u64| (rss.saturating_sub(rss_server) * 1024) as f64 / n.max(1) as f64;
    let out = json!({
        "sessions": n,
        "steps_per_session": last + 1,
        "execute_steps": l,
        "max_offset": max_offset,
        "image_size": image_size,
        "frame_bytes_mean": super::mean(&frames.iter().flatten().map(|f| f.len() as f64).collect::<Vec<_>>()),
        "rss_kib": {
            "start": kib(rss_start),
            "server_ready": kib(rss_server),
            "idle": kib(rss_idle),
            "active": kib(rss_active),
        },
        "rss_bytes_per_session": {
            "idle": per_session(rss_idle),
            "active": per_session(rss_active),
        },
        "engine_bytes_held_per_session": {
            "idle": mean(&idle_bytes),
            "active": mean(&bytes),
            "active_min": bytes.iter().copied().fold(f64::INFINITY, f64::min),
            "active_max": bytes.iter().copied().fold(0.0, f64::max),
        },
        "engine_frames_held_per_session": mean(&frames_held),
        "predicted_per_session": prediction,
        "hindsight_bytes_not_in_accounting": hindsight,
        "environment": environment(),
    });
    rt.block_on(server.shutdown());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(offsets: &[u32], l: u32) -> Schedule {
        Schedule::new(SamplingSet::new(offsets.to_vec()).unwrap(), l, 0)
    }

    /// K' = {0, 1, 2}, a request every step, ten steps seen: the next
    /// request (11) samples 11, 10 and 9, so 9 and 10 stay raw and
    /// prepared, only 10 (current) keeps pixels, and of the masks the
    /// requests computed only (10, 9) joins two kept frames.
    #[test]
    fn dense_every_step() {
        let r = predict_retained(&schedule(&[1, 2], 1), 10, true, |_| false);
        assert_eq!(r.window, vec![9, 10]);
        assert_eq!(r.raw, vec![9, 10]);
        assert_eq!(r.prepared, vec![9, 10]);
        assert_eq!(r.pixels, vec![10]);
        assert_eq!(r.pairs, vec![(10, 9)]);
        let no_masks = predict_retained(&schedule(&[1, 2], 1), 10, false, |_| false);
        assert!(no_masks.pairs.is_empty());
    }

    /// K' = {0, 1, 3}, L = 2, steps 0..=6 (requests at 0, 2, 4, 6; next
    /// at 8 samples 8, 7, 5; then 10 samples 10, 9, 7): the window keeps
    /// 4, 5, 6 raw; 4 is never sampled again, 5 is, 6 is current. The
    /// request at 6 computed (6, 5) and (5, 3); only the first survives.
    #[test]
    fn sparse_offsets_every_other_step() {
        let r = predict_retained(&schedule(&[1, 3], 2), 6, true, |_| false);
        assert_eq!(r.raw, vec![4, 5, 6]);
        assert_eq!(r.prepared, vec![5, 6]);
        assert_eq!(r.pixels, vec![6]);
        assert_eq!(r.pairs, vec![(6, 5)]);
        // 32 px model input, raw frames of 100 bytes: 3 raw + 2 luma + 1
        // pixel frame + 1 mask.
        let px = 32 * 32;
        assert_eq!(
            retained_bytes(&r, |_| 100, 32),
            300 + 2 * px * 4 + px * 12 + px
        );
    }

    /// The same with raw frames larger than the luma: every window frame
    /// is kept as luma instead (4 too, for off-schedule requests), the
    /// masks are still only those between frames aligned requests read.
    #[test]
    fn luma_stands_in_for_large_raw_frames() {
        let r = predict_retained(&schedule(&[1, 3], 2), 6, true, |_| true);
        assert_eq!(r.window, vec![4, 5, 6]);
        assert!(r.raw.is_empty());
        assert_eq!(r.prepared, vec![4, 5, 6]);
        assert_eq!(r.pixels, vec![6]);
        assert_eq!(r.pairs, vec![(6, 5)]);
        let px = 32 * 32;
        assert_eq!(
            retained_bytes(&r, |_| 10_000, 32),
            3 * px * 4 + px * 12 + px
        );
    }

    /// K' = {0, 1, 3}, L = 2, steps 0..=7: 7 is the step before the due 8,
    /// so the session has folded 8's hindsight image over (7, 5), its only
    /// pair without 8's frame, and holds that mask and the folded image.
    #[test]
    fn the_step_before_a_due_one_holds_the_image_folded_ahead() {
        let r = predict_retained(&schedule(&[1, 3], 2), 7, true, |_| false);
        assert!(r.ahead);
        assert_eq!(r.pairs, vec![(7, 5)]);
        let px = 32 * 32;
        let without = Retained {
            ahead: false,
            ..r.clone()
        };
        assert_eq!(
            retained_bytes(&r, |_| 100, 32),
            retained_bytes(&without, |_| 100, 32) + px * 12
        );
        assert!(!predict_retained(&schedule(&[1, 3], 2), 6, true, |_| false).ahead);
        assert!(!predict_retained(&schedule(&[1, 3], 2), 7, false, |_| false).ahead);
    }

    #[test]
    fn rss_is_readable() {
        assert!(vm_rss_kib().unwrap() > 0);
    }
}
