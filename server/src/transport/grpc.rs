//! gRPC (`fibvla.v1.Policy`) over tonic, plus standard `grpc.health.v1`
//! health and server reflection.

use super::auth::ApiKeys;
use super::proto;
use crate::engine::{
    Answer, ChunkTicket, ChunkWhen, Engine, EngineError, ErrorCode, MovedTo, Transport,
};
use fibvla_proto::v1 as pb;
use fibvla_proto::v1::policy_server::{Policy, PolicyServer};
use prost::Message;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::time::Instant;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::{Code, Request, Response, Status, Streaming};

/// An engine error as its gRPC status, message unchanged; handlers use `?`.
impl From<EngineError> for Status {
    fn from(e: EngineError) -> Self {
        let code = match e.code() {
            ErrorCode::InvalidArgument => Code::InvalidArgument,
            ErrorCode::NotFound => Code::NotFound,
            ErrorCode::FailedPrecondition => Code::FailedPrecondition,
            ErrorCode::ResourceExhausted => Code::ResourceExhausted,
            ErrorCode::Unavailable => Code::Unavailable,
            ErrorCode::Internal => Code::Internal,
        };
        let mut status = Status::new(code, e.to_string());
        if let EngineError::Moved {
            next_step, replica, ..
        } = &e
        {
            // The client resumes from here on its new replica.
            let m = status.metadata_mut();
            if let Ok(v) = next_step.to_string().parse() {
                m.insert(fibvla_proto::MOVED_HEADER, v);
            }
            if let Ok(v) = replica.parse() {
                m.insert(fibvla_proto::REPLICA_HEADER, v);
            }
        }
        status
    }
}

/// What the gRPC door is configured with besides the engine and the keys.
pub struct GrpcOptions {
    /// Largest request or reply message, in bytes.
    pub max_message_bytes: usize,
    /// TLS for the server; `None`: plain HTTP/2.
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// This replica's name, sent back as `x-fibvla-replica`.
    pub replica: String,
}

/// The `fibvla.v1.Policy` gRPC service over an [`Engine`].
pub struct PolicyService {
    engine: Engine,
    keys: ApiKeys,
    max_message_bytes: usize,
    /// `x-fibvla-replica` on every OpenSession reply; None if the name is
    /// not a valid header value (the config check keeps it one).
    replica: Option<MetadataValue<Ascii>>,
}

impl PolicyService {
    /// A service over `engine` checking `keys`, with messages up to
    /// `max_message_bytes` bytes, naming itself `replica` on OpenSession replies.
    pub fn new(engine: Engine, keys: ApiKeys, max_message_bytes: usize, replica: &str) -> Self {
        Self {
            engine,
            keys,
            max_message_bytes,
            replica: replica.parse().ok(),
        }
    }

    /// The tonic service, with explicit message size limits. tonic itself
    /// refuses messages over twice the limit before reading them
    /// (OUT_OF_RANGE); between the limit and that, we answer
    /// RESOURCE_EXHAUSTED naming the limit.
    pub fn into_server(self) -> PolicyServer<Self> {
        let n = self.max_message_bytes;
        PolicyServer::new(self)
            .max_decoding_message_size(n.saturating_mul(2))
            .max_encoding_message_size(n.saturating_mul(2))
    }

    /// The caller's identity for per-client limits: its API key when keys
    /// are configured, else its IP address.
    fn client<T>(&self, req: &Request<T>) -> Result<String, Status> {
        authenticate(&self.engine, &self.keys, req)
    }

    fn check_size(&self, m: &impl Message, what: &str) -> Result<(), EngineError> {
        let len = m.encoded_len();
        if len > self.max_message_bytes {
            return Err(EngineError::ResourceExhausted(format!(
                "{what} is {len} bytes, more than the limit of {} bytes (grpc.max_message_bytes)",
                self.max_message_bytes
            )));
        }
        Ok(())
    }

    fn record<T>(&self, started: Instant, r: &Result<T, EngineError>) {
        let code = r.as_ref().err().map(|e| e.code());
        self.engine
            .metrics()
            .record_request(Transport::grpc, code, Some(started.elapsed()));
    }
}

/// The caller's identity for per-client limits: its API key when keys are
/// configured, else its IP address; UNAUTHENTICATED for a missing or wrong key.
pub(super) fn authenticate<T>(
    engine: &Engine,
    keys: &ApiKeys,
    req: &Request<T>,
) -> Result<String, Status> {
    let presented = req
        .metadata()
        .get("authorization")
        .and_then(|v| v.to_str().ok())
        .map(ApiKeys::from_authorization)
        .or_else(|| {
            req.metadata()
                .get("x-api-key")
                .and_then(|v| v.to_str().ok())
        });
    match keys.check(presented) {
        Ok(Some(id)) => Ok(id),
        Ok(None) => Ok(req
            .remote_addr()
            .map(|a: SocketAddr| a.ip().to_string())
            .unwrap_or_else(|| "unknown".into())),
        Err(e) => {
            engine.metrics().record_unauthenticated(Transport::grpc);
            Err(Status::unauthenticated(e.to_string()))
        }
    }
}

/// Names the session and the replica that now holds it on a reply. A
/// balancer in front of several replicas learns from `x-fibvla-session`
/// which one holds the session (docs/fleet.md); the client repeats it on
/// every later call.
pub(super) fn mark_holder<T>(
    reply: &mut Response<T>,
    session_id: &str,
    replica: Option<&MetadataValue<Ascii>>,
) {
    if let Ok(v) = session_id.parse::<MetadataValue<Ascii>>() {
        reply.metadata_mut().insert(fibvla_proto::SESSION_HEADER, v);
    }
    if let Some(v) = replica {
        reply
            .metadata_mut()
            .insert(fibvla_proto::REPLICA_HEADER, v.clone());
    }
}

/// How long a stream that ended reads on what its client still sends.
const DRAIN_AFTER_END: std::time::Duration = std::time::Duration::from_secs(10);

enum StreamItem {
    Pending(ChunkTicket, Instant),
    Fail(Status),
}

#[tonic::async_trait]
impl Policy for PolicyService {
    async fn get_info(
        &self,
        req: Request<pb::GetInfoRequest>,
    ) -> Result<Response<pb::PolicyInfo>, Status> {
        self.client(&req)?;
        Ok(Response::new(proto::policy_info(self.engine.info())))
    }

    async fn open_session(
        &self,
        req: Request<pb::OpenSessionRequest>,
    ) -> Result<Response<pb::OpenSessionResponse>, Status> {
        let started = Instant::now();
        let client = self.client(&req)?;
        let r = match proto::open_session(req.into_inner(), client, None) {
            Ok(open) => self.engine.open_session(open).await,
            Err(e) => Err(e),
        };
        self.record(started, &r);
        let opened = r?;
        let info = proto::session_info(&opened.info, opened.execute_steps);
        let mut reply = Response::new(pb::OpenSessionResponse {
            session_id: opened.session_id.clone(),
            info: Some(info),
        });
        mark_holder(&mut reply, &opened.session_id, self.replica.as_ref());
        Ok(reply)
    }

    async fn infer(
        &self,
        req: Request<pb::Observation>,
    ) -> Result<Response<pb::ActionChunk>, Status> {
        let started = Instant::now();
        self.client(&req)?;
        let obs = req.into_inner();
        let r = match self
            .check_size(&obs, "the observation")
            .and_then(|()| proto::observation(obs))
        {
            Ok(o) => self.engine.infer(o).await,
            Err(e) => Err(e),
        };
        self.record(started, &r);
        Ok(Response::new(proto::chunk(r?)))
    }

    type StreamStream = ReceiverStream<Result<pb::ActionChunk, Status>>;

    async fn stream(
        &self,
        req: Request<Streaming<pb::Observation>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        self.client(&req)?;
        let mut inbound = req.into_inner();
        let (tx, rx) = mpsc::channel::<Result<pb::ActionChunk, Status>>(16);
        let (pending_tx, mut pending_rx) = mpsc::channel::<StreamItem>(64);
        let engine = self.engine.clone();
        let limit = self.max_message_bytes;
        let mut session_id = String::new();
        // Chunks go out in step order; an error ends the stream after the
        // chunks already due.
        let out = tx.clone();
        let metrics = engine.metrics().clone();
        let waiter = tokio::spawn(async move {
            while let Some(item) = pending_rx.recv().await {
                let result = match item {
                    StreamItem::Pending(ticket, arrived) => match ticket.answer().await {
                        // Its step is listed in the chunk that replaced it.
                        Ok(Answer::Superseded { .. }) => {
                            metrics.record_request(Transport::grpc, None, None);
                            continue;
                        }
                        Ok(Answer::Chunk(c)) => {
                            metrics.record_request(Transport::grpc, None, Some(arrived.elapsed()));
                            Ok(proto::chunk(c))
                        }
                        Err(e) => {
                            metrics.record_request(
                                Transport::grpc,
                                Some(e.code()),
                                Some(arrived.elapsed()),
                            );
                            Err(e.into())
                        }
                    },
                    StreamItem::Fail(s) => Err(s),
                };
                let failed = result.is_err();
                if out.send(result).await.is_err() || failed {
                    break;
                }
            }
        });
        tokio::spawn(async move {
            // Once the session is known: resolves when it moves away, which
            // ends the stream after its chunks so the client goes on there.
            let mut moved: Option<Pin<Box<dyn Future<Output = MovedTo> + Send>>> = None;
            loop {
                let msg = tokio::select! {
                    m = inbound.message() => m,
                    _ = tx.closed() => break,
                    Some(to) = async {
                        match moved.as_mut() {
                            Some(f) => Some(f.await),
                            None => std::future::pending().await,
                        }
                    } => {
                        let e = EngineError::Moved {
                            session: session_id.clone(),
                            next_step: to.next_step,
                            replica: to.replica,
                        };
                        let _ = pending_tx.send(StreamItem::Fail(e.into())).await;
                        break;
                    }
                };
                let obs = match msg {
                    Ok(Some(obs)) => obs,
                    Ok(None) => break,
                    Err(s) => {
                        let s = if s.code() == Code::OutOfRange {
                            Status::resource_exhausted(format!(
                                "{} (grpc.max_message_bytes is {limit})",
                                s.message()
                            ))
                        } else {
                            s
                        };
                        let _ = pending_tx.send(StreamItem::Fail(s)).await;
                        break;
                    }
                };
                let arrived = Instant::now();
                let len = obs.encoded_len();
                let r = if len > limit {
                    Err(EngineError::ResourceExhausted(format!(
                        "an observation is {len} bytes, more than the limit of {limit} bytes"
                    )))
                } else {
                    match proto::observation(obs) {
                        Ok(o) => {
                            if moved.is_none() {
                                session_id.clone_from(&o.session_id);
                                moved = engine
                                    .watch_move(&o.session_id)
                                    .map(|f| Box::pin(f) as Pin<Box<_>>);
                            }
                            engine.observe(o, ChunkWhen::Due).await
                        }
                        Err(e) => Err(e),
                    }
                };
                let item = match r {
                    Ok(Some(ticket)) => StreamItem::Pending(ticket, arrived),
                    Ok(None) => {
                        engine.metrics().record_request(Transport::grpc, None, None);
                        continue;
                    }
                    Err(e) => {
                        engine
                            .metrics()
                            .record_request(Transport::grpc, Some(e.code()), None);
                        StreamItem::Fail(e.into())
                    }
                };
                let failed = matches!(item, StreamItem::Fail(_));
                if pending_tx.send(item).await.is_err() || failed {
                    break;
                }
            }
            drop(pending_tx);
            let _ = waiter.await;
            // The reply ends here, with its status in the trailers. A client
            // may still be sending: dropping its request stream now would
            // reset the HTTP/2 stream (RST_STREAM CANCEL), and some clients
            // (grpcio) then report CANCELLED instead of the status. So read
            // on, discarding, until it half-closes (it does once it sees the
            // status) or for a bounded time.
            drop(tx);
            let _ = tokio::time::timeout(DRAIN_AFTER_END, async {
                while let Ok(Some(_)) = inbound.message().await {}
            })
            .await;
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn reset_session(
        &self,
        req: Request<pb::ResetSessionRequest>,
    ) -> Result<Response<pb::ResetSessionResponse>, Status> {
        let started = Instant::now();
        self.client(&req)?;
        let r = self
            .engine
            .reset_session(&req.into_inner().session_id)
            .await;
        self.record(started, &r);
        r?;
        Ok(Response::new(pb::ResetSessionResponse {}))
    }

    async fn close_session(
        &self,
        req: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let started = Instant::now();
        self.client(&req)?;
        let r = self.engine.close_session(&req.into_inner().session_id);
        self.record(started, &r);
        r?;
        Ok(Response::new(pb::CloseSessionResponse {}))
    }
}

/// HTTP/2 flow control sized for observations. A raw 224 px frame pair is
/// 301 KB; through h2's default 64 KiB window every such message waited on
/// several WINDOW_UPDATE round trips, each needing the server's connection
/// task to run, and on a busy 2-core server those waits were half the time
/// outside the engine (docs/bench/README.md). It is also the most that a
/// stream's unread input can hold while its session waits on the model.
const STREAM_WINDOW_BYTES: u32 = 2 << 20;
/// Four streams' windows, for a client that multiplexes sessions.
const CONNECTION_WINDOW_BYTES: u32 = 4 * STREAM_WINDOW_BYTES;
/// An observation crosses as one DATA frame instead of 16 KiB ones.
const MAX_FRAME_BYTES: u32 = 1 << 20;

/// Serves gRPC on `listener` until `shutdown` resolves, then finishes
/// in-flight calls. Health reports SERVING once the engine is ready.
pub async fn serve(
    engine: Engine,
    keys: ApiKeys,
    options: GrpcOptions,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), tonic::transport::Error> {
    let (health, health_service) = tonic_health::server::health_reporter();
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fibvla_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("the embedded descriptor set is valid");
    let reflection_alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(fibvla_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .expect("the embedded descriptor set is valid");
    health
        .set_not_serving::<PolicyServer<PolicyService>>()
        .await;
    let mut ready = engine.subscribe_ready();
    let reporter = health.clone();
    tokio::spawn(async move {
        // Err: the engine is gone before it was ready.
        if ready.wait_for(|&r| r).await.is_ok() {
            reporter.set_serving::<PolicyServer<PolicyService>>().await;
        }
    });
    let fleet = super::handoff::FleetService::new(
        engine.clone(),
        keys.clone(),
        &options.replica,
        options.max_message_bytes,
    )
    .into_server();
    let service =
        PolicyService::new(engine, keys, options.max_message_bytes, &options.replica).into_server();
    let mut builder = tonic::transport::Server::builder()
        .initial_stream_window_size(Some(STREAM_WINDOW_BYTES))
        .initial_connection_window_size(Some(CONNECTION_WINDOW_BYTES))
        .max_frame_size(Some(MAX_FRAME_BYTES));
    if let Some(tls) = options.tls {
        builder = builder.tls_config(tls)?;
    }
    // Small request/response messages: without TCP_NODELAY, Nagle plus
    // delayed ACKs add ~40 ms to every round trip.
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(service)
        .add_service(fleet)
        .serve_with_incoming_shutdown(incoming, async move {
            shutdown.await;
            health
                .set_not_serving::<PolicyServer<PolicyService>>()
                .await;
        })
        .await
}
