//! The engine's one error type. Every variant says which field or state was
//! wrong; transports map [`ErrorCode`] to their own status (gRPC code, HTTP
//! status, Zenoh error reply, openpi error frame).

use crate::config::ConfigError;
use thiserror::Error;

/// Transport-neutral error classes, named after gRPC's codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    /// The request is malformed.
    InvalidArgument,
    /// What the request names (a session, a camera) does not exist.
    NotFound,
    /// Well-formed, but not acceptable in the current state.
    FailedPrecondition,
    /// A limit was reached (queue, sessions, message size).
    ResourceExhausted,
    /// The server cannot serve now (not ready, shutting down, draining).
    Unavailable,
    /// The server's own fault.
    Internal,
}

impl ErrorCode {
    /// The code's snake_case name, as error replies and metric labels carry it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::InvalidArgument => "invalid_argument",
            Self::NotFound => "not_found",
            Self::FailedPrecondition => "failed_precondition",
            Self::ResourceExhausted => "resource_exhausted",
            Self::Unavailable => "unavailable",
            Self::Internal => "internal",
        }
    }
}

/// Why the engine refused or failed a request; [`EngineError::code`] gives
/// its transport-neutral class.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EngineError {
    /// A field of the request is malformed, whatever the server's state.
    #[error("{field}: {message}")]
    InvalidArgument {
        /// The offending field, as the client named it (e.g. `state[3]`).
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// What was asked for does not exist (e.g. an unknown session).
    #[error("{0}")]
    NotFound(String),
    /// Well-formed, but not acceptable in the session's current state (e.g.
    /// a step older than the last one).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A limit: the queue, the number of sessions, a message size.
    #[error("{0}")]
    ResourceExhausted(String),
    /// The model is not ready or the server is shutting down.
    #[error("{0}")]
    Unavailable(String),
    /// The session moved to another replica (this one drained and handed
    /// it over): its requests go there, through the balancer, from
    /// `next_step` on.
    #[error("session {session:?} moved to replica {replica} (this replica is draining): send its observations from step {next_step} on through the balancer")]
    Moved {
        /// The session's id.
        session: String,
        /// The first step the new replica has not seen.
        next_step: u64,
        /// The replica holding it now.
        replica: String,
    },
    /// A failure of the server's own (e.g. the model failed or panicked).
    #[error("internal error: {0}")]
    Internal(String),
    /// The server's own configuration, refused at start-up.
    #[error("configuration: {0}")]
    Config(#[from] ConfigError),
}

impl EngineError {
    /// An [`EngineError::InvalidArgument`] about `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The error's class, for the transport's status.
    pub fn code(&self) -> ErrorCode {
        match self {
            Self::InvalidArgument { .. } => ErrorCode::InvalidArgument,
            Self::NotFound(_) => ErrorCode::NotFound,
            Self::FailedPrecondition(_) => ErrorCode::FailedPrecondition,
            Self::ResourceExhausted(_) => ErrorCode::ResourceExhausted,
            Self::Unavailable(_) | Self::Moved { .. } => ErrorCode::Unavailable,
            // Nothing a client sent: to one it is the server's fault.
            Self::Internal(_) | Self::Config(_) => ErrorCode::Internal,
        }
    }

    /// The [`EngineError::NotFound`] for a session id that is not open.
    pub fn unknown_session(id: &str) -> Self {
        Self::NotFound(format!(
            "session_id: no open session {id:?} (closed, expired, or never opened)"
        ))
    }
}
