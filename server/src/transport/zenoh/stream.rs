//! Streaming: `<prefix>/*/obs` in; `<prefix>/<session>/actions` and
//! `<prefix>/<session>/error` out.
//!
//! One worker per session, fed by a bounded queue, ingests that session's
//! observations strictly in arrival order; a companion task waits for the
//! chunk tickets in the same order and publishes them. Sessions never wait
//! on each other: a session whose queue is full has its observation
//! dropped with a `resource_exhausted` error instead.

use super::codec;
use super::error::RequestError;
use super::keys::Op;
use super::shared::Shared;
use crate::engine::{ChunkTicket, OpenSession};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;
use zenoh::Wait;

/// Observations waiting per session. Clients stream at control rate; this
/// absorbs bursts (e.g. a whole episode replayed at once) without letting
/// one runaway client hold unbounded memory.
pub const QUEUE_CAPACITY: usize = 128;
/// Chunks being computed per session before its worker waits.
const PENDING_CAPACITY: usize = 32;
/// How often an idle worker checks whether its session still exists.
const IDLE_CHECK: Duration = Duration::from_secs(10);

/// One observation as it arrived, not decoded yet.
struct Inbound {
    payload: ZBytes,
    encoding: Encoding,
    client: String,
    arrived: Instant,
}

/// What a worker hands its publisher, in step order.
enum Outgoing {
    Chunk(ChunkTicket, Instant),
    Error(RequestError, u64),
}

struct Entry {
    id: u64,
    tx: mpsc::Sender<Inbound>,
}

/// The session workers, by session name.
#[derive(Default)]
pub struct Workers {
    map: Mutex<HashMap<String, Entry>>,
    next_id: AtomicU64,
}

impl Workers {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Entry>> {
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn spawn(&self, shared: &Arc<Shared>, session: &str) -> Entry {
        let (tx, rx) = mpsc::channel(QUEUE_CAPACITY);
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        tokio::spawn(worker(shared.clone(), session.to_string(), id, rx));
        Entry { id, tx }
    }

    /// Queues an observation for its session's worker, starting one if
    /// needed. Never waits.
    fn push(&self, shared: &Arc<Shared>, session: &str, msg: Inbound) -> Result<(), RequestError> {
        let mut map = self.lock();
        let entry = map
            .entry(session.to_string())
            .or_insert_with(|| self.spawn(shared, session));
        let full = |_| RequestError::QueueFull {
            capacity: QUEUE_CAPACITY,
        };
        match entry.tx.try_send(msg) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(m)) => Err(full(m)),
            // The worker is gone (its publisher failed): start afresh.
            Err(mpsc::error::TrySendError::Closed(m)) => {
                *entry = self.spawn(shared, session);
                entry.tx.try_send(m).map_err(|e| full(e.into_inner()))
            }
        }
    }

    /// Stops feeding a session's worker (after `/close`); it finishes
    /// what is queued and exits.
    pub fn remove(&self, session: &str) {
        self.lock().remove(session);
    }

    /// Stops feeding every worker (shutdown).
    pub fn clear(&self) {
        self.lock().clear();
    }

    /// Removes worker `id` if it is still the session's and nothing is
    /// queued (checked under the lock `push` takes, so nothing is lost).
    fn retire(&self, session: &str, id: u64, rx: &mpsc::Receiver<Inbound>) -> bool {
        let mut map = self.lock();
        match map.get(session) {
            Some(e) if e.id == id && rx.is_empty() => {
                map.remove(session);
                true
            }
            _ => false,
        }
    }
}

pub type ObsSubscriber = Subscriber<FifoChannelHandler<Sample>>;

/// Routes every observation to its session's worker until `stop`.
pub async fn dispatch(
    shared: Arc<Shared>,
    sub: ObsSubscriber,
    mut stop: watch::Receiver<bool>,
) -> Result<(), String> {
    let key = sub.key_expr().to_string();
    let result = loop {
        let sample = tokio::select! {
            _ = stop.wait_for(|s| *s) => break Ok(()),
            s = sub.recv_async() => s,
        };
        match sample {
            Ok(sample) => on_sample(&shared, sample).await,
            Err(e) => break Err(format!("the subscriber on {key} stopped: {e}")),
        }
    };
    if let Err(e) = sub.undeclare().await {
        tracing::debug!(%key, error = %e, "zenoh: undeclaring the subscriber");
    }
    result
}

async fn on_sample(shared: &Arc<Shared>, sample: Sample) {
    let arrived = Instant::now();
    let key = sample.key_expr().as_str();
    let raw = shared.layout.raw_session(key, Op::Obs).unwrap_or_default();
    let routed = shared.layout.session(key, Op::Obs).and_then(|session| {
        let client = shared.authenticate(sample.attachment())?;
        let msg = Inbound {
            payload: sample.payload().clone(),
            encoding: sample.encoding().clone(),
            client,
            arrived,
        };
        shared.workers.push(shared, session, msg)
    });
    if let Err(e) = routed {
        shared.record(Some(&e), None);
        shared.publish_error(raw, 0, &e).await;
    }
}

async fn worker(shared: Arc<Shared>, session: String, id: u64, mut rx: mpsc::Receiver<Inbound>) {
    let (out, out_rx) = mpsc::channel(PENDING_CAPACITY);
    let publisher = tokio::spawn(publish(shared.clone(), session.clone(), out_rx));
    // Implicit open happens on the worker's first observation only: later
    // ones for a vanished session (closed, expired) get `not_found`.
    let mut first = true;
    loop {
        let msg = match tokio::time::timeout(IDLE_CHECK, rx.recv()).await {
            Ok(Some(m)) => m,
            Ok(None) => break,
            Err(_idle) => {
                if !shared.engine.has_session(&session) && shared.workers.retire(&session, id, &rx)
                {
                    break;
                }
                continue;
            }
        };
        let Some(item) = ingest(&shared, &session, &mut first, msg).await else {
            continue;
        };
        if out.send(item).await.is_err() {
            break;
        }
    }
    drop(out);
    let _ = publisher.await;
}

/// Decodes, opens the session implicitly if needed, and hands the
/// observation to the engine. None: accepted, no chunk due.
async fn ingest(
    shared: &Shared,
    session: &str,
    first: &mut bool,
    msg: Inbound,
) -> Option<Outgoing> {
    let obs = match codec::observation(session, Some(&msg.payload), Some(&msg.encoding)) {
        Ok(o) => o,
        Err((e, step)) => return Some(Outgoing::Error(e, step)),
    };
    let step = obs.step;
    if std::mem::take(first) && !shared.engine.has_session(session) {
        let open = OpenSession {
            instruction: obs.prompt.clone().unwrap_or_default(),
            client: msg.client,
            session_id: Some(session.to_string()),
            ..OpenSession::default()
        };
        // Losing a race with `/open` is fine.
        if let Err(e) = shared.engine.open_session(open).await {
            if !shared.engine.has_session(session) {
                *first = true;
                return Some(Outgoing::Error(e.into(), step));
            }
        }
    }
    match shared.engine.observe(obs, false).await {
        Ok(Some(ticket)) => Some(Outgoing::Chunk(ticket, msg.arrived)),
        Ok(None) => {
            shared.record(None, None);
            None
        }
        Err(e) => Some(Outgoing::Error(e.into(), step)),
    }
}

/// Actions and errors are small and due now: reliable, interactive
/// priority, sent without batching delay, and never dropped: `Block`.
/// (`Drop` loses a message whenever a link's priority queue, two batches
/// by default, has no free batch for 1 ms, which happens under plain CPU
/// load when a few chunks are published back to back; a robot waiting for
/// that chunk would stall.) A consumer that stops reading altogether makes
/// Zenoh close its link after `wait_before_close` (5 s by default).
async fn declare(shared: &Shared, key: String) -> Result<Publisher<'static>, String> {
    shared
        .session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::InteractiveHigh)
        .express(true)
        .await
        .map_err(|e| format!("cannot declare a publisher on {key}: {e}"))
}

async fn publish(shared: Arc<Shared>, session: String, mut rx: mpsc::Receiver<Outgoing>) {
    let publishers = futures::future::try_join(
        declare(&shared, shared.layout.key(&session, Op::Actions)),
        declare(&shared, shared.layout.key(&session, Op::Error)),
    )
    .await;
    let (actions, errors) = match publishers {
        Ok(p) => p,
        Err(e) => {
            // The worker sees the closed channel; the next observation
            // starts a new one.
            tracing::error!(%session, error = %e, "zenoh: session worker cannot publish");
            return;
        }
    };
    while let Some(item) = rx.recv().await {
        let (error, step, arrived) = match item {
            Outgoing::Chunk(ticket, arrived) => {
                let step = ticket.step();
                match ticket.wait().await {
                    Ok(chunk) => {
                        let bytes = codec::encode(&super::super::proto::chunk(chunk));
                        let put = send(&actions, bytes, "fibvla.v1.ActionChunk");
                        if let Err(e) = put {
                            tracing::warn!(%session, step, error = %e, "zenoh: cannot publish a chunk");
                        }
                        shared.record(None, Some(arrived.elapsed()));
                        continue;
                    }
                    Err(e) => (RequestError::from(e), step, Some(arrived)),
                }
            }
            Outgoing::Error(e, step) => (e, step, None),
        };
        let reply = error.reply(&session, step);
        let put = send(&errors, codec::encode(&reply), "fibvla.v1.ErrorReply");
        if let Err(e) = put {
            tracing::warn!(%session, step, error = %e, "zenoh: cannot publish an error");
        }
        shared.record(Some(&error), arrived.map(|a| a.elapsed()));
    }
    // Dropping a publisher undeclares it.
    drop((actions, errors));
}

/// One `Block` put. Zenoh performs it synchronously (its future is ready
/// at once) and it may wait for a congested link, so it runs as blocking
/// code: tokio moves this worker thread's other tasks elsewhere meanwhile.
fn send(publisher: &Publisher<'_>, bytes: Vec<u8>, message: &'static str) -> zenoh::Result<()> {
    tokio::task::block_in_place(|| {
        publisher
            .put(bytes)
            .encoding(codec::encoding(message))
            .wait()
    })
}
