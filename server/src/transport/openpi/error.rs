//! Why one openpi request failed. The wire form is one text frame
//! `"<class>: <message>"` (class = the engine's error code name), which
//! openpi-client raises as `RuntimeError("Error in inference server:\n…")`.

use super::msgpack::DecodeError;
use super::numpy::NdError;
use crate::engine::{EngineError, ErrorCode};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum RequestError {
    #[error("the observation is not valid msgpack: {0}")]
    Msgpack(#[from] DecodeError),
    #[error("the observation must be a msgpack map (a dict), got {0}")]
    NotAMap(&'static str),
    #[error("{0}")]
    Frame(String),
    /// An observation field is missing or has the wrong shape or type.
    #[error("{key}: {message}")]
    Field { key: String, message: String },
    #[error("{0}")]
    Busy(String),
    #[error("{0}")]
    Engine(#[from] EngineError),
}

impl RequestError {
    pub fn field(key: &str, message: impl Into<String>) -> Self {
        Self::Field {
            key: key.to_string(),
            message: message.into(),
        }
    }

    pub fn array(key: &str, e: NdError) -> Self {
        Self::field(key, format!("bad ndarray: {e}"))
    }

    pub fn code(&self) -> ErrorCode {
        match self {
            Self::Engine(e) => e.code(),
            Self::Busy(_) => ErrorCode::ResourceExhausted,
            _ => ErrorCode::InvalidArgument,
        }
    }

    /// The text frame's content.
    pub fn wire_message(&self) -> String {
        format!("{}: {self}", self.code().as_str())
    }
}
