//! Errors of the Zenoh transport: start-up failures, and per-request
//! failures that become an `ErrorReply` (on `/error` or as `reply_err`).

use super::super::auth::AuthError;
use super::super::proto;
use crate::engine::{EngineError, ErrorCode};
use fibvla_proto::v1 as pb;
use thiserror::Error;

/// Why the transport could not start or stop.
#[derive(Debug, Error)]
pub enum ZenohError {
    /// `[zenoh]` could not be turned into a zenoh configuration.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// The zenoh session could not be opened.
    #[error("cannot open the zenoh session: {0}")]
    Open(String),
    /// A subscriber, queryable or liveliness token could not be declared.
    #[error("cannot declare the {what} on {key}: {message}")]
    Declare {
        /// What was being declared.
        what: &'static str,
        /// The key expression.
        key: String,
        /// Zenoh's error.
        message: String,
    },
    /// Zenoh dropped the callbacks feeding the dispatcher.
    #[error("the zenoh inbox closed: {0}")]
    InboxClosed(String),
    /// A transport task panicked.
    #[error("a zenoh task panicked: {0}")]
    Panicked(#[from] tokio::task::JoinError),
    /// The zenoh session did not close cleanly.
    #[error("cannot close the zenoh session: {0}")]
    Close(String),
}

/// Why one observation or query was refused.
#[derive(Debug, Error)]
pub enum RequestError {
    #[error("{0} (Zenoh: send the key as the attachment, `Bearer <key>` or the raw key)")]
    Unauthenticated(AuthError),
    #[error("key {key}: {reason}")]
    BadKey { key: String, reason: String },
    #[error("payload: {0}")]
    Payload(String),
    #[error(
        "session_id: the observation names session {body:?} but was sent on the key of session {key:?}"
    )]
    SessionMismatch { key: String, body: String },
    #[error("the session's observation queue is full ({capacity} waiting): the server cannot keep up; this observation was dropped")]
    QueueFull { capacity: usize },
    /// Fleet mode: the session was opened but its keys could not be
    /// declared, so it was closed again.
    #[error("cannot declare the session's keys on this replica: {0}; open it again")]
    Fleet(String),
    #[error(transparent)]
    Engine(#[from] EngineError),
}

impl RequestError {
    /// The engine code for metrics; None for refused credentials (counted
    /// separately).
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            Self::Unauthenticated(_) => None,
            Self::BadKey { .. } | Self::Payload(_) | Self::SessionMismatch { .. } => {
                Some(ErrorCode::InvalidArgument)
            }
            Self::QueueFull { .. } => Some(ErrorCode::ResourceExhausted),
            Self::Fleet(_) => Some(ErrorCode::Unavailable),
            Self::Engine(e) => Some(e.code()),
        }
    }

    pub fn reply(&self, session_id: &str, step: u64) -> pb::ErrorReply {
        if let Self::Engine(e) = self {
            return proto::error_reply(e, session_id, step);
        }
        pb::ErrorReply {
            code: self
                .code()
                .map_or("unauthenticated", ErrorCode::as_str)
                .to_string(),
            message: self.to_string(),
            session_id: session_id.to_string(),
            step,
            moved_step: None,
            moved_to: None,
        }
    }
}
