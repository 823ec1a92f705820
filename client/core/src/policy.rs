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

#[derive(Debug, Error)]
pub enum ClientError {
    #[error("cannot connect to {url} after {attempts} attempts: {reason}")]
    Connect {
        url: String,
        attempts: u32,
        reason: String,
    },
    #[error("invalid server URL {0:?}")]
    Url(String),
    #[error("server answered {code:?}: {message}")]
    Status { code: tonic::Code, message: String },
    #[error("the stream to the server closed")]
    Closed,
}

impl From<Status> for ClientError {
    fn from(s: Status) -> Self {
        Self::Status {
            code: s.code(),
            message: s.message().to_string(),
        }
    }
}

impl ClientError {
    /// The gRPC code, for errors the server answered.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            Self::Status { code, .. } => Some(*code),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ConnectOptions {
    pub api_key: Option<String>,
    /// Connection attempts before giving up (at least 1).
    pub attempts: u32,
    /// Delay before the first retry; doubles up to 2 s.
    pub retry_delay: Duration,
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

/// Attempts of an OpenSession answered UNAVAILABLE, and the first pause.
const OPEN_ATTEMPTS: u32 = 5;
const OPEN_RETRY_DELAY: Duration = Duration::from_millis(100);

/// An open session.
#[derive(Debug, Clone)]
pub struct Session {
    pub id: String,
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

    pub async fn infer(&mut self, obs: pb::Observation) -> Result<pb::ActionChunk, ClientError> {
        let session = obs.session_id.clone();
        Ok(self
            .raw
            .infer(for_session(obs, &session))
            .await?
            .into_inner())
    }

    pub async fn reset(&mut self, session_id: &str) -> Result<(), ClientError> {
        let req = pb::ResetSessionRequest {
            session_id: session_id.to_string(),
        };
        self.raw.reset_session(for_session(req, session_id)).await?;
        Ok(())
    }

    pub async fn close(&mut self, session_id: &str) -> Result<(), ClientError> {
        let req = pb::CloseSessionRequest {
            session_id: session_id.to_string(),
        };
        self.raw.close_session(for_session(req, session_id)).await?;
        Ok(())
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
