//! The model thread: one OS thread owns the model, takes prepared requests
//! from a bounded queue, batches the ones that arrive together, and answers
//! each through its own channel (TEI's backend-thread pattern). candle never
//! runs on a tokio worker.

use super::error::EngineError;
use super::metrics::Metrics;
use crate::model::rtc::Leftover;
use crate::model::{ModelTiming, Pi0Model, PreparedRow, SlotInput};
use candle_core::Tensor;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// What a request gets back from the model thread.
#[derive(Debug)]
pub struct JobOutput {
    /// `chunk × max_action_dim`, normalised.
    pub actions: Vec<f32>,
    pub timing: ModelTiming,
    pub queue_ms: f64,
    pub batch_size: usize,
    /// Image tokens computed for `Image` slots whose tokens the session
    /// caches (frame stacking).
    pub new_tokens: Vec<SlotTokens>,
}

/// The image tokens of one slot of a job's row.
#[derive(Debug)]
pub struct SlotTokens {
    pub slot: usize,
    pub tokens: Tensor,
}

/// Why the model thread could not answer a job. Every job of a failed
/// batch gets the same error, hence the shared candle error.
#[derive(Debug, Clone, thiserror::Error)]
pub enum JobError {
    #[error("{0}")]
    Model(Arc<candle_core::Error>),
    /// The model thread is marked unhealthy after this.
    #[error("the model panicked")]
    Panicked,
}

impl From<candle_core::Error> for JobError {
    fn from(e: candle_core::Error) -> Self {
        Self::Model(Arc::new(e))
    }
}

/// Both are the server's fault, not the request's.
impl From<JobError> for EngineError {
    fn from(e: JobError) -> Self {
        EngineError::Internal(e.to_string())
    }
}

pub type JobResult = Result<JobOutput, JobError>;

pub struct Job {
    pub row: PreparedRow,
    /// Slots whose tokens should be computed one image at a time and
    /// returned (frame stacking caches them per frame).
    pub cache_tokens: Vec<usize>,
    /// Real-time chunking: what is left of the session's previous chunk.
    pub leftover: Option<Leftover>,
    pub enqueued: Instant,
    pub span: tracing::Span,
    pub reply: oneshot::Sender<JobResult>,
}

/// Batching policy.
#[derive(Debug, Clone, Copy)]
pub struct BatchPolicy {
    pub max_batch: usize,
    /// How long the first request of a batch waits for company.
    pub max_wait: Duration,
}

#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error(
        "the model queue is full ({0} requests waiting): the server is overloaded, retry later"
    )]
    Full(usize),
    #[error("the model thread has stopped")]
    Stopped,
}

/// The async side's handle on the model thread.
pub struct Worker {
    tx: Option<SyncSender<Job>>,
    capacity: usize,
    healthy: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    metrics: Arc<Metrics>,
}

impl Worker {
    pub fn start(
        model: Pi0Model,
        policy: BatchPolicy,
        capacity: usize,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel::<Job>(capacity);
        let healthy = Arc::new(AtomicBool::new(true));
        let h = healthy.clone();
        let m = metrics.clone();
        let thread = std::thread::Builder::new()
            .name("fibvla-model".into())
            .spawn(move || run(model, rx, policy, m, h))?;
        Ok(Self {
            tx: Some(tx),
            capacity,
            healthy,
            thread: Some(thread),
            metrics,
        })
    }

    /// Enqueues without waiting: a full queue is an immediate error.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        let tx = self.tx.as_ref().ok_or(SubmitError::Stopped)?;
        self.metrics.queue_depth.inc();
        match tx.try_send(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.metrics.queue_depth.dec();
                match e {
                    TrySendError::Full(_) => Err(SubmitError::Full(self.capacity)),
                    TrySendError::Disconnected(_) => Err(SubmitError::Stopped),
                }
            }
        }
    }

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

fn run(
    model: Pi0Model,
    rx: mpsc::Receiver<Job>,
    policy: BatchPolicy,
    metrics: Arc<Metrics>,
    healthy: Arc<AtomicBool>,
) {
    while let Ok(first) = rx.recv() {
        metrics.queue_depth.dec();
        let mut batch = vec![first];
        let deadline = Instant::now() + policy.max_wait;
        while batch.len() < policy.max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(job) => {
                    metrics.queue_depth.dec();
                    batch.push(job);
                }
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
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
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_batch(&model, &mut batch)
        }));
        match outcome {
            Ok(Ok(outputs)) => {
                for (job, out) in batch.into_iter().zip(outputs) {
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
    let leftovers: Vec<Option<&Leftover>> = batch.iter().map(|j| j.leftover.as_ref()).collect();
    let (actions, mut timing) = model.sample_actions_rtc(&rows, &leftovers, None)?;
    timing.vision_ms += cached_vision_ms;
    let actions = actions.flatten_from(1).and_then(|a| a.to_vec2::<f32>())?;
    let n = batch.len();
    Ok(actions
        .into_iter()
        .zip(queue_ms)
        .zip(new_tokens)
        .map(|((actions, queue_ms), new_tokens)| JobOutput {
            actions,
            timing: timing.clone(),
            queue_ms,
            batch_size: n,
            new_tokens,
        })
        .collect())
}
