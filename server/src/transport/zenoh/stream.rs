//! Streaming: `<prefix>/*/obs` (in fleet mode each held session's
//! `<prefix>/<session>/obs`) in; `<prefix>/<session>/actions` and
//! `<prefix>/<session>/error` out.
//!
//! Everything the server receives (observations and queries) enters one
//! inbox in arrival order, straight from Zenoh's callbacks, and one
//! dispatcher routes it. One worker per session, fed by a bounded queue,
//! ingests that session's observations strictly in arrival order; a
//! companion task waits for the chunk tickets in the same order and
//! publishes them. `/reset` and `/close` of a streaming session travel the
//! same path, so they take effect after every observation sent before them
//! and are answered after the chunks those produced. Sessions never wait
//! on each other: a session whose queue is full has its observation
//! dropped with a `resource_exhausted` error instead.

use super::codec;
use super::error::{RequestError, ZenohError};
use super::keys::Op;
use super::queries::{self, Kind};
use super::shared::Shared;
use crate::engine::{Answer, ChunkTicket, ChunkWhen, OpenSession};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot, watch};
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh::Wait;

/// Observations waiting per session. Clients stream at control rate; this
/// absorbs bursts (e.g. a whole episode replayed at once) without letting
/// one runaway client hold unbounded memory.
pub const QUEUE_CAPACITY: usize = 128;
/// Samples and queries received but not yet routed. When it is full,
/// Zenoh's receiving thread waits (back-pressure to the senders).
pub const INBOX_CAPACITY: usize = 256;
/// Chunks being computed per session before its worker waits.
const PENDING_CAPACITY: usize = 32;
/// How often an idle worker checks whether its session still exists.
const IDLE_CHECK: Duration = Duration::from_secs(10);

/// What Zenoh's callbacks put in the inbox, in arrival order.
pub enum Event {
    Obs(Sample),
    Query(Kind, Query),
}

/// One observation as it arrived, not decoded yet.
struct Observed {
    payload: ZBytes,
    encoding: Encoding,
    client: String,
    arrived: Instant,
}

/// What a session's worker takes, in arrival order.
enum Inbound {
    Obs(Observed),
    /// `/reset` or `/close` of this session.
    Control(Kind, Query),
}

/// What a worker hands its publisher, in step order.
enum Outgoing {
    Chunk(ChunkTicket, Instant),
    Error(RequestError, u64),
    /// Answer this query once everything before it is published, then
    /// tell the worker.
    Control(Kind, Query, oneshot::Sender<()>),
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
    fn push(&self, shared: &Arc<Shared>, session: &str, msg: Observed) -> Result<(), RequestError> {
        let mut map = self.lock();
        let entry = map
            .entry(session.to_string())
            .or_insert_with(|| self.spawn(shared, session));
        let full = |_| RequestError::QueueFull {
            capacity: QUEUE_CAPACITY,
        };
        match entry.tx.try_send(Inbound::Obs(msg)) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(m)) => Err(full(m)),
            // The worker is gone (its publisher failed): start afresh.
            Err(mpsc::error::TrySendError::Closed(m)) => {
                *entry = self.spawn(shared, session);
                entry.tx.try_send(m).map_err(|e| full(e.into_inner()))
            }
        }
    }

    /// Queues a reset or close behind the session's observations. Gives
    /// the query back when the session has no live worker (nothing to
    /// order it after) or its queue is full.
    fn push_control(&self, session: &str, kind: Kind, query: Query) -> Option<Query> {
        let map = self.lock();
        let Some(entry) = map.get(session) else {
            return Some(query);
        };
        match entry.tx.try_send(Inbound::Control(kind, query)) {
            Ok(()) => None,
            Err(e) => match e.into_inner() {
                Inbound::Control(_, q) => Some(q),
                Inbound::Obs(_) => None,
            },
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

/// The declarations feeding the inbox, kept alive (and undeclared at
/// shutdown) by the dispatcher.
pub struct Declared {
    /// The wildcard `obs` subscriber (none in fleet mode).
    pub subscriber: Option<Subscriber<()>>,
    pub queryables: Vec<Queryable<()>>,
}

/// Routes everything in the inbox until `stop`: observations to their
/// session's worker; resets and closes behind them; other queries to a
/// task of their own, so a slow `/infer` never delays anything else.
pub async fn dispatch(
    shared: Arc<Shared>,
    inbox: FifoChannelHandler<Event>,
    declared: Declared,
    mut stop: watch::Receiver<bool>,
) -> Result<(), ZenohError> {
    let result = loop {
        let event = tokio::select! {
            _ = stop.wait_for(|s| *s) => break Ok(()),
            e = inbox.recv_async() => e,
        };
        match event {
            Ok(Event::Obs(sample)) => on_sample(&shared, sample).await,
            Ok(Event::Query(kind, query)) => on_query(&shared, kind, query),
            Err(e) => break Err(ZenohError::InboxClosed(e.to_string())),
        }
    };
    if let Some(subscriber) = declared.subscriber {
        let key = subscriber.key_expr().to_string();
        if let Err(e) = subscriber.undeclare().await {
            tracing::debug!(%key, error = %e, "zenoh: undeclaring the subscriber");
        }
    }
    for q in declared.queryables {
        let key = q.key_expr().to_string();
        if let Err(e) = q.undeclare().await {
            tracing::debug!(%key, error = %e, "zenoh: undeclaring a queryable");
        }
    }
    result
}

fn on_query(shared: &Arc<Shared>, kind: Kind, query: Query) {
    if let (Kind::Session(Op::Open), Some(fleet)) = (kind, &shared.fleet) {
        if !fleet.answers_open(&query) {
            // Placed on another replica: dropping the query tells Zenoh
            // this one has nothing to answer.
            return;
        }
    }
    let query = match kind {
        Kind::Session(op @ (Op::Reset | Op::Close)) => {
            match shared.layout.session(query.key_expr().as_str(), op) {
                Ok(session) => {
                    let session = session.to_string();
                    match shared.workers.push_control(&session, kind, query) {
                        None => return,
                        Some(q) => q,
                    }
                }
                // Refused by `handle`, naming the key.
                Err(_) => query,
            }
        }
        _ => query,
    };
    tokio::spawn(queries::handle(shared.clone(), kind, query));
}

async fn on_sample(shared: &Arc<Shared>, sample: Sample) {
    let arrived = Instant::now();
    let key = sample.key_expr().as_str();
    let raw = shared.layout.raw_session(key, Op::Obs).unwrap_or_default();
    let routed = shared.layout.session(key, Op::Obs).and_then(|session| {
        let client = shared.authenticate(sample.attachment())?;
        let msg = Observed {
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
        let item = match msg {
            Inbound::Obs(o) => match ingest(&shared, &session, &mut first, o).await {
                Some(item) => item,
                None => continue,
            },
            Inbound::Control(kind, query) => {
                // Wait until it is answered: observations sent after a
                // reset belong to the new episode.
                let (done, answered) = oneshot::channel();
                if let Err(mpsc::error::SendError(unsent)) =
                    out.send(Outgoing::Control(kind, query, done)).await
                {
                    // The publisher is gone: answer anyway, then stop.
                    if let Outgoing::Control(kind, query, _) = unsent {
                        queries::handle(shared.clone(), kind, query).await;
                    }
                    break;
                }
                let _ = answered.await;
                continue;
            }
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
    msg: Observed,
) -> Option<Outgoing> {
    let obs = match codec::observation(session, Some(&msg.payload), Some(&msg.encoding)) {
        Ok(o) => o,
        Err((e, step)) => return Some(Outgoing::Error(e, step)),
    };
    let step = obs.step;
    let mut opened = false;
    // In fleet mode a session is opened by `/open` only: that is what
    // places it and declares its keys.
    if std::mem::take(first) && shared.fleet.is_none() && !shared.engine.has_session(session) {
        let open = OpenSession {
            instruction: obs.prompt.clone().unwrap_or_default(),
            client: msg.client,
            session_id: Some(session.to_string()),
            door: crate::engine::Door::Zenoh,
            ..OpenSession::default()
        };
        // Losing a race with `/open` is fine.
        match shared.engine.open_session(open).await {
            Ok(_) => opened = true,
            Err(e) if !shared.engine.has_session(session) => {
                *first = true;
                return Some(Outgoing::Error(e.into(), step));
            }
            Err(_) => {}
        }
    }
    match shared.engine.observe(obs, ChunkWhen::Due).await {
        Ok(Some(ticket)) => Some(Outgoing::Chunk(ticket, msg.arrived)),
        Ok(None) => {
            shared.record(None, None);
            None
        }
        Err(e) => {
            // A refused observation changes nothing: not even the session
            // its arrival opened (it would linger until the TTL).
            if opened {
                let _ = shared.engine.close_session(session);
                *first = true;
            }
            Some(Outgoing::Error(e.into(), step))
        }
    }
}

/// Actions and errors are small and due now: reliable, interactive
/// priority, sent without batching delay, and never dropped: `Block`.
/// (`Drop` loses a message whenever a link's priority queue, two batches
/// by default, has no free batch for 1 ms, which happens under plain CPU
/// load when a few chunks are published back to back; a robot waiting for
/// that chunk would stall.) A consumer that stops reading altogether makes
/// Zenoh close its link after `wait_before_close` (5 s by default).
async fn declare(shared: &Shared, key: String) -> Result<Publisher<'static>, ZenohError> {
    shared
        .session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .priority(Priority::InteractiveHigh)
        .express(true)
        .await
        .map_err(|e| super::declare_error("publisher", key, e))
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
                match ticket.answer().await {
                    // Its step is listed in the chunk that replaced it.
                    Ok(Answer::Superseded { .. }) => {
                        shared.record(None, None);
                        continue;
                    }
                    Ok(Answer::Chunk(chunk)) => {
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
            Outgoing::Control(kind, query, done) => {
                queries::handle(shared.clone(), kind, query).await;
                let _ = done.send(());
                continue;
            }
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
