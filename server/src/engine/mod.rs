//! The serving engine: the one API every transport calls. Sessions with
//! their history, Fibonacci-aligned scheduling, the bounded model queue with
//! batching and admission control, and metrics hooks. Knows nothing of
//! gRPC, Zenoh, websockets or HTTP.

pub mod error;
mod handoff;
#[cfg(test)]
mod handoff_tests;
pub mod metrics;
mod recent;
pub mod rtc;
pub mod session;
pub mod types;
pub mod worker;

#[cfg(test)]
pub(crate) mod cache_tests;
#[cfg(test)]
mod listing_tests;
#[cfg(test)]
mod noise_tests;
#[cfg(test)]
mod pacing_tests;
#[cfg(test)]
mod pi05_tests;
#[cfg(test)]
mod rtc_tests;
#[cfg(test)]
mod smolvla_tests;

pub use error::{EngineError, ErrorCode};
pub use handoff::{Leaving, MovedTo};
pub use metrics::{Metrics, Transport};
pub use session::{luma_bytes, ScheduleState, SessionSnapshot, StoredFrame};
pub use types::*;

use crate::config::ConfigError;
use crate::imaging::{encode_png, PlanarImage};
use crate::model::normalize::Normalizer;
use crate::model::relative::to_absolute as relative_to_absolute;
use crate::model::{LoadedCheckpoint, PreparedRow, SlotInput};
use crate::temporal::Schedule;
use rtc::{RtcConfig, RtcReport, SessionRtc};
use session::{FrameTokens, PreparedRequest, Session, SessionContext, TokenSlot, WriteBack};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, watch};
use worker::{
    BatchPolicy, Job, JobError, JobResult, Placed, RtcHook, SubmitError, Waiting, Worker,
};

/// Jobs an `every_chunk` session may have queued or running at once before
/// its next due observation waits: enough to keep the model busy with a
/// pipelining client, few enough that one fast sender never fills the
/// queue every session shares.
pub const EVERY_CHUNK_DEPTH: usize = 4;

/// Engine settings (the `[engine]` table of the server config).
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EngineConfig {
    /// The most sessions open at once.
    pub max_sessions: usize,
    /// The most sessions one client (API key or peer address) holds at once.
    pub max_sessions_per_client: usize,
    /// Idle sessions are closed after this many seconds.
    pub session_ttl_s: f64,
    /// The most requests one model call batches.
    pub max_batch: usize,
    /// How long the first request of a batch waits for others, in ms.
    pub batch_wait_ms: f64,
    /// Requests the model queue holds before answering "overloaded".
    pub queue_capacity: usize,
    /// Reuse per-frame and per-pair work across requests.
    pub cache: bool,
    /// Largest accepted jump between consecutive steps.
    pub max_step_gap: u64,
    /// L when neither the session nor the checkpoint sets it.
    pub execute_steps: Option<u32>,
    /// The sampler's starting-noise scale, over the checkpoint's
    /// (`fibvla.json` `noise_scale`, else 1).
    pub noise_scale: Option<f32>,
    /// Longest accepted instruction or prompt, in bytes.
    pub max_prompt_bytes: usize,
    /// Every model call takes at least this long (ms): emulates a bigger
    /// model's latency with a small one, for latency sweeps. 0 in service.
    pub inject_latency_ms: f64,
    /// Real-time chunking (`[engine.rtc]`), per session when enabled.
    pub rtc: RtcConfig,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            max_sessions: 256,
            max_sessions_per_client: 64,
            session_ttl_s: 300.0,
            max_batch: 8,
            batch_wait_ms: 2.0,
            queue_capacity: 64,
            cache: true,
            max_step_gap: 10_000,
            execute_steps: None,
            noise_scale: None,
            max_prompt_bytes: 4096,
            inject_latency_ms: 0.0,
            rtc: RtcConfig::default(),
        }
    }
}

impl EngineConfig {
    /// Checks the limits (≥ 1), the times, the noise scale and `[engine.rtc]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.max_sessions == 0 || self.max_sessions_per_client == 0 {
            return Err(ConfigError::Bound(
                "engine.max_sessions and engine.max_sessions_per_client must be >= 1",
            ));
        }
        if self.max_batch == 0 || self.queue_capacity == 0 {
            return Err(ConfigError::Bound(
                "engine.max_batch and engine.queue_capacity must be >= 1",
            ));
        }
        let wait_ok = self.batch_wait_ms.is_finite() && self.batch_wait_ms >= 0.0;
        let ttl_ok = self.session_ttl_s.is_finite() && self.session_ttl_s > 0.0;
        let inject_ok = (0.0..=60_000.0).contains(&self.inject_latency_ms);
        if !(wait_ok && ttl_ok && inject_ok) {
            return Err(ConfigError::Bound(
                "engine.batch_wait_ms must be >= 0, engine.session_ttl_s > 0 and engine.inject_latency_ms in [0, 60000]",
            ));
        }
        if let Some(scale) = self.noise_scale {
            if !crate::model::config::noise_scale_ok(scale) {
                return Err(ConfigError::NoiseScale(scale));
            }
        }
        self.rtc.validate().map_err(ConfigError::Rtc)
    }
}

struct Inner {
    ctx: Arc<SessionContext>,
    info: PolicyInfo,
    config: EngineConfig,
    /// A std lock: held only to look up, insert or remove, never across an
    /// await, so every transport's task can take it briefly.
    sessions: Mutex<HashMap<String, SessionSlot>>,
    worker: Mutex<Worker>,
    metrics: Arc<Metrics>,
    action_normalizer: Normalizer,
    action_dim: usize,
    /// Image slots per request, for the warm-up row.
    slot_count: usize,
    /// True once warmed up, false again when shutdown begins; transports
    /// wait on it instead of polling.
    ready: watch::Sender<bool>,
    /// No new sessions; open ones are still served (a replica leaving).
    draining: AtomicBool,
    /// No requests at all (shutdown).
    closing: AtomicBool,
    next_id: AtomicU64,
    id_salt: u64,
    /// Sessions handed to other replicas, so that their late requests
    /// here are told where they went.
    moved: Mutex<HashMap<String, Arc<handoff::MoveState>>>,
}

/// A session and, outside its lock, who owns it (for per-client limits)
/// and what its chunks write back.
struct SessionSlot {
    client: String,
    /// The door that opened it (a drain's handoff moves each door's own).
    door: Door,
    /// A tokio lock: ingest holds it across the blocking preprocessing of
    /// one observation, which orders a session's observations.
    handle: Arc<tokio::sync::Mutex<Session>>,
    write_back: Arc<WriteBack>,
    /// The session's real-time chunking, `None` when off.
    rtc: Option<Arc<SessionRtc>>,
    /// Its place in the model queue (newest wins), `None` when every due
    /// request queues.
    waiting: Option<Arc<Waiting>>,
    /// The last summary listed, shown while the session is busy ingesting
    /// (so a dashboard row does not blink out during an observation).
    listed: Arc<Mutex<Option<SessionSummary>>>,
    /// Its jobs on the model thread, and whether it is leaving.
    in_flight: Arc<handoff::InFlight>,
    moving: Arc<handoff::MoveState>,
}

/// What a request needs of its session's slot, taken under the map's lock.
struct SlotHandles {
    session: Arc<tokio::sync::Mutex<Session>>,
    write_back: Arc<WriteBack>,
    rtc: Option<Arc<SessionRtc>>,
    waiting: Option<Arc<Waiting>>,
    in_flight: Arc<handoff::InFlight>,
    moving: Arc<handoff::MoveState>,
}

/// How a prepared request came: for whom, when, and what it asks.
struct Arrival {
    session_id: String,
    rtc_delay: Option<u32>,
    at: Instant,
    when: ChunkWhen,
}

/// Cheap to clone: all clones share one engine.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

/// A chunk being computed. Dropping it before it resolves tells the model
/// thread the client has gone away.
pub struct ChunkTicket {
    rx: oneshot::Receiver<JobResult>,
    engine: Engine,
    write_back: Arc<WriteBack>,
    meta: TicketMeta,
}

struct TicketMeta {
    session_id: String,
    step: u64,
    aligned: bool,
    next_step: u64,
    execute_steps: u32,
    cache: CacheReport,
    preprocess_ms: f64,
    arrived: Instant,
    cache_tokens: Vec<TokenSlot>,
    episode: u64,
    action_origin: Option<Vec<f32>>,
}

/// How a streaming request ends.
#[derive(Debug)]
pub enum Answer {
    /// The chunk for the request's step.
    Chunk(Chunk),
    /// A newer due observation of the session replaced this request before
    /// the model reached it; that one's chunk lists this step.
    Superseded {
        /// The step of the replaced request.
        step: u64,
        /// The step of the request that replaced it.
        by: u64,
    },
}

impl ChunkTicket {
    /// The session step the ticket's chunk answers.
    pub fn step(&self) -> u64 {
        self.meta.step
    }

    /// Waits for the model and returns the unnormalised chunk. A request
    /// that was superseded (possible only for [`ChunkWhen::Due`] when the
    /// caller did not wait for the previous chunk) is an error here; use
    /// [`ChunkTicket::answer`] to tell it apart.
    pub async fn wait(self) -> Result<Chunk, EngineError> {
        match self.answer().await? {
            Answer::Chunk(c) => Ok(c),
            Answer::Superseded { step, by } => Err(JobError::Superseded { step, by }.into()),
        }
    }

    /// Waits for the model: the chunk, or word that a newer request of the
    /// session took this one's place.
    pub async fn answer(self) -> Result<Answer, EngineError> {
        let out = match self.rx.await {
            Ok(Ok(out)) => out,
            Ok(Err(JobError::Superseded { step, by })) => {
                return Ok(Answer::Superseded { step, by })
            }
            Ok(Err(e)) => return Err(e.into()),
            Err(_) => {
                return Err(EngineError::Unavailable(
                    "the model thread stopped before answering".into(),
                ))
            }
        };
        let inner = &self.engine.inner;
        let m = self.meta;
        if !m.cache_tokens.is_empty() && inner.ctx.cache {
            let episode = m.episode;
            self.write_back
                .push_tokens(out.new_tokens.into_iter().filter_map(|t| {
                    let frame = m.cache_tokens.iter().find(|c| c.slot == t.slot)?;
                    Some(FrameTokens {
                        episode,
                        camera: frame.camera,
                        step: frame.step,
                        tokens: t.tokens,
                    })
                }));
        }
        let (horizon, action_dim) = (inner.ctx.chunk, inner.action_dim);
        let actions = match out.robot_actions {
            Some(a) => a,
            None => robot_actions(inner, &out.actions, m.action_origin.as_deref()),
        };
        let timing = Timing {
            queue_ms: out.queue_ms,
            preprocess_ms: m.preprocess_ms,
            vision_ms: out.timing.vision_ms,
            prefix_ms: out.timing.prefix_ms,
            denoise_ms: out.timing.denoise_total_ms(),
            total_ms: m.arrived.elapsed().as_secs_f64() * 1e3,
            batch_size: out.batch_size as u32,
        };
        inner.metrics.record_chunk(&timing, &m.cache, m.aligned);
        self.write_back.set_last_timing(timing.clone());
        Ok(Answer::Chunk(Chunk {
            session_id: m.session_id,
            start_step: m.step,
            horizon: horizon as u32,
            action_dim: action_dim as u32,
            execute_steps: m.execute_steps,
            actions,
            timing,
            aligned: m.aligned,
            cache: m.cache,
            next_step: m.next_step,
            rtc: out.rtc,
            superseded_steps: out.superseded,
        }))
    }
}

impl Engine {
    /// Starts the model thread and the session reaper. Call [`Engine::warm_up`]
    /// before reporting ready.
    pub fn start(ckpt: LoadedCheckpoint, config: EngineConfig) -> Result<Self, EngineError> {
        config.validate()?;
        let spec = ckpt.model.spec().clone();
        let history = &spec.config.history;
        let set = history
            .sampling_set()
            .map_err(|e| EngineError::Internal(e.to_string()))?;
        let execute_steps = config
            .execute_steps
            .unwrap_or(history.execute_steps)
            .clamp(1, spec.chunk as u32);
        let schedule = Schedule::new(set.clone(), execute_steps, 0);
        let model_name = ckpt
            .dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "pi0".into());
        let info = PolicyInfo {
            model: model_name,
            version: env!("CARGO_PKG_VERSION").to_string(),
            cameras: spec.cameras.clone(),
            image_width: spec.image_size as u32,
            image_height: spec.image_size as u32,
            state_dim: spec.state_dim as u32,
            action_dim: spec.action_dim as u32,
            chunk_length: spec.chunk as u32,
            execute_steps,
            offsets: set.offsets().to_vec(),
            sampling_scheme: history.sampling.name().to_string(),
            fusion: history.fusion.name().to_string(),
            state_history: history.state_history,
            reused_from_previous: schedule.reused_from_previous() as u32,
            new_frames_per_request: schedule.new_frames_per_request() as u32,
            max_batch: config.max_batch as u32,
        };
        let ctx = SessionContext::new(
            &spec,
            ckpt.tokenizer.map(Arc::new),
            ckpt.normalizer.clone(),
            execute_steps,
            &config,
        )
        .map_err(|e| EngineError::Internal(e.to_string()))?;
        let metrics = Arc::new(Metrics::new());
        let policy = BatchPolicy {
            max_batch: config.max_batch,
            max_wait: Duration::from_secs_f64(config.batch_wait_ms / 1e3),
            min_latency: Duration::from_secs_f64(config.inject_latency_ms / 1e3),
        };
        let worker = Worker::start(ckpt.model, policy, config.queue_capacity, metrics.clone())
            .map_err(|e| EngineError::Internal(format!("cannot start the model thread: {e}")))?;
        let salt = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let engine = Self {
            inner: Arc::new(Inner {
                ctx: Arc::new(ctx),
                info,
                config,
                sessions: Mutex::new(HashMap::new()),
                worker: Mutex::new(worker),
                metrics,
                action_normalizer: ckpt.normalizer,
                action_dim: spec.action_dim,
                slot_count: spec.slot_count(),
                ready: watch::Sender::new(false),
                draining: AtomicBool::new(false),
                closing: AtomicBool::new(false),
                next_id: AtomicU64::new(1),
                id_salt: salt,
                moved: Mutex::default(),
            }),
        };
        if tokio::runtime::Handle::try_current().is_ok() {
            tokio::spawn(reaper(Arc::downgrade(&engine.inner)));
        }
        Ok(engine)
    }

    /// What the served model expects and how chunks are scheduled.
    pub fn info(&self) -> &PolicyInfo {
        &self.inner.info
    }

    /// The scale of the sampler's starting noise every request gets.
    pub fn noise_scale(&self) -> f32 {
        self.inner.ctx.noise_scale
    }

    /// The engine's settings.
    pub fn config(&self) -> &EngineConfig {
        &self.inner.config
    }

    /// The engine's metrics registry.
    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.inner.metrics
    }

    /// Whether the model is loaded, warmed up and its thread alive.
    pub fn is_ready(&self) -> bool {
        *self.inner.ready.borrow() && !self.is_draining() && self.worker().is_healthy()
    }

    /// Whether the engine refuses new sessions (draining or shutting down).
    pub fn is_draining(&self) -> bool {
        self.inner.draining.load(Ordering::Relaxed) || self.inner.closing.load(Ordering::Relaxed)
    }

    /// Sessions open now.
    pub fn session_count(&self) -> usize {
        self.sessions().len()
    }

    /// Readiness as a channel: true once warmed up, false again when
    /// shutdown begins. It does not keep the engine alive; once the engine
    /// is dropped, waiting on it ends with an error.
    pub fn subscribe_ready(&self) -> watch::Receiver<bool> {
        self.inner.ready.subscribe()
    }

    fn worker(&self) -> std::sync::MutexGuard<'_, Worker> {
        self.inner.worker.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn sessions(&self) -> std::sync::MutexGuard<'_, HashMap<String, SessionSlot>> {
        self.inner
            .sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    /// One inference on blank inputs, so the first client does not pay for
    /// lazy initialisation; marks the engine ready.
    pub async fn warm_up(&self) -> Result<(), EngineError> {
        let ctx = &self.inner.ctx;
        let blank = Arc::new(PlanarImage::zeros(3, ctx.image_size, ctx.image_size));
        let row = PreparedRow {
            slots: (0..self.inner.slot_count)
                .map(|_| SlotInput::Image {
                    pixels: blank.clone(),
                    hindsight: Some(blank.clone()),
                })
                .collect(),
            tokens: vec![crate::model::text::BOS_ID],
            states: vec![vec![0.0; ctx.state_dim]; ctx.state_tokens],
            noise: vec![0.0; ctx.chunk * ctx.action_pad],
        };
        let (tx, rx) = oneshot::channel();
        self.submit(Job {
            step: 0,
            superseded: Vec::new(),
            row,
            cache_tokens: Vec::new(),
            rtc: None,
            enqueued: Instant::now(),
            span: tracing::Span::current(),
            reply: tx,
            in_flight: None,
        })?;
        rx.await
            .map_err(|_| EngineError::Unavailable("model thread stopped during warm-up".into()))?
            .map_err(|e| EngineError::Internal(format!("warm-up inference failed: {e}")))?;
        // Checked under the channel's lock, which `begin_drain` also takes
        // after setting `draining`: a late warm-up cannot undo it.
        self.inner.ready.send_if_modified(|ready| {
            let becomes = !*ready && !self.is_draining();
            *ready |= becomes;
            becomes
        });
        Ok(())
    }

    fn submit(&self, job: Job) -> Result<(), EngineError> {
        self.worker().submit(job).map_err(|e| match e {
            SubmitError::Full(_) => {
                self.inner.metrics.overloaded.inc();
                EngineError::ResourceExhausted(e.to_string())
            }
            SubmitError::Stopped => EngineError::Unavailable(e.to_string()),
        })
    }

    /// Puts a streaming request in its session's place in the queue.
    fn submit_newest(
        &self,
        slot: &SlotHandles,
        waiting: &Arc<Waiting>,
        job: Job,
    ) -> Result<(), EngineError> {
        match self.worker().submit_newest(waiting, job) {
            Ok(Placed::Queued) => Ok(()),
            Ok(Placed::Replaced(_)) => {
                self.inner.metrics.superseded.inc();
                slot.write_back.count_superseded();
                Ok(())
            }
            Err(e) => Err(EngineError::Unavailable(e.to_string())),
        }
    }

    fn check_open(&self) -> Result<(), EngineError> {
        if self.inner.closing.load(Ordering::Relaxed) {
            return Err(EngineError::Unavailable(
                "the server is shutting down".into(),
            ));
        }
        Ok(())
    }

    fn new_id(&self) -> String {
        let n = self.inner.next_id.fetch_add(1, Ordering::Relaxed);
        format!(
            "{:016x}",
            crate::model::flow::request_seed(self.inner.id_salt, n)
        )
    }

    /// Opens a session. Fails with `Unavailable` while shutting down or
    /// draining, `InvalidArgument` for a bad id, cameras, L, instruction or RTC
    /// setting, `FailedPrecondition` when the id is taken, and
    /// `ResourceExhausted` when the model queue is full or a session limit is
    /// reached.
    pub async fn open_session(&self, open: OpenSession) -> Result<SessionOpened, EngineError> {
        self.check_open()?;
        if self.inner.draining.load(Ordering::Relaxed) {
            return Err(EngineError::Unavailable(
                "this replica is draining (shutting down): open the session on another replica"
                    .into(),
            ));
        }
        let id = match &open.session_id {
            Some(id) => {
                validate_session_id(id)?;
                id.clone()
            }
            None => self.new_id(),
        };
        let session = Session::new(id.clone(), &open, &self.inner.ctx)?;
        let rtc = self.session_rtc(&open)?;
        let execute_steps = session.execute_steps();
        if self.worker().is_saturated() {
            self.inner.metrics.overloaded.inc();
            return Err(EngineError::ResourceExhausted(format!(
                "the model queue is full ({} requests waiting): no new sessions until it drains, retry later",
                self.inner.config.queue_capacity
            )));
        }
        self.insert_session(id.clone(), session, rtc, open.every_chunk)?;
        Ok(SessionOpened {
            session_id: id,
            info: self.inner.info.clone(),
            execute_steps,
        })
    }

    /// The session's real-time chunking, from the server's settings and
    /// its overrides; `None` when off.
    fn session_rtc(&self, open: &OpenSession) -> Result<Option<Arc<SessionRtc>>, EngineError> {
        Ok(self
            .inner
            .config
            .rtc
            .for_session(&open.rtc, open.control_hz)
            .map_err(|e| EngineError::invalid("rtc", e.to_string()))?
            .map(Arc::new))
    }

    /// Adds a session to the table, within the session limits.
    fn insert_session(
        &self,
        id: String,
        session: Session,
        rtc: Option<Arc<SessionRtc>>,
        every_chunk: bool,
    ) -> Result<(), EngineError> {
        let mut sessions = self.sessions();
        if sessions.contains_key(&id) {
            return Err(EngineError::FailedPrecondition(format!(
                "session_id: a session {id:?} is already open"
            )));
        }
        if sessions.len() >= self.inner.config.max_sessions {
            return Err(EngineError::ResourceExhausted(format!(
                "the server holds its maximum of {} sessions; close one or retry later",
                self.inner.config.max_sessions
            )));
        }
        let owned = sessions
            .values()
            .filter(|s| s.client == session.client)
            .count();
        if owned >= self.inner.config.max_sessions_per_client {
            return Err(EngineError::ResourceExhausted(format!(
                "client {:?} already holds {owned} sessions, the per-client maximum",
                session.client
            )));
        }
        sessions.insert(
            id,
            SessionSlot {
                client: session.client.clone(),
                door: session.door(),
                write_back: session.write_back(),
                handle: Arc::new(tokio::sync::Mutex::new(session)),
                rtc,
                waiting: (!every_chunk).then(Arc::default),
                listed: Arc::default(),
                in_flight: Arc::default(),
                moving: Arc::default(),
            },
        );
        self.inner.metrics.sessions.set(sessions.len() as i64);
        Ok(())
    }

    fn session(&self, id: &str) -> Result<Arc<tokio::sync::Mutex<Session>>, EngineError> {
        self.session_slot(id).map(|s| s.session)
    }

    /// The error for a session not in the table: where it moved, or that
    /// it is unknown.
    fn missing_session(&self, id: &str) -> EngineError {
        match self.moved_state(id).and_then(|m| m.moved()) {
            Some(to) => handoff::moved_error(id, to),
            None => EngineError::unknown_session(id),
        }
    }

    /// The session's lock and, beside it, its write-back and RTC settings.
    fn session_slot(&self, id: &str) -> Result<SlotHandles, EngineError> {
        self.sessions()
            .get(id)
            .map(|s| SlotHandles {
                session: s.handle.clone(),
                write_back: s.write_back.clone(),
                rtc: s.rtc.clone(),
                waiting: s.waiting.clone(),
                in_flight: s.in_flight.clone(),
                moving: s.moving.clone(),
            })
            .ok_or_else(|| self.missing_session(id))
    }

    /// Whether a session `id` is open.
    pub fn has_session(&self, id: &str) -> bool {
        self.sessions().contains_key(id)
    }

    /// Ingests an observation. Returns a ticket when `when` asks for a
    /// chunk at this step: when one is due, or always (unary inference).
    ///
    /// A due request takes its session's one place in the model queue,
    /// replacing a request of the session still waiting there (newest
    /// wins), so a stream is never refused for its own pace. A forced one,
    /// or any of a session opened with `every_chunk`, is a job of its own,
    /// refused when the queue is full; a due one of an `every_chunk`
    /// session first waits until fewer than [`EVERY_CHUNK_DEPTH`] of its
    /// jobs are in the queue.
    pub async fn observe(
        &self,
        obs: Observation,
        when: ChunkWhen,
    ) -> Result<Option<ChunkTicket>, EngineError> {
        self.check_open()?;
        let slot = self.session_slot(&obs.session_id)?;
        if when == ChunkWhen::Due && slot.waiting.is_none() {
            // An `every_chunk` session queues every due request; one that
            // sends faster than the model answers waits here (and its
            // transport stops reading) rather than filling the queue that
            // every session shares.
            slot.in_flight.wait_below(EVERY_CHUNK_DEPTH).await;
        }
        let arrived = Instant::now();
        let rtc_delay = obs.rtc_delay;
        let guard = slot.session.clone().lock_owned().await;
        // A move held the lock; once it is done the session is elsewhere.
        if let Some(to) = slot.moving.moved() {
            return Err(handoff::moved_error(&obs.session_id, to));
        }
        let force = when == ChunkWhen::Always;
        let ctx = self.inner.ctx.clone();
        // Decoding, CTE and the like run on the blocking pool, never on a
        // tokio worker.
        let (guard, result) = tokio::task::spawn_blocking(move || {
            let mut g = guard;
            let r = g.ingest(obs, &ctx, force);
            (g, r)
        })
        .await
        .map_err(|e| EngineError::Internal(format!("preprocessing task failed: {e}")))?;
        self.inner.metrics.observations.inc();
        let Some(req) = result? else { return Ok(None) };
        let session_id = guard.id.clone();
        // Counted before the lock is let go, so a move waits for it.
        let in_flight = slot.in_flight.enter();
        drop(guard);
        let arrival = Arrival {
            session_id,
            rtc_delay,
            at: arrived,
            when,
        };
        self.enqueue(req, slot, arrival, in_flight).map(Some)
    }

    fn enqueue(
        &self,
        req: PreparedRequest,
        slot: SlotHandles,
        arrival: Arrival,
        in_flight: handoff::InFlightGuard,
    ) -> Result<ChunkTicket, EngineError> {
        let Arrival {
            session_id,
            rtc_delay,
            at: arrived,
            when,
        } = arrival;
        let rtc = slot.rtc.clone().map(|session| {
            Box::new(SessionSteer {
                engine: self.clone(),
                write_back: slot.write_back.clone(),
                session,
                requested_delay: rtc_delay,
                step: req.step,
                episode: req.episode,
                origin: req.action_origin.clone(),
                arrived,
            }) as Box<dyn RtcHook>
        });
        let (tx, rx) = oneshot::channel();
        let job = Job {
            step: req.step,
            superseded: Vec::new(),
            row: req.row,
            cache_tokens: req.cache_tokens.iter().map(|t| t.slot).collect(),
            rtc,
            enqueued: Instant::now(),
            span: tracing::Span::current(),
            reply: tx,
            in_flight: Some(in_flight),
        };
        match (when, &slot.waiting) {
            (ChunkWhen::Due, Some(waiting)) => self.submit_newest(&slot, waiting, job)?,
            _ => self.submit(job)?,
        }
        Ok(ChunkTicket {
            rx,
            engine: self.clone(),
            write_back: slot.write_back,
            meta: TicketMeta {
                session_id,
                step: req.step,
                aligned: req.aligned,
                next_step: req.next_step,
                execute_steps: req.execute_steps,
                cache: req.cache,
                preprocess_ms: req.preprocess_ms,
                arrived,
                cache_tokens: req.cache_tokens,
                episode: req.episode,
                action_origin: req.action_origin,
            },
        })
    }

    /// Unary inference: ingest and always answer with a chunk.
    pub async fn infer(&self, obs: Observation) -> Result<Chunk, EngineError> {
        match self.observe(obs, ChunkWhen::Always).await? {
            Some(ticket) => ticket.wait().await,
            None => Err(EngineError::Internal(
                "forced inference produced no request".into(),
            )),
        }
    }

    /// Starts a new episode of the session: its history is cleared, the next
    /// observation starts the schedule again. `NotFound` for an unknown id.
    pub async fn reset_session(&self, id: &str) -> Result<(), EngineError> {
        let slot = self.session_slot(id)?;
        let mut session = slot.session.lock().await;
        if let Some(to) = slot.moving.moved() {
            return Err(handoff::moved_error(id, to));
        }
        session.reset();
        Ok(())
    }

    /// Closes the session; `NotFound` for an unknown id.
    pub fn close_session(&self, id: &str) -> Result<(), EngineError> {
        let mut sessions = self.sessions();
        if sessions.remove(id).is_none() {
            drop(sessions);
            return Err(self.missing_session(id));
        }
        self.inner.metrics.sessions.set(sessions.len() as i64);
        Ok(())
    }

    /// Summaries of every session, never waiting: a session busy ingesting
    /// right now shows its last listed summary (one busy since it opened is
    /// left out).
    pub fn list_sessions(&self) -> Vec<SessionSummary> {
        let slots: Vec<_> = self
            .sessions()
            .values()
            .map(|s| (s.handle.clone(), s.listed.clone()))
            .collect();
        let mut out: Vec<SessionSummary> = slots
            .iter()
            .filter_map(|(handle, listed)| {
                let mut listed = listed.lock().unwrap_or_else(|p| p.into_inner());
                if let Ok(s) = handle.try_lock() {
                    *listed = Some(s.summary(&self.inner.ctx));
                }
                listed.clone()
            })
            .collect();
        out.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        out
    }

    /// The session's summary, waiting for its lock; `NotFound` for an unknown
    /// id.
    pub async fn session_summary(&self, id: &str) -> Result<SessionSummary, EngineError> {
        let handle = self.session(id)?;
        let s = handle.lock().await;
        Ok(s.summary(&self.inner.ctx))
    }

    /// The session's last hindsight image for `camera`, as PNG.
    pub async fn hindsight_png(&self, id: &str, camera: &str) -> Result<Vec<u8>, EngineError> {
        let slot = self
            .inner
            .ctx
            .cameras
            .iter()
            .position(|c| c == camera)
            .ok_or_else(|| {
                EngineError::invalid(
                    "camera",
                    format!(
                        "unknown camera {camera:?}; the model's cameras are {:?}",
                        self.inner.ctx.cameras
                    ),
                )
            })?;
        let handle = self.session(id)?;
        let img = handle.lock().await.hindsight(slot);
        let img = img.ok_or_else(|| EngineError::NotFound(format!("session {id:?} has no hindsight image for camera {camera:?} yet (no request with history so far)")))?;
        tokio::task::spawn_blocking(move || encode_png(&img))
            .await
            .map_err(|e| EngineError::Internal(e.to_string()))
    }

    /// Stops taking new sessions and reports not ready; the open sessions
    /// are still served, so their episodes can end here.
    pub fn begin_drain(&self) {
        self.inner.draining.store(true, Ordering::Relaxed);
        self.inner.ready.send_replace(false);
    }

    /// Stops taking requests; queued work still completes.
    pub fn begin_shutdown(&self) {
        self.inner.closing.store(true, Ordering::Relaxed);
        self.begin_drain();
    }

    /// Waits for the model thread to finish its queue and stop.
    pub fn shutdown(&self) {
        self.begin_shutdown();
        self.worker().shutdown();
    }
}

/// A chunk's normalised model output (`chunk × action_pad`) as the robot
/// takes it: unnormalised, and absolute for a checkpoint with relative
/// actions (`origin`: the request's state).
fn robot_actions(inner: &Inner, out: &[f32], origin: Option<&[f32]>) -> Vec<f32> {
    let (horizon, action_pad, action_dim) =
        (inner.ctx.chunk, inner.ctx.action_pad, inner.action_dim);
    let mut actions = Vec::with_capacity(horizon * action_dim);
    for row in out.chunks_exact(action_pad).take(horizon) {
        let start = actions.len();
        actions.extend_from_slice(&row[..action_dim]);
        let a = &mut actions[start..];
        inner.action_normalizer.action.unnormalize(a);
        if let Some(origin) = origin {
            relative_to_absolute(a, origin);
        }
    }
    actions
}

/// Real-time chunking for one request of a session, run on the model
/// thread (see [`RtcHook`]).
struct SessionSteer {
    engine: Engine,
    write_back: Arc<WriteBack>,
    session: Arc<SessionRtc>,
    requested_delay: Option<u32>,
    step: u64,
    episode: u64,
    origin: Option<Vec<f32>>,
    arrived: Instant,
}

impl RtcHook for SessionSteer {
    /// What is left of the session's last finished chunk at this request's
    /// step, in model space.
    fn leftover(&mut self) -> Option<(crate::model::rtc::Leftover, RtcReport)> {
        let norm = &self.engine.inner.action_normalizer.action;
        self.write_back.with_last_chunk(|sent, latencies| {
            let delay = self.session.delay(self.requested_delay, latencies);
            let left = sent?.leftover(
                self.step,
                self.episode,
                self.origin.as_deref(),
                norm,
                delay,
                self.session.params,
            )?;
            let report = RtcReport {
                inference_delay: delay as u32,
                first_fresh_step: self.step + delay as u64,
                leftover_steps: left.steps as u32,
            };
            Some((left, report))
        })
    }

    fn finished(&mut self, actions: &[f32]) -> Vec<f32> {
        let inner = &self.engine.inner;
        let actions = robot_actions(inner, actions, self.origin.as_deref());
        let latency_ms = self.arrived.elapsed().as_secs_f64() * 1e3;
        self.write_back.set_last_chunk(
            self.episode,
            self.step,
            inner.action_dim,
            &actions,
            latency_ms,
        );
        actions
    }
}

fn validate_session_id(id: &str) -> Result<(), EngineError> {
    let ok = !id.is_empty()
        && id.len() <= 128
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    if ok {
        Ok(())
    } else {
        Err(EngineError::invalid(
            "session_id",
            format!("{id:?} is not a valid session id (1-128 characters of A-Z a-z 0-9 - _ .)"),
        ))
    }
}

/// Closes idle sessions and samples gauges, once a second, until the engine
/// is dropped.
async fn reaper(inner: std::sync::Weak<Inner>) {
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tick.tick().await;
        let Some(inner) = inner.upgrade() else { return };
        let ttl = Duration::from_secs_f64(inner.config.session_ttl_s);
        let mut sessions = inner.sessions.lock().unwrap_or_else(|p| p.into_inner());
        sessions.retain(|_, s| {
            s.handle
                .try_lock()
                .map_or(true, |s| s.last_active.elapsed() < ttl)
        });
        inner.metrics.sessions.set(sessions.len() as i64);
        drop(sessions);
        inner.metrics.sample_gauges();
    }
}
