//! openpi's websocket policy protocol: a drop-in for openpi's
//! `serve_policy.py`, so an unmodified `openpi_client.WebsocketClientPolicy`
//! (LIBERO, ALOHA, … examples) talks to this server. User guide and module
//! map: docs/openpi.md.
//!
//! Each connection is one engine session with server-side step numbers, so
//! the history holds the (sparse) frames a client sends at the steps they
//! belong to.

mod connection;
mod error;
mod mapping;
mod msgpack;
mod numpy;
pub mod observation;
mod reply;
mod session;

pub use connection::ERROR_REASON;
pub use mapping::KeyMap;

use super::auth::ApiKeys;
use crate::config::{ConfigError, OpenpiConfig};
use crate::engine::{Engine, Transport};
use crate::temporal::SparseMapping;
use axum::extract::ws::{rejection::WebSocketUpgradeRejection, WebSocketUpgrade};
use axum::extract::{ConnectInfo, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::serve::ListenerExt;
use axum::Router;
use session::Settings;
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::sync::{watch, Semaphore};

/// Largest websocket message (and frame) accepted: multi-camera float
/// observations run to tens of MiB; openpi itself has no limit.
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;
/// Most simultaneous connections; also how shutdown counts open ones.
const MAX_CONNECTIONS: u32 = 1 << 16;

struct Server {
    settings: Arc<Settings>,
    keys: ApiKeys,
    stop: watch::Receiver<bool>,
    /// One permit per open websocket: upgraded connections outlive axum's
    /// graceful shutdown, so shutdown waits for all permits.
    live: Arc<Semaphore>,
}

/// Why the openpi server could not start or stopped serving.
#[derive(Debug, thiserror::Error)]
pub enum OpenpiError {
    /// `[openpi]` does not fit the served model.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The HTTP server under the websocket failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Serves openpi's websocket protocol on `listener` until `shutdown`, each
/// connection an engine session. Fails at once if `config` does not fit
/// the engine's model ([`OpenpiError::Config`]).
pub async fn serve(
    engine: Engine,
    keys: ApiKeys,
    config: OpenpiConfig,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), OpenpiError> {
    let info = engine.info();
    let map = KeyMap::resolve(&config, info)?;
    if config.steps_per_request > info.chunk_length {
        return Err(ConfigError::StepsPerRequest {
            steps: config.steps_per_request,
            chunk: info.chunk_length,
        }
        .into());
    }
    tracing::info!(
        preset = %config.preset,
        cameras = ?map.cameras,
        state = %map.state,
        prompt = %map.prompt,
        "openpi key mapping"
    );
    let execute_steps = (config.steps_per_request > 0).then_some(config.steps_per_request);
    let history = SparseMapping::new(&info.offsets, execute_steps.unwrap_or(info.execute_steps));
    tracing::info!(
        steps_per_request = history.steps_per_request,
        offsets = ?history.offsets,
        resolve_to = ?history.effective,
        exact = history.exact,
        distinct_frames = history.distinct_frames,
        "openpi clients send a frame per request: the history offsets resolve to these frame ages"
    );
    engine.metrics().set_openpi_history(&history);
    let (stop_tx, stop) = watch::channel(false);
    let server = Arc::new(Server {
        settings: Arc::new(Settings {
            engine,
            map,
            execute_steps,
            history,
            default_prompt: config.default_prompt,
        }),
        keys,
        stop: stop.clone(),
        live: Arc::new(Semaphore::new(MAX_CONNECTIONS as usize)),
    });
    let app = Router::new()
        .route("/healthz", get(|| async { "OK\n" }))
        .fallback(upgrade)
        .with_state(server.clone());
    // One small reply per request: Nagle plus delayed ACKs would add ~40 ms.
    let listener = listener.tap_io(|tcp| {
        let _ = tcp.set_nodelay(true);
    });
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let mut stopped = stop;
    axum::serve(
        listener,
        app.into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(async move {
        let _ = stopped.wait_for(|s| *s).await;
    })
    .await?;
    // Connections finish their in-flight request, then close with 1001.
    let _ = server.live.acquire_many(MAX_CONNECTIONS).await;
    Ok(())
}

fn presented_key(headers: &HeaderMap) -> Option<&str> {
    headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(ApiKeys::from_authorization)
        .or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()))
}

/// Any path: authenticate, then upgrade.
async fn upgrade(
    State(server): State<Arc<Server>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let client = match server.keys.check(presented_key(&headers)) {
        Ok(Some(id)) => id,
        Ok(None) => peer.ip().to_string(),
        Err(e) => {
            let metrics = server.settings.engine.metrics();
            metrics.record_unauthenticated(Transport::openpi);
            return (StatusCode::UNAUTHORIZED, format!("{e}\n")).into_response();
        }
    };
    let ws = match ws {
        Ok(ws) => ws,
        Err(rejection) => return rejection.into_response(),
    };
    let Ok(permit) = server.live.clone().try_acquire_owned() else {
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            "too many openpi connections\n",
        )
            .into_response();
    };
    let settings = server.settings.clone();
    let stop = server.stop.clone();
    let session_id = format!("openpi-{:016x}", rand::random::<u64>());
    ws.max_message_size(MAX_MESSAGE_BYTES)
        .max_frame_size(MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| async move {
            connection::run(socket, settings, session_id, client, stop).await;
            drop(permit);
        })
}
