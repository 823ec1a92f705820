//! Runs episodes of a simulated environment closed-loop through a FibVLA
//! server: an observation every control step, the chunk's actions executed
//! through the action queue, success and latency per episode.
//!
//! Evaluation runs synchronously, as openpi's LIBERO loop does: at a step
//! where a chunk is due the runner waits for it, so results do not depend
//! on how fast the machine happens to be.

use crate::{Environment, Frame, GoalGap};
use fibvla_client::action_queue::ActionQueue;
use fibvla_client::link::{Link, LinkError};
use fibvla_client::stats::Percentiles;
use fibvla_proto::v1 as pb;
use serde::Serialize;
use std::time::{Duration, Instant};
use thiserror::Error;

/// Why a run stopped.
#[derive(Debug, Error)]
pub enum RunError {
    /// The connection or session to the server failed (beyond the reopens
    /// a lost session is allowed).
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The environment rejected an action.
    #[error("environment: {0}")]
    Env(#[from] crate::EnvError),
    /// A chunk could not be queued (e.g. its shape does not fit the action
    /// dimension).
    #[error("the server's chunk is unusable: {0}")]
    Queue(#[from] fibvla_client::action_queue::QueueError),
    /// The server broke the stream's protocol: a chunk for a future step,
    /// or no chunk covering a step that needs an action.
    #[error("at step {step}: {message}")]
    Protocol {
        /// The control step at which it happened.
        step: u64,
        /// What went wrong.
        message: String,
    },
}

/// What [`run_episodes`] runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Number of episodes.
    pub episodes: usize,
    /// Episode i uses seed `seed + i`.
    pub seed: u64,
    /// Cap on steps per episode (default: the environment's).
    pub max_steps: Option<usize>,
    /// Longest wait for a due chunk before the run fails.
    pub chunk_timeout: Duration,
    /// Keep each episode's states and executed actions in its report.
    pub trace: bool,
}

/// One step of a traced episode: the state the policy saw, the action taken.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TraceStep {
    /// The observation's proprioceptive state.
    pub state: Vec<f32>,
    /// The action executed at that step.
    pub action: Vec<f32>,
}

/// The outcome of one closed-loop episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    /// The seed the environment was reset with.
    pub seed: u64,
    /// Control steps executed.
    pub steps: usize,
    /// The environment's verdict at the last step.
    pub success: bool,
    /// Chunks received during the episode.
    pub chunks: usize,
    /// Where the episode ended against its goal (envs that have one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub final_gap: Option<GoalGap>,
    /// With `RunOptions::trace`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trace: Option<Vec<TraceStep>>,
}

/// The outcome of a lockstep run of episodes.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// The environment's name.
    pub env: String,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that ended in success.
    pub successes: usize,
    /// `successes / episodes` (0 for no episodes).
    pub success_rate: f64,
    /// Wilson score 95 % interval of the success rate.
    pub success_ci95: [f64; 2],
    /// Control steps executed over all episodes.
    pub steps: usize,
    /// Actions received in chunks (sum of their horizons), lost attempts
    /// included.
    pub actions_received: usize,
    /// Chunks received over all episodes.
    pub chunks: usize,
    /// Observation sent → chunk received, ms.
    pub latency_ms: Percentiles,
    /// Server-side total per chunk, ms.
    pub server_latency_ms: Percentiles,
    /// Control steps per wall-clock second over the whole run.
    pub control_loop_hz: f64,
    /// Wall-clock duration of the run, in seconds.
    pub wall_s: f64,
    /// Sessions opened again after a loss (each restarts its episode).
    pub reopens: usize,
    /// How the failed episodes missed (envs with a goal).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub misses: Option<MissSummary>,
    /// Each episode's report, in seed order.
    pub per_episode: Vec<EpisodeReport>,
}

/// The failed episodes by kind: aimed at another target, or at the right
/// one and ended outside it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MissSummary {
    /// Failed episodes that ended nearest to a target other than the goal.
    pub wrong_target: usize,
    /// Failed episodes that ended nearest to the goal, but outside its
    /// success radius.
    pub right_target_outside: usize,
    /// Median final distance to the goal of the right-target misses.
    pub right_target_median_distance: Option<f32>,
}

impl MissSummary {
    fn of(episodes: &[EpisodeReport]) -> Option<Self> {
        Self::of_outcomes(episodes.iter().map(|e| (e.success, e.final_gap)))
    }

    /// From each episode's success and final goal gap; `None` when a
    /// failed episode's env has no goal.
    pub(crate) fn of_outcomes(
        episodes: impl IntoIterator<Item = (bool, Option<GoalGap>)>,
    ) -> Option<Self> {
        let misses: Vec<GoalGap> = episodes
            .into_iter()
            .filter(|(success, _)| !success)
            .map(|(_, gap)| gap)
            .collect::<Option<_>>()?;
        let mut short: Vec<f32> = misses
            .iter()
            .filter(|g| g.nearest_is_goal)
            .map(|g| g.distance)
            .collect();
        short.sort_by(f32::total_cmp);
        Some(Self {
            wrong_target: misses.len() - short.len(),
            right_target_outside: short.len(),
            right_target_median_distance: short.get(short.len() / 2).copied(),
        })
    }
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
    // The bounds are exactly 0 and 1 at k = 0 and k = n; rounding would
    // otherwise leave e.g. 5.6e-17.
    let lo = if k == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k >= n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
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
        rtc_delay: None,
        resent: false,
    }
}

/// Times a new session may replace a lost one within one episode.
const REOPENS_PER_EPISODE: usize = 2;

/// What the episodes measured, summed over the run.
#[derive(Default)]
struct Tally {
    latencies: Vec<f64>,
    server_ms: Vec<f64>,
    actions_received: usize,
}

/// Runs `opts.episodes` episodes; `on_episode` sees each result (progress).
///
/// An episode whose session is lost (its server, say one replica of a
/// fleet, died or restarted) is run again from its start on a new
/// session (`Link::reopen`), at most twice; `RunReport::reopens` counts
/// them. What the lost attempt measured stays in the latency figures.
pub async fn run_episodes(
    link: &mut Link,
    env: &mut dyn Environment,
    opts: &RunOptions,
    mut on_episode: impl FnMut(&EpisodeReport),
) -> Result<RunReport, RunError> {
    let spec = env.spec();
    let started = Instant::now();
    let mut tally = Tally::default();
    let (mut steps_total, mut chunks_total, mut reopens) = (0, 0, 0);
    let mut per_episode = Vec::with_capacity(opts.episodes);
    let max_steps = opts.max_steps.unwrap_or(spec.max_steps).min(spec.max_steps);
    for i in 0..opts.episodes {
        let seed = opts.seed + i as u64;
        // A new session needs no reset.
        let mut fresh = i == 0;
        let mut reopened = 0;
        let report = loop {
            let attempt = async {
                if !fresh {
                    link.reset().await?;
                }
                run_episode(link, env, opts, seed, max_steps, &mut tally).await
            };
            match attempt.await {
                Err(RunError::Link(e)) if e.is_session_lost() && reopened < REOPENS_PER_EPISODE => {
                    link.reopen(e).await?;
                    (reopened, fresh) = (reopened + 1, true);
                }
                r => break r?,
            }
        };
        reopens += reopened;
        steps_total += report.steps;
        chunks_total += report.chunks;
        on_episode(&report);
        per_episode.push(report);
    }
    let Tally {
        latencies,
        server_ms,
        actions_received,
    } = tally;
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
        reopens,
        misses: MissSummary::of(&per_episode),
        per_episode,
    })
}

/// One episode from `env.reset(seed)`, on the link's current session.
async fn run_episode(
    link: &mut Link,
    env: &mut dyn Environment,
    opts: &RunOptions,
    seed: u64,
    max_steps: usize,
    tally: &mut Tally,
) -> Result<EpisodeReport, RunError> {
    // Static facts only: the instruction may change per seed (reach names a
    // colour), so it is read after the reset.
    let spec = env.spec();
    let mut frame = env.reset(seed);
    let instruction = env.spec().instruction;
    let mut queue = ActionQueue::new(spec.action_dim);
    let mut due = 0u64;
    let (mut success, mut chunks, mut steps) = (false, 0, 0);
    let mut trace = opts.trace.then(Vec::new);
    for t in 0..max_steps as u64 {
        // The t = 0 prompt replaces the session's instruction for this episode.
        let prompt = (t == 0).then(|| instruction.clone());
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
                tally.actions_received += c.horizon as usize;
                chunks += 1;
                if let Some(tm) = &c.timing {
                    tally.server_ms.push(tm.total_ms);
                }
                if c.start_step == t {
                    tally.latencies.push(sent.elapsed().as_secs_f64() * 1e3);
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
        if let Some(trace) = &mut trace {
            trace.push(TraceStep {
                state: frame.state.clone(),
                action: action.to_vec(),
            });
        }
        let out = env.step(action)?;
        steps += 1;
        frame = out.frame;
        if out.done {
            success = out.success;
            break;
        }
        success = out.success;
    }
    Ok(EpisodeReport {
        seed,
        steps,
        success,
        chunks,
        final_gap: env.goal_gap(),
        trace,
    })
}

/// A scripted `fibvla.v1.Policy` server on loopback for client tests: it
/// records every streamed observation and answers a chunk at every multiple
/// of `execute_steps`, computed by a closure over the stream's observations.
#[cfg(test)]
pub(crate) mod fake {
    use fibvla_client::link::Link;
    use fibvla_proto::v1 as pb;
    use fibvla_proto::v1::policy_server::{Policy, PolicyServer};
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::{Arc, Mutex};
    use tokio::sync::mpsc;
    use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
    use tonic::{Request, Response, Status, Streaming};

    /// The chunk's actions (horizon × action_dim, row-major) given the
    /// stream's observations so far (the last one is the chunk's step).
    pub type Script = Arc<dyn Fn(&[pb::Observation]) -> Vec<f32> + Send + Sync>;
    type Streams = Arc<Mutex<Vec<Vec<pb::Observation>>>>;

    #[derive(Clone)]
    struct Fake {
        info: pb::PolicyInfo,
        script: Script,
        /// Each chunk is sent this long after its observation is read (the
        /// stream reads nothing meanwhile: one request at a time).
        delay: std::time::Duration,
        streams: Streams,
        sessions: Arc<AtomicUsize>,
        /// Stream `.0` ends with NOT_FOUND at step `.1`, as a restarted
        /// server would answer.
        lose_at: Option<(usize, u64)>,
    }

    pub struct FakeServer {
        pub url: String,
        streams: Streams,
        task: tokio::task::JoinHandle<()>,
    }

    impl FakeServer {
        pub async fn start(info: pb::PolicyInfo, script: Script) -> Self {
            Self::start_with_delay(info, script, std::time::Duration::ZERO).await
        }

        pub async fn start_with_delay(
            info: pb::PolicyInfo,
            script: Script,
            delay: std::time::Duration,
        ) -> Self {
            Self::start_with(info, script, delay, None).await
        }

        /// A server that loses the session of stream `stream` (counted
        /// from 0, one per episode) at step `step`.
        pub async fn start_losing(
            info: pb::PolicyInfo,
            script: Script,
            stream: usize,
            step: u64,
        ) -> Self {
            Self::start_with(
                info,
                script,
                std::time::Duration::ZERO,
                Some((stream, step)),
            )
            .await
        }

        async fn start_with(
            info: pb::PolicyInfo,
            script: Script,
            delay: std::time::Duration,
            lose_at: Option<(usize, u64)>,
        ) -> Self {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            let url = format!("http://{}", listener.local_addr().unwrap());
            let streams = Streams::default();
            let fake = Fake {
                info,
                script,
                delay,
                streams: streams.clone(),
                sessions: Arc::default(),
                lose_at,
            };
            let task = tokio::spawn(async move {
                let _ = tonic::transport::Server::builder()
                    .add_service(PolicyServer::new(fake))
                    .serve_with_incoming(TcpListenerStream::new(listener))
                    .await;
            });
            Self { url, streams, task }
        }

        pub async fn link(&self, instruction: &str) -> Link {
            let open = pb::OpenSessionRequest {
                instruction: instruction.into(),
                ..Default::default()
            };
            Link::grpc(&self.url, None, open).await.unwrap().0
        }

        /// Every stream's observations, in the order the streams opened
        /// (the link opens one per episode).
        pub fn streams(&self) -> Vec<Vec<pb::Observation>> {
            self.streams.lock().unwrap().clone()
        }
    }

    impl Drop for FakeServer {
        fn drop(&mut self) {
            self.task.abort();
        }
    }

    #[tonic::async_trait]
    impl Policy for Fake {
        async fn get_info(
            &self,
            _: Request<pb::GetInfoRequest>,
        ) -> Result<Response<pb::PolicyInfo>, Status> {
            Ok(Response::new(self.info.clone()))
        }

        async fn open_session(
            &self,
            _: Request<pb::OpenSessionRequest>,
        ) -> Result<Response<pb::OpenSessionResponse>, Status> {
            let n = self.sessions.fetch_add(1, Ordering::Relaxed);
            Ok(Response::new(pb::OpenSessionResponse {
                session_id: format!("fake-{n}"),
                info: Some(self.info.clone()),
            }))
        }

        async fn infer(
            &self,
            _: Request<pb::Observation>,
        ) -> Result<Response<pb::ActionChunk>, Status> {
            Err(Status::unimplemented("the fake only streams"))
        }

        type StreamStream = ReceiverStream<Result<pb::ActionChunk, Status>>;

        async fn stream(
            &self,
            req: Request<Streaming<pb::Observation>>,
        ) -> Result<Response<Self::StreamStream>, Status> {
            let mut inbound = req.into_inner();
            let (tx, rx) = mpsc::channel(16);
            let index = {
                let mut s = self.streams.lock().unwrap();
                s.push(Vec::new());
                s.len() - 1
            };
            let me = self.clone();
            tokio::spawn(async move {
                let l = u64::from(me.info.execute_steps);
                while let Ok(Some(obs)) = inbound.message().await {
                    let reply = {
                        let mut s = me.streams.lock().unwrap();
                        let seen = &mut s[index];
                        // A real server rejects gaps too; a client bug shows here.
                        if me.lose_at == Some((index, obs.step)) {
                            Some(Err(Status::not_found(format!(
                                "session_id: no open session {:?}",
                                obs.session_id
                            ))))
                        } else if obs.step != seen.len() as u64 {
                            Some(Err(Status::invalid_argument(format!(
                                "step {} after {} observations",
                                obs.step,
                                seen.len()
                            ))))
                        } else {
                            seen.push(obs.clone());
                            obs.step.is_multiple_of(l).then(|| {
                                Ok(pb::ActionChunk {
                                    session_id: obs.session_id.clone(),
                                    start_step: obs.step,
                                    horizon: me.info.chunk_length,
                                    action_dim: me.info.action_dim,
                                    execute_steps: me.info.execute_steps,
                                    actions: (me.script)(seen),
                                    aligned: true,
                                    next_step: obs.step + l,
                                    ..Default::default()
                                })
                            })
                        }
                    };
                    if let Some(r) = reply {
                        tokio::time::sleep(me.delay).await;
                        let failed = r.is_err();
                        if tx.send(r).await.is_err() || failed {
                            break;
                        }
                    }
                }
            });
            Ok(Response::new(ReceiverStream::new(rx)))
        }

        async fn reset_session(
            &self,
            _: Request<pb::ResetSessionRequest>,
        ) -> Result<Response<pb::ResetSessionResponse>, Status> {
            Ok(Response::new(pb::ResetSessionResponse {}))
        }

        async fn close_session(
            &self,
            _: Request<pb::CloseSessionRequest>,
        ) -> Result<Response<pb::CloseSessionResponse>, Status> {
            Ok(Response::new(pb::CloseSessionResponse {}))
        }
    }

    /// PolicyInfo for a 2-D action, 2-D-or-more state env: L = 3.
    pub fn info(state_dim: u32, horizon: u32) -> pb::PolicyInfo {
        pb::PolicyInfo {
            cameras: vec!["top".into()],
            image_width: 64,
            image_height: 64,
            state_dim,
            action_dim: 2,
            chunk_length: horizon,
            execute_steps: 3,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{make_env, EnvOptions};
    use std::sync::Arc;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn every_episode_is_prompted_with_its_own_instruction() {
        let server = fake::FakeServer::start(
            fake::info(4, 4),
            Arc::new(|_: &[pb::Observation]| vec![0.0; 8]),
        )
        .await;
        let mut env = make_env("reach", &EnvOptions::default()).unwrap();
        let (seed, episodes) = (0, 8);
        let expected: Vec<String> = (seed..seed + episodes as u64)
            .map(|s| {
                env.reset(s);
                env.spec().instruction
            })
            .collect();
        // The test is only sensitive if the seeds name different colours,
        // and one of them differs from a fresh env's (seed 0's) instruction.
        assert!(expected.iter().any(|i| *i != expected[0]), "{expected:?}");
        let mut env = make_env("reach", &EnvOptions::default()).unwrap();
        let mut link = server.link(&env.spec().instruction).await;
        let opts = RunOptions {
            episodes,
            seed,
            max_steps: Some(4),
            chunk_timeout: Duration::from_secs(10),
            trace: true,
        };
        let report = run_episodes(&mut link, env.as_mut(), &opts, |_| {})
            .await
            .unwrap();
        link.close().await;
        // The trace holds what was executed: the scripted server answers 0.
        let trace = report.per_episode[0].trace.as_ref().unwrap();
        assert_eq!(trace.len(), 4);
        assert!(trace
            .iter()
            .all(|s| s.action == [0.0, 0.0] && s.state.len() == 4));
        let streams = server.streams();
        assert_eq!(streams.len(), episodes);
        for (i, (seen, want)) in streams.iter().zip(&expected).enumerate() {
            assert_eq!(seen[0].step, 0);
            assert_eq!(seen[0].prompt.as_ref(), Some(want), "episode {i}");
            assert!(seen[1..].iter().all(|o| o.prompt.is_none()), "episode {i}");
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_episode_whose_session_is_lost_runs_again_on_a_new_session() {
        // Episode 2's stream (the third) is told NOT_FOUND at step 5.
        let server = fake::FakeServer::start_losing(
            fake::info(4, 4),
            Arc::new(|_: &[pb::Observation]| vec![0.0; 8]),
            2,
            5,
        )
        .await;
        let mut env = make_env("reach", &EnvOptions::default()).unwrap();
        let mut link = server.link(&env.spec().instruction).await;
        let first = link.session_id().to_string();
        let opts = RunOptions {
            episodes: 3,
            seed: 0,
            max_steps: Some(9),
            chunk_timeout: Duration::from_secs(10),
            trace: false,
        };
        let report = run_episodes(&mut link, env.as_mut(), &opts, |_| {})
            .await
            .unwrap();
        assert_eq!(report.reopens, 1);
        assert_ne!(link.session_id(), first, "a new session after the loss");
        assert_eq!(report.episodes, 3);
        // Episode 2 ran again from step 0 on the new session's stream.
        let streams = server.streams();
        let lengths: Vec<usize> = streams.iter().map(Vec::len).collect();
        assert_eq!(lengths.len(), 4, "{lengths:?}");
        assert_eq!(lengths[2], 5, "the lost attempt: {lengths:?}");
        // (Observations after the last due step may still be in flight.)
        assert!(lengths[3] >= 7, "the episode again: {lengths:?}");
        assert_eq!(report.per_episode[2].steps, 9);
        assert_eq!(streams[3][0].step, 0);
        assert_ne!(streams[3][0].session_id, streams[2][0].session_id);
        link.close().await;
    }

    #[test]
    fn misses_are_told_apart_by_where_they_ended() {
        let ep = |success, gap: Option<(f32, bool)>| EpisodeReport {
            seed: 0,
            steps: 1,
            success,
            chunks: 1,
            trace: None,
            final_gap: gap.map(|(distance, nearest_is_goal)| GoalGap {
                distance,
                nearest_is_goal,
            }),
        };
        let eps = [
            ep(true, Some((0.01, true))),
            ep(false, Some((0.9, false))),
            ep(false, Some((0.3, true))),
            ep(false, Some((0.2, true))),
            ep(false, Some((0.25, true))),
        ];
        let m = MissSummary::of(&eps).unwrap();
        assert_eq!((m.wrong_target, m.right_target_outside), (1, 3));
        assert_eq!(m.right_target_median_distance, Some(0.25));
        // An env without a goal reports no summary rather than a wrong one.
        assert_eq!(MissSummary::of(&[ep(false, None)]), None);
        // The real envs say where their goal is.
        for name in ["reach", "shell-game"] {
            let env = make_env(name, &EnvOptions::default()).unwrap();
            let gap = env.goal_gap().unwrap();
            assert!(gap.distance > 0.0, "{name}");
        }
    }

    #[test]
    fn wilson_interval() {
        let [lo, hi] = wilson95(50, 100);
        assert!(
            (lo - 0.4038).abs() < 1e-3 && (hi - 0.5962).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson95(0, 10);
        assert_eq!(lo, 0.0);
        assert_eq!(wilson95(0, 3)[0], 0.0);
        assert_eq!(wilson95(3, 3)[1], 1.0);
        assert!((hi - 0.2775).abs() < 1e-3);
        let [lo, hi] = wilson95(10, 10);
        assert!(
            (lo - 0.7225).abs() < 1e-3 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
    }
}
