//! `fibvla serve`: loads the model, starts the engine and every configured
//! transport, and shuts them down gracefully. A library function so tests
//! start real servers in-process on port 0.

use crate::config::{Addresses, ConfigError, ServerConfig};
use crate::embedded::MaterializeError;
use crate::engine::{Engine, EngineError};
use crate::model::{Kernels, LoadedCheckpoint, ModelError};
use crate::transport::auth::ApiKeys;
use crate::transport::handoff::{hand_off_all, HandoffTarget};
use crate::transport::openpi::OpenpiError;
use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;
use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::{JoinError, JoinSet};

/// Why a server could not start ([`RunningServer::start`]), or why it stopped
/// with a failure.
#[derive(Debug, Error)]
pub enum ServeError {
    /// The configuration is invalid.
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
    /// The embedded model could not be written to the cache directory.
    #[error(transparent)]
    Embedded(#[from] MaterializeError),
    // Boxed: a model error is large, and every serve function returns this.
    /// The checkpoint (or the tokenizer file given for it) could not be loaded.
    #[error("loading the model from {path}: {source}")]
    Model {
        /// The checkpoint directory or tokenizer file that failed.
        path: String,
        /// What was wrong with it.
        source: Box<ModelError>,
    },
    /// The engine could not be built from the model and `[engine]`.
    #[error("starting the engine: {0}")]
    Engine(#[from] EngineError),
    /// A listen address could not be bound.
    #[error("cannot listen on {what} {addr}: {source}")]
    Bind {
        /// The door: gRPC, HTTP or openpi.
        what: &'static str,
        /// The address.
        addr: SocketAddr,
        /// The bind error (in use, permission, …).
        source: std::io::Error,
    },
    /// A door (gRPC, HTTP, openpi, Zenoh) failed while serving.
    #[error("{what}: {source}")]
    Transport {
        /// The door.
        what: &'static str,
        /// Its own error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A bug, not a configuration: `task` names the door or job.
    #[error("the {task} task panicked: {source}")]
    Panicked {
        /// The task that panicked.
        task: &'static str,
        /// The join error carrying the panic.
        source: JoinError,
    },
}

/// Wraps a door's own error, naming the door.
fn failed<E>(what: &'static str) -> impl FnOnce(E) -> ServeError
where
    E: std::error::Error + Send + Sync + 'static,
{
    move |e| ServeError::Transport {
        what,
        source: Box::new(e),
    }
}

/// Where the checkpoint comes from: the config, else the model shipped
/// with the binary (written once to the cache dir).
pub fn resolve_checkpoint(config: &ServerConfig) -> Result<PathBuf, ServeError> {
    if !config.model.checkpoint.is_empty() {
        return Ok(PathBuf::from(&config.model.checkpoint));
    }
    Ok(crate::embedded::materialize(&cache_dir())?)
}

fn cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("FIBVLA_CACHE_DIR") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("fibvla");
    }
    if let Some(h) = std::env::var_os("HOME") {
        return PathBuf::from(h).join(".cache/fibvla");
    }
    std::env::temp_dir().join("fibvla")
}

/// Loads the checkpoint in `dir`, with the tokenizer file `tokenizer`
/// instead of its own when one is given.
pub fn load_checkpoint(
    dir: &Path,
    device: &candle_core::Device,
    tokenizer: Option<&Path>,
) -> Result<LoadedCheckpoint, ServeError> {
    let failed = |path: &Path, source| ServeError::Model {
        path: path.display().to_string(),
        source: Box::new(source),
    };
    let ckpt = LoadedCheckpoint::load(dir, device, Kernels::Fast).map_err(|e| failed(dir, e))?;
    match tokenizer {
        Some(path) => ckpt.with_tokenizer(path).map_err(|e| failed(path, e)),
        None => Ok(ckpt),
    }
}

/// How often a drain looks at the number of open sessions.
const DRAIN_POLL: Duration = Duration::from_millis(50);

/// [`RunningServer::drain`], on the engine alone (so that the server's
/// tasks can be watched meanwhile).
async fn drain(engine: &Engine, timeout: Duration, handoff: Option<&HandoffTarget>) -> usize {
    engine.begin_drain();
    let deadline = tokio::time::Instant::now() + timeout;
    if let Some(target) = handoff {
        let r = hand_off_all(engine, target).await;
        if r.moved + r.stayed > 0 {
            tracing::info!(
                moved = r.moved,
                stayed = r.stayed,
                bytes = r.bytes,
                max_ms = r.max_ms,
                max_hold_ms = r.max_hold_ms,
                max_import_ms = r.max_import_ms,
                to = %target.url,
                "handed the open sessions to other replicas"
            );
        }
    }
    let mut open = engine.session_count();
    if open > 0 {
        tracing::info!(
            sessions = open,
            timeout_s = timeout.as_secs_f64(),
            "draining: waiting for the open sessions to close (a second signal stops now)"
        );
    }
    while open > 0 && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(DRAIN_POLL.min(deadline - tokio::time::Instant::now())).await;
        open = engine.session_count();
    }
    open
}

/// A server started in this process.
pub struct RunningServer {
    /// The engine serving every door; tests use it to inspect sessions.
    pub engine: Engine,
    /// Bound gRPC address (the real port when configured with port 0); `None`: disabled.
    pub grpc: Option<SocketAddr>,
    /// Bound HTTP address; `None`: disabled.
    pub http: Option<SocketAddr>,
    /// Bound openpi websocket address; `None`: disabled.
    pub openpi: Option<SocketAddr>,
    /// The Zenoh endpoints the server listens on.
    pub zenoh: Vec<String>,
    /// The checkpoint directory the model was loaded from.
    pub checkpoint: PathBuf,
    /// How long a drain waits for the open sessions to close.
    pub drain_timeout: Duration,
    /// Where a drain hands the open sessions first, if anywhere.
    pub handoff: Option<HandoffTarget>,
    stop: watch::Sender<bool>,
    tasks: JoinSet<Result<(), ServeError>>,
    /// Which door each task serves, to name one that panics.
    doors: Vec<(tokio::task::Id, &'static str)>,
}

async fn bind(
    what: &'static str,
    addr: Option<SocketAddr>,
) -> Result<Option<TcpListener>, ServeError> {
    match addr {
        None => Ok(None),
        Some(addr) => TcpListener::bind(addr)
            .await
            .map(Some)
            .map_err(|source| ServeError::Bind { what, addr, source }),
    }
}

fn stopped(rx: &watch::Receiver<bool>) -> impl std::future::Future<Output = ()> + Send + 'static {
    let mut rx = rx.clone();
    async move {
        let _ = rx.wait_for(|s| *s).await;
    }
}

/// A certificate chain and its private key, PEM.
type PemPair = (Vec<u8>, Vec<u8>);

fn tls(what: &'static str, cert: &str, key: &str) -> Result<Option<PemPair>, ServeError> {
    if cert.is_empty() {
        return Ok(None);
    }
    let read = |p: &str| {
        std::fs::read(p).map_err(|e| ConfigError::TlsFile {
            door: what,
            path: p.into(),
            reason: e.to_string(),
        })
    };
    Ok(Some((read(cert)?, read(key)?)))
}

impl RunningServer {
    /// Loads the model, binds every listener, starts the transports and
    /// warms the model up in the background (`/readyz` and gRPC health
    /// report ready when done).
    pub async fn start(config: ServerConfig) -> Result<Self, ServeError> {
        let addrs: Addresses = config.validate()?;
        let checkpoint = resolve_checkpoint(&config)?;
        let dir = checkpoint.clone();
        let device = config.model.device()?;
        let tokenizer =
            (!config.model.tokenizer.is_empty()).then(|| PathBuf::from(&config.model.tokenizer));
        let ckpt = tokio::task::spawn_blocking(move || {
            load_checkpoint(&dir, &device, tokenizer.as_deref())
        })
        .await
        .map_err(|source| ServeError::Panicked {
            task: "model loading",
            source,
        })??;
        let engine = Engine::start(ckpt, config.engine.clone())?;
        let keys = ApiKeys::new(&config.auth.api_keys);
        let (stop, stop_rx) = watch::channel(false);
        let mut tasks = JoinSet::new();
        let mut doors = Vec::new();

        let grpc_listener = bind("gRPC", addrs.grpc).await?;
        let http_listener = bind("HTTP", addrs.http).await?;
        let openpi_listener = bind("openpi", addrs.openpi).await?;
        let grpc = grpc_listener.as_ref().and_then(|l| l.local_addr().ok());
        let http = http_listener.as_ref().and_then(|l| l.local_addr().ok());
        let openpi = openpi_listener.as_ref().and_then(|l| l.local_addr().ok());

        if let Some(listener) = grpc_listener {
            let tls_cfg =
                tls("gRPC", &config.grpc.tls_cert, &config.grpc.tls_key)?.map(|(c, k)| {
                    tonic::transport::ServerTlsConfig::new()
                        .identity(tonic::transport::Identity::from_pem(c, k))
                });
            let options = crate::transport::grpc::GrpcOptions {
                max_message_bytes: config.grpc.max_message_bytes,
                tls: tls_cfg,
                replica: config.fleet.replica_name(),
            };
            let (e, k) = (engine.clone(), keys.clone());
            let shutdown = stopped(&stop_rx);
            let task = tasks.spawn(async move {
                crate::transport::grpc::serve(e, k, options, listener, shutdown)
                    .await
                    .map_err(failed("gRPC"))
            });
            doors.push((task.id(), "gRPC"));
        }
        if let Some(listener) = http_listener {
            let tls_pem = tls("HTTP", &config.http.tls_cert, &config.http.tls_key)?;
            let (e, k) = (engine.clone(), keys.clone());
            let shutdown = stopped(&stop_rx);
            let task = tasks.spawn(async move {
                crate::http::serve(e, k, tls_pem, listener, shutdown)
                    .await
                    .map_err(failed("HTTP"))
            });
            doors.push((task.id(), "HTTP"));
        }
        if let Some(listener) = openpi_listener {
            let (e, k, c) = (engine.clone(), keys.clone(), config.openpi.clone());
            let shutdown = stopped(&stop_rx);
            let task = tasks.spawn(async move {
                crate::transport::openpi::serve(e, k, c, listener, shutdown)
                    .await
                    .map_err(|e| match e {
                        // `[openpi]` checked against the model: still a bad config.
                        OpenpiError::Config(c) => ServeError::Config(c),
                        e => failed("openpi")(e),
                    })
            });
            doors.push((task.id(), "openpi"));
        }
        let mut zenoh = Vec::new();
        if config.zenoh.enabled {
            let handle = crate::transport::zenoh::start(
                engine.clone(),
                keys.clone(),
                config.zenoh.clone(),
                config.fleet.replica_name(),
            )
            .await
            .map_err(failed("Zenoh"))?;
            zenoh = handle.endpoints.clone();
            let shutdown = stopped(&stop_rx);
            let task =
                tasks.spawn(async move { handle.run(shutdown).await.map_err(failed("Zenoh")) });
            doors.push((task.id(), "Zenoh"));
        }
        let warm = engine.clone();
        tokio::spawn(async move {
            if let Err(e) = warm.warm_up().await {
                tracing::error!(error = %e, "model warm-up failed; the server stays not-ready");
            }
        });
        Ok(Self {
            engine,
            grpc,
            http,
            openpi,
            zenoh,
            checkpoint,
            drain_timeout: Duration::from_secs_f64(config.fleet.drain_timeout_s),
            handoff: (!config.fleet.handoff_to.is_empty()).then(|| HandoffTarget {
                url: config.fleet.handoff_to.clone(),
                api_key: config.auth.api_keys.first().cloned(),
            }),
            stop,
            tasks,
            doors,
        })
    }

    /// Waits until the engine is warmed up (or `timeout`).
    pub async fn wait_ready(&self, timeout: std::time::Duration) -> bool {
        let mut ready = self.engine.subscribe_ready();
        // The guard `wait_for` returns is dropped before `is_ready` reads
        // the channel again.
        let signalled = tokio::time::timeout(timeout, ready.wait_for(|&r| r))
            .await
            .is_ok_and(|r| r.is_ok());
        signalled && self.engine.is_ready()
    }

    /// Runs until `signal` resolves or a transport fails. After the
    /// signal the replica drains ([`Self::drain`], cut short when
    /// `stop_now` resolves), then shuts down.
    pub async fn run_until(
        mut self,
        signal: impl Future<Output = ()>,
        stop_now: impl Future<Output = ()>,
    ) -> Result<(), ServeError> {
        let mut failed = tokio::select! {
            _ = signal => None,
            Some(r) = self.tasks.join_next() => Some(r),
        };
        if failed.is_none() {
            let engine = self.engine.clone();
            tokio::select! {
                left = drain(&engine, self.drain_timeout, self.handoff.as_ref()) => {
                    if left > 0 {
                        tracing::warn!(sessions = left, "drain timed out; closing the sessions still open");
                    }
                }
                _ = stop_now => tracing::warn!("second signal: stopping without waiting for open sessions"),
                Some(r) = self.tasks.join_next() => failed = Some(r),
            }
        }
        let result = match failed {
            Some(Ok(Err(e))) => Err(e),
            Some(Err(source)) => {
                let task = self
                    .doors
                    .iter()
                    .find(|(id, _)| *id == source.id())
                    .map_or("transport", |(_, door)| *door);
                Err(ServeError::Panicked { task, source })
            }
            _ => Ok(()),
        };
        self.shutdown().await;
        result
    }

    /// Drains this replica: readiness turns false (a balancer stops
    /// sending it new sessions), opening a session is refused as
    /// UNAVAILABLE naming the drain; with `[fleet] handoff_to` the open
    /// sessions are handed to other replicas first, and those that stay
    /// are still served until their clients close them or `timeout`
    /// passes. Returns
    /// how many sessions were still open at the end.
    pub async fn drain(&self, timeout: Duration) -> usize {
        drain(&self.engine, timeout, self.handoff.as_ref()).await
    }

    /// Graceful shutdown: stop accepting, let in-flight requests finish,
    /// then stop the model thread.
    pub async fn shutdown(mut self) {
        self.engine.begin_shutdown();
        let _ = self.stop.send(true);
        while self.tasks.join_next().await.is_some() {}
        let engine = self.engine.clone();
        let _ = tokio::task::spawn_blocking(move || engine.shutdown()).await;
    }
}
