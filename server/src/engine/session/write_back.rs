//! What a chunk's answer leaves for its session: the image tokens of
//! stacked frames and the chunk's timing.
//!
//! It sits beside the session rather than under its lock, so a finished
//! chunk never waits for the ingest of the next observation (which holds
//! that lock while it decodes), and no timing is lost to a busy session.
//! The session applies the tokens at its next ingest.

use crate::engine::types::Timing;
use candle_core::Tensor;
use std::sync::{Mutex, MutexGuard};

/// Image tokens of one stacked frame, computed on the model thread.
pub struct FrameTokens {
    /// The episode of the request that computed them.
    pub episode: u64,
    pub camera: usize,
    pub step: u64,
    pub tokens: Tensor,
}

#[derive(Default)]
struct Pending {
    tokens: Vec<FrameTokens>,
    last_timing: Option<Timing>,
}

/// A std lock: held only to push or take, never across an await.
#[derive(Default)]
pub struct WriteBack(Mutex<Pending>);

impl WriteBack {
    fn lock(&self) -> MutexGuard<'_, Pending> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn push_tokens(&self, tokens: impl IntoIterator<Item = FrameTokens>) {
        self.lock().tokens.extend(tokens);
    }

    pub fn set_last_timing(&self, timing: Timing) {
        self.lock().last_timing = Some(timing);
    }

    pub fn last_timing(&self) -> Option<Timing> {
        self.lock().last_timing.clone()
    }

    pub(super) fn take_tokens(&self) -> Vec<FrameTokens> {
        std::mem::take(&mut self.lock().tokens)
    }

    pub(super) fn pending_token_bytes(&self) -> usize {
        self.lock()
            .tokens
            .iter()
            .map(|t| t.tokens.elem_count() * 4)
            .sum()
    }
}
