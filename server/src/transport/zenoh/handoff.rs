//! Session handoff in a Zenoh fleet (`[zenoh] handoff`): a draining
//! replica moves each of its Zenoh sessions to another live replica, which
//! continues it bit-exact (docs/fleet.md).
//!
//! The fleet's statuses are asked once per drain. Per session: hold it
//! still (`Engine::begin_move`), send its `SessionState` to the least
//! loaded live replica's
//! `<prefix>/@fleet/<replica>/import` queryable, which restores it and
//! declares its keys and holder token; then commit here (later requests
//! are answered "moved"), publish the MOVED notice (next step, new
//! replica) on the session's error key and withdraw this replica's keys.
//!
//! While both replicas subscribe to the session's observations, neither
//! ingests one twice: this one has committed (or holds the session still),
//! and the importer drops every observation until the client resends from
//! the step named, marked `resent` (`Session::await_resend`).

use super::codec;
use super::error::RequestError;
use super::fleet::{Fleet, Status};
use super::keys::{valid_session_name, Op};
use super::shared::Shared;
use crate::engine::metrics::Direction;
use crate::engine::{Door, EngineError};
use crate::transport::proto;
use fibvla_proto::v1 as pb;
use prost::Message;
use std::time::{Duration, Instant};
use zenoh::query::Query;

/// How long a session's chunks in flight may take before it stays here.
const IN_FLIGHT_WAIT: Duration = Duration::from_secs(10);
/// How long the status and import queries may take.
const QUERY_WAIT: Duration = Duration::from_secs(5);

/// Moves every session this replica holds over Zenoh, one after another;
/// a session no replica takes stays and drains here.
pub async fn hand_off_all(shared: &Shared, fleet: &Fleet) {
    let ids = fleet.held_sessions();
    if ids.is_empty() {
        return;
    }
    let started = Instant::now();
    // Asked once per drain; each move then counts against its replica.
    let mut offers = statuses(shared, fleet).await;
    let (mut moved, mut stayed, mut bytes, mut max_ms) = (0usize, 0usize, 0usize, 0f64);
    for id in &ids {
        let one = Instant::now();
        match hand_off(shared, fleet, id, &mut offers).await {
            Ok(n) => {
                moved += 1;
                bytes += n;
                max_ms = max_ms.max(one.elapsed().as_secs_f64() * 1e3);
            }
            // Closed meanwhile: nothing to move.
            Err(RequestError::Engine(EngineError::NotFound(_))) => {}
            Err(e) => {
                stayed += 1;
                tracing::warn!(session = %id, error = %e, "zenoh handoff failed; the session drains here");
            }
        }
    }
    tracing::info!(
        moved,
        stayed,
        bytes,
        max_ms,
        total_ms = started.elapsed().as_secs_f64() * 1e3,
        "zenoh: handed the open sessions to other replicas"
    );
}

/// Moves one session to the least loaded of `offers` that takes it; the
/// encoded state's size once another replica holds it.
async fn hand_off(
    shared: &Shared,
    fleet: &Fleet,
    id: &str,
    offers: &mut [Status],
) -> Result<usize, RequestError> {
    let started = Instant::now();
    let engine = &shared.engine;
    let leaving = engine.begin_move(id, IN_FLIGHT_WAIT).await?;
    let state = proto::session_state(leaving.snapshot(), &engine.info().model).encode_to_vec();
    let mut refusals = Vec::new();
    let load = |s: &Status| s.sessions as f64 / s.capacity.max(1) as f64;
    offers.sort_by(|a, b| load(a).total_cmp(&load(b)).then(a.replica.cmp(&b.replica)));
    for offer in offers.iter_mut().filter(|s| s.sessions < s.capacity) {
        let target = offer.replica.clone();
        match import_on(shared, fleet, &target, state.clone()).await {
            Ok(replica) => {
                offer.sessions += 1;
                let to = leaving.commit(&replica);
                notify_moved(shared, id, to.next_step, &to.replica).await;
                fleet.release(id);
                let m = engine.metrics();
                m.record_handoff(Direction::exported, state.len());
                m.handoff_seconds.observe(started.elapsed().as_secs_f64());
                tracing::info!(session = %id, to = %replica, bytes = state.len(),
                    ms = started.elapsed().as_secs_f64() * 1e3, "zenoh: handed off");
                return Ok(state.len());
            }
            Err(why) => refusals.push(format!("{target}: {why}")),
        }
    }
    // Dropping `leaving` lets the session go on here.
    Err(RequestError::Fleet(if refusals.is_empty() {
        "no other live replica to hand it to".into()
    } else {
        format!("no replica took it ({})", refusals.join("; "))
    }))
}

/// The other live replicas' statuses.
async fn statuses(shared: &Shared, fleet: &Fleet) -> Vec<Status> {
    let mut get = shared
        .session
        .get(shared.layout.any_replica())
        .timeout(QUERY_WAIT);
    if let Some(k) = shared.keys.any() {
        get = get.attachment(format!("Bearer {k}"));
    }
    let Ok(replies) = get.await else {
        return Vec::new();
    };
    let mut offers: Vec<Status> = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        if let Ok(s) = serde_json::from_slice::<Status>(&sample.payload().to_bytes()) {
            if s.replica != fleet.replica() {
                offers.push(s);
            }
        }
    }
    offers
}

/// Asks `target` to take the session; its name once it holds it.
async fn import_on(
    shared: &Shared,
    fleet: &Fleet,
    target: &str,
    state: Vec<u8>,
) -> Result<String, String> {
    let mut get = shared
        .session
        .get(fleet.layout().import(target))
        .payload(state)
        .encoding(codec::encoding("fibvla.v1.SessionState"))
        .timeout(QUERY_WAIT);
    if let Some(k) = shared.keys.any() {
        get = get.attachment(format!("Bearer {k}"));
    }
    let replies = get.await.map_err(|e| e.to_string())?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| "no answer".to_string())?;
    match reply.result() {
        Ok(s) => pb::ImportSessionResponse::decode(&*s.payload().to_bytes())
            .map(|r| r.replica)
            .map_err(|e| format!("unreadable answer: {e}")),
        Err(e) => Err(pb::ErrorReply::decode(&*e.payload().to_bytes())
            .map_or_else(|_| "refused".into(), |r| r.message)),
    }
}

/// Tells the session's client where it went: an `unavailable` error reply
/// carrying the next step and the replica.
async fn notify_moved(shared: &Shared, id: &str, next_step: u64, replica: &str) {
    let moved = EngineError::Moved {
        session: id.to_string(),
        next_step,
        replica: replica.to_string(),
    };
    shared
        .publish_error_reliably(id, next_step, &RequestError::Engine(moved))
        .await;
}

/// Answers `<prefix>/@fleet/<replica>/import`: takes over the session,
/// declares its keys and holder token, and answers with this replica's name.
pub async fn answer_import(shared: &Shared, fleet: &Fleet, query: Query) {
    let key = query.key_expr().clone();
    let sent = match import(shared, fleet, &query).await {
        Ok(reply) => {
            query
                .reply(key.clone(), codec::encode(&reply))
                .encoding(codec::encoding("fibvla.v1.ImportSessionResponse"))
                .await
        }
        Err((e, session)) => {
            tracing::warn!(%session, error = %e, "zenoh: refused an import");
            query
                .reply_err(codec::encode(&e.reply(&session, 0)))
                .encoding(codec::encoding("fibvla.v1.ErrorReply"))
                .await
        }
    };
    if let Err(e) = sent {
        tracing::debug!(%key, error = %e, "zenoh fleet: cannot answer an import");
    }
}

async fn import(
    shared: &Shared,
    fleet: &Fleet,
    query: &Query,
) -> Result<pb::ImportSessionResponse, (RequestError, String)> {
    let unnamed = |e: RequestError| (e, String::new());
    shared.authenticate(query.attachment()).map_err(unnamed)?;
    let state: pb::SessionState =
        codec::decode(query.payload(), query.encoding(), "fibvla.v1.SessionState")
            .map_err(unnamed)?;
    let bytes = state.encoded_len();
    let (snap, model) = proto::session_snapshot(state).map_err(|e| unnamed(e.into()))?;
    let id = snap.open.session_id.clone().unwrap_or_default();
    let named = |e: RequestError| (e, id.clone());
    if !valid_session_name(&id) {
        return Err(named(RequestError::BadKey {
            key: shared.layout.key(&id, Op::Obs),
            reason: "a handed-off session needs a valid session name".into(),
        }));
    }
    let engine = &shared.engine;
    engine
        .import_session(snap, &model, Door::Zenoh)
        .map_err(|e| named(e.into()))?;
    if let Err(e) = fleet.hold(&id).await {
        let _ = engine.close_session(&id);
        return Err(named(RequestError::Fleet(e.to_string())));
    }
    engine.metrics().record_handoff(Direction::imported, bytes);
    tracing::info!(session = %id, bytes, "zenoh: took over a handed-off session");
    Ok(pb::ImportSessionResponse {
        replica: fleet.replica().to_string(),
    })
}
