//! Fleet mode: this replica as one of several behind Zenoh routers
//! (docs/fleet.md).
//!
//! * Announcement: while the replica is ready and not draining, a
//!   liveliness token `<prefix>/@fleet/<replica>` and, on the same key, a
//!   queryable answering its [`Status`] (Zenoh 1.x tokens carry a key
//!   only, so the load is asked for). A drain withdraws both; the router
//!   withdraws a dead replica's.
//! * Placement: every replica keeps the `<prefix>/*/open` queryable. An
//!   open naming a replica (`<prefix>/<session>/open?replica=<name>`, what
//!   the shipped client sends after reading the statuses) is answered by
//!   that replica only; one naming none by the live replica that
//!   rendezvous hashing of the session name over the live set picks. The
//!   others drop the query unanswered.
//! * Affinity: the replica that opened a session declares its `obs`
//!   subscriber, its `infer`/`reset`/`close` queryables and a token
//!   `<prefix>/<session>/holder/<replica>`; no other replica receives that
//!   session's keys. All are withdrawn when the session closes or expires,
//!   or by the router when the replica dies: the client's signal that the
//!   session is lost.
//! * Handoff (`[zenoh] handoff`): while announced, the replica also
//!   answers `<prefix>/@fleet/<replica>/import`; once its drain has
//!   withdrawn it, it moves its sessions to the others (`handoff.rs`).

use super::error::ZenohError;
use super::keys::{Layout, Op};
use super::queries::Kind;
use super::shared::Shared;
use super::stream::Event;
use super::{codec, declare_error};
use crate::engine::Engine;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::watch;
use zenoh::bytes::Encoding;
use zenoh::handlers::Callback;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::query::{Query, Queryable};
use zenoh::sample::SampleKind;

/// How often sessions that expired or were closed behind Zenoh's back
/// (another door, the TTL) have their keys withdrawn.
const SWEEP: Duration = Duration::from_millis(500);

/// What `<prefix>/@fleet/<replica>` answers (JSON).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Status {
    /// This replica's name.
    pub replica: String,
    /// Sessions this replica takes (`engine.max_sessions`).
    pub capacity: usize,
    /// Sessions open now.
    pub sessions: usize,
}

/// One session's own declarations; dropping them undeclares them.
struct Held {
    _subscriber: Subscriber<()>,
    _queryables: Vec<Queryable<()>>,
    _token: LivelinessToken,
}

pub struct Fleet {
    replica: String,
    layout: Layout,
    session: zenoh::Session,
    /// Feeds the transport's inbox (declarations made per session).
    inbox: Callback<Event>,
    /// Replicas whose token is alive, as this replica's router reports.
    live: Arc<Mutex<BTreeSet<String>>>,
    /// Whether this replica's own token is declared (ready, not draining).
    announced: AtomicBool,
    /// Whether a drain first hands the sessions to other replicas.
    handoff: bool,
    held: Mutex<HashMap<String, Held>>,
    _watch: Subscriber<()>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Fleet {
    /// Starts watching the fleet's tokens; announces nothing yet.
    pub async fn new(
        replica: String,
        layout: Layout,
        session: zenoh::Session,
        inbox: Callback<Event>,
        handoff: bool,
    ) -> Result<Self, ZenohError> {
        let live = Arc::new(Mutex::new(BTreeSet::new()));
        let (seen, watch_layout) = (live.clone(), layout.clone());
        let key = layout.any_replica();
        let watch = session
            .liveliness()
            .declare_subscriber(key.clone())
            .history(true)
            .callback(move |s| {
                let Some(r) = watch_layout.replica_of(s.key_expr().as_str()) else {
                    return;
                };
                let mut live = lock(&seen);
                match s.kind() {
                    SampleKind::Put => live.insert(r.to_string()),
                    SampleKind::Delete => live.remove(r),
                };
            })
            .await
            .map_err(|e| declare_error("liveliness subscriber", key, e))?;
        Ok(Self {
            replica,
            layout,
            session,
            inbox,
            live,
            announced: AtomicBool::new(false),
            handoff,
            held: Mutex::new(HashMap::new()),
            _watch: watch,
        })
    }

    /// This replica's name.
    pub fn replica(&self) -> &str {
        &self.replica
    }

    /// The key layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The sessions whose keys this replica holds.
    pub fn held_sessions(&self) -> Vec<String> {
        lock(&self.held).keys().cloned().collect()
    }

    /// Whether this replica answers an open query (the others drop it).
    pub fn answers_open(&self, query: &Query) -> bool {
        if let Some(named) = query.parameters().get("replica") {
            return named == self.replica;
        }
        let key = query.key_expr().as_str();
        let session = self.layout.raw_session(key, Op::Open).unwrap_or(key);
        let mut live = lock(&self.live).clone();
        if self.announced.load(Ordering::SeqCst) {
            live.insert(self.replica.clone());
        } else {
            live.remove(&self.replica);
        }
        rendezvous(session, &live) == Some(self.replica.as_str())
    }

    /// Declares an opened session's own keys and its holder token, before
    /// the open is answered: the client's first observation finds them.
    pub async fn hold(&self, session: &str) -> Result<(), ZenohError> {
        let key = self.layout.key(session, Op::Obs);
        let tx = self.inbox.clone();
        let subscriber = self
            .session
            .declare_subscriber(key.clone())
            .callback(move |s| tx.call(Event::Obs(s)))
            .await
            .map_err(|e| declare_error("subscriber", key, e))?;
        let mut queryables = Vec::new();
        for op in [Op::Infer, Op::Reset, Op::Close] {
            let key = self.layout.key(session, op);
            let tx = self.inbox.clone();
            let q = self
                .session
                .declare_queryable(key.clone())
                .callback(move |q| tx.call(Event::Query(Kind::Session(op), q)))
                .await
                .map_err(|e| declare_error("queryable", key, e))?;
            queryables.push(q);
        }
        let key = self.layout.holder(session, &self.replica);
        let token = self
            .session
            .liveliness()
            .declare_token(key.clone())
            .await
            .map_err(|e| declare_error("liveliness token", key, e))?;
        let held = Held {
            _subscriber: subscriber,
            _queryables: queryables,
            _token: token,
        };
        lock(&self.held).insert(session.to_string(), held);
        Ok(())
    }

    /// Withdraws a closed session's keys and token.
    pub fn release(&self, session: &str) {
        let gone = lock(&self.held).remove(session);
        drop(gone);
    }

    /// Withdraws the keys of sessions the engine no longer has.
    fn release_gone(&self, engine: &Engine) {
        let gone: Vec<Held> = {
            let mut held = lock(&self.held);
            let names: Vec<String> = held
                .keys()
                .filter(|s| !engine.has_session(s))
                .cloned()
                .collect();
            names.iter().filter_map(|s| held.remove(s)).collect()
        };
        if !gone.is_empty() {
            tracing::debug!(
                sessions = gone.len(),
                "zenoh fleet: withdrew closed sessions' keys"
            );
        }
    }

    /// Withdraws every session's keys (shutdown).
    pub fn release_all(&self) {
        let all: Vec<Held> = lock(&self.held).drain().map(|(_, h)| h).collect();
        drop(all);
    }

    fn status(&self, engine: &Engine) -> Status {
        Status {
            replica: self.replica.clone(),
            capacity: engine.config().max_sessions,
            sessions: engine.session_count(),
        }
    }
}

/// The replica rendezvous hashing picks for `session` among `live`.
pub fn rendezvous<'r>(session: &str, live: &'r BTreeSet<String>) -> Option<&'r str> {
    live.iter()
        .max_by_key(|r| score(session, r))
        .map(String::as_str)
}

/// A stable hash of (session, replica): FNV-1a, then a 64-bit finaliser so
/// that names differing in their last byte still spread. Stable across
/// builds, so replicas of different versions pick alike.
pub fn score(session: &str, replica: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in session.bytes().chain([0]).chain(replica.bytes()) {
        h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
    }
    h ^= h >> 33;
    h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
    h ^= h >> 33;
    h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    h ^ (h >> 33)
}

/// Announces the replica once it is ready and withdraws it when it stops
/// being ready (a drain, shutdown) or at `stop`; answers status queries
/// meanwhile. A drain is final: the replica does not announce again. Ends
/// only at `stop` (or on an error): the transport stops when a task ends.
pub async fn announce(
    shared: Arc<Shared>,
    mut stop: watch::Receiver<bool>,
) -> Result<(), ZenohError> {
    if let Some(fleet) = shared.fleet.as_ref() {
        announced(&shared, fleet, &mut stop).await?;
    }
    let _ = stop.wait_for(|s| *s).await;
    Ok(())
}

async fn announced(
    shared: &Shared,
    fleet: &Fleet,
    stop: &mut watch::Receiver<bool>,
) -> Result<(), ZenohError> {
    let engine = &shared.engine;
    let mut ready = engine.subscribe_ready();
    let up = tokio::select! {
        _ = stop.wait_for(|s| *s) => false,
        r = ready.wait_for(|r| *r) => r.is_ok(),
    };
    if !up || engine.is_draining() {
        return Ok(());
    }
    let key = fleet.layout.replica(&fleet.replica);
    let status = fleet
        .session
        .declare_queryable(key.clone())
        .await
        .map_err(|e| declare_error("queryable", key.clone(), e))?;
    let token = fleet
        .session
        .liveliness()
        .declare_token(key.clone())
        .await
        .map_err(|e| declare_error("liveliness token", key.clone(), e))?;
    let import_key = fleet.layout.import(&fleet.replica);
    let import = fleet
        .session
        .declare_queryable(import_key.clone())
        .await
        .map_err(|e| declare_error("queryable", import_key.clone(), e))?;
    fleet.announced.store(true, Ordering::SeqCst);
    tracing::info!(%key, "zenoh fleet: replica announced");
    loop {
        // The watch guards are dropped inside `select!`; only the query
        // is awaited on.
        let query = tokio::select! {
            _ = stop.wait_for(|s| *s) => None,
            _ = ready.wait_for(|r| !*r) => None,
            q = status.recv_async() => q.ok().map(|q| (false, q)),
            q = import.recv_async() => q.ok().map(|q| (true, q)),
        };
        match query {
            Some((false, q)) => answer_status(shared, fleet, &key, q).await,
            Some((true, q)) => super::handoff::answer_import(shared, fleet, q).await,
            None => break,
        }
    }
    fleet.announced.store(false, Ordering::SeqCst);
    if let Err(e) = token.undeclare().await {
        tracing::debug!(%key, error = %e, "zenoh fleet: undeclaring the token");
    }
    for q in [status, import] {
        if let Err(e) = q.undeclare().await {
            tracing::debug!(%key, error = %e, "zenoh fleet: undeclaring a queryable");
        }
    }
    tracing::info!(%key, "zenoh fleet: replica withdrawn (no new sessions here)");
    if fleet.handoff && engine.is_draining() && !*stop.borrow() {
        super::handoff::hand_off_all(shared, fleet).await;
    }
    Ok(())
}

async fn answer_status(shared: &Shared, fleet: &Fleet, key: &str, q: Query) {
    let sent = match shared.authenticate(q.attachment()) {
        Ok(_) => {
            let body = serde_json::to_vec(&fleet.status(&shared.engine)).unwrap_or_default();
            q.reply(key, body)
                .encoding(Encoding::APPLICATION_JSON)
                .await
        }
        Err(e) => {
            q.reply_err(codec::encode(&e.reply("", 0)))
                .encoding(codec::encoding("fibvla.v1.ErrorReply"))
                .await
        }
    };
    if let Err(e) = sent {
        tracing::debug!(%key, error = %e, "zenoh fleet: cannot answer a status query");
    }
}

/// Withdraws the keys of sessions that ended without a Zenoh `/close`.
pub async fn sweep(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) -> Result<(), ZenohError> {
    let Some(fleet) = shared.fleet.as_ref() else {
        return Ok(());
    };
    loop {
        tokio::select! {
            _ = stop.wait_for(|s| *s) => return Ok(()),
            _ = tokio::time::sleep(SWEEP) => fleet.release_gone(&shared.engine),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rendezvous_is_stable_and_moves_only_the_lost_replicas_sessions() {
        let three: BTreeSet<String> = ["r1", "r2", "r3"].map(String::from).into();
        let two: BTreeSet<String> = ["r1", "r3"].map(String::from).into();
        let mut per = HashMap::new();
        for k in 0..300 {
            let s = format!("s-{k}");
            let a = rendezvous(&s, &three).unwrap();
            *per.entry(a).or_insert(0) += 1;
            let b = rendezvous(&s, &two).unwrap();
            if a != "r2" {
                assert_eq!(a, b, "{s} moved though its replica stayed");
            }
        }
        // Every replica gets a fair share of many sessions.
        for (r, n) in &per {
            assert!((70..=130).contains(n), "{r}: {n} of 300 ({per:?})");
        }
        assert_eq!(score("a", "b"), score("a", "b"));
        assert_ne!(score("ab", "c"), score("a", "bc"));
        assert_eq!(rendezvous("s", &BTreeSet::new()), None);
    }
}
