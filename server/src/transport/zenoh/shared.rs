//! What every Zenoh task shares: the engine, the key layout, credentials
//! and the zenoh session.

use super::super::auth::ApiKeys;
use super::codec;
use super::error::RequestError;
use super::fleet::Fleet;
use super::keys::{Layout, Op};
use super::stream::Workers;
use crate::engine::{Engine, Transport};
use fibvla_proto::v1 as pb;
use tokio::sync::mpsc;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;

pub struct Shared {
    pub engine: Engine,
    pub keys: ApiKeys,
    pub layout: Layout,
    pub session: zenoh::Session,
    pub workers: Workers,
    /// Fleet mode: placement and per-session keys (None: one server
    /// answers every session, opened implicitly on its first observation).
    pub fleet: Option<Fleet>,
    /// Dropped with the last task that holds `Shared`: shutdown waits on it.
    pub _alive: mpsc::Sender<()>,
}

impl Shared {
    /// The caller's identity for per-client limits: its API key when keys
    /// are configured. Zenoh has no headers, so the key travels as the
    /// attachment (`Bearer <key>` or the raw key). Without keys, every
    /// Zenoh caller is the one client "zenoh" (source ids are unstable API).
    pub fn authenticate(&self, attachment: Option<&ZBytes>) -> Result<String, RequestError> {
        let text = attachment.and_then(|a| a.try_to_string().ok());
        let presented = text.as_deref().map(ApiKeys::from_authorization);
        match self.keys.check(presented) {
            Ok(id) => Ok(id.unwrap_or_else(|| "zenoh".into())),
            Err(e) => {
                self.engine
                    .metrics()
                    .record_unauthenticated(Transport::zenoh);
                Err(RequestError::Unauthenticated(e))
            }
        }
    }

    /// Counts one request; refused credentials were counted already.
    pub fn record(&self, error: Option<&RequestError>, round_trip: Option<std::time::Duration>) {
        if matches!(error, Some(RequestError::Unauthenticated(_))) {
            return;
        }
        self.engine.metrics().record_request(
            Transport::zenoh,
            error.and_then(RequestError::code),
            round_trip,
        );
    }

    /// Publishes an error for a session that has no worker (bad key,
    /// refused key, full queue). Never on a key with wildcards: it would
    /// reach every session's subscriber. `Drop`: this runs on the task that
    /// routes every session's observations, which must never wait for one
    /// peer's link (a flood of refused observations loses some errors).
    pub async fn publish_error(&self, session: &str, step: u64, e: &RequestError) {
        self.put_error(session, step, e, CongestionControl::Drop)
            .await;
    }

    /// As [`Self::publish_error`], but `Block`: for a notice the client
    /// must not miss (a moved session's), sent from a task of its own.
    pub async fn publish_error_reliably(&self, session: &str, step: u64, e: &RequestError) {
        self.put_error(session, step, e, CongestionControl::Block)
            .await;
    }

    async fn put_error(
        &self,
        session: &str,
        step: u64,
        e: &RequestError,
        congestion: CongestionControl,
    ) {
        let key = self.layout.key(session, Op::Error);
        if session.is_empty() || session.contains(['*', '$']) {
            tracing::debug!(%key, error = %e, "zenoh: observation refused; no error key to answer on");
            return;
        }
        let reply: pb::ErrorReply = e.reply(session, step);
        if let Err(err) = self
            .session
            .put(key.as_str(), codec::encode(&reply))
            .encoding(codec::encoding("fibvla.v1.ErrorReply"))
            .congestion_control(congestion)
            .await
        {
            tracing::warn!(%key, error = %err, "zenoh: cannot publish an error");
        }
    }
}
