//! Zenoh transport: protobuf `fibvla.v1` messages on a key layout under a
//! prefix (default `fibvla`), for robots that already speak Zenoh (see
//! docs/zenoh.md).
//!
//! * `<prefix>/<session>/obs` (subscribed): observations, every control
//!   step; a session opens implicitly on its first one.
//! * `<prefix>/<session>/actions`, `<prefix>/<session>/error` (published):
//!   chunks when due, in step order; errors for refused observations.
//! * Queryables `<prefix>/info` and `<prefix>/<session>/{open,infer,reset,close}`.
//!
//! With API keys configured, every sample and query must carry the key as
//! its attachment.
//!
//! In fleet mode (`zenoh.fleet`, see `fleet.rs`) the wildcards are only
//! `<prefix>/*/open` and `<prefix>/info`; each session's other keys are
//! declared by the one replica that opened it.

mod codec;
mod config;
mod error;
mod fleet;
mod handoff;
mod keys;
mod queries;
mod shared;
mod stream;

/// The zenoh crate this server links, for embedders and tests that need a
/// peer of the exact same version.
pub use ::zenoh as api;
pub use error::ZenohError;
pub use fleet::Status as ReplicaStatus;
pub use keys::Layout;
pub use stream::QUEUE_CAPACITY;

use super::auth::ApiKeys;
use crate::config::ZenohConfig;
use crate::engine::Engine;
use ::zenoh::handlers::{FifoChannel, IntoHandler};
use keys::Op;
use queries::Kind;
use shared::Shared;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use stream::Event;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinSet;

/// How long shutdown waits for chunks already being computed to go out.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// A started transport: everything is declared and already serving.
pub struct ZenohHandle {
    /// The endpoints the server listens on (e.g. `tcp/127.0.0.1:7447`,
    /// with port 0 replaced by the port picked); empty in client mode.
    pub endpoints: Vec<String>,
    session: ::zenoh::Session,
    shared: Arc<Shared>,
    /// Closed when the last task holding `Shared` is gone.
    drained: mpsc::Receiver<()>,
    stop: watch::Sender<bool>,
    tasks: JoinSet<Result<(), ZenohError>>,
}

/// Opens the zenoh session and declares the subscriber and queryables.
/// `replica` names this server in fleet mode.
pub async fn start(
    engine: Engine,
    keys: ApiKeys,
    config: ZenohConfig,
    replica: String,
) -> Result<ZenohHandle, ZenohError> {
    open(engine, keys, &config, replica).await
}

async fn open(
    engine: Engine,
    keys: ApiKeys,
    c: &ZenohConfig,
    replica: String,
) -> Result<ZenohHandle, ZenohError> {
    let (session, endpoints) = open_session(c).await?;
    let (alive, drained) = mpsc::channel(1);
    let layout = Layout::new(&c.prefix);
    // One inbox for every sample and query, filled by Zenoh's callbacks in
    // the order they arrive (see stream.rs).
    let (inbox_tx, inbox) =
        IntoHandler::<Event>::into_handler(FifoChannel::new(stream::INBOX_CAPACITY));
    let fleet = match c.fleet {
        true => {
            let f = fleet::Fleet::new(
                replica,
                layout.clone(),
                session.clone(),
                inbox_tx.clone(),
                c.handoff,
            );
            Some(f.await?)
        }
        false => None,
    };
    let shared = Arc::new(Shared {
        engine,
        keys,
        layout,
        session: session.clone(),
        workers: stream::Workers::default(),
        fleet,
        _alive: alive,
    });
    let (stop, stop_rx) = watch::channel(false);
    let mut tasks = JoinSet::new();

    // In fleet mode a session's observations reach only the replica that
    // holds it: no wildcard subscriber (see fleet.rs).
    let subscriber = match shared.fleet {
        Some(_) => None,
        None => {
            let obs_key = shared.layout.any_session(Op::Obs);
            let tx = inbox_tx.clone();
            let s = session
                .declare_subscriber(obs_key.clone())
                .callback(move |s| tx.call(Event::Obs(s)))
                .await
                .map_err(|e| declare_error("subscriber", obs_key, e))?;
            Some(s)
        }
    };
    let mut keys = vec![(Kind::Info, shared.layout.info())];
    let ops = match shared.fleet {
        Some(_) => &[Op::Open][..],
        None => &[Op::Open, Op::Infer, Op::Reset, Op::Close][..],
    };
    for &op in ops {
        keys.push((Kind::Session(op), shared.layout.any_session(op)));
    }
    let mut queryables = Vec::new();
    for (kind, key) in keys {
        let tx = inbox_tx.clone();
        let q = session
            .declare_queryable(key.clone())
            .callback(move |q| tx.call(Event::Query(kind, q)))
            .await
            .map_err(|e| declare_error("queryable", key, e))?;
        queryables.push(q);
    }
    drop(inbox_tx);
    let declared = stream::Declared {
        subscriber,
        queryables,
    };
    tasks.spawn(stream::dispatch(
        shared.clone(),
        inbox,
        declared,
        stop_rx.clone(),
    ));
    if shared.fleet.is_some() {
        tasks.spawn(fleet::announce(shared.clone(), stop_rx.clone()));
        tasks.spawn(fleet::sweep(shared.clone(), stop_rx));
    }
    Ok(ZenohHandle {
        endpoints,
        session,
        shared,
        drained,
        stop,
        tasks,
    })
}

/// Opens the zenoh session. A port picked for `tcp/IP:0` can be taken by
/// someone else before zenoh binds it; then another one is tried.
async fn open_session(c: &ZenohConfig) -> Result<(::zenoh::Session, Vec<String>), ZenohError> {
    const ATTEMPTS: usize = 5;
    let mut attempt = 1;
    loop {
        let (zconfig, endpoints) = config::zenoh_config(c)?;
        match ::zenoh::open(zconfig).await {
            Ok(session) => return Ok((session, endpoints)),
            Err(e) => {
                let message = e.to_string();
                let picked = endpoints != c.listen;
                if picked && attempt < ATTEMPTS && message.contains("Address already in use") {
                    tracing::debug!(attempt, error = %message, "zenoh: the picked port was taken; picking another");
                    attempt += 1;
                    continue;
                }
                return Err(ZenohError::Open(message));
            }
        }
    }
}

fn declare_error(what: &'static str, key: String, e: impl std::fmt::Display) -> ZenohError {
    ZenohError::Declare {
        what,
        key,
        message: e.to_string(),
    }
}

impl ZenohHandle {
    /// Serves until `shutdown` (or until a declaration dies), then stops
    /// taking observations and queries, lets chunks being computed go out,
    /// and closes the session.
    pub async fn run(
        mut self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ZenohError> {
        let failed = tokio::select! {
            _ = shutdown => None,
            Some(r) = self.tasks.join_next() => Some(r),
        };
        let _ = self.stop.send(true);
        while self.tasks.join_next().await.is_some() {}
        self.shared.workers.clear();
        if let Some(f) = &self.shared.fleet {
            f.release_all();
        }
        drop(self.shared);
        if tokio::time::timeout(DRAIN_TIMEOUT, self.drained.recv())
            .await
            .is_err()
        {
            tracing::warn!("zenoh: chunks still pending after {DRAIN_TIMEOUT:?}; closing anyway");
        }
        let closed = self
            .session
            .close()
            .await
            .map_err(|e| ZenohError::Close(e.to_string()));
        match failed {
            Some(Ok(Err(e))) => Err(e),
            Some(Err(e)) => Err(e.into()),
            _ => closed,
        }
    }
}
