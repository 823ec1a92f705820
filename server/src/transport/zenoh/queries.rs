//! Queryables: `<prefix>/info` and `<prefix>/*/{open,infer,reset,close}`
//! (in fleet mode `infer`/`reset`/`close` per held session): what each
//! answers.

use super::super::proto;
use super::codec;
use super::error::RequestError;
use super::keys::Op;
use super::shared::Shared;
use fibvla_proto::v1 as pb;
use std::sync::Arc;
use std::time::Instant;
use zenoh::bytes::Encoding;
use zenoh::query::Query;

/// What a queryable answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Info,
    Session(Op),
}

/// A successful reply: protobuf bytes and their encoding.
struct Answer(Vec<u8>, Encoding);

impl Answer {
    fn of(m: &impl prost::Message, name: &'static str) -> Self {
        Self(codec::encode(m), codec::encoding(name))
    }

    /// Reset and close answer the empty message (zero bytes).
    fn empty(name: &'static str) -> Self {
        Self(Vec::new(), codec::encoding(name))
    }
}

/// A refusal, with what the `ErrorReply` names.
struct Refusal {
    error: RequestError,
    session: String,
    step: u64,
}

impl From<(RequestError, &str)> for Refusal {
    fn from((error, session): (RequestError, &str)) -> Self {
        Self {
            error,
            session: session.to_string(),
            step: 0,
        }
    }
}

/// Answers one query and counts it. Info, open and infer run on a task
/// of their own (see `stream::dispatch`); reset and close of a streaming
/// session run in that session's order, after its earlier observations.
pub async fn handle(shared: Arc<Shared>, kind: Kind, query: Query) {
    let started = Instant::now();
    let (sent, error) = match answer(&shared, kind, &query).await {
        Ok(Answer(bytes, encoding)) => {
            // Info answers on its concrete key even for a wildcard query
            // (`fibvla/**`); session keys were checked to be concrete.
            let key = match kind {
                Kind::Info => shared.layout.info(),
                Kind::Session(_) => query.key_expr().to_string(),
            };
            let sent = query.reply(key, bytes).encoding(encoding).await;
            (sent, None)
        }
        Err(r) => {
            let reply = r.error.reply(&r.session, r.step);
            let sent = query
                .reply_err(codec::encode(&reply))
                .encoding(codec::encoding("fibvla.v1.ErrorReply"))
                .await;
            (sent, Some(r.error))
        }
    };
    if let Err(e) = sent {
        tracing::debug!(key = %query.key_expr(), error = %e, "zenoh: cannot reply");
    }
    // A closed session's own keys go once its close is answered (the
    // reply travels on the queryable being withdrawn).
    if let (Kind::Session(Op::Close), None, Some(fleet)) = (kind, &error, &shared.fleet) {
        if let Some(session) = shared
            .layout
            .raw_session(query.key_expr().as_str(), Op::Close)
        {
            fleet.release(session);
        }
    }
    // Like gRPC GetInfo, info queries are not counted as requests.
    if kind != Kind::Info {
        shared.record(error.as_ref(), Some(started.elapsed()));
    }
}

async fn answer(shared: &Shared, kind: Kind, query: &Query) -> Result<Answer, Refusal> {
    let op = match kind {
        Kind::Info => {
            shared
                .authenticate(query.attachment())
                .map_err(|e| (e, ""))?;
            let info = proto::policy_info(shared.engine.info());
            return Ok(Answer::of(&info, "fibvla.v1.PolicyInfo"));
        }
        Kind::Session(op) => op,
    };
    let key = query.key_expr().as_str();
    let raw = shared.layout.raw_session(key, op).unwrap_or_default();
    let session = shared.layout.session(key, op).map_err(|e| (e, raw))?;
    let client = shared
        .authenticate(query.attachment())
        .map_err(|e| (e, session))?;
    let engine = &shared.engine;
    let failed = |e: crate::engine::EngineError| Refusal::from((e.into(), session));
    match op {
        Op::Open => {
            let req: pb::OpenSessionRequest = codec::decode(
                query.payload(),
                query.encoding(),
                "fibvla.v1.OpenSessionRequest",
            )
            .map_err(|e| (e, session))?;
            let open = crate::engine::OpenSession {
                door: crate::engine::Door::Zenoh,
                ..proto::open_session(req, client, Some(session.to_string())).map_err(failed)?
            };
            let opened = engine.open_session(open).await.map_err(failed)?;
            if let Some(fleet) = &shared.fleet {
                if let Err(e) = fleet.hold(&opened.session_id).await {
                    let _ = engine.close_session(&opened.session_id);
                    return Err((RequestError::Fleet(e.to_string()), session).into());
                }
            }
            let resp = pb::OpenSessionResponse {
                info: Some(proto::session_info(&opened.info, opened.execute_steps)),
                session_id: opened.session_id,
            };
            Ok(Answer::of(&resp, "fibvla.v1.OpenSessionResponse"))
        }
        Op::Infer => {
            let obs = codec::observation(session, query.payload(), query.encoding()).map_err(
                |(error, step)| Refusal {
                    error,
                    session: session.to_string(),
                    step,
                },
            )?;
            let step = obs.step;
            let chunk = engine
                .infer(obs)
                .await
                .map_err(|e| Refusal { step, ..failed(e) })?;
            Ok(Answer::of(&proto::chunk(chunk), "fibvla.v1.ActionChunk"))
        }
        Op::Reset => {
            engine.reset_session(session).await.map_err(failed)?;
            Ok(Answer::empty("fibvla.v1.ResetSessionResponse"))
        }
        Op::Close => {
            engine.close_session(session).map_err(failed)?;
            shared.workers.remove(session);
            Ok(Answer::empty("fibvla.v1.CloseSessionResponse"))
        }
        Op::Obs | Op::Actions | Op::Error => Err(Refusal::from((
            RequestError::BadKey {
                key: key.to_string(),
                reason: "not a queryable".into(),
            },
            session,
        ))),
    }
}
