//! What a chunk's answer leaves for its session: the image tokens of
//! stacked frames and the chunk's timing.
//!
//! It sits beside the session rather than under its lock, so a finished
//! chunk never waits for the ingest of the next observation (which holds
//! that lock while it decodes), and no timing is lost to a busy session.
//! The session applies the tokens at its next ingest.

use crate::engine::rtc::SentChunk;
use crate::engine::types::Timing;
use candle_core::Tensor;
use std::collections::VecDeque;
use std::sync::{Mutex, MutexGuard};

/// Latencies kept for the real-time chunking delay estimate.
const LATENCY_WINDOW: usize = 32;

/// Image tokens of one stacked frame, computed on the model thread.
pub struct FrameTokens {
    /// The episode of the request that computed them.
    pub episode: u64,
    /// The frame's camera (index into the model's cameras).
    pub camera: usize,
    /// The frame's step.
    pub step: u64,
    /// The vision encoder's output for the frame.
    pub tokens: Tensor,
}

#[derive(Default)]
struct Pending {
    tokens: Vec<FrameTokens>,
    last_timing: Option<Timing>,
    /// Only with real-time chunking on: the last chunk sent and the
    /// latencies of the recent ones (ms).
    last_chunk: Option<SentChunk>,
    latencies_ms: VecDeque<f64>,
    /// Requests replaced by newer ones while they waited for the model.
    superseded: u64,
}

/// A std lock: held only to push or take, never across an await.
#[derive(Default)]
pub struct WriteBack(Mutex<Pending>);

impl WriteBack {
    fn lock(&self) -> MutexGuard<'_, Pending> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Leaves computed frame tokens for the session's next ingest.
    pub fn push_tokens(&self, tokens: impl IntoIterator<Item = FrameTokens>) {
        self.lock().tokens.extend(tokens);
    }

    /// Records the timing of the session's latest chunk.
    pub fn set_last_timing(&self, timing: Timing) {
        self.lock().last_timing = Some(timing);
    }

    /// The timing of the session's latest chunk, if any.
    pub fn last_timing(&self) -> Option<Timing> {
        self.lock().last_timing.clone()
    }

    /// Counts one of the session's requests replaced while it waited.
    pub fn count_superseded(&self) {
        self.lock().superseded += 1;
    }

    /// The session's requests replaced while they waited, so far.
    pub fn superseded(&self) -> u64 {
        self.lock().superseded
    }

    /// Keeps a chunk as sent (copied into the previous chunk's buffer, so
    /// a streaming session allocates once), and its latency, for the next
    /// request's real-time chunking.
    pub fn set_last_chunk(
        &self,
        episode: u64,
        start: u64,
        action_dim: usize,
        actions: &[f32],
        latency_ms: f64,
    ) {
        let mut p = self.lock();
        let kept = p.last_chunk.get_or_insert_with(|| SentChunk {
            episode,
            start,
            action_dim,
            actions: Vec::with_capacity(actions.len()),
        });
        kept.episode = episode;
        kept.start = start;
        kept.action_dim = action_dim;
        kept.actions.clear();
        kept.actions.extend_from_slice(actions);
        if p.latencies_ms.len() == LATENCY_WINDOW {
            p.latencies_ms.pop_front();
        }
        p.latencies_ms.push_back(latency_ms);
    }

    /// Runs `f` on the last chunk sent and the recent latencies.
    pub fn with_last_chunk<T>(&self, f: impl FnOnce(Option<&SentChunk>, &[f64]) -> T) -> T {
        let mut p = self.lock();
        let p = &mut *p;
        f(p.last_chunk.as_ref(), p.latencies_ms.make_contiguous())
    }

    /// A handed-off session's last chunk and latencies.
    pub(super) fn restore_last_chunk(&self, chunk: SentChunk, latencies_ms: &[f64]) {
        let mut p = self.lock();
        p.last_chunk = Some(chunk);
        p.latencies_ms = latencies_ms
            .iter()
            .rev()
            .take(LATENCY_WINDOW)
            .rev()
            .copied()
            .collect();
    }

    /// A handed-off session's count of replaced requests.
    pub(super) fn restore_superseded(&self, n: u64) {
        self.lock().superseded = n;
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
