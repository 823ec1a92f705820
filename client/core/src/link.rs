//! One session with a FibVLA server over gRPC or Zenoh, behind one
//! interface: open, send an observation every step, take chunks as they
//! come, reset between episodes.

use crate::policy::{
    ChunkReceiver, ClientError, ConnectOptions, ObservationSender, PolicyClient, MAX_MOVES,
};
use fibvla_proto::v1 as pb;
use prost::Message;
use std::collections::{BTreeSet, VecDeque};
use std::time::Duration;
use thiserror::Error;

/// Why a [`Link`] call failed. [`LinkError::SessionLost`] asks for a new
/// session ([`Link::reopen`]); the others are reported as they are.
#[derive(Debug, Error)]
pub enum LinkError {
    /// A gRPC failure not taken for a lost session: connecting, a bad URL
    /// or API key, a refused open, or a status such as INVALID_ARGUMENT.
    #[error(transparent)]
    Grpc(#[from] ClientError),
    /// A Zenoh failure (configuring, opening, declaring, publishing,
    /// querying or receiving), with Zenoh's message.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The server answered with an error (over Zenoh), or every replica of
    /// a fleet is full (`resource_exhausted`).
    #[error("server error {code}: {message}")]
    Server {
        /// The error's code: `invalid_argument`, `not_found`,
        /// `resource_exhausted`, `failed_precondition`, `unavailable`,
        /// `internal`, or `unknown` for a reply that did not decode.
        code: String,
        /// What went wrong, in words.
        message: String,
    },
    /// No chunk came within [`Link::next_chunk`]'s timeout (held here).
    #[error("no chunk within {0:?}")]
    Timeout(Duration),
    /// A message from the server that is not valid protobuf, with the
    /// decoder's error.
    #[error("malformed message from the server: {0}")]
    Decode(String),
    /// The gRPC chunk stream ended, or [`Link::next_chunk`] was called
    /// before any [`Link::send`] opened it.
    #[error("the server closed the stream")]
    Closed,
    /// A Zenoh query that no server answered.
    #[error("no reply from {0} (is a FibVLA server on this Zenoh network?)")]
    NoReply(String),
    /// A Zenoh fleet's query was answered by the replica the session left
    /// (followed by [`Link::reset`] and [`Link::close`] themselves).
    #[error("the session moved to replica {replica}")]
    Moved {
        /// The replica that holds it now.
        replica: String,
    },
    /// The server holding the session is gone or no longer knows it (a
    /// replica that crashed or restarted, a session that expired): open a
    /// new one.
    #[error("session {session} is lost: {reason} (its server stopped, restarted or dropped it; open a new session)")]
    SessionLost {
        /// The lost session's id.
        session: String,
        /// What showed it lost (the gRPC error, the withdrawn token, …).
        reason: String,
    },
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
        // Followed where it can be; here it moved again and again.
        ClientError::Closed | ClientError::Moved { .. } => true,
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

/// One open session with a server, over either transport; opened by
/// [`Link::grpc`] or [`Link::zenoh`].
// The gRPC variant is the larger; a link lives once per client, so the size
// difference costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
pub enum Link {
    /// Over gRPC.
    Grpc(GrpcLink),
    /// Over Zenoh.
    Zenoh(ZenohLink),
}

/// A session over gRPC: the client, the session's id and, once the first
/// observation is sent, its stream.
pub struct GrpcLink {
    client: PolicyClient,
    session: String,
    replica: Option<String>,
    stream: Option<(ObservationSender, ChunkReceiver)>,
    /// Behind a fleet (the open named its replica): the observations sent
    /// since the last chunk, which a session moved to another replica may
    /// need again (from the step its MOVED status names).
    unanswered: VecDeque<pb::Observation>,
    /// Moves followed so far.
    moves: u64,
    /// How the session was opened, to open a new one after a loss.
    url: String,
    api_key: Option<String>,
    open: pb::OpenSessionRequest,
}

impl GrpcLink {
    async fn send(&mut self, obs: pb::Observation) -> Result<(), LinkError> {
        if self.stream.is_none() {
            let stream = self.client.stream_session(&self.session).await;
            self.stream = Some(stream.map_err(|e| grpc_error(&self.session, e))?);
        }
        let fleet = self.replica.is_some();
        if fleet {
            // Cheap: image data is reference-counted.
            self.unanswered.push_back(obs.clone());
        }
        let (tx, _) = self.stream.as_ref().ok_or(LinkError::Closed)?;
        match tx.send(obs).await {
            Ok(()) => Ok(()),
            // Behind a fleet the stream may have ended because the session
            // moved: the next chunk's wait reads why and sends it again.
            Err(_) if fleet => Ok(()),
            Err(e) => Err(grpc_error(&self.session, e)),
        }
    }

    async fn next_chunk(&mut self) -> Result<pb::ActionChunk, LinkError> {
        let mut moves = 0;
        loop {
            let (_, rx) = self.stream.as_mut().ok_or(LinkError::Closed)?;
            match rx.next().await {
                Ok(Some(c)) => {
                    forget_before(&mut self.unanswered, c.start_step + 1);
                    return Ok(c);
                }
                Ok(None) => return Err(LinkError::Closed),
                Err(ClientError::Moved {
                    next_step,
                    replica,
                    message,
                }) if self.replica.is_some() && moves < MAX_MOVES => {
                    moves += 1;
                    if replica.is_some() {
                        self.replica = replica;
                    }
                    tracing::info!(session = %self.session, next_step, %message, "following the moved session");
                    self.resume(next_step).await?;
                }
                Err(e) => return Err(grpc_error(&self.session, e)),
            }
        }
    }

    /// Goes on with a session that moved: a new stream through the
    /// balancer (to the replica holding it now), and the observations
    /// from `next_step` on sent again.
    async fn resume(&mut self, next_step: u64) -> Result<(), LinkError> {
        self.stream = None;
        self.moves += 1;
        forget_before(&mut self.unanswered, next_step);
        let stream = self.client.stream_session(&self.session).await;
        let (tx, rx) = stream.map_err(|e| grpc_error(&self.session, e))?;
        for obs in &self.unanswered {
            tx.send(obs.clone())
                .await
                .map_err(|e| grpc_error(&self.session, e))?;
        }
        self.stream = Some((tx, rx));
        Ok(())
    }
}

type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// A session over Zenoh: the Zenoh session, the key prefix, the session's
/// id and subscribers to its chunks and errors.
pub struct ZenohLink {
    session: zenoh::Session,
    prefix: String,
    id: String,
    api_key: Option<String>,
    /// How the session was opened, to open a new one after a loss.
    open: pb::OpenSessionRequest,
    chunks: Sub,
    errors: Sub,
    /// Behind a Zenoh fleet: the replica holding the session, and the
    /// subscriber to the session's holder tokens (the holder's withdrawn
    /// without a MOVED notice: the session is lost).
    holder: Option<(String, Sub)>,
    /// Replicas whose holder token for this session is alive.
    holders: BTreeSet<String>,
    /// Behind a fleet: the observations sent since the last chunk, which a
    /// session moved to another replica needs again (from the step its
    /// MOVED notice names).
    unanswered: VecDeque<pb::Observation>,
    /// The holder's token went without a MOVED notice: lost at this
    /// instant unless one comes first, and why.
    orphaned: Option<(tokio::time::Instant, String)>,
    /// Moves followed so far.
    moves: u64,
}

/// What a Zenoh session's subscribers bring, first come first served.
enum Seen {
    Chunk(pb::ActionChunk),
    Error(pb::ErrorReply),
    Holder(zenoh::sample::Sample),
    Orphaned(String),
}

/// What a fleet replica's `<prefix>/@fleet/<replica>` answers.
#[derive(Debug, Clone, serde::Deserialize)]
struct ReplicaStatus {
    replica: String,
    capacity: usize,
    sessions: usize,
}

/// How long a Zenoh open keeps trying replicas that vanish or drain
/// between their status reply and the open.
const FLEET_OPEN_WINDOW: Duration = Duration::from_secs(2);
/// How long status queries and the holder token may take.
const FLEET_WAIT: Duration = Duration::from_secs(2);
/// How long a withdrawn holder token waits for its MOVED notice (a
/// handoff publishes the notice before it withdraws the token; a replica
/// that died sends none).
const MOVED_GRACE: Duration = Duration::from_millis(300);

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
                replica: s.replica,
                stream: None,
                unanswered: VecDeque::new(),
                moves: 0,
                url: url.to_string(),
                api_key,
                open,
            }),
            s.info,
        ))
    }

    /// After [`LinkError::SessionLost`]: opens a new session with the same
    /// options, a new episode with no history: over gRPC through the
    /// balancer (to whichever replica it picks), over Zenoh on the same
    /// network (on a live replica of a fleet).
    pub async fn reopen(&mut self, lost: LinkError) -> Result<pb::PolicyInfo, LinkError> {
        tracing::info!(error = %lost, "opening a new session");
        match self {
            Self::Grpc(g) => {
                let (fresh, info) = Self::grpc(&g.url, g.api_key.clone(), g.open.clone()).await?;
                *self = fresh;
                Ok(info)
            }
            Self::Zenoh(z) => {
                let (fresh, info) = ZenohLink::open(
                    z.session.clone(),
                    &z.prefix,
                    z.api_key.clone(),
                    z.open.clone(),
                )
                .await?;
                *z = fresh;
                Ok(info)
            }
        }
    }

    /// How many times the session moved to another replica and was
    /// followed there (behind a fleet).
    pub fn moves(&self) -> u64 {
        match self {
            Self::Grpc(g) => g.moves,
            Self::Zenoh(z) => z.moves,
        }
    }

    /// The replica holding the session, where the server names it (a
    /// fleet: gRPC's `x-fibvla-replica`, a Zenoh replica's holder token).
    pub fn replica(&self) -> Option<&str> {
        match self {
            Self::Grpc(g) => g.replica.as_deref(),
            Self::Zenoh(z) => z.replica(),
        }
    }

    /// Joins a Zenoh network through `endpoint` (client mode, scouting off)
    /// and opens a session under `prefix`. Behind a fleet (replicas that
    /// answer `<prefix>/@fleet/*`) the session goes to the least loaded
    /// replica, which alone then receives its keys.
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
        let (link, info) = ZenohLink::open(session, prefix, api_key, open).await?;
        Ok((Self::Zenoh(link), info))
    }

    /// The session's id: the server's over gRPC, the client's own
    /// (`sim-` and 16 hex digits) over Zenoh.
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
            Self::Grpc(g) => g.send(obs).await,
            Self::Zenoh(z) => {
                z.put(&obs).await?;
                if z.holder.is_some() {
                    z.unanswered.push_back(obs);
                }
                Ok(())
            }
        }
    }

    /// The next chunk the server sends, waiting up to `timeout`.
    pub async fn next_chunk(&mut self, timeout: Duration) -> Result<pb::ActionChunk, LinkError> {
        let wait = async {
            match self {
                Self::Grpc(g) => g.next_chunk().await,
                Self::Zenoh(z) => z.next_chunk().await,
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
                g.unanswered.clear();
                let id = g.session.clone();
                g.client.reset(&id).await.map_err(|e| grpc_error(&id, e))
            }
            Self::Zenoh(z) => {
                z.session_query("reset").await?;
                // Drop chunks of the previous episode still queued; its
                // observations are never sent again.
                while z.chunks.try_recv().ok().flatten().is_some() {}
                z.unanswered.clear();
                Ok(())
            }
        }
    }

    /// Closes the session on the server, best effort: a failure (the
    /// server gone already) is ignored.
    pub async fn close(mut self) {
        match &mut self {
            Self::Grpc(g) => {
                g.stream = None;
                let id = g.session.clone();
                let _ = g.client.close(&id).await;
            }
            Self::Zenoh(z) => {
                let _ = z.session_query("close").await;
            }
        }
    }
}

fn zerr(e: zenoh::Error) -> LinkError {
    LinkError::Zenoh(e.to_string())
}

/// An error reply's `ErrorReply` as a server error.
fn server_error(bytes: &[u8]) -> LinkError {
    match pb::ErrorReply::decode(bytes) {
        Ok(r) => LinkError::Server {
            code: r.code,
            message: r.message,
        },
        Err(_) => LinkError::Server {
            code: "unknown".into(),
            message: String::from_utf8_lossy(bytes).into_owned(),
        },
    }
}

/// The replica a new session goes to: the least loaded for its capacity,
/// ties broken by a hash of (session, replica) so that clients opening at
/// the same moment spread instead of all taking the same one.
fn choose<'s>(session: &str, offers: &'s [ReplicaStatus]) -> Option<&'s ReplicaStatus> {
    let tie = |r: &str| {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in session.bytes().chain([0]).chain(r.bytes()) {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        h
    };
    offers
        .iter()
        .filter(|o| o.sessions < o.capacity)
        .min_by(|a, b| {
            let load = |o: &ReplicaStatus| o.sessions as f64 / o.capacity as f64;
            load(a)
                .total_cmp(&load(b))
                .then_with(|| tie(&a.replica).cmp(&tie(&b.replica)))
        })
}

impl ZenohLink {
    /// Opens a session on this Zenoh network: on the one server, or on a
    /// fleet's least loaded replica (retrying for [`FLEET_OPEN_WINDOW`] if
    /// the chosen one vanishes or starts draining meanwhile).
    async fn open(
        session: zenoh::Session,
        prefix: &str,
        api_key: Option<String>,
        open: pb::OpenSessionRequest,
    ) -> Result<(Self, pb::PolicyInfo), LinkError> {
        let id = format!("sim-{:016x}", rand::random::<u64>());
        let chunks = session
            .declare_subscriber(format!("{prefix}/{id}/actions"))
            .await
            .map_err(zerr)?;
        let errors = session
            .declare_subscriber(format!("{prefix}/{id}/error"))
            .await
            .map_err(zerr)?;
        let mut link = ZenohLink {
            session,
            prefix: prefix.to_string(),
            id,
            api_key,
            open,
            chunks,
            errors,
            holder: None,
            holders: BTreeSet::new(),
            unanswered: VecDeque::new(),
            orphaned: None,
            moves: 0,
        };
        let payload = link.open.encode_to_vec();
        let deadline = tokio::time::Instant::now() + FLEET_OPEN_WINDOW;
        loop {
            let offers = link.offers().await?;
            if offers.is_empty() {
                // One server, not a fleet.
                let reply = link.query("open", None, payload).await?;
                return Ok((link, opened(&reply)?));
            }
            let Some(pick) = choose(&link.id, &offers) else {
                return Err(LinkError::Server {
                    code: "resource_exhausted".into(),
                    message: format!("every replica of the fleet is full: {offers:?}"),
                });
            };
            let replica = pick.replica.clone();
            let holder = link
                .session
                .liveliness()
                .declare_subscriber(format!("{}/{}/holder/*", link.prefix, link.id))
                .history(true)
                .await
                .map_err(zerr)?;
            let result = match link.query("open", Some(&replica), payload.clone()).await {
                Ok(reply) => match wait_put(&holder).await {
                    true => opened(&reply),
                    false => Err(LinkError::SessionLost {
                        session: link.id.clone(),
                        reason: format!(
                            "replica {replica} opened it but its holder token never came"
                        ),
                    }),
                },
                Err(e) => Err(e),
            };
            let retry = |e: &LinkError| match e {
                LinkError::NoReply(_) | LinkError::SessionLost { .. } => true,
                LinkError::Server { code, .. } => code == "unavailable",
                _ => false,
            };
            match result {
                Ok(info) => {
                    link.holders.insert(replica.clone());
                    link.holder = Some((replica, holder));
                    return Ok((link, info));
                }
                Err(e) if retry(&e) && tokio::time::Instant::now() < deadline => {
                    tracing::debug!(%replica, error = %e, "fleet open failed; trying again");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The fleet's live replicas and their load; empty for a single server
    /// (nothing answers `<prefix>/@fleet/*`). A refusal (a wrong API key)
    /// is the error when no replica accepted.
    async fn offers(&self) -> Result<Vec<ReplicaStatus>, LinkError> {
        let mut get = self
            .session
            .get(format!("{}/@fleet/*", self.prefix))
            .timeout(FLEET_WAIT);
        if let Some(k) = &self.api_key {
            get = get.attachment(format!("Bearer {k}"));
        }
        let replies = get.await.map_err(zerr)?;
        let (mut offers, mut refused) = (Vec::new(), None);
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(s) => match serde_json::from_slice(&s.payload().to_bytes()) {
                    Ok(status) => offers.push(status),
                    Err(e) => {
                        tracing::warn!(key = %s.key_expr(), error = %e, "unreadable replica status")
                    }
                },
                Err(e) => refused = Some(server_error(&e.payload().to_bytes())),
            }
        }
        match refused {
            Some(e) if offers.is_empty() => Err(e),
            _ => Ok(offers),
        }
    }

    /// `/reset` or `/close` of the open session. Behind a fleet, an answer
    /// that the session moved (a query racing a handoff) is followed: the
    /// query goes again once the new holder's token is seen.
    async fn session_query(&mut self, verb: &str) -> Result<Vec<u8>, LinkError> {
        let mut moves = 0;
        loop {
            match self.query(verb, None, Vec::new()).await {
                Err(LinkError::Moved { replica }) if moves < MAX_MOVES => {
                    moves += 1;
                    if self.replica() != Some(replica.as_str()) {
                        self.adopt(replica).await?;
                    }
                }
                Err(LinkError::Moved { replica }) => {
                    return Err(LinkError::SessionLost {
                        session: self.id.clone(),
                        reason: format!("it kept moving (last to replica {replica})"),
                    })
                }
                other => return other,
            }
        }
    }

    /// One query on `<prefix>/<session>/<verb>` (for `replica` only, in a
    /// fleet); the first reply's payload.
    async fn query(
        &self,
        verb: &str,
        replica: Option<&str>,
        payload: Vec<u8>,
    ) -> Result<Vec<u8>, LinkError> {
        let key = format!("{}/{}/{verb}", self.prefix, self.id);
        let selector = match replica {
            Some(r) => format!("{key}?replica={r}"),
            None => key.clone(),
        };
        let mut get = self
            .session
            .get(selector)
            .payload(payload)
            .timeout(Duration::from_secs(30));
        if let Some(k) = &self.api_key {
            get = get.attachment(format!("Bearer {k}"));
        }
        let replies = get.await.map_err(zerr)?;
        let reply = replies
            .recv_async()
            .await
            .map_err(|_| LinkError::NoReply(key))?;
        match reply.result() {
            Ok(s) => Ok(s.payload().to_bytes().to_vec()),
            Err(e) => {
                let bytes = e.payload().to_bytes();
                match pb::ErrorReply::decode(&*bytes)
                    .ok()
                    .and_then(|r| r.moved_to)
                {
                    Some(replica) if self.holder.is_some() => Err(LinkError::Moved { replica }),
                    _ => Err(server_error(&bytes)),
                }
            }
        }
    }

    /// One observation on `<prefix>/<session>/obs`.
    async fn put(&self, obs: &pb::Observation) -> Result<(), LinkError> {
        let key = format!("{}/{}/obs", self.prefix, self.id);
        // `put` defaults to `Drop`: under load an observation could vanish
        // and its aligned chunk never come.
        let mut put = self
            .session
            .put(key, obs.encode_to_vec())
            .congestion_control(zenoh::qos::CongestionControl::Block);
        if let Some(k) = &self.api_key {
            put = put.attachment(format!("Bearer {k}"));
        }
        put.await.map_err(|e| LinkError::Zenoh(e.to_string()))
    }

    /// The next chunk. Behind a fleet a MOVED notice is followed (the
    /// session goes on at the replica it names, from the step it names),
    /// and a holder token withdrawn without one is a lost session.
    async fn next_chunk(&mut self) -> Result<pb::ActionChunk, LinkError> {
        let mut moves = 0;
        loop {
            match self.next_seen().await? {
                Seen::Chunk(c) => {
                    forget_before(&mut self.unanswered, c.start_step + 1);
                    return Ok(c);
                }
                Seen::Error(e) => match (e.moved_step, e.moved_to) {
                    (Some(step), Some(to)) if self.holder.is_some() && moves < MAX_MOVES => {
                        if self.replica() != Some(to.as_str()) {
                            moves += 1;
                            self.follow(step, to).await?;
                        }
                        // Else a late copy of a move already followed.
                    }
                    _ => {
                        return Err(LinkError::Server {
                            code: e.code,
                            message: e.message,
                        })
                    }
                },
                Seen::Holder(s) => self.saw_holder(&s),
                Seen::Orphaned(reason) => {
                    return Err(LinkError::SessionLost {
                        session: self.id.clone(),
                        reason,
                    })
                }
            }
        }
    }

    fn replica(&self) -> Option<&str> {
        self.holder.as_ref().map(|(r, _)| r.as_str())
    }

    async fn next_seen(&self) -> Result<Seen, LinkError> {
        let decode = |e: prost::DecodeError| LinkError::Decode(e.to_string());
        let received = |e: zenoh::Error| LinkError::Zenoh(e.to_string());
        let holder = async {
            match &self.holder {
                Some((_, sub)) => sub.recv_async().await,
                None => std::future::pending().await,
            }
        };
        let orphaned = async {
            match &self.orphaned {
                Some((at, why)) => {
                    tokio::time::sleep_until(*at).await;
                    why.clone()
                }
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            // A chunk already here goes first, even if the replica left.
            biased;
            s = self.chunks.recv_async() => {
                let s = s.map_err(received)?;
                pb::ActionChunk::decode(&*s.payload().to_bytes()).map(Seen::Chunk).map_err(decode)
            }
            s = self.errors.recv_async() => {
                let s = s.map_err(received)?;
                pb::ErrorReply::decode(&*s.payload().to_bytes()).map(Seen::Error).map_err(decode)
            }
            s = holder => s.map(Seen::Holder).map_err(received),
            why = orphaned => Ok(Seen::Orphaned(why)),
        }
    }

    /// Notes a holder token's arrival or withdrawal; the current holder's
    /// withdrawal loses the session unless a MOVED notice follows soon.
    fn saw_holder(&mut self, s: &zenoh::sample::Sample) {
        let key = s.key_expr().as_str();
        let replica = key.rsplit('/').next().unwrap_or_default().to_string();
        if s.kind() == zenoh::sample::SampleKind::Put {
            self.holders.insert(replica);
            return;
        }
        self.holders.remove(&replica);
        if self.replica() == Some(replica.as_str()) && self.orphaned.is_none() {
            let why = format!(
                "replica {replica} no longer holds it (its token {key} was withdrawn: \
                 the replica stopped, or the session closed or expired there)"
            );
            self.orphaned = Some((tokio::time::Instant::now() + MOVED_GRACE, why));
        }
    }

    /// Goes on with a session that moved to `to`: once `to`'s holder token
    /// shows its subscriber is declared, the observations from `next_step`
    /// on are sent again, marked as resent.
    async fn follow(&mut self, next_step: u64, to: String) -> Result<(), LinkError> {
        tracing::info!(session = %self.id, next_step, replica = %to, "following the moved session");
        self.adopt(to).await?;
        forget_before(&mut self.unanswered, next_step);
        for obs in &mut self.unanswered {
            obs.resent = true;
        }
        for obs in &self.unanswered {
            self.put(obs).await?;
        }
        Ok(())
    }

    /// Takes `to` as the session's holder once its token is seen (its
    /// subscriber and queryables are declared by then).
    async fn adopt(&mut self, to: String) -> Result<(), LinkError> {
        if let Some((current, _)) = &mut self.holder {
            *current = to.clone();
        }
        self.orphaned = None;
        self.moves += 1;
        let deadline = tokio::time::Instant::now() + FLEET_WAIT;
        while !self.holders.contains(&to) {
            let sample = match &self.holder {
                Some((_, sub)) => tokio::time::timeout_at(deadline, sub.recv_async()).await,
                None => break,
            };
            match sample {
                Ok(Ok(s)) => self.saw_holder(&s),
                _ => {
                    return Err(LinkError::SessionLost {
                        session: self.id.clone(),
                        reason: format!("it moved to replica {to}, whose holder token never came"),
                    })
                }
            }
        }
        Ok(())
    }
}

/// Drops the kept observations before `step` (answered, or not needed by
/// the replica a session moved to).
fn forget_before(unanswered: &mut VecDeque<pb::Observation>, step: u64) {
    while unanswered.front().is_some_and(|o| o.step < step) {
        unanswered.pop_front();
    }
}

/// An open's reply: the session's info.
fn opened(reply: &[u8]) -> Result<pb::PolicyInfo, LinkError> {
    let r = pb::OpenSessionResponse::decode(reply).map_err(|e| LinkError::Decode(e.to_string()))?;
    Ok(r.info.unwrap_or_default())
}

/// Whether the holder token appears within [`FLEET_WAIT`]: it is declared
/// after the session's subscriber, so once it is seen here the routers
/// also route the session's observations to its replica.
async fn wait_put(holder: &Sub) -> bool {
    let put = async {
        loop {
            match holder.recv_async().await {
                Ok(s) if s.kind() == zenoh::sample::SampleKind::Put => return true,
                Ok(_) => continue,
                Err(_) => return false,
            }
        }
    };
    tokio::time::timeout(FLEET_WAIT, put).await.unwrap_or(false)
}
