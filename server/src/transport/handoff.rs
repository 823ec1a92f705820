//! Session handoff over gRPC (`fibvla.v1.Fleet`): a draining replica sends
//! each of its sessions through the balancer to another replica, whose
//! reply (`x-fibvla-session`) moves the balancer's stick entry there; the
//! session's client is told by a MOVED status and sends on from the step
//! it names (docs/fleet.md).

use super::auth::ApiKeys;
use super::grpc::{authenticate, mark_holder};
use super::proto;
use crate::engine::metrics::Direction;
use crate::engine::{Door, Engine, EngineError};
use fibvla_proto::v1 as pb;
use fibvla_proto::v1::fleet_client::FleetClient;
use fibvla_proto::v1::fleet_server::{Fleet, FleetServer};
use prost::Message;
use std::time::{Duration, Instant};
use thiserror::Error;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::{Code, Request, Response, Status};

/// How long a session's chunks in flight may take before it stays here.
const IN_FLIGHT_WAIT: Duration = Duration::from_secs(10);
/// How long an import may be refused as UNAVAILABLE (the balancer picked
/// this replica or another draining one) before the session stays here.
const IMPORT_WINDOW: Duration = Duration::from_secs(5);
const IMPORT_RETRY: Duration = Duration::from_millis(100);

/// The `fibvla.v1.Fleet` service: takes over sessions other replicas hand off.
pub struct FleetService {
    engine: Engine,
    keys: ApiKeys,
    replica: String,
    replica_header: Option<MetadataValue<Ascii>>,
    max_message_bytes: usize,
}

impl FleetService {
    /// A service over `engine` checking `keys`, naming itself `replica`.
    pub fn new(engine: Engine, keys: ApiKeys, replica: &str, max_message_bytes: usize) -> Self {
        Self {
            engine,
            keys,
            replica: replica.to_string(),
            replica_header: replica.parse().ok(),
            max_message_bytes,
        }
    }

    /// The tonic service, with the same message limits as the policy's.
    pub fn into_server(self) -> FleetServer<Self> {
        let n = self.max_message_bytes.saturating_mul(2);
        FleetServer::new(self)
            .max_decoding_message_size(n)
            .max_encoding_message_size(n)
    }
}

#[tonic::async_trait]
impl Fleet for FleetService {
    async fn import_session(
        &self,
        req: Request<pb::SessionState>,
    ) -> Result<Response<pb::ImportSessionResponse>, Status> {
        authenticate(&self.engine, &self.keys, &req)?;
        let state = req.into_inner();
        let bytes = state.encoded_len();
        let (snap, model) = proto::session_snapshot(state)?;
        let id = snap.open.session_id.clone().unwrap_or_default();
        self.engine.import_session(snap, &model, Door::Grpc)?;
        self.engine
            .metrics()
            .record_handoff(Direction::imported, bytes);
        tracing::info!(session = %id, bytes, "took over a handed-off session");
        let mut reply = Response::new(pb::ImportSessionResponse {
            replica: self.replica.clone(),
        });
        mark_holder(&mut reply, &id, self.replica_header.as_ref());
        Ok(reply)
    }
}

/// Where a draining replica hands its sessions: the balancer's gRPC URL.
#[derive(Debug, Clone)]
pub struct HandoffTarget {
    /// `http://HOST:PORT` of the balancer in front of the replicas.
    pub url: String,
    /// The key the replicas accept, when they require one.
    pub api_key: Option<String>,
}

/// Why a session could not be handed off (it stays here and is drained).
#[derive(Debug, Error)]
pub enum HandoffError {
    /// The balancer's URL does not parse, or no connection to it.
    #[error("cannot reach the handoff target {url}: {reason}")]
    Connect {
        /// The configured URL.
        url: String,
        /// Why.
        reason: String,
    },
    /// The session could not be held still.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// No replica took it.
    #[error("no replica took session {session:?}: {status}")]
    Refused {
        /// The session's id.
        session: String,
        /// The last answer.
        status: Status,
    },
}

/// What a drain's handoff did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HandoffReport {
    /// Sessions now held by other replicas.
    pub moved: usize,
    /// Sessions that stayed (refused or failed; they drain here).
    pub stayed: usize,
    /// Encoded state sent, over all moved sessions.
    pub bytes: usize,
    /// The longest one session took, from holding it still to the answer.
    pub max_ms: f64,
    /// Of that, the longest wait to hold a session still (its ingest and
    /// chunks in flight), and the longest import (the balancer and the
    /// other replica, retries included).
    pub max_hold_ms: f64,
    /// See `max_hold_ms`.
    pub max_import_ms: f64,
}

/// One session's move: bytes and the two waits, in ms.
struct Moved {
    bytes: usize,
    hold_ms: f64,
    import_ms: f64,
}

/// Hands every session gRPC opened on `engine` to another replica through
/// `target`, one after another; a session that cannot move stays and is
/// served here until it closes. (Zenoh moves its own, `zenoh/handoff.rs`;
/// an openpi connection cannot follow a move.)
pub async fn hand_off_all(engine: &Engine, target: &HandoffTarget) -> HandoffReport {
    let mut report = HandoffReport::default();
    let ids = engine.session_ids_of(Door::Grpc);
    if ids.is_empty() {
        return report;
    }
    let mut client = match connect(target).await {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!(error = %e, "no handoff: the sessions drain here");
            report.stayed = ids.len();
            return report;
        }
    };
    for id in ids {
        let started = Instant::now();
        match hand_off(engine, &mut client, target, &id).await {
            Ok(Moved {
                bytes,
                hold_ms,
                import_ms,
            }) => {
                let ms = started.elapsed().as_secs_f64() * 1e3;
                report.moved += 1;
                report.bytes += bytes;
                report.max_ms = report.max_ms.max(ms);
                report.max_hold_ms = report.max_hold_ms.max(hold_ms);
                report.max_import_ms = report.max_import_ms.max(import_ms);
                let m = engine.metrics();
                m.record_handoff(Direction::exported, bytes);
                m.handoff_seconds.observe(ms / 1e3);
                tracing::info!(session = %id, bytes, ms, "handed off");
            }
            // Closed meanwhile: nothing to move.
            Err(HandoffError::Engine(EngineError::NotFound(_))) => {}
            Err(e) => {
                report.stayed += 1;
                tracing::warn!(session = %id, error = %e, "handoff failed; the session drains here");
            }
        }
    }
    report
}

type Client = FleetClient<tonic::transport::Channel>;

async fn connect(target: &HandoffTarget) -> Result<Client, HandoffError> {
    let failed = |reason: String| HandoffError::Connect {
        url: target.url.clone(),
        reason,
    };
    let channel = tonic::transport::Endpoint::from_shared(target.url.clone())
        .map_err(|e| failed(e.to_string()))?
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await
        .map_err(|e| failed(e.to_string()))?;
    Ok(FleetClient::new(channel)
        .max_decoding_message_size(usize::MAX)
        .max_encoding_message_size(usize::MAX))
}

/// Moves one session; what it cost once another replica holds it.
async fn hand_off(
    engine: &Engine,
    client: &mut Client,
    target: &HandoffTarget,
    id: &str,
) -> Result<Moved, HandoffError> {
    let started = Instant::now();
    let leaving = engine.begin_move(id, IN_FLIGHT_WAIT).await?;
    let held = Instant::now();
    let state = proto::session_state(leaving.snapshot(), &engine.info().model);
    let bytes = state.encoded_len();
    let deadline = Instant::now() + IMPORT_WINDOW;
    loop {
        let mut req = Request::new(state.clone());
        if let Some(key) = &target.api_key {
            if let Ok(v) = format!("Bearer {key}").parse() {
                req.metadata_mut().insert("authorization", v);
            }
        }
        match client.import_session(req).await {
            Ok(reply) => {
                let _ = leaving.commit(&reply.into_inner().replica);
                return Ok(Moved {
                    bytes,
                    hold_ms: held.duration_since(started).as_secs_f64() * 1e3,
                    import_ms: held.elapsed().as_secs_f64() * 1e3,
                });
            }
            Err(s) if s.code() == Code::Unavailable && Instant::now() < deadline => {
                tokio::time::sleep(IMPORT_RETRY).await;
            }
            Err(status) => {
                return Err(HandoffError::Refused {
                    session: id.to_string(),
                    status,
                })
            }
        }
    }
}
