//! Episodes on a virtual clock at the control rate, so latency costs what
//! it would cost on a robot: a chunk that takes X ms arrives X · hz steps
//! after its observation, and the world keeps stepping meanwhile.
//!
//! - **Synchronous:** at a due step the client sends its observation and
//!   waits; the arm holds (those steps count as paused); the chunk then runs
//!   from its first action. The server sees one observation per executed
//!   step, so a pause is invisible in the session's step numbers.
//! - **Asynchronous:** an observation goes out at every world step without
//!   waiting; a chunk joins the action queue when it arrives (by the chosen
//!   [`Merge`]); the arm holds only when the queue has nothing for the step.
//!
//! The clock: a request sent at real time s for step t has arrived by world
//! step w when it is received before s + (w − t) / hz. Before acting at
//! step w the runner waits (in real time) for exactly that, so the world
//! steps as fast as the machine allows while nothing is outstanding and at
//! the control rate while a chunk is being computed.

use crate::runner::{frame_to_observation, wilson95, MissSummary, RunError, RunOptions};
use crate::{Environment, Frame, GoalGap};
use fibvla_client::action_queue::{ActionQueue, Merge};
use fibvla_client::link::{Link, LinkError};
use fibvla_client::stats::Percentiles;
use fibvla_proto::v1 as pb;
use serde::Serialize;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// How the client executes chunks on the virtual clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Execution {
    /// Wait for each due chunk with the arm holding.
    Sync,
    /// Keep executing the queue while the next chunk is computed.
    Async(Merge),
}

impl Execution {
    /// The mode as reports name it: `sync`, or `async+` and the merge's name.
    pub fn name(self) -> String {
        match self {
            Self::Sync => "sync".into(),
            Self::Async(m) => format!("async+{}", m.name()),
        }
    }
}

/// The virtual clock of [`run_clocked`].
#[derive(Debug, Clone, Copy)]
pub struct ClockOptions {
    /// The control rate of the virtual clock.
    pub hz: f64,
    /// Synchronous or asynchronous execution.
    pub execution: Execution,
}

/// |Δa| and jerk where the executed action changes source (one chunk to
/// the next, a chunk to a hold or back).
#[derive(Debug, Clone, Default, Serialize)]
pub struct BoundaryStats {
    /// Number of source changes measured.
    pub boundaries: usize,
    /// Mean of ‖a_t − a_{t−1}‖ over the boundaries.
    pub delta_mean: f64,
    /// 99th percentile of `‖a_t − a_{t−1}‖`.
    pub delta_p99: f64,
    /// Mean jerk ‖a_t − 3a_{t−1} + 3a_{t−2} − a_{t−3}‖ (per step³) over the
    /// boundaries with three earlier actions.
    pub jerk_mean: f64,
    /// 99th percentile of the jerk.
    pub jerk_p99: f64,
}

impl BoundaryStats {
    fn of(deltas: &[f64], jerks: &[f64]) -> Self {
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        Self {
            boundaries: deltas.len(),
            delta_mean: mean(deltas),
            delta_p99: Percentiles::of(deltas).p99,
            jerk_mean: mean(jerks),
            jerk_p99: Percentiles::of(jerks).p99,
        }
    }
}

/// One world step of a traced episode.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ClockedStep {
    /// The executed action.
    pub action: Vec<f32>,
    /// The start step of the chunk the action came from; `None`: a hold.
    pub source: Option<u64>,
}

/// The outcome of one episode on the virtual clock.
#[derive(Debug, Clone, Serialize)]
pub struct ClockedEpisode {
    /// The seed the environment was reset with.
    pub seed: u64,
    /// World steps.
    pub steps: usize,
    /// The environment's verdict at the last world step.
    pub success: bool,
    /// Chunks received during the episode.
    pub chunks: usize,
    /// World steps the arm held for want of an action.
    pub paused_steps: usize,
    /// Due requests the server replaced by newer ones (asynchronous).
    pub superseded: usize,
    /// Where the episode ended against its goal (envs that have one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub final_gap: Option<GoalGap>,
    /// With `RunOptions::trace`: what ran at every world step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trace: Option<Vec<ClockedStep>>,
}

/// The outcome of a run on the virtual clock (`fibvla-sim run` with a sync or
/// async execution mode).
#[derive(Debug, Clone, Serialize)]
pub struct ClockedReport {
    /// The environment's name.
    pub env: String,
    /// [`Execution::name`] of the mode run.
    pub execution: String,
    /// The virtual clock's control rate, in Hz.
    pub hz: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that ended in success.
    pub successes: usize,
    /// `successes / episodes` (0 for no episodes).
    pub success_rate: f64,
    /// Wilson score 95 % interval of the success rate.
    pub success_ci95: [f64; 2],
    /// Seconds of world time to the end of each successful episode.
    pub time_to_success_s: Option<Percentiles>,
    /// Mean paused (holding) world steps per episode.
    pub paused_steps_per_episode: f64,
    /// Paused steps over all world steps.
    pub paused_fraction: f64,
    /// Smoothness where the executed action changes source.
    pub boundary: BoundaryStats,
    /// Observation sent → chunk received, ms.
    pub latency_ms: Percentiles,
    /// The same in control steps, rounded up: the delay d.
    pub delay_steps: Percentiles,
    /// Chunks received over all episodes.
    pub chunks: usize,
    /// Requests the server replaced by newer ones, over all episodes.
    pub superseded: usize,
    /// Real (wall-clock) duration of the run, in seconds.
    pub wall_s: f64,
    /// How the failed episodes missed (envs with a goal).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub misses: Option<MissSummary>,
    /// Each episode's report, in seed order.
    pub per_episode: Vec<ClockedEpisode>,
}

/// What one episode measures as it goes.
struct Tally {
    hz: f64,
    latencies_ms: Vec<f64>,
    deltas: Vec<f64>,
    jerks: Vec<f64>,
    chunks: usize,
    superseded: usize,
    paused: usize,
    /// The last four executed actions (newest last) and their sources.
    recent: VecDeque<Vec<f32>>,
    last_source: Option<Option<u64>>,
    trace: Option<Vec<ClockedStep>>,
}

impl Tally {
    fn new(hz: f64) -> Self {
        Self {
            hz,
            latencies_ms: Vec::new(),
            deltas: Vec::new(),
            jerks: Vec::new(),
            chunks: 0,
            superseded: 0,
            paused: 0,
            recent: VecDeque::with_capacity(4),
            last_source: None,
            trace: None,
        }
    }

    fn chunk(&mut self, c: &pb::ActionChunk, latency: Duration) {
        self.chunks += 1;
        self.superseded += c.superseded_steps.len();
        self.latencies_ms.push(latency.as_secs_f64() * 1e3);
    }

    /// Records an executed action; `source` is the start step of the chunk
    /// it came from, `None` for a hold.
    fn executed(&mut self, action: &[f32], source: Option<u64>) {
        if source.is_none() {
            self.paused += 1;
        }
        if let Some(trace) = &mut self.trace {
            trace.push(ClockedStep {
                action: action.to_vec(),
                source,
            });
        }
        if self.recent.len() == 4 {
            self.recent.pop_front();
        }
        self.recent.push_back(action.to_vec());
        let changed = self.last_source.is_some_and(|s| s != source);
        self.last_source = Some(source);
        if !changed {
            return;
        }
        let n = self.recent.len();
        let a = |k: usize| &self.recent[n - 1 - k];
        let norm = |f: &dyn Fn(usize) -> f32| {
            (0..action.len())
                .map(|i| f64::from(f(i)).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        self.deltas.push(norm(&|i| a(0)[i] - a(1)[i]));
        if n == 4 {
            self.jerks
                .push(norm(&|i| a(0)[i] - 3.0 * a(1)[i] + 3.0 * a(2)[i] - a(3)[i]));
        }
    }

    fn delay_steps(&self) -> Vec<f64> {
        self.latencies_ms
            .iter()
            .map(|ms| (ms * self.hz / 1e3).ceil())
            .collect()
    }
}

/// Runs `opts.episodes` episodes on the virtual clock.
/// Runs `opts.episodes` episodes on the virtual clock `clock`;
/// `on_episode` sees each result (progress). In asynchronous execution a
/// request is due every `execute_steps` world steps (at least 1); in
/// synchronous execution the chunk's `next_step` says when the next is due.
/// Unlike [`crate::runner::run_episodes`], a lost session is not reopened.
pub async fn run_clocked(
    link: &mut Link,
    env: &mut dyn Environment,
    opts: &RunOptions,
    clock: &ClockOptions,
    execute_steps: u32,
    mut on_episode: impl FnMut(&ClockedEpisode),
) -> Result<ClockedReport, RunError> {
    let spec = env.spec();
    let started = Instant::now();
    let max_steps = opts.max_steps.unwrap_or(spec.max_steps).min(spec.max_steps);
    let mut tally = Tally::new(clock.hz);
    let mut per_episode = Vec::with_capacity(opts.episodes);
    let mut success_s = Vec::new();
    let mut world_steps = 0;
    for i in 0..opts.episodes {
        if i > 0 {
            link.reset().await?;
        }
        let seed = opts.seed + i as u64;
        let frame = env.reset(seed);
        let (paused, chunks, superseded) = (tally.paused, tally.chunks, tally.superseded);
        tally.recent.clear();
        tally.last_source = None;
        tally.trace = opts.trace.then(Vec::new);
        let episode = Episode {
            link: &mut *link,
            env: &mut *env,
            tally: &mut tally,
            step_s: 1.0 / clock.hz,
            max_steps,
            execute_steps: u64::from(execute_steps.max(1)),
            timeout: opts.chunk_timeout,
        };
        let (steps, success) = match clock.execution {
            Execution::Sync => episode.run_sync(frame).await?,
            Execution::Async(merge) => episode.run_async(frame, merge).await?,
        };
        world_steps += steps;
        if success {
            success_s.push(steps as f64 / clock.hz);
        }
        let report = ClockedEpisode {
            seed,
            steps,
            success,
            chunks: tally.chunks - chunks,
            paused_steps: tally.paused - paused,
            superseded: tally.superseded - superseded,
            final_gap: env.goal_gap(),
            trace: tally.trace.take(),
        };
        on_episode(&report);
        per_episode.push(report);
    }
    let n = per_episode.len();
    let successes = per_episode.iter().filter(|e| e.success).count();
    Ok(ClockedReport {
        env: spec.name,
        execution: clock.execution.name(),
        hz: clock.hz,
        episodes: n,
        successes,
        success_rate: successes as f64 / n.max(1) as f64,
        success_ci95: wilson95(successes, n),
        time_to_success_s: (!success_s.is_empty()).then(|| Percentiles::of(&success_s)),
        paused_steps_per_episode: tally.paused as f64 / n.max(1) as f64,
        paused_fraction: tally.paused as f64 / world_steps.max(1) as f64,
        boundary: BoundaryStats::of(&tally.deltas, &tally.jerks),
        latency_ms: Percentiles::of(&tally.latencies_ms),
        delay_steps: Percentiles::of(&tally.delay_steps()),
        chunks: tally.chunks,
        superseded: tally.superseded,
        wall_s: started.elapsed().as_secs_f64(),
        misses: MissSummary::of_outcomes(per_episode.iter().map(|e| (e.success, e.final_gap))),
        per_episode,
    })
}

struct Episode<'a> {
    link: &'a mut Link,
    env: &'a mut dyn Environment,
    tally: &'a mut Tally,
    step_s: f64,
    max_steps: usize,
    execute_steps: u64,
    timeout: Duration,
}

impl Episode<'_> {
    /// The observation of the env's current frame as step `step`.
    async fn send(&mut self, step: u64, frame: &Frame) -> Result<(), RunError> {
        let prompt = (step == 0).then(|| self.env.spec().instruction);
        let obs = frame_to_observation(frame, step, prompt);
        Ok(self.link.send(obs).await?)
    }

    /// Steps the world; returns whether the episode is over and its success.
    fn act(
        &mut self,
        action: &[f32],
        source: Option<u64>,
    ) -> Result<(bool, bool, Frame), RunError> {
        self.tally.executed(action, source);
        let out = self.env.step(action)?;
        Ok((out.done, out.success, out.frame))
    }

    async fn run_sync(mut self, mut frame: Frame) -> Result<(usize, bool), RunError> {
        let mut queue = ActionQueue::new(self.env.spec().action_dim);
        let (mut world, mut step, mut due) = (0usize, 0u64, 0u64);
        let mut success = false;
        while world < self.max_steps {
            self.send(step, &frame).await?;
            if step >= due {
                let sent = Instant::now();
                let c = self.link.next_chunk(self.timeout).await?;
                if c.start_step != step {
                    return Err(RunError::Protocol {
                        step,
                        message: format!(
                            "expected the chunk for step {step}, got {}",
                            c.start_step
                        ),
                    });
                }
                let latency = sent.elapsed();
                self.tally.chunk(&c, latency);
                queue.push(&c)?;
                queue.prune(step);
                due = c.next_step.max(step + 1);
                // The world went on while the client waited: the arm held.
                let waited = (latency.as_secs_f64() / self.step_s).ceil() as usize;
                for _ in 0..waited {
                    if world >= self.max_steps {
                        break;
                    }
                    let hold = self.env.hold_action();
                    let (done, ok, _) = self.act(&hold, None)?;
                    world += 1;
                    success = ok;
                    if done {
                        return Ok((world, success));
                    }
                }
                if world >= self.max_steps {
                    break;
                }
            }
            let action = queue
                .action_at(step)
                .ok_or_else(|| RunError::Protocol {
                    step,
                    message: "no chunk covers this step".into(),
                })?
                .to_vec();
            let source = queue.source_at(step);
            let (done, ok, f) = self.act(&action, source)?;
            world += 1;
            step += 1;
            (frame, success) = (f, ok);
            if done {
                break;
            }
        }
        Ok((world, success))
    }

    async fn run_async(
        mut self,
        mut frame: Frame,
        merge: Merge,
    ) -> Result<(usize, bool), RunError> {
        let mut queue = ActionQueue::with_merge(self.env.spec().action_dim, merge);
        // Due steps sent and not yet answered, with when they were sent.
        let mut pending: VecDeque<(u64, Instant)> = VecDeque::new();
        let mut due = 0u64;
        let mut success = false;
        let mut world = 0usize;
        // The newest chunk received, and the last step the arm moved at.
        let mut newest: Option<pb::ActionChunk> = None;
        let mut last_moved: Option<u64> = None;
        while world < self.max_steps {
            let w = world as u64;
            self.send(w, &frame).await?;
            if w >= due {
                pending.push_back((w, Instant::now()));
                due = w + self.execute_steps;
            }
            // Every chunk that has arrived by world step w joins the queue.
            while let Some(&(t, sent)) = pending.front() {
                let deadline = sent + Duration::from_secs_f64((w - t) as f64 * self.step_s);
                let left = deadline.saturating_duration_since(Instant::now());
                let c = match self.link.next_chunk(left).await {
                    Ok(c) => c,
                    Err(LinkError::Timeout(_)) => {
                        if sent.elapsed() > self.timeout {
                            return Err(LinkError::Timeout(self.timeout).into());
                        }
                        break;
                    }
                    Err(e) => return Err(e.into()),
                };
                let Some(at) = pending.iter().position(|&(s, _)| s == c.start_step) else {
                    return Err(RunError::Protocol {
                        step: w,
                        message: format!("a chunk for step {}, which was not due", c.start_step),
                    });
                };
                let (_, sent) = pending[at];
                // Older due steps are answered by this chunk or superseded.
                pending.drain(..=at);
                self.tally.chunk(&c, sent.elapsed());
                let fresh = c.rtc.map_or(c.start_step, |r| r.first_fresh_step);
                queue.push_fresh_from(&c, fresh)?;
                newest = Some(c);
            }
            queue.prune(w);
            if queue.action_at(w).is_none() {
                if let Some(c) = newest.take() {
                    // A chunk later than its own horizon (d ≥ H) has no
                    // action left for now. If the arm has held still since
                    // its observation, its plan still starts from where the
                    // arm is: it runs from its first action, as a
                    // synchronous client would run it.
                    let held_since = last_moved.is_none_or(|m| m < c.start_step);
                    if held_since && c.start_step + u64::from(c.horizon) <= w {
                        queue.push(&pb::ActionChunk { start_step: w, ..c })?;
                    }
                }
            }
            let (action, source) = match queue.action_at(w) {
                Some(a) => (a.to_vec(), queue.source_at(w)),
                None => (self.env.hold_action(), None),
            };
            if source.is_some() {
                last_moved = Some(w);
            }
            let (done, ok, f) = self.act(&action, source)?;
            world += 1;
            (frame, success) = (f, ok);
            if done {
                break;
            }
        }
        Ok((world, success))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::fake;
    use crate::{make_env, EnvOptions};
    use std::sync::Arc;

    /// Each action says which step it was computed for: the chunk for step
    /// t holds t, t + 1, … in its first value.
    fn step_stamped(horizon: u32) -> fake::Script {
        Arc::new(move |seen: &[pb::Observation]| {
            let t = seen.last().map_or(0, |o| o.step) as f32;
            (0..horizon).flat_map(|i| [t + i as f32, 0.0]).collect()
        })
    }

    fn options(episodes: usize, max_steps: usize) -> RunOptions {
        RunOptions {
            episodes,
            seed: 0,
            max_steps: Some(max_steps),
            chunk_timeout: Duration::from_secs(10),
            trace: false,
        }
    }

    /// A scripted server `delay_ms` late with step-stamped chunks of 20,
    /// a reach env and a link to it.
    async fn rig(delay_ms: u64) -> (fake::FakeServer, Box<dyn Environment>, Link) {
        rig_with_horizon(delay_ms, 20).await
    }

    /// As [`rig`], with chunks of `horizon` actions.
    async fn rig_with_horizon(
        delay_ms: u64,
        horizon: u32,
    ) -> (fake::FakeServer, Box<dyn Environment>, Link) {
        let delay = Duration::from_millis(delay_ms);
        let server = fake::FakeServer::start_with_delay(
            fake::info(4, horizon),
            step_stamped(horizon),
            delay,
        )
        .await;
        let env = make_env("reach", &EnvOptions::default()).unwrap();
        let link = server.link("reach").await;
        (server, env, link)
    }

    /// Synchronous on the clock: every chunk costs the steps its latency
    /// spans, the arm holding; the server sees one observation per executed
    /// step, numbered without gaps.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn synchronous_execution_pauses_for_each_chunk() {
        let (server, mut env, mut link) = rig(50).await;
        let clock = ClockOptions {
            hz: 100.0,
            execution: Execution::Sync,
        };
        let r = run_clocked(&mut link, env.as_mut(), &options(2, 30), &clock, 3, |_| {})
            .await
            .unwrap();
        link.close().await;
        for e in &r.per_episode {
            // 50 ms at 100 Hz: at least 5 held steps per chunk (the last
            // one's may be cut short by the episode's end).
            assert!(e.paused_steps >= 5 * (e.chunks - 1), "{e:?}");
            assert_eq!(e.steps, 30);
        }
        for seen in server.streams() {
            let steps: Vec<u64> = seen.iter().map(|o| o.step).collect();
            assert_eq!(steps, (0..steps.len() as u64).collect::<Vec<_>>());
            assert!(
                steps.len() < 30,
                "paused steps send nothing: {}",
                steps.len()
            );
        }
        assert!(r.delay_steps.p50 >= 5.0, "{:?}", r.delay_steps);
    }

    /// Asynchronous on the clock: the arm waits only for the first chunk;
    /// afterwards every executed action is the one its chunk computed for
    /// that very step (never an older one), and observations go out at
    /// every world step.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn asynchronous_execution_takes_each_action_for_its_own_step() {
        let (server, mut env, mut link) = rig(20).await;
        let clock = ClockOptions {
            hz: 100.0,
            execution: Execution::Async(Merge::Index),
        };
        let mut opts = options(1, 60);
        opts.trace = true;
        let r = run_clocked(&mut link, env.as_mut(), &opts, &clock, 3, |_| {})
            .await
            .unwrap();
        link.close().await;
        let e = &r.per_episode[0];
        assert_eq!(e.steps, 60);
        let trace = e.trace.as_ref().unwrap();
        for (w, s) in trace.iter().enumerate() {
            if let Some(start) = s.source {
                assert!(start <= w as u64, "step {w} ran a chunk from the future");
                assert_eq!(s.action[0], w as f32, "step {w} ran {s:?}");
            }
        }
        // The first chunk takes at least 2 steps (20 ms at 100 Hz) to come;
        // later ones arrive while the queue still covers the steps (a few
        // holds are allowed for a loaded machine).
        let held = trace.iter().take_while(|s| s.source.is_none()).count();
        assert!(held >= 2, "{e:?}");
        assert!(e.paused_steps - held <= 10, "the queue kept running: {e:?}");
        // The scripted server stops reading once the link is closed, so
        // it has seen a gapless prefix of the world's steps.
        let seen = &server.streams()[0];
        let steps: Vec<u64> = seen.iter().map(|o| o.step).collect();
        assert_eq!(steps, (0..steps.len() as u64).collect::<Vec<u64>>());
        assert!(
            steps.len() >= 30,
            "an observation every world step: {}",
            steps.len()
        );
        assert!(r.boundary.boundaries >= 1);
    }

    /// A model slower than its chunk is long (d ≥ H): every chunk arrives
    /// with no action left for its steps. The arm, holding since the
    /// chunk's observation, runs it from its first action instead of
    /// waiting for ever; each such run starts only after a hold.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_chunk_later_than_its_horizon_runs_from_its_first_action_after_a_hold() {
        let (_server, mut env, mut link) = rig_with_horizon(80, 4).await;
        let clock = ClockOptions {
            hz: 100.0,
            execution: Execution::Async(Merge::Index),
        };
        let mut opts = options(1, 60);
        opts.trace = true;
        let r = run_clocked(&mut link, env.as_mut(), &opts, &clock, 3, |_| {})
            .await
            .unwrap();
        link.close().await;
        let trace = r.per_episode[0].trace.as_ref().unwrap();
        let ran: Vec<usize> = (0..trace.len())
            .filter(|&w| trace[w].source.is_some())
            .collect();
        assert!(ran.len() >= 8, "the arm moved at {ran:?}");
        for &w in &ran {
            let s = &trace[w];
            let start = s.source.unwrap();
            // A re-based run: the chunk's own actions, from its first, and
            // the step before its start held (or was its previous action).
            assert!(start <= w as u64, "step {w} ran a chunk from the future");
            let i = w as u64 - start;
            assert!(i < 4, "step {w}: index {i} beyond the horizon");
            if i == 0 {
                assert!(
                    w == 0 || trace[w - 1].source.is_none(),
                    "step {w} did not follow a hold"
                );
            }
            let stamp = trace[w - i as usize].action[0];
            assert_eq!(s.action[0], stamp + i as f32, "step {w} ran {s:?}");
        }
    }
}
