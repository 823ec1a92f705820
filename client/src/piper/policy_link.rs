//! How the (synchronous) bridge loop talks to the policy server: a small
//! non-blocking trait, and its gRPC implementation. The gRPC stream lives on
//! the tokio runtime; the control thread only touches two channels, so a
//! slow network never delays a command or the watchdog.

use std::sync::mpsc as std_mpsc;
use std::time::Duration;

use fibvla_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use crate::policy::{ClientError, ConnectOptions, PolicyClient, Session};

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
}

/// Observations buffered towards the server (about 2 s at 30 Hz).
const OBSERVATION_BUFFER: usize = 64;

/// The control thread's end of a gRPC stream.
pub struct GrpcLink {
    session_id: String,
    obs: mpsc::Sender<pb::Observation>,
    chunks: std_mpsc::Receiver<Result<pb::ActionChunk, ClientError>>,
}

/// The async end: owns the client and the pump tasks; close it after the
/// bridge loop has finished.
pub struct GrpcSession {
    client: PolicyClient,
    session: Session,
    tasks: Vec<JoinHandle<()>>,
}

impl GrpcLink {
    /// Connects, opens a session and starts the stream. Must be called on a
    /// tokio runtime, which then carries the stream.
    pub async fn open(
        url: &str,
        opts: ConnectOptions,
        req: pb::OpenSessionRequest,
    ) -> Result<(GrpcLink, GrpcSession), ClientError> {
        let mut client = PolicyClient::connect(url, opts).await?;
        let session = client.open_session(req).await?;
        let (tx, mut rx) = client.stream().await?;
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
        Ok((
            GrpcLink {
                session_id: session.id.clone(),
                obs: obs_tx,
                chunks: chunk_rx,
            },
            GrpcSession {
                client,
                session,
                tasks: vec![forward, receive],
            },
        ))
    }
}

impl GrpcSession {
    pub fn info(&self) -> &pb::PolicyInfo {
        &self.session.info
    }

    pub fn session_id(&self) -> &str {
        &self.session.id
    }

    /// Waits (bounded) for the stream to wind down, then closes the session.
    /// Drop the [`GrpcLink`] first: that ends the observation stream.
    pub async fn close(mut self) {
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

impl PolicyLink for GrpcLink {
    fn send(&mut self, mut obs: pb::Observation) -> Result<bool, ClientError> {
        obs.session_id.clone_from(&self.session_id);
        match self.obs.try_send(obs) {
            Ok(()) => Ok(true),
            Err(mpsc::error::TrySendError::Full(_)) => Ok(false),
            Err(mpsc::error::TrySendError::Closed(_)) => Err(ClientError::Closed),
        }
    }

    fn try_recv(&mut self) -> Result<Option<pb::ActionChunk>, ClientError> {
        match self.chunks.try_recv() {
            Ok(r) => r.map(Some),
            Err(std_mpsc::TryRecvError::Empty) => Ok(None),
            Err(std_mpsc::TryRecvError::Disconnected) => Err(ClientError::Closed),
        }
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<pb::ActionChunk>, ClientError> {
        match self.chunks.recv_timeout(timeout) {
            Ok(r) => r.map(Some),
            Err(std_mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(std_mpsc::RecvTimeoutError::Disconnected) => Err(ClientError::Closed),
        }
    }
}
