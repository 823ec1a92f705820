//! Zenoh pub/sub transport (placeholder until the transport lands).

use super::auth::ApiKeys;
use crate::config::ZenohConfig;
use crate::engine::Engine;

pub struct ZenohHandle {
    pub endpoints: Vec<String>,
}

pub async fn start(
    _engine: Engine,
    _keys: ApiKeys,
    _config: ZenohConfig,
) -> Result<ZenohHandle, String> {
    Ok(ZenohHandle {
        endpoints: Vec::new(),
    })
}

impl ZenohHandle {
    pub async fn run(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> Result<(), String> {
        shutdown.await;
        Ok(())
    }
}
