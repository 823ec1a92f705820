//! Moving a session to another replica: the exporting side holds the
//! session still, waits for its chunks in flight, takes a
//! [`SessionSnapshot`], and once another replica has imported it answers
//! the session's later requests with [`EngineError::Moved`]; the importing
//! side restores it and serves it from the next step on.

use super::session::{Session, SessionSnapshot};
use super::{Door, Engine, EngineError, SlotHandles};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{watch, Notify, OwnedMutexGuard};

/// A session's jobs queued or running on the model thread.
#[derive(Default)]
pub struct InFlight {
    jobs: AtomicUsize,
    idle: Notify,
}

/// Held by a job until the model thread is done with it.
pub struct InFlightGuard(Arc<InFlight>);

impl InFlight {
    /// Counts one job until the guard drops.
    pub fn enter(self: &Arc<Self>) -> InFlightGuard {
        self.jobs.fetch_add(1, Ordering::SeqCst);
        InFlightGuard(self.clone())
    }

    async fn wait_idle(&self) {
        self.wait_below(1).await;
    }

    /// Returns once fewer than `n` of the session's jobs are queued or running.
    pub async fn wait_below(&self, n: usize) {
        loop {
            let notified = self.idle.notified();
            if self.jobs.load(Ordering::SeqCst) < n {
                return;
            }
            notified.await;
        }
    }
}

impl Drop for InFlightGuard {
    fn drop(&mut self) {
        self.0.jobs.fetch_sub(1, Ordering::SeqCst);
        self.0.idle.notify_waiters();
    }
}

/// Where a session moved: the first step its new replica has not seen,
/// and that replica's name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MovedTo {
    /// The client sends its observations from this step on.
    pub next_step: u64,
    /// The replica that holds the session now.
    pub replica: String,
}

/// Whether a session is leaving; shared by its slot and its requests.
#[derive(Default)]
pub struct MoveState {
    moved: Mutex<Option<MovedTo>>,
    /// Streams of the session wait on it to end themselves once it moved.
    signal: Mutex<Option<watch::Sender<Option<MovedTo>>>>,
}

impl MoveState {
    /// Where the session went, once it has.
    pub fn moved(&self) -> Option<MovedTo> {
        self.moved.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    fn subscribe(&self) -> watch::Receiver<Option<MovedTo>> {
        let mut signal = self.signal.lock().unwrap_or_else(|p| p.into_inner());
        signal
            .get_or_insert_with(|| watch::channel(None).0)
            .subscribe()
    }

    fn set(&self, to: MovedTo) {
        *self.moved.lock().unwrap_or_else(|p| p.into_inner()) = Some(to.clone());
        if let Some(s) = &*self.signal.lock().unwrap_or_else(|p| p.into_inner()) {
            s.send_replace(Some(to));
        }
    }
}

/// The error for a request of a session that moved.
pub(super) fn moved_error(id: &str, to: MovedTo) -> EngineError {
    EngineError::Moved {
        session: id.to_string(),
        next_step: to.next_step,
        replica: to.replica,
    }
}

/// A session held still for a move: no observation reaches it and none of
/// its chunks is in flight. [`Leaving::commit`] once another replica holds
/// it; dropped without, the session stays here as it was.
pub struct Leaving {
    engine: Engine,
    id: String,
    slot: SlotHandles,
    session: OwnedMutexGuard<Session>,
}

impl Leaving {
    /// The session's state for the importing replica.
    pub fn snapshot(&self) -> SessionSnapshot {
        self.session.snapshot(&self.engine.inner.ctx)
    }

    /// The session now lives on `replica`: it leaves this engine, and its
    /// requests here (streams still open, calls that raced the move) are
    /// answered [`EngineError::Moved`]. Returns where it went.
    pub fn commit(self, replica: &str) -> MovedTo {
        let to = MovedTo {
            next_step: self.session.next_unseen_step(),
            replica: replica.to_string(),
        };
        self.slot.moving.set(to.clone());
        let mut sessions = self.engine.sessions();
        sessions.remove(&self.id);
        self.engine
            .inner
            .metrics
            .sessions
            .set(sessions.len() as i64);
        drop(sessions);
        self.engine
            .inner
            .moved
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(self.id, self.slot.moving.clone());
        to
    }
}

impl Engine {
    /// Holds session `id` still for a move (its pending observations wait)
    /// once its chunks in flight are done, at most `timeout`.
    pub async fn begin_move(&self, id: &str, timeout: Duration) -> Result<Leaving, EngineError> {
        let slot = self.session_slot(id)?;
        let session = slot.session.clone().lock_owned().await;
        if !self.has_session(id) {
            return Err(EngineError::unknown_session(id));
        }
        tokio::time::timeout(timeout, slot.in_flight.wait_idle())
            .await
            .map_err(|_| {
                EngineError::Unavailable(format!(
                    "session {id:?} still had chunks computing after {timeout:?}; it stays here"
                ))
            })?;
        Ok(Leaving {
            engine: self.clone(),
            id: id.to_string(),
            slot,
            session,
        })
    }

    /// Takes over a session another replica handed off, for `door`;
    /// refused while this replica drains, for another model, a taken id or
    /// a full table. Over Zenoh the session takes observations only from
    /// the client's resend on ([`Session::await_resend`]).
    pub fn import_session(
        &self,
        mut snap: SessionSnapshot,
        model: &str,
        door: Door,
    ) -> Result<(), EngineError> {
        self.check_open()?;
        if self.inner.draining.load(Ordering::Relaxed) {
            return Err(EngineError::Unavailable(
                "this replica is draining: hand the session to another one".into(),
            ));
        }
        if model != self.inner.info.model {
            return Err(EngineError::invalid(
                "model",
                format!(
                    "the session was served by model {model:?}; this replica serves {:?}",
                    self.inner.info.model
                ),
            ));
        }
        snap.open.door = door;
        let every_chunk = snap.open.every_chunk;
        let rtc = self.session_rtc(&snap.open)?;
        let mut session = Session::restore(snap, &self.inner.ctx)?;
        if door == Door::Zenoh {
            session.await_resend();
        }
        let id = session.id.clone();
        self.insert_session(id, session, rtc, every_chunk)
    }

    /// The ids of the open sessions `door` opened (or imported).
    pub fn session_ids_of(&self, door: Door) -> Vec<String> {
        self.sessions()
            .iter()
            .filter(|(_, s)| s.door == door)
            .map(|(id, _)| id.clone())
            .collect()
    }

    /// Resolves when session `id` moves away (now, if it has); `None`
    /// for a session this engine does not know.
    pub fn watch_move(&self, id: &str) -> Option<impl std::future::Future<Output = MovedTo>> {
        let state = match self.sessions().get(id) {
            Some(s) => s.moving.clone(),
            None => self.moved_state(id)?,
        };
        let mut rx = state.subscribe();
        Some(async move {
            loop {
                if let Some(to) = state.moved() {
                    return to;
                }
                if rx.changed().await.is_err() {
                    std::future::pending::<()>().await;
                }
            }
        })
    }

    pub(super) fn moved_state(&self, id: &str) -> Option<Arc<MoveState>> {
        self.inner
            .moved
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
            .cloned()
    }
}
