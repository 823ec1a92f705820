//! The model thread: one OS thread owns the model, takes prepared requests
//! from a queue, batches the ones that arrive together, and answers each
//! through its own channel (TEI's backend-thread pattern). candle never runs
//! on a tokio worker.
//!
//! Two kinds of entries share the queue. A unary request is a job of its
//! own, refused when `capacity` entries are waiting. A streaming session
//! has one [`Waiting`] place: a newer due request replaces the one still
//! waiting there (newest wins), so a session that streams faster than the
//! model answers holds at most one entry and is never refused for its pace.

use super::error::EngineError;
use super::metrics::Metrics;
use super::rtc::RtcReport;
use crate::model::rtc::Leftover;
use crate::model::{ModelTiming, Pi0Model, PreparedRow, SlotInput};
use candle_core::Tensor;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// What a request gets back from the model thread.
#[derive(Debug)]
pub struct JobOutput {
    /// `chunk × max_action_dim`, normalised.
    pub actions: Vec<f32>,
    /// The model's own stage times for the batch.
    pub timing: ModelTiming,
    /// How long the job waited in the queue before its batch ran, in ms.
    pub queue_ms: f64,
    /// Jobs in the model call that answered this one.
    pub batch_size: usize,
    /// Image tokens computed for `Image` slots whose tokens the session
    /// caches (frame stacking).
    pub new_tokens: Vec<SlotTokens>,
    /// Steps of the session whose waiting requests this one replaced.
    pub superseded: Vec<u64>,
    /// What real-time chunking steered this chunk with.
    pub rtc: Option<RtcReport>,
    /// The chunk as the robot takes it, when the job's [`RtcHook`] already
    /// made it (so the engine does not unnormalise it twice).
    pub robot_actions: Option<Vec<f32>>,
}

/// Real-time chunking for one job, resolved on the model thread: the
/// leftover is taken just before the job's batch runs, and the finished
/// chunk is kept as the session's last before it is answered, so a request
/// sent while its session's previous chunk was computing is steered towards
/// that chunk once it is done (unless both run in one batch).
pub trait RtcHook: Send {
    /// The leftover to steer towards and what the chunk will report.
    fn leftover(&mut self) -> Option<(Leftover, RtcReport)>;
    /// The finished chunk, normalised (`chunk × action_pad`); returns it
    /// as the robot takes it (`chunk × action_dim`).
    fn finished(&mut self, actions: &[f32]) -> Vec<f32>;
}

/// The image tokens of one slot of a job's row.
#[derive(Debug)]
pub struct SlotTokens {
    /// The slot's index in the row.
    pub slot: usize,
    /// The vision encoder's output for the slot's image.
    pub tokens: Tensor,
}

/// Why the model thread could not answer a job. Every job of a failed
/// batch gets the same error, hence the shared candle error.
#[derive(Debug, Clone, thiserror::Error)]
pub enum JobError {
    /// The model call failed.
    #[error("{0}")]
    Model(Arc<candle_core::Error>),
    /// The model thread is marked unhealthy after this.
    #[error("the model panicked")]
    Panicked,
    /// A newer due request of the same session took this one's place
    /// before the model reached it.
    #[error("the request for step {step} was superseded by the one for step {by}")]
    Superseded {
        /// The step of the replaced request.
        step: u64,
        /// The step of the request that replaced it.
        by: u64,
    },
}

impl From<candle_core::Error> for JobError {
    fn from(e: candle_core::Error) -> Self {
        Self::Model(Arc::new(e))
    }
}

/// A failure is the server's fault, not the request's; only a caller that
/// never asked for newest-wins can meet a superseded job here.
impl From<JobError> for EngineError {
    fn from(e: JobError) -> Self {
        match e {
            JobError::Superseded { .. } => EngineError::FailedPrecondition(e.to_string()),
            _ => EngineError::Internal(e.to_string()),
        }
    }
}

/// What the model thread sends back for a job.
pub type JobResult = Result<JobOutput, JobError>;

/// One request for the model thread.
pub struct Job {
    /// The session step it answers.
    pub step: u64,
    /// Steps whose waiting requests this one replaced.
    pub superseded: Vec<u64>,
    /// The model inputs.
    pub row: PreparedRow,
    /// Slots whose tokens should be computed one image at a time and
    /// returned (frame stacking caches them per frame).
    pub cache_tokens: Vec<usize>,
    /// Real-time chunking for the job's session, `None` when off.
    pub rtc: Option<Box<dyn RtcHook>>,
    /// When the job was queued, for `queue_ms`.
    pub enqueued: Instant,
    /// The request's tracing span, entered while its batch runs.
    pub span: tracing::Span,
    /// Where the answer goes.
    pub reply: oneshot::Sender<JobResult>,
    /// Counts the job as its session's until the model thread drops it
    /// (a handoff waits for none to be left); `None` for the warm-up.
    pub in_flight: Option<super::handoff::InFlightGuard>,
}

/// A streaming session's place in the queue: at most one request waits
/// there. A std lock, held only to put or take.
#[derive(Default)]
pub struct Waiting(Mutex<Option<Job>>);

impl Waiting {
    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Job>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn take(&self) -> Option<Job> {
        self.lock().take()
    }
}

/// What the queue holds.
enum Entry {
    /// Boxed: a session's entry is one pointer.
    Job(Box<Job>),
    /// Whatever the session has waiting when the model thread gets here.
    Session(Arc<Waiting>),
}

/// What [`Worker::submit_newest`] did.
#[derive(Debug, PartialEq, Eq)]
pub enum Placed {
    /// The session had nothing waiting: the job joined the queue.
    Queued,
    /// It replaced the waiting request for this step.
    Replaced(u64),
}

/// Batching policy.
#[derive(Debug, Clone, Copy)]
pub struct BatchPolicy {
    /// The most jobs one model call takes.
    pub max_batch: usize,
    /// How long the first request of a batch waits for company.
    pub max_wait: Duration,
    /// Answers are held back until a model call has taken this long
    /// (latency emulation; zero in service).
    pub min_latency: Duration,
}

/// Why a job was not queued.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    /// The queue is full; the value is its capacity in requests.
    #[error(
        "the model queue is full ({0} requests waiting): the server is overloaded, retry later"
    )]
    Full(usize),
    /// The model thread has exited.
    #[error("the model thread has stopped")]
    Stopped,
}

/// The async side's handle on the model thread.
pub struct Worker {
    tx: Option<Sender<Entry>>,
    capacity: usize,
    /// Entries in the queue, for admission control.
    queued: Arc<AtomicUsize>,
    healthy: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    metrics: Arc<Metrics>,
}

impl Worker {
    /// Starts the model thread with a queue of `capacity` requests; fails
    /// when the thread cannot be spawned.
    pub fn start(
        model: Pi0Model,
        policy: BatchPolicy,
        capacity: usize,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::channel::<Entry>();
        let healthy = Arc::new(AtomicBool::new(true));
        let queued = Arc::new(AtomicUsize::new(0));
        let queue = Queue {
            rx,
            queued: queued.clone(),
            metrics: metrics.clone(),
        };
        let h = healthy.clone();
        let thread = std::thread::Builder::new()
            .name("fibvla-model".into())
            .spawn(move || run(model, queue, policy, h))?;
        Ok(Self {
            tx: Some(tx),
            capacity,
            queued,
            healthy,
            thread: Some(thread),
            metrics,
        })
    }

    /// Enqueues a job of its own without waiting: a full queue is an
    /// immediate error.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        if self.is_saturated() {
            return Err(SubmitError::Full(self.capacity));
        }
        self.push(Entry::Job(Box::new(job)))
    }

    /// Puts a streaming session's due request in its place: beside nothing,
    /// it joins the queue; beside a request still waiting, it takes that
    /// one's place and inherits its list of superseded steps, and the
    /// replaced request is answered [`JobError::Superseded`]. Never refused
    /// for a full queue: each session holds at most one entry.
    pub fn submit_newest(
        &self,
        waiting: &Arc<Waiting>,
        mut job: Job,
    ) -> Result<Placed, SubmitError> {
        if self.tx.is_none() {
            return Err(SubmitError::Stopped);
        }
        let mut place = waiting.lock();
        match place.take() {
            Some(old) => {
                job.superseded = old.superseded;
                job.superseded.push(old.step);
                let by = job.step;
                *place = Some(job);
                drop(place);
                let step = old.step;
                let _ = old.reply.send(Err(JobError::Superseded { step, by }));
                Ok(Placed::Replaced(step))
            }
            None => {
                *place = Some(job);
                // Pushed under the place's lock: the model thread takes
                // from the place only after popping this entry.
                let pushed = self.push(Entry::Session(waiting.clone()));
                if pushed.is_err() {
                    place.take();
                }
                pushed.map(|()| Placed::Queued)
            }
        }
    }

    /// Whether the queue holds `capacity` entries: unary calls and new
    /// sessions are refused then.
    pub fn is_saturated(&self) -> bool {
        self.queued.load(Ordering::Relaxed) >= self.capacity
    }

    fn push(&self, entry: Entry) -> Result<(), SubmitError> {
        let tx = self.tx.as_ref().ok_or(SubmitError::Stopped)?;
        self.queued.fetch_add(1, Ordering::Relaxed);
        self.metrics.queue_depth.inc();
        tx.send(entry).map_err(|_| {
            self.queued.fetch_sub(1, Ordering::Relaxed);
            self.metrics.queue_depth.dec();
            SubmitError::Stopped
        })
    }

    /// False once the model has panicked.
    pub fn is_healthy(&self) -> bool {
        self.healthy.load(Ordering::Relaxed)
    }

    /// Stops taking work; the thread finishes what is queued and exits.
    pub fn shutdown(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.tx = None;
        // Detach: joining here could block an async context.
        self.thread.take();
    }
}

/// The model thread's end of the queue.
struct Queue {
    rx: mpsc::Receiver<Entry>,
    queued: Arc<AtomicUsize>,
    metrics: Arc<Metrics>,
}

impl Queue {
    /// The next job, waiting at most `timeout` (forever when `None`);
    /// `None` when the time is up or every sender is gone. A session's
    /// entry whose place was emptied (its job taken with an earlier entry)
    /// is skipped.
    fn next(&self, timeout: Option<Duration>) -> Option<Job> {
        let deadline = timeout.map(|t| Instant::now() + t);
        loop {
            let entry = match deadline {
                None => self.rx.recv().ok()?,
                Some(d) => match self
                    .rx
                    .recv_timeout(d.saturating_duration_since(Instant::now()))
                {
                    Ok(e) => e,
                    Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => return None,
                },
            };
            self.queued.fetch_sub(1, Ordering::Relaxed);
            self.metrics.queue_depth.dec();
            let job = match entry {
                Entry::Job(job) => Some(*job),
                Entry::Session(place) => place.take(),
            };
            if job.is_some() {
                return job;
            }
        }
    }
}

fn run(model: Pi0Model, queue: Queue, policy: BatchPolicy, healthy: Arc<AtomicBool>) {
    let metrics = queue.metrics.clone();
    while let Some(first) = queue.next(None) {
        let mut batch = vec![first];
        let deadline = Instant::now() + policy.max_wait;
        while batch.len() < policy.max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match queue.next(Some(left)) {
                Some(job) => batch.push(job),
                None => break,
            }
        }
        // Work for clients that have gone away is dropped.
        let before = batch.len();
        batch.retain(|j| !j.reply.is_closed());
        metrics
            .dropped_client_gone
            .inc_by((before - batch.len()) as u64);
        if batch.is_empty() {
            continue;
        }
        let started = Instant::now();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_batch(&model, &mut batch)
        }));
        let short = policy.min_latency.saturating_sub(started.elapsed());
        if !short.is_zero() {
            std::thread::sleep(short);
        }
        match outcome {
            Ok(Ok(outputs)) => {
                for (mut job, mut out) in batch.into_iter().zip(outputs) {
                    if let Some(hook) = &mut job.rtc {
                        out.robot_actions = Some(hook.finished(&out.actions));
                    }
                    let _ = job.reply.send(Ok(out));
                }
            }
            Ok(Err(e)) => {
                for job in batch {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
            Err(_) => {
                healthy.store(false, Ordering::Relaxed);
                for job in batch {
                    let _ = job.reply.send(Err(JobError::Panicked));
                }
            }
        }
    }
}

fn run_batch(model: &Pi0Model, batch: &mut [Job]) -> Result<Vec<JobOutput>, JobError> {
    let started = Instant::now();
    let queue_ms: Vec<f64> = batch
        .iter()
        .map(|j| started.duration_since(j.enqueued).as_secs_f64() * 1e3)
        .collect();
    let _spans: Vec<_> = batch.iter().map(|j| j.span.clone().entered()).collect();
    // Frames whose tokens are cached are encoded one image at a time, so a
    // cached token equals what recomputation would give, bit for bit.
    let vision_start = Instant::now();
    let mut new_tokens: Vec<Vec<SlotTokens>> = Vec::with_capacity(batch.len());
    for job in batch.iter_mut() {
        let mut mine = Vec::new();
        for &slot in &job.cache_tokens {
            if let Some(SlotInput::Image { pixels, hindsight }) = job.row.slots.get(slot) {
                let h = hindsight.as_deref().map(|h| vec![h]);
                let t = model
                    .encode_images(&[pixels.as_ref()], h.as_deref())
                    .and_then(|t| t.get(0))?;
                job.row.slots[slot] = SlotInput::Tokens(t.clone());
                mine.push(SlotTokens { slot, tokens: t });
            }
        }
        new_tokens.push(mine);
    }
    let cached_vision_ms = vision_start.elapsed().as_secs_f64() * 1e3;
    let rows: Vec<PreparedRow> = batch.iter().map(|j| j.row.clone()).collect();
    let superseded: Vec<Vec<u64>> = batch
        .iter_mut()
        .map(|j| std::mem::take(&mut j.superseded))
        .collect();
    let (owned, reports): (Vec<Option<Leftover>>, Vec<Option<RtcReport>>) = batch
        .iter_mut()
        .map(|j| j.rtc.as_mut().and_then(|h| h.leftover()).unzip())
        .unzip();
    let leftovers: Vec<Option<&Leftover>> = owned.iter().map(Option::as_ref).collect();
    let (actions, mut timing) = model.sample_actions_rtc(&rows, &leftovers, None)?;
    timing.vision_ms += cached_vision_ms;
    let actions = actions.flatten_from(1).and_then(|a| a.to_vec2::<f32>())?;
    let n = batch.len();
    Ok(actions
        .into_iter()
        .zip(queue_ms)
        .zip(new_tokens)
        .zip(superseded)
        .zip(reports)
        .map(
            |((((actions, queue_ms), new_tokens), superseded), rtc)| JobOutput {
                actions,
                timing: timing.clone(),
                queue_ms,
                batch_size: n,
                new_tokens,
                superseded,
                rtc,
                robot_actions: None,
            },
        )
        .collect())
}
