//! One session with a FibVLA server over gRPC or Zenoh, behind one
//! interface: open, send an observation every step, take chunks as they
//! come, reset between episodes.

use crate::policy::{ChunkReceiver, ClientError, ConnectOptions, ObservationSender, PolicyClient};
use fibvla_proto::v1 as pb;
use prost::Message;
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum LinkError {
    #[error(transparent)]
    Grpc(#[from] ClientError),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("server error {code}: {message}")]
    Server { code: String, message: String },
    #[error("no chunk within {0:?}")]
    Timeout(Duration),
    #[error("malformed message from the server: {0}")]
    Decode(String),
    #[error("the server closed the stream")]
    Closed,
    /// The server holding the session is gone or no longer knows it (a
    /// replica that crashed or restarted, a session that expired): open a
    /// new one.
    #[error("session {session} is lost: {reason} (its server stopped, restarted or dropped it; open a new session)")]
    SessionLost { session: String, reason: String },
}

impl LinkError {
    /// Whether a new session (a new episode) is the way on.
    pub fn is_session_lost(&self) -> bool {
        matches!(self, Self::SessionLost { .. })
    }
}

/// A gRPC failure of session `session`, as a lost session where that is
/// what it means: NOT_FOUND (the server does not know it), UNAVAILABLE,
/// or a stream cut without a status (the server died; a balancer in front
/// reports it as UNKNOWN or CANCELLED).
fn grpc_error(session: &str, e: ClientError) -> LinkError {
    use tonic::Code;
    let lost = match &e {
        ClientError::Status { code, .. } => matches!(
            code,
            Code::NotFound | Code::Unavailable | Code::Unknown | Code::Cancelled | Code::Aborted
        ),
        ClientError::Closed => true,
        ClientError::Connect { .. } | ClientError::Url(_) => false,
    };
    if lost {
        LinkError::SessionLost {
            session: session.to_string(),
            reason: e.to_string(),
        }
    } else {
        LinkError::Grpc(e)
    }
}

// The gRPC variant is the larger; a link lives once per client, so the size
// difference costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
pub enum Link {
    Grpc(GrpcLink),
    Zenoh(ZenohLink),
}

pub struct GrpcLink {
    client: PolicyClient,
    session: String,
    stream: Option<(ObservationSender, ChunkReceiver)>,
    /// How the session was opened, to open a new one after a loss.
    url: String,
    api_key: Option<String>,
    open: pb::OpenSessionRequest,
}

pub struct ZenohLink {
    session: zenoh::Session,
    prefix: String,
    id: String,
    api_key: Option<String>,
    chunks: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    errors: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

impl Link {
    /// Connects over gRPC (`http://HOST:PORT`) and opens a session.
    pub async fn grpc(
        url: &str,
        api_key: Option<String>,
        open: pb::OpenSessionRequest,
    ) -> Result<(Self, pb::PolicyInfo), LinkError> {
        let mut client = PolicyClient::connect(
            url,
            ConnectOptions {
                api_key: api_key.clone(),
                ..ConnectOptions::default()
            },
        )
        .await?;
        let s = client.open_session(open.clone()).await?;
        Ok((
            Self::Grpc(GrpcLink {
                client,
                session: s.id,
                stream: None,
                url: url.to_string(),
                api_key,
                open,
            }),
            s.info,
        ))
    }

    /// After [`LinkError::SessionLost`]: connects again (through a balancer,
    /// to whichever replica it picks) and opens a new session with the
    /// same options: a new episode, no history. gRPC only; a Zenoh link
    /// answers with the error it is given back.
    pub async fn reopen(&mut self, lost: LinkError) -> Result<pb::PolicyInfo, LinkError> {
        let Self::Grpc(g) = self else {
            return Err(lost);
        };
        let (fresh, info) = Self::grpc(&g.url, g.api_key.clone(), g.open.clone()).await?;
        *self = fresh;
        Ok(info)
    }

    /// Joins a Zenoh network through `endpoint` (client mode, scouting off)
    /// and opens a session under `prefix`.
    pub async fn zenoh(
        endpoint: &str,
        prefix: &str,
        api_key: Option<String>,
        open: pb::OpenSessionRequest,
    ) -> Result<(Self, pb::PolicyInfo), LinkError> {
        let z = |e: zenoh::Error| LinkError::Zenoh(e.to_string());
        let mut cfg = zenoh::Config::default();
        let set = |cfg: &mut zenoh::Config, k: &str, v: String| {
            cfg.insert_json5(k, &v)
                .map_err(|e| LinkError::Zenoh(e.to_string()))
        };
        set(&mut cfg, "mode", "\"client\"".into())?;
        set(&mut cfg, "scouting/multicast/enabled", "false".into())?;
        set(&mut cfg, "connect/endpoints", format!("[\"{endpoint}\"]"))?;
        let session = zenoh::open(cfg).await.map_err(z)?;
        let id = format!("sim-{:016x}", rand::random::<u64>());
        let chunks = session
            .declare_subscriber(format!("{prefix}/{id}/actions"))
            .await
            .map_err(z)?;
        let errors = session
            .declare_subscriber(format!("{prefix}/{id}/error"))
            .await
            .map_err(z)?;
        let link = ZenohLink {
            session,
            prefix: prefix.to_string(),
            id,
            api_key,
            chunks,
            errors,
        };
        let reply = link.query("open", open.encode_to_vec()).await?;
        let r = pb::OpenSessionResponse::decode(reply.as_slice())
            .map_err(|e| LinkError::Decode(e.to_string()))?;
        Ok((Self::Zenoh(link), r.info.unwrap_or_default()))
    }

    pub fn session_id(&self) -> &str {
        match self {
            Self::Grpc(g) => &g.session,
            Self::Zenoh(z) => &z.id,
        }
    }

    /// Sends one observation (its session id is filled in).
    pub async fn send(&mut self, mut obs: pb::Observation) -> Result<(), LinkError> {
        obs.session_id = self.session_id().to_string();
        match self {
            Self::Grpc(g) => {
                if g.stream.is_none() {
                    let stream = g.client.stream_session(&g.session).await;
                    g.stream = Some(stream.map_err(|e| grpc_error(&g.session, e))?);
                }
                let (tx, _) = g.stream.as_ref().ok_or(LinkError::Closed)?;
                tx.send(obs).await.map_err(|e| grpc_error(&g.session, e))
            }
            Self::Zenoh(z) => {
                let key = format!("{}/{}/obs", z.prefix, z.id);
                // `put` defaults to `Drop`: under load an observation could
                // vanish and its aligned chunk never come.
                let mut put = z
                    .session
                    .put(key, obs.encode_to_vec())
                    .congestion_control(zenoh::qos::CongestionControl::Block);
                if let Some(k) = &z.api_key {
                    put = put.attachment(format!("Bearer {k}"));
                }
                put.await.map_err(|e| LinkError::Zenoh(e.to_string()))
            }
        }
    }

    /// The next chunk the server sends, waiting up to `timeout`.
    pub async fn next_chunk(&mut self, timeout: Duration) -> Result<pb::ActionChunk, LinkError> {
        let wait = async {
            match self {
                Self::Grpc(g) => {
                    let (_, rx) = g.stream.as_mut().ok_or(LinkError::Closed)?;
                    match rx.next().await {
                        Ok(Some(c)) => Ok(c),
                        Ok(None) => Err(LinkError::Closed),
                        Err(e) => Err(grpc_error(&g.session, e)),
                    }
                }
                Self::Zenoh(z) => {
                    tokio::select! {
                        s = z.chunks.recv_async() => {
                            let s = s.map_err(|e| LinkError::Zenoh(e.to_string()))?;
                            pb::ActionChunk::decode(&*s.payload().to_bytes()).map_err(|e| LinkError::Decode(e.to_string()))
                        }
                        s = z.errors.recv_async() => {
                            let s = s.map_err(|e| LinkError::Zenoh(e.to_string()))?;
                            let e = pb::ErrorReply::decode(&*s.payload().to_bytes()).map_err(|e| LinkError::Decode(e.to_string()))?;
                            Err(LinkError::Server { code: e.code, message: e.message })
                        }
                    }
                }
            }
        };
        tokio::time::timeout(timeout, wait)
            .await
            .map_err(|_| LinkError::Timeout(timeout))?
    }

    /// A new episode: history cleared on the server.
    pub async fn reset(&mut self) -> Result<(), LinkError> {
        match self {
            Self::Grpc(g) => {
                // End the stream first so no observation of the old episode
                // is still in flight after the reset.
                if let Some((tx, mut rx)) = g.stream.take() {
                    drop(tx);
                    while let Ok(Some(_)) = rx.next().await {}
                }
                let id = g.session.clone();
                g.client.reset(&id).await.map_err(|e| grpc_error(&id, e))
            }
            Self::Zenoh(z) => {
                z.query("reset", Vec::new()).await?;
                // Drop chunks of the previous episode still queued.
                while z.chunks.try_recv().ok().flatten().is_some() {}
                Ok(())
            }
        }
    }

    pub async fn close(mut self) {
        match &mut self {
            Self::Grpc(g) => {
                g.stream = None;
                let id = g.session.clone();
                let _ = g.client.close(&id).await;
            }
            Self::Zenoh(z) => {
                let _ = z.query("close", Vec::new()).await;
            }
        }
    }
}

impl ZenohLink {
    async fn query(&self, verb: &str, payload: Vec<u8>) -> Result<Vec<u8>, LinkError> {
        let key = format!("{}/{}/{verb}", self.prefix, self.id);
        let mut get = self
            .session
            .get(&key)
            .payload(payload)
            .timeout(Duration::from_secs(30));
        if let Some(k) = &self.api_key {
            get = get.attachment(format!("Bearer {k}"));
        }
        let replies = get.await.map_err(|e| LinkError::Zenoh(e.to_string()))?;
        let reply = replies.recv_async().await.map_err(|_| {
            LinkError::Zenoh(format!(
                "no reply from {key} (is a FibVLA server on this Zenoh network?)"
            ))
        })?;
        match reply.result() {
            Ok(s) => Ok(s.payload().to_bytes().to_vec()),
            Err(e) => {
                let bytes = e.payload().to_bytes();
                match pb::ErrorReply::decode(&*bytes) {
                    Ok(r) => Err(LinkError::Server {
                        code: r.code,
                        message: r.message,
                    }),
                    Err(_) => Err(LinkError::Server {
                        code: "unknown".into(),
                        message: String::from_utf8_lossy(&bytes).into_owned(),
                    }),
                }
            }
        }
    }
}
