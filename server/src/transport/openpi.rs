//! openpi websocket protocol (placeholder until the transport lands).

use super::auth::ApiKeys;
use crate::config::OpenpiConfig;
use crate::engine::Engine;

pub async fn serve(
    _engine: Engine,
    _keys: ApiKeys,
    _config: OpenpiConfig,
    _listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), String> {
    shutdown.await;
    Ok(())
}
