//! Open-loop gates for the shell-game memory task (`docs/probe.md`).
//!
//! The scripted expert's episode is streamed to the server whatever the
//! policy answers, and the chunks at the decision step and at a later hold
//! step are scored against the layout. That takes seconds where a
//! closed-loop evaluation takes minutes, and a replay of the same layout
//! with another cue tells a policy that remembers the cue from one that
//! only reacts to what it sees now.

use crate::geom::Vec2;
use crate::runner::{frame_to_observation, wilson95};
use crate::shell_game::{layout_for_seed, ShellGameConfig, ShellGameEnv, ShellLayout};
use crate::{EnvError, Environment};
use fibvla_client::link::{Link, LinkError};
use fibvla_proto::v1 as pb;
use serde::Serialize;
use std::time::{Duration, Instant};
use thiserror::Error;

/// Why the probe stopped.
#[derive(Debug, Error)]
pub enum ProbeError {
    /// The connection or session to the server failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The environment rejected a layout or an action.
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    /// The probe options do not fit the environment (no episodes, or not
    /// `decide_step < hold_step <= max_steps`).
    #[error("invalid probe options: {0}")]
    Options(String),
    /// The server's answers cannot be scored: a chunk for a future step,
    /// no chunk at a probed step, or actions that are not finite 2-D points.
    #[error("at step {step}: {message}")]
    Protocol {
        /// The control step concerned.
        step: u64,
        /// What went wrong.
        message: String,
    },
}

/// What [`probe`] runs.
#[derive(Debug, Clone)]
pub struct ProbeOptions {
    /// Number of seeds (each streamed three times: once, plus two cue swaps).
    pub episodes: usize,
    /// Episode i uses seed `seed + i` (use seeds unseen in training).
    pub seed: u64,
    /// The step whose chunk must stay at the cued place: the expert has
    /// arrived (by ~22 with the default config) and holds there.
    pub hold_step: u64,
    /// Longest wait for a due chunk before the probe fails.
    pub chunk_timeout: Duration,
}

impl Default for ProbeOptions {
    fn default() -> Self {
        Self {
            episodes: 120,
            seed: 1_000_000,
            hold_step: 30,
            chunk_timeout: Duration::from_secs(30),
        }
    }
}

/// The decision chunk's end point when the same layout is replayed with
/// another cue.
#[derive(Debug, Clone, Serialize)]
pub struct Swap {
    /// The replay's cue (index into the layout's places).
    pub cue: usize,
    /// The replay's decision-chunk end point, in workspace units.
    pub end: Vec2,
    /// The place nearest to `end`.
    pub nearest: usize,
}

/// One seed's end points (the last action of each chunk, in workspace units).
#[derive(Debug, Clone, Serialize)]
pub struct ProbeEpisode {
    /// The seed whose layout was streamed.
    pub seed: u64,
    /// The seed's own cue (index into the places).
    pub cue: usize,
    /// End point of the chunk at `decide_step`.
    pub decision: Vec2,
    /// The place nearest to `decision`.
    pub decision_nearest: usize,
    /// The same layout replayed with each other cue (two).
    pub swaps: Vec<Swap>,
    /// End point of the chunk at `hold_step`.
    pub hold: Vec2,
}

/// The probe's scores over all seeds (`docs/probe.md` gives the gates).
/// Rates are fractions in `[0, 1]` with their Wilson 95 % intervals;
/// distances are in workspace units.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    /// The environment's name.
    pub env: String,
    /// Filled in by the caller that served it.
    pub checkpoint: Option<String>,
    /// The full environment config (defaults plus any `--env-config`).
    pub env_config: ShellGameConfig,
    /// Seeds probed.
    pub n: usize,
    /// Episodes used seeds `seed .. seed + n`.
    pub seed: u64,
    /// The environment's first cue-dependent step, whose chunk is scored.
    pub decide_step: u64,
    /// [`ProbeOptions::hold_step`].
    pub hold_step: u64,
    /// The environment's success radius, the "within" threshold.
    pub success_radius: f32,
    /// Fraction of decision end points nearest to the cued place.
    pub decision_nearest_cued: f64,
    /// Wilson 95 % interval of `decision_nearest_cued`.
    pub decision_nearest_cued_ci95: [f64; 2],
    /// Fraction of decision end points within `success_radius` of any
    /// place: the policy commits to one.
    pub decision_within: f64,
    /// Wilson 95 % interval of `decision_within`.
    pub decision_within_ci95: [f64; 2],
    /// Fraction of decision end points within `success_radius` of the cued
    /// place.
    pub decision_within_cued: f64,
    /// Wilson 95 % interval of `decision_within_cued`.
    pub decision_within_cued_ci95: [f64; 2],
    /// Median distance from a decision end point to its nearest place.
    pub decision_dist_nearest_median: f64,
    /// Median distance from a decision end point to the places' centroid
    /// (small for a policy that averages over the places).
    pub decision_dist_centroid_median: f64,
    /// Replays with another cue: two per episode.
    pub swaps: usize,
    /// Fraction of replays whose end point is nearest to the replay's cue.
    pub swap_follow_rate: f64,
    /// Wilson 95 % interval of `swap_follow_rate`.
    pub swap_follow_rate_ci95: [f64; 2],
    /// Median distance between a replay's end point and the original
    /// decision end point (0 for a policy that ignores the cue).
    pub swap_shift_median: f64,
    /// Mean of the same distances.
    pub swap_shift_mean: f64,
    /// Fraction of hold-step end points within `success_radius` of the cued
    /// place.
    pub hold_within_cued: f64,
    /// Wilson 95 % interval of `hold_within_cued`.
    pub hold_within_cued_ci95: [f64; 2],
    /// Chunks received over all streams.
    pub chunks: usize,
    /// Wall-clock duration of the probe, in seconds.
    pub wall_s: f64,
    /// Each seed's end points, in seed order.
    pub per_episode: Vec<ProbeEpisode>,
}

/// The index of the place nearest to `p`, and its distance.
pub fn nearest(places: &[Vec2], p: Vec2) -> Option<(usize, f32)> {
    places
        .iter()
        .map(|q| q.dist(p))
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The mean of the places' positions (the origin for none).
pub fn centroid(places: &[Vec2]) -> Vec2 {
    let n = places.len().max(1) as f32;
    let sum = places.iter().fold(Vec2::default(), |s, p| s + *p);
    sum * (1.0 / n)
}

/// Whether `p` is within `radius` of any place (at most one can be: places
/// are more than two radii apart).
pub fn within_any(places: &[Vec2], p: Vec2, radius: f32) -> bool {
    places.iter().any(|q| q.dist(p) <= radius)
}

/// The median (mean of the middle two for an even count); 0 when empty.
pub fn median(xs: &[f64]) -> f64 {
    let mut s = xs.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    match s.len() {
        0 => 0.0,
        n if !n.is_multiple_of(2) => s[n / 2],
        n => (s[n / 2 - 1] + s[n / 2]) / 2.0,
    }
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len().max(1) as f64
}

/// The chunk's last action as a point.
fn end_point(c: &pb::ActionChunk) -> Result<Vec2, ProbeError> {
    let (h, a) = (c.horizon as usize, c.action_dim as usize);
    let bad = |message: String| ProbeError::Protocol {
        step: c.start_step,
        message,
    };
    if a != 2 {
        return Err(bad(format!(
            "the policy's actions have {a} values, shell-game's have 2"
        )));
    }
    if h == 0 || c.actions.len() != h * a {
        return Err(bad(format!(
            "chunk of horizon {h} carries {} values",
            c.actions.len()
        )));
    }
    let p = Vec2::new(c.actions[(h - 1) * a], c.actions[(h - 1) * a + 1]);
    if !p.is_finite() {
        return Err(bad("the chunk's last action is not finite".into()));
    }
    Ok(p)
}

/// One episode in a fresh server episode: the expert's observations at
/// steps `0..=last`, every chunk read in order; returns the end points of
/// the chunks that start at the `wanted` steps.
async fn stream_expert(
    link: &mut Link,
    env: &mut ShellGameEnv,
    layout: ShellLayout,
    last: u64,
    wanted: &[u64],
    timeout: Duration,
    chunks: &mut usize,
) -> Result<Vec<Vec2>, ProbeError> {
    // Also on the first run: the caller's session may have seen steps.
    link.reset().await?;
    let mut frame = env.reset_with_layout(layout)?;
    let instruction = env.spec().instruction;
    let mut ends = vec![None; wanted.len()];
    let mut due = 0u64;
    for t in 0..=last {
        let prompt = (t == 0).then(|| instruction.clone());
        link.send(frame_to_observation(&frame, t, prompt)).await?;
        while t >= due {
            let c = link.next_chunk(timeout).await?;
            if c.start_step > t {
                return Err(ProbeError::Protocol {
                    step: t,
                    message: format!("received a chunk for future step {}", c.start_step),
                });
            }
            *chunks += 1;
            if let Some(i) = wanted.iter().position(|&w| w == c.start_step) {
                ends[i] = Some(end_point(&c)?);
            }
            if c.start_step == t {
                due = c.next_step.max(t + 1);
            }
        }
        if t < last {
            // Open loop: the expert acts, whatever the policy said.
            frame = env.step(&env.expert_action())?.frame;
        }
    }
    ends.into_iter()
        .zip(wanted)
        .map(|(e, &step)| {
            e.ok_or_else(|| ProbeError::Protocol {
                step,
                message: "the server sent no chunk for this step (it must be a multiple of execute_steps)".into(),
            })
        })
        .collect()
}

fn rate(k: usize, n: usize) -> (f64, [f64; 2]) {
    (k as f64 / n.max(1) as f64, wilson95(k, n))
}

/// Runs the probe on `link`'s session (reset before every replay; open it
/// with a fixed seed so replays share the flow-matching noise).
pub async fn probe(
    link: &mut Link,
    env: &mut ShellGameEnv,
    opts: &ProbeOptions,
    mut on_episode: impl FnMut(&ProbeEpisode),
) -> Result<ProbeReport, ProbeError> {
    let cfg = env.config().clone();
    let decide = cfg.decide_step as u64;
    if opts.episodes == 0 {
        return Err(ProbeError::Options("episodes must be at least 1".into()));
    }
    if !(decide < opts.hold_step && opts.hold_step <= cfg.max_steps as u64) {
        return Err(ProbeError::Options(format!(
            "need decide_step ({decide}) < hold_step ({}) <= max_steps ({})",
            opts.hold_step, cfg.max_steps
        )));
    }
    let started = Instant::now();
    let radius = cfg.success_radius;
    let mut chunks = 0;
    let mut per_episode = Vec::with_capacity(opts.episodes);
    for i in 0..opts.episodes {
        let seed = opts.seed.wrapping_add(i as u64);
        let layout = layout_for_seed(&cfg, seed);
        let ends = stream_expert(
            link,
            env,
            layout.clone(),
            opts.hold_step,
            &[decide, opts.hold_step],
            opts.chunk_timeout,
            &mut chunks,
        )
        .await?;
        let (decision, hold) = (ends[0], ends[1]);
        let places = layout.places;
        let mut swaps = Vec::new();
        for cue in (0..places.len()).filter(|&c| c != layout.cue) {
            let swapped = ShellLayout {
                cue,
                ..layout.clone()
            };
            let end = stream_expert(
                link,
                env,
                swapped,
                decide,
                &[decide],
                opts.chunk_timeout,
                &mut chunks,
            )
            .await?[0];
            swaps.push(Swap {
                cue,
                end,
                nearest: nearest(&places, end).map_or(0, |n| n.0),
            });
        }
        let e = ProbeEpisode {
            seed,
            cue: layout.cue,
            decision,
            decision_nearest: nearest(&places, decision).map_or(0, |n| n.0),
            swaps,
            hold,
        };
        on_episode(&e);
        per_episode.push(e);
    }

    let n = per_episode.len();
    let mut dist_nearest = Vec::with_capacity(n);
    let mut dist_centroid = Vec::with_capacity(n);
    let mut shifts = Vec::with_capacity(2 * n);
    let (mut nearest_cued, mut within, mut within_cued, mut followed, mut held) = (0, 0, 0, 0, 0);
    for e in &per_episode {
        let places = layout_for_seed(&cfg, e.seed).places;
        let cued = places[e.cue];
        nearest_cued += usize::from(e.decision_nearest == e.cue);
        within += usize::from(within_any(&places, e.decision, radius));
        within_cued += usize::from(e.decision.dist(cued) <= radius);
        dist_nearest.push(nearest(&places, e.decision).map_or(0.0, |n| f64::from(n.1)));
        dist_centroid.push(f64::from(e.decision.dist(centroid(&places))));
        for s in &e.swaps {
            followed += usize::from(s.nearest == s.cue);
            shifts.push(f64::from(s.end.dist(e.decision)));
        }
        held += usize::from(e.hold.dist(cued) <= radius);
    }
    let swaps = shifts.len();
    let (decision_nearest_cued, decision_nearest_cued_ci95) = rate(nearest_cued, n);
    let (decision_within, decision_within_ci95) = rate(within, n);
    let (decision_within_cued, decision_within_cued_ci95) = rate(within_cued, n);
    let (swap_follow_rate, swap_follow_rate_ci95) = rate(followed, swaps);
    let (hold_within_cued, hold_within_cued_ci95) = rate(held, n);
    Ok(ProbeReport {
        env: env.spec().name,
        checkpoint: None,
        env_config: cfg,
        n,
        seed: opts.seed,
        decide_step: decide,
        hold_step: opts.hold_step,
        success_radius: radius,
        decision_nearest_cued,
        decision_nearest_cued_ci95,
        decision_within,
        decision_within_ci95,
        decision_within_cued,
        decision_within_cued_ci95,
        decision_dist_nearest_median: median(&dist_nearest),
        decision_dist_centroid_median: median(&dist_centroid),
        swaps,
        swap_follow_rate,
        swap_follow_rate_ci95,
        swap_shift_median: median(&shifts),
        swap_shift_mean: mean(&shifts),
        hold_within_cued,
        hold_within_cued_ci95,
        chunks,
        wall_s: started.elapsed().as_secs_f64(),
        per_episode,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::fake::{self, FakeServer};
    use crate::shell_game::INSTRUCTION;
    use std::collections::HashMap;
    use std::sync::Arc;

    fn places() -> [Vec2; 3] {
        [
            Vec2::new(0.0, 0.0),
            Vec2::new(1.0, 0.0),
            Vec2::new(0.0, 1.0),
        ]
    }

    #[test]
    fn metric_math() {
        let p = places();
        let (i, d) = nearest(&p, Vec2::new(0.9, 0.2)).unwrap();
        assert!(i == 1 && (d - 0.05f32.sqrt()).abs() < 1e-6, "{i} {d}");
        assert_eq!(nearest(&p, Vec2::new(0.1, 0.8)).map(|n| n.0), Some(2));
        assert_eq!(nearest(&[], Vec2::default()), None);
        let c = centroid(&p);
        assert!((c.x - 1.0 / 3.0).abs() < 1e-6 && (c.y - 1.0 / 3.0).abs() < 1e-6);
        assert!(within_any(&p, Vec2::new(0.05, 0.95), 0.13));
        assert!(within_any(&p, Vec2::new(1.13, 0.0), 0.13));
        assert!(!within_any(&p, c, 0.13));
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[]), 0.0);
        assert_eq!(mean(&[1.0, 2.0, 6.0]), 3.0);
    }

    #[test]
    fn the_end_point_is_the_last_action() {
        let c = pb::ActionChunk {
            start_step: 12,
            horizon: 3,
            action_dim: 2,
            actions: vec![9.0, 9.0, 8.0, 8.0, 0.25, -0.5],
            ..Default::default()
        };
        assert_eq!(end_point(&c).unwrap(), Vec2::new(0.25, -0.5));
        for bad in [
            pb::ActionChunk {
                action_dim: 7,
                actions: vec![0.0; 21],
                ..c.clone()
            },
            pb::ActionChunk {
                actions: vec![0.0; 5],
                ..c.clone()
            },
            pb::ActionChunk {
                actions: vec![0.0, 0.0, 0.0, 0.0, f32::NAN, 0.0],
                ..c.clone()
            },
        ] {
            assert!(matches!(
                end_point(&bad),
                Err(ProbeError::Protocol { step: 12, .. })
            ));
        }
    }

    const H: usize = 4;

    /// A chunk whose last row is `end` and whose earlier rows are far off,
    /// so scoring any other row fails the tests.
    fn chunk_ending_at(end: Vec2) -> Vec<f32> {
        let mut a = vec![5.0; 2 * (H - 1)];
        a.extend([end.x, end.y]);
        a
    }

    fn env() -> ShellGameEnv {
        ShellGameEnv::new(ShellGameConfig::default()).unwrap()
    }

    fn opts(episodes: usize) -> ProbeOptions {
        ProbeOptions {
            episodes,
            seed: 1_000_000,
            chunk_timeout: Duration::from_secs(10),
            ..ProbeOptions::default()
        }
    }

    async fn run(script: fake::Script, episodes: usize) -> (ProbeReport, FakeServer) {
        let server = FakeServer::start(fake::info(2, H as u32), script).await;
        let mut link = server.link(INSTRUCTION).await;
        let report = probe(&mut link, &mut env(), &opts(episodes), |_| {})
            .await
            .unwrap();
        link.close().await;
        (report, server)
    }

    fn raw_top(o: &pb::Observation) -> Vec<u8> {
        match &o.images[0].data {
            Some(pb::image::Data::RawRgb(b)) => b.to_vec(),
            other => panic!("not raw RGB: {other:?}"),
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_policy_that_remembers_the_cue_passes_every_gate() {
        let episodes = 5;
        // Oracle memory: the episode's first frame (which shows the cue)
        // looked up among every (seed, cue) first frame.
        let mut env = env();
        let mut cued = HashMap::new();
        for i in 0..episodes as u64 {
            let layout = layout_for_seed(env.config(), 1_000_000 + i);
            for cue in 0..3 {
                let l = ShellLayout {
                    cue,
                    ..layout.clone()
                };
                let f = env.reset_with_layout(l).unwrap();
                cued.insert(f.images[0].1.as_raw().clone(), layout.places[cue]);
            }
        }
        let script: fake::Script =
            Arc::new(move |seen: &[pb::Observation]| chunk_ending_at(cued[&raw_top(&seen[0])]));
        let (r, server) = run(script, episodes).await;
        assert_eq!((r.n, r.swaps, r.decide_step, r.hold_step), (5, 10, 12, 30));
        assert_eq!(r.success_radius, 0.13);
        assert_eq!(r.decision_nearest_cued, 1.0);
        assert_eq!(r.decision_within, 1.0);
        assert_eq!(r.decision_within_cued, 1.0);
        assert_eq!(r.decision_dist_nearest_median, 0.0);
        assert!(r.decision_dist_centroid_median > 0.0);
        assert_eq!(r.swap_follow_rate, 1.0);
        // Places are at least min_separation apart.
        assert!(r.swap_shift_median >= 0.5 && r.swap_shift_mean >= 0.5);
        assert_eq!(r.hold_within_cued, 1.0);
        assert!(r.hold_within_cued_ci95[0] > 0.5 && r.hold_within_cued_ci95[1] == 1.0);
        // One fresh server episode per replay, each prompted at t = 0, and
        // every chunk of it read: 0, 3, …, 30 and 0, 3, …, 12.
        let streams = server.streams();
        assert_eq!(streams.len(), 3 * episodes);
        for (i, s) in streams.iter().enumerate() {
            assert_eq!(s.len(), if i % 3 == 0 { 31 } else { 13 }, "stream {i}");
            assert_eq!(s[0].prompt.as_deref(), Some(INSTRUCTION));
            assert!(s[1..].iter().all(|o| o.prompt.is_none()));
        }
        assert_eq!(r.chunks, episodes * (11 + 2 * 5));
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["env_config"]["cue_steps"], 4);
        assert_eq!(json["per_episode"].as_array().unwrap().len(), episodes);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_memoryless_policy_ignores_the_swap() {
        let episodes = 6;
        // Goes where the arm is: at the decision the expert waits at the
        // ready point in every replay, at the hold it is on the cued place.
        let script: fake::Script = Arc::new(|seen: &[pb::Observation]| {
            let s = &seen[seen.len() - 1].state;
            chunk_ending_at(Vec2::new(s[0], s[1]))
        });
        let (r, _server) = run(script, episodes).await;
        assert_eq!((r.n, r.swaps), (episodes, 2 * episodes));
        assert_eq!((r.swap_shift_median, r.swap_shift_mean), (0.0, 0.0));
        assert_eq!(r.decision_within, 0.0);
        assert_eq!(r.hold_within_cued, 1.0);
        // The same place is nearest in all three replays: one of the two
        // swaps follows unless that place was the original cue.
        let hits = (r.decision_nearest_cued * episodes as f64).round() as usize;
        let follows = (r.swap_follow_rate * r.swaps as f64).round() as usize;
        assert_eq!(follows, episodes - hits);
        for e in &r.per_episode {
            assert!(e.swaps.iter().all(|s| s.end == e.decision));
            assert_eq!(e.decision, ShellGameConfig::default().ready_point);
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn unaligned_steps_and_bad_options_are_typed_errors() {
        let mut info = fake::info(2, H as u32);
        info.execute_steps = 5; // aligned at 0, 5, 10, 15: never at 12
        let script: fake::Script = Arc::new(|_: &[pb::Observation]| vec![0.0; 2 * H]);
        let server = FakeServer::start(info, script).await;
        let mut link = server.link(INSTRUCTION).await;
        let err = probe(&mut link, &mut env(), &opts(1), |_| {}).await;
        assert!(
            matches!(err, Err(ProbeError::Protocol { step: 12, .. })),
            "{err:?}"
        );
        for hold_step in [12, 37] {
            let o = ProbeOptions {
                hold_step,
                ..opts(1)
            };
            let err = probe(&mut link, &mut env(), &o, |_| {}).await;
            assert!(matches!(err, Err(ProbeError::Options(_))), "{err:?}");
        }
        let err = probe(&mut link, &mut env(), &opts(0), |_| {}).await;
        assert!(matches!(err, Err(ProbeError::Options(_))), "{err:?}");
    }
}
