//! Runs episodes of a simulated environment closed-loop through a FibVLA
//! server: an observation every control step, the chunk's actions executed
//! through the action queue, success and latency per episode.
//!
//! Evaluation runs synchronously, as openpi's LIBERO loop does: at a step
//! where a chunk is due the runner waits for it, so results do not depend
//! on how fast the machine happens to be.

use crate::action_queue::ActionQueue;
use crate::link::{Link, LinkError};
use crate::sim::{Environment, Frame};
use fibvla_proto::v1 as pb;
use serde::Serialize;
use std::time::{Duration, Instant};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum RunError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("environment: {0}")]
    Env(#[from] crate::sim::EnvError),
    #[error("the server's chunk is unusable: {0}")]
    Queue(#[from] crate::action_queue::QueueError),
    #[error("at step {step}: {message}")]
    Protocol { step: u64, message: String },
}

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub episodes: usize,
    /// Episode i uses seed `seed + i`.
    pub seed: u64,
    /// Cap on steps per episode (default: the environment's).
    pub max_steps: Option<usize>,
    pub chunk_timeout: Duration,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    pub seed: u64,
    pub steps: usize,
    pub success: bool,
    pub chunks: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    pub fn of(samples: &[f64]) -> Self {
        let mut s = samples.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| {
            if s.is_empty() {
                0.0
            } else {
                s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1]
            }
        };
        Self {
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            max: s.last().copied().unwrap_or(0.0),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub env: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Wilson score 95 % interval of the success rate.
    pub success_ci95: [f64; 2],
    pub steps: usize,
    pub actions_received: usize,
    pub chunks: usize,
    /// Observation sent → chunk received, ms.
    pub latency_ms: Percentiles,
    /// Server-side total per chunk, ms.
    pub server_latency_ms: Percentiles,
    pub control_loop_hz: f64,
    pub wall_s: f64,
    pub per_episode: Vec<EpisodeReport>,
}

/// The Wilson score interval for `k` successes in `n` trials at 95 %.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (z, n_f) = (1.959_963_984_540_054_f64, n as f64);
    let p = k as f64 / n_f;
    let denom = 1.0 + z * z / n_f;
    let centre = (p + z * z / (2.0 * n_f)) / denom;
    let half = z * ((p * (1.0 - p) / n_f) + z * z / (4.0 * n_f * n_f)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// An environment frame as a protobuf observation (raw RGB: exact pixels).
pub fn frame_to_observation(frame: &Frame, step: u64, prompt: Option<String>) -> pb::Observation {
    pb::Observation {
        session_id: String::new(),
        step,
        images: frame
            .images
            .iter()
            .map(|(name, img)| pb::Image {
                camera: name.clone(),
                width: img.width(),
                height: img.height(),
                data: Some(pb::image::Data::RawRgb(img.as_raw().clone().into())),
            })
            .collect(),
        state: frame.state.clone(),
        prompt,
    }
}

/// Runs `opts.episodes` episodes; `on_episode` sees each result (progress).
pub async fn run_episodes(
    link: &mut Link,
    env: &mut dyn Environment,
    opts: &RunOptions,
    mut on_episode: impl FnMut(&EpisodeReport),
) -> Result<RunReport, RunError> {
    let spec = env.spec();
    let started = Instant::now();
    let (mut latencies, mut server_ms) = (Vec::new(), Vec::new());
    let (mut steps_total, mut actions_received, mut chunks_total) = (0, 0, 0);
    let mut per_episode = Vec::with_capacity(opts.episodes);
    let max_steps = opts.max_steps.unwrap_or(spec.max_steps).min(spec.max_steps);
    for i in 0..opts.episodes {
        if i > 0 {
            link.reset().await?;
        }
        let seed = opts.seed + i as u64;
        let mut frame = env.reset(seed);
        let mut queue = ActionQueue::new(spec.action_dim);
        let mut due = 0u64;
        let (mut success, mut chunks, mut steps) = (false, 0, 0);
        for t in 0..max_steps as u64 {
            let prompt = (t == 0).then(|| spec.instruction.clone());
            let sent = Instant::now();
            link.send(frame_to_observation(&frame, t, prompt)).await?;
            if t >= due {
                // Chunks arrive in step order; the one for step t is due now.
                loop {
                    let c = link.next_chunk(opts.chunk_timeout).await?;
                    if c.start_step > t {
                        return Err(RunError::Protocol {
                            step: t,
                            message: format!("received a chunk for future step {}", c.start_step),
                        });
                    }
                    queue.push(&c)?;
                    actions_received += c.horizon as usize;
                    chunks += 1;
                    if let Some(tm) = &c.timing {
                        server_ms.push(tm.total_ms);
                    }
                    if c.start_step == t {
                        latencies.push(sent.elapsed().as_secs_f64() * 1e3);
                        due = c.next_step.max(t + 1);
                        break;
                    }
                }
                queue.prune(t);
            }
            let action = queue.action_at(t).ok_or_else(|| RunError::Protocol {
                step: t,
                message: "no chunk covers this step".into(),
            })?;
            let out = env.step(action)?;
            steps += 1;
            frame = out.frame;
            if out.done {
                success = out.success;
                break;
            }
            success = out.success;
        }
        steps_total += steps;
        chunks_total += chunks;
        let report = EpisodeReport {
            seed,
            steps,
            success,
            chunks,
        };
        on_episode(&report);
        per_episode.push(report);
    }
    let successes = per_episode.iter().filter(|e| e.success).count();
    let wall = started.elapsed().as_secs_f64();
    Ok(RunReport {
        env: spec.name.clone(),
        episodes: per_episode.len(),
        successes,
        success_rate: successes as f64 / per_episode.len().max(1) as f64,
        success_ci95: wilson95(successes, per_episode.len()),
        steps: steps_total,
        actions_received,
        chunks: chunks_total,
        latency_ms: Percentiles::of(&latencies),
        server_latency_ms: Percentiles::of(&server_ms),
        control_loop_hz: steps_total as f64 / wall.max(1e-9),
        wall_s: wall,
        per_episode,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval() {
        let [lo, hi] = wilson95(50, 100);
        assert!(
            (lo - 0.4038).abs() < 1e-3 && (hi - 0.5962).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson95(0, 10);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.2775).abs() < 1e-3);
        let [lo, hi] = wilson95(10, 10);
        assert!(
            (lo - 0.7225).abs() < 1e-3 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
    }

    #[test]
    fn percentiles() {
        let p = Percentiles::of(&[3.0, 1.0, 2.0, 4.0]);
        assert_eq!((p.p50, p.p99, p.max), (2.0, 4.0, 4.0));
    }
}
