//! How the (synchronous) bridge loop talks to the policy server: a small
//! non-blocking trait, and its gRPC implementation. The gRPC stream lives on
//! the tokio runtime; the control thread only touches channels (and spawns
//! reconnection attempts onto the runtime), so a slow network never delays a
//! command or the watchdog.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::Arc;
use std::time::Duration;

use fibvla_proto::v1 as pb;
use thiserror::Error;
use tokio::runtime::Handle;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use fibvla_client::policy::{ClientError, ConnectOptions, PolicyClient, Session};

/// Why a reconnection attempt failed.
#[derive(Debug, Error)]
pub enum ReconnectError {
    /// Connecting or opening the session failed.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The session opened, but its policy failed the [`PolicyCheck`].
    #[error("the re-opened session's policy does not fit this robot: {0}")]
    Mismatch(String),
}

/// The bridge's view of a policy session.
pub trait PolicyLink: Send {
    /// Hands an observation to the transport without waiting. `Ok(false)`:
    /// the transport is backed up and the observation was dropped (the
    /// server accepts gaps in the step sequence).
    fn send(&mut self, obs: pb::Observation) -> Result<bool, ClientError>;
    /// A chunk that has arrived, if any, without waiting.
    fn try_recv(&mut self) -> Result<Option<pb::ActionChunk>, ClientError>;
    /// Waits up to `timeout` for a chunk (lock-step runs and the first chunk).
    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<pb::ActionChunk>, ClientError>;
    /// Starts opening a fresh session in the background, without waiting.
    fn start_reconnect(&mut self);
    /// The outcome of the last `start_reconnect`, once known, without
    /// waiting: `Ok(session id)` and the link now talks to that session
    /// (whose steps start at 0).
    fn poll_reconnect(&mut self) -> Option<Result<String, ReconnectError>>;
}

/// Observations buffered towards the server (about 2 s at 30 Hz).
const OBSERVATION_BUFFER: usize = 64;

/// Decides whether a (re-)opened session's policy fits the robot.
pub type PolicyCheck = Arc<dyn Fn(&pb::PolicyInfo) -> Result<(), String> + Send + Sync>;

/// The async end of one session: the client and the pump tasks.
struct GrpcSession {
    client: PolicyClient,
    session: Session,
    tasks: Vec<JoinHandle<()>>,
}

/// One open session with its stream.
struct Opened {
    obs: mpsc::Sender<pb::Observation>,
    chunks: std_mpsc::Receiver<Result<pb::ActionChunk, ClientError>>,
    session: GrpcSession,
}

impl Opened {
    async fn open(
        url: &str,
        opts: ConnectOptions,
        req: pb::OpenSessionRequest,
    ) -> Result<Self, ClientError> {
        let mut client = PolicyClient::connect(url, opts).await?;
        let session = client.open_session(req).await?;
        let (tx, mut rx) = client.stream_session(&session.id).await?;
        let (obs_tx, mut obs_rx) = mpsc::channel::<pb::Observation>(OBSERVATION_BUFFER);
        let (chunk_tx, chunk_rx) = std_mpsc::channel();
        let forward = tokio::spawn(async move {
            while let Some(o) = obs_rx.recv().await {
                if tx.send(o).await.is_err() {
                    break;
                }
            }
            // Dropping `tx` half-closes the stream: the server finishes and ends it.
        });
        let receive = tokio::spawn(async move {
            // Ends at the server's end of stream (the bridge then sees the
            // channel close), after passing on an error, or when the bridge is gone.
            while let Some(item) = rx.next().await.transpose() {
                let failed = item.is_err();
                if chunk_tx.send(item).is_err() || failed {
                    break;
                }
            }
        });
        Ok(Self {
            obs: obs_tx,
            chunks: chunk_rx,
            session: GrpcSession {
                client,
                session,
                tasks: vec![forward, receive],
            },
        })
    }

    /// Ends the observation stream, then closes the session.
    async fn close(self) {
        drop(self.obs);
        drop(self.chunks);
        self.session.close().await;
    }
}

impl GrpcSession {
    /// Waits (bounded) for the stream to wind down, then closes the session.
    /// The observation sender must be gone: that ends the stream.
    async fn close(mut self) {
        for t in self.tasks.drain(..) {
            if tokio::time::timeout(Duration::from_secs(5), t)
                .await
                .is_err()
            {
                tracing::warn!("the policy stream did not end within 5 s");
            }
        }
        let id = self.session.id.clone();
        if let Err(e) = self.client.close(&id).await {
            tracing::warn!(error = %e, "closing the policy session failed");
        }
    }
}

/// What it takes to open another session like the first.
struct Dial {
    rt: Handle,
    url: String,
    opts: ConnectOptions,
    req: pb::OpenSessionRequest,
    check: Option<PolicyCheck>,
}

/// The control thread's end of a gRPC session; it can re-open the session
/// (same server, same request) when the stream fails.
pub struct GrpcPolicyLink {
    current: Opened,
    dial: Dial,
    pending: Option<std_mpsc::Receiver<Result<Opened, ReconnectError>>>,
}

impl GrpcPolicyLink {
    /// Connects, opens a session and starts the stream. Must be called on a
    /// tokio runtime, which then carries the stream and every reconnection.
    pub async fn open(
        url: &str,
        opts: ConnectOptions,
        req: pb::OpenSessionRequest,
    ) -> Result<GrpcPolicyLink, ClientError> {
        let current = Opened::open(url, opts.clone(), req.clone()).await?;
        Ok(GrpcPolicyLink {
            current,
            dial: Dial {
                rt: Handle::current(),
                url: url.to_string(),
                opts,
                req,
                check: None,
            },
            pending: None,
        })
    }

    /// [`open`](Self::open), unless `stop` is raised first (Ctrl-C while the
    /// server is unreachable): then `Ok(None)`.
    pub async fn open_unless_stopped(
        url: &str,
        opts: ConnectOptions,
        req: pb::OpenSessionRequest,
        stop: &AtomicBool,
    ) -> Result<Option<GrpcPolicyLink>, ClientError> {
        tokio::select! {
            r = Self::open(url, opts, req) => r.map(Some),
            () = wait_for(stop) => Ok(None),
        }
    }

    /// Re-opened sessions must pass `check` (the server may have been
    /// restarted with another policy); a failing one counts as a failed attempt.
    pub fn with_check(mut self, check: PolicyCheck) -> Self {
        self.dial.check = Some(check);
        self
    }

    /// The current session's policy (state/action sizes, cameras, …).
    pub fn info(&self) -> &pb::PolicyInfo {
        &self.current.session.session.info
    }

    /// The current session's id (it changes on reconnection).
    pub fn session_id(&self) -> &str {
        &self.current.session.session.id
    }

    /// Ends the stream and closes the session (bounded waits). Call after
    /// the bridge loop has finished (`Bridge::into_link`).
    pub async fn close(self) {
        self.current.close().await;
    }
}

/// Returns once `flag` is raised (checked every 20 ms).
async fn wait_for(flag: &AtomicBool) {
    while !flag.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

impl PolicyLink for GrpcPolicyLink {
    fn send(&mut self, mut obs: pb::Observation) -> Result<bool, ClientError> {
        obs.session_id.clone_from(&self.current.session.session.id);
        match self.current.obs.try_send(obs) {
            Ok(()) => Ok(true),
            Err(mpsc::error::TrySendError::Full(_)) => Ok(false),
            Err(mpsc::error::TrySendError::Closed(_)) => Err(ClientError::Closed),
        }
    }

    fn try_recv(&mut self) -> Result<Option<pb::ActionChunk>, ClientError> {
        match self.current.chunks.try_recv() {
            Ok(r) => r.map(Some),
            Err(std_mpsc::TryRecvError::Empty) => Ok(None),
            Err(std_mpsc::TryRecvError::Disconnected) => Err(ClientError::Closed),
        }
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<pb::ActionChunk>, ClientError> {
        match self.current.chunks.recv_timeout(timeout) {
            Ok(r) => r.map(Some),
            Err(std_mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(std_mpsc::RecvTimeoutError::Disconnected) => Err(ClientError::Closed),
        }
    }

    fn start_reconnect(&mut self) {
        let (tx, rx) = std_mpsc::channel();
        self.pending = Some(rx);
        let url = self.dial.url.clone();
        // One connection attempt each: the bridge paces the retries.
        let opts = ConnectOptions {
            attempts: 1,
            ..self.dial.opts.clone()
        };
        let req = self.dial.req.clone();
        let check = self.dial.check.clone();
        self.dial.rt.spawn(async move {
            let r = match Opened::open(&url, opts, req).await {
                Ok(o) => match check.map_or(Ok(()), |c| c(&o.session.session.info)) {
                    Ok(()) => Ok(o),
                    Err(why) => {
                        o.close().await;
                        Err(ReconnectError::Mismatch(why))
                    }
                },
                Err(e) => Err(e.into()),
            };
            if let Err(std_mpsc::SendError(Ok(o))) = tx.send(r) {
                o.close().await; // the bridge has gone
            }
        });
    }

    fn poll_reconnect(&mut self) -> Option<Result<String, ReconnectError>> {
        let r = match self.pending.as_ref()?.try_recv() {
            Ok(r) => r,
            Err(std_mpsc::TryRecvError::Empty) => return None,
            Err(std_mpsc::TryRecvError::Disconnected) => Err(ClientError::Closed.into()),
        };
        self.pending = None;
        Some(r.map(|new| {
            let old = std::mem::replace(&mut self.current, new);
            self.dial.rt.spawn(old.close());
            self.session_id().to_string()
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A server that accepts TCP connections and never says a word: opening
    /// a session hangs until the stop flag is raised.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_stop_during_connect_returns_without_a_session() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let silent = tokio::spawn(async move {
            let mut held = vec![];
            while let Ok((sock, _)) = listener.accept().await {
                held.push(sock);
            }
        });
        let stop = Arc::new(AtomicBool::new(false));
        let raise = {
            let stop = stop.clone();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(200)).await;
                stop.store(true, Ordering::Relaxed);
            })
        };
        let opened = tokio::time::timeout(
            Duration::from_secs(60), // only against a hang
            GrpcPolicyLink::open_unless_stopped(
                &url,
                ConnectOptions::default(),
                pb::OpenSessionRequest::default(),
                &stop,
            ),
        )
        .await
        .expect("open_unless_stopped ignored the stop flag");
        assert!(
            matches!(opened, Ok(None)),
            "{:?}",
            opened.map(|l| l.is_some())
        );
        raise.await.unwrap();
        silent.abort();
    }
}
