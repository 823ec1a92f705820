//! A client for `fibvla.v1.Policy`: connect with retry, open a session,
//! infer, or stream observations and receive chunks.

use fibvla_proto::v1 as pb;
use fibvla_proto::v1::policy_client::PolicyClient as Raw;
use std::time::Duration;
use thiserror::Error;
use tokio::sync::mpsc;
use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Status};

/// Why a [`PolicyClient`] call failed.
#[derive(Debug, Error)]
pub enum ClientError {
    /// Every connection attempt of [`PolicyClient::connect`] failed.
    #[error("cannot connect to {url} after {attempts} attempts: {reason}")]
    Connect {
        /// The server URL.
        url: String,
        /// How many attempts were made.
        attempts: u32,
        /// The last attempt's error.
        reason: String,
    },
    /// A server URL that does not parse (held here), or an API key that
    /// is not valid ASCII (then a message saying so).
    #[error("invalid server URL {0:?}")]
    Url(String),
    /// The server answered with a gRPC error status.
    #[error("server answered {code:?}: {message}")]
    Status {
        /// The status code.
        code: tonic::Code,
        /// The server's message.
        message: String,
    },
    /// The observation stream has ended: [`ObservationSender::send`] has
    /// no stream left to send on.
    #[error("the stream to the server closed")]
    Closed,
    /// The session moved to another replica (its replica drained and
    /// handed it over): send its observations from `next_step` on, again
    /// through the balancer. [`crate::Link`] does this by itself.
    #[error("{message}")]
    Moved {
        /// The first step the session's new replica has not seen.
        next_step: u64,
        /// The replica holding it now (`x-fibvla-replica`), when named.
        replica: Option<String>,
        /// The server's message.
        message: String,
    },
}

impl From<Status> for ClientError {
    fn from(s: Status) -> Self {
        let moved = s
            .metadata()
            .get(fibvla_proto::MOVED_HEADER)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok());
        match moved {
            Some(next_step) => Self::Moved {
                next_step,
                replica: s
                    .metadata()
                    .get(fibvla_proto::REPLICA_HEADER)
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string),
                message: s.message().to_string(),
            },
            None => Self::Status {
                code: s.code(),
                message: s.message().to_string(),
            },
        }
    }
}

impl ClientError {
    /// The gRPC code, for errors the server answered.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            Self::Status { code, .. } => Some(*code),
            Self::Moved { .. } => Some(tonic::Code::Unavailable),
            _ => None,
        }
    }
}

/// How [`PolicyClient::connect`] connects. The default: no API key, 20
/// attempts from a 100 ms delay, messages up to 64 MiB.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// The server's API key, sent with every request as `authorization:
    /// Bearer <key>`; `None` (the default) sends none.
    pub api_key: Option<String>,
    /// Connection attempts before giving up (at least 1).
    pub attempts: u32,
    /// Delay before the first retry; doubles up to 2 s.
    pub retry_delay: Duration,
    /// The largest gRPC message sent or received, in bytes; 64 MiB by
    /// default (tonic's own limit on a received message is 4 MiB).
    pub max_message_bytes: usize,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        Self {
            api_key: None,
            attempts: 20,
            retry_delay: Duration::from_millis(100),
            max_message_bytes: 64 * 1024 * 1024,
        }
    }
}

/// The interceptor that adds the API key (`authorization: Bearer <key>`)
/// to every request; `None` adds nothing.
#[derive(Clone)]
pub struct ApiKey(Option<MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for ApiKey {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A connected client; cheap to clone (one HTTP/2 connection).
#[derive(Clone)]
pub struct PolicyClient {
    raw: Raw<InterceptedService<Channel, ApiKey>>,
}

/// Moves of one session a single call follows (a session moves once per
/// drain; more means replicas are handing it around).
pub(crate) const MAX_MOVES: u32 = 3;

/// Attempts of an OpenSession answered UNAVAILABLE, and the first pause.
const OPEN_ATTEMPTS: u32 = 5;
const OPEN_RETRY_DELAY: Duration = Duration::from_millis(100);

/// An open session.
#[derive(Debug, Clone)]
pub struct Session {
    /// The session's id, as the server assigned it.
    pub id: String,
    /// The policy serving it, as the server describes it (the default
    /// when the reply carries none).
    pub info: pb::PolicyInfo,
    /// The replica that opened it (`x-fibvla-replica`), when the server
    /// names itself.
    pub replica: Option<String>,
}

/// The sending half of an observation stream.
pub struct ObservationSender {
    tx: mpsc::Sender<pb::Observation>,
}

impl ObservationSender {
    /// Sends one observation, waiting while the stream's buffer (64
    /// observations) is full; [`ClientError::Closed`] once the stream has
    /// ended.
    pub async fn send(&self, obs: pb::Observation) -> Result<(), ClientError> {
        self.tx.send(obs).await.map_err(|_| ClientError::Closed)
    }
}

/// The receiving half: chunks as the server sends them.
pub struct ChunkReceiver {
    inner: tonic::Streaming<pb::ActionChunk>,
}

impl ChunkReceiver {
    /// The next chunk; `Ok(None)` when the server ended the stream.
    pub async fn next(&mut self) -> Result<Option<pb::ActionChunk>, ClientError> {
        Ok(self.inner.message().await?)
    }
}

impl PolicyClient {
    /// Connects to `url` (e.g. `http://127.0.0.1:50051`), retrying while
    /// the server starts.
    pub async fn connect(url: &str, opts: ConnectOptions) -> Result<Self, ClientError> {
        let endpoint = Endpoint::from_shared(url.to_string())
            .map_err(|_| ClientError::Url(url.to_string()))?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true);
        let key = match &opts.api_key {
            Some(k) => Some(
                format!("Bearer {k}")
                    .parse()
                    .map_err(|_| ClientError::Url("the API key is not valid ASCII".into()))?,
            ),
            None => None,
        };
        let attempts = opts.attempts.max(1);
        let mut delay = opts.retry_delay;
        let mut last = String::new();
        for attempt in 1..=attempts {
            match endpoint.connect().await {
                Ok(channel) => {
                    let raw = Raw::with_interceptor(channel, ApiKey(key))
                        .max_decoding_message_size(opts.max_message_bytes)
                        .max_encoding_message_size(opts.max_message_bytes);
                    return Ok(Self { raw });
                }
                Err(e) => {
                    last = e.to_string();
                    if attempt < attempts {
                        tokio::time::sleep(delay).await;
                        delay = (delay * 2).min(Duration::from_secs(2));
                    }
                }
            }
        }
        Err(ClientError::Connect {
            url: url.to_string(),
            attempts,
            reason: last,
        })
    }

    /// The policy the server serves (`GetInfo`), without opening a session.
    pub async fn info(&mut self) -> Result<pb::PolicyInfo, ClientError> {
        Ok(self.raw.get_info(pb::GetInfoRequest {}).await?.into_inner())
    }

    /// Opens a session. UNAVAILABLE (a replica still warming up, or one
    /// draining that a balancer has not taken out yet) is retried a few
    /// times within about 1.5 s: a refused open left nothing behind.
    pub async fn open_session(
        &mut self,
        req: pb::OpenSessionRequest,
    ) -> Result<Session, ClientError> {
        let mut delay = OPEN_RETRY_DELAY;
        let mut attempt = 1;
        let reply = loop {
            match self.raw.open_session(req.clone()).await {
                Err(s) if s.code() == tonic::Code::Unavailable && attempt < OPEN_ATTEMPTS => {
                    tokio::time::sleep(delay).await;
                    delay *= 2;
                    attempt += 1;
                }
                r => break r?,
            }
        };
        let replica = reply
            .metadata()
            .get(fibvla_proto::REPLICA_HEADER)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let r = reply.into_inner();
        Ok(Session {
            id: r.session_id,
            info: r.info.unwrap_or_default(),
            replica,
        })
    }

    /// One chunk for one observation (unary `Infer`), for the session its
    /// `session_id` names. A session that moved to another replica is
    /// followed there (through the balancer).
    pub async fn infer(&mut self, obs: pb::Observation) -> Result<pb::ActionChunk, ClientError> {
        let session = obs.session_id.clone();
        let mut moves = 0;
        loop {
            // Cheap: image data is reference-counted.
            let r = self.raw.infer(for_session(obs.clone(), &session)).await;
            if let Some(r) = followed(r, &mut moves)? {
                return Ok(r.into_inner());
            }
        }
    }

    /// Clears session `session_id`'s history on the server: a new episode.
    pub async fn reset(&mut self, session_id: &str) -> Result<(), ClientError> {
        let req = pb::ResetSessionRequest {
            session_id: session_id.to_string(),
        };
        let mut moves = 0;
        loop {
            let r = self
                .raw
                .reset_session(for_session(req.clone(), session_id))
                .await;
            if followed(r, &mut moves)?.is_some() {
                return Ok(());
            }
        }
    }

    /// Closes session `session_id` on the server.
    pub async fn close(&mut self, session_id: &str) -> Result<(), ClientError> {
        let req = pb::CloseSessionRequest {
            session_id: session_id.to_string(),
        };
        let mut moves = 0;
        loop {
            let r = self
                .raw
                .close_session(for_session(req.clone(), session_id))
                .await;
            if followed(r, &mut moves)?.is_some() {
                return Ok(());
            }
        }
    }

    /// Opens a bidirectional stream: send an observation every control
    /// step, receive chunks when they are due.
    pub async fn stream(&mut self) -> Result<(ObservationSender, ChunkReceiver), ClientError> {
        self.open_stream(None).await
    }

    /// A stream for one session's observations, marked with its id so that
    /// a balancer sends it to the replica holding the session.
    pub async fn stream_session(
        &mut self,
        session_id: &str,
    ) -> Result<(ObservationSender, ChunkReceiver), ClientError> {
        self.open_stream(Some(session_id)).await
    }

    async fn open_stream(
        &mut self,
        session_id: Option<&str>,
    ) -> Result<(ObservationSender, ChunkReceiver), ClientError> {
        let (tx, rx) = mpsc::channel(64);
        let inbound = tokio_stream::wrappers::ReceiverStream::new(rx);
        let req = match session_id {
            Some(id) => for_session(inbound, id),
            None => Request::new(inbound),
        };
        let resp = self.raw.stream(req).await?;
        Ok((
            ObservationSender { tx },
            ChunkReceiver {
                inner: resp.into_inner(),
            },
        ))
    }
}

/// A unary call's outcome for a session that may move: `Some` its reply,
/// `None` to send it again (it moved: the balancer now routes it to its
/// new replica, at most [`MAX_MOVES`] times), or the error.
fn followed<T>(r: Result<T, Status>, moves: &mut u32) -> Result<Option<T>, ClientError> {
    match r {
        Ok(v) => Ok(Some(v)),
        Err(s) => match ClientError::from(s) {
            ClientError::Moved { .. } if *moves < MAX_MOVES => {
                *moves += 1;
                Ok(None)
            }
            e => Err(e),
        },
    }
}

/// A request carrying the session header (`x-fibvla-session`), which a
/// load balancer in front of several replicas routes on. An id that is not
/// a valid header value goes without it; the server then names the id as
/// wrong.
fn for_session<T>(msg: T, session_id: &str) -> Request<T> {
    let mut req = Request::new(msg);
    if let Ok(v) = session_id.parse() {
        req.metadata_mut().insert(fibvla_proto::SESSION_HEADER, v);
    }
    req
}
