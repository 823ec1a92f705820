//! Turns action chunks into one action per control tick. Chunks arrive
//! late (inference takes time); the queue keeps executing the older chunk
//! and switches to a newer one at the right index, so a chunk started at
//! step t that arrives at tick t + 2 is executed from its third action.

use fibvla_proto::v1::ActionChunk;
use std::collections::VecDeque;
use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum QueueError {
    #[error("chunk at step {step} has {got} values, expected horizon {horizon} x action_dim {action_dim}")]
    BadLength {
        step: u64,
        got: usize,
        horizon: u32,
        action_dim: u32,
    },
    #[error("chunk action_dim {got} differs from the queue's {expected}")]
    ActionDim { got: u32, expected: usize },
    #[error("chunk at step {step} contains a non-finite action value")]
    NonFinite { step: u64 },
}

#[derive(Debug, Clone)]
struct Held {
    start: u64,
    horizon: u64,
    actions: Vec<f32>,
}

#[derive(Debug, Clone)]
pub struct ActionQueue {
    action_dim: usize,
    chunks: VecDeque<Held>,
}

impl ActionQueue {
    pub fn new(action_dim: usize) -> Self {
        Self {
            action_dim,
            chunks: VecDeque::new(),
        }
    }

    /// Adds a chunk (validated: an action is never made up or NaN).
    pub fn push(&mut self, chunk: &ActionChunk) -> Result<(), QueueError> {
        if chunk.action_dim as usize != self.action_dim {
            return Err(QueueError::ActionDim {
                got: chunk.action_dim,
                expected: self.action_dim,
            });
        }
        let expected = chunk.horizon as usize * self.action_dim;
        if chunk.actions.len() != expected {
            return Err(QueueError::BadLength {
                step: chunk.start_step,
                got: chunk.actions.len(),
                horizon: chunk.horizon,
                action_dim: chunk.action_dim,
            });
        }
        if chunk.actions.iter().any(|v| !v.is_finite()) {
            return Err(QueueError::NonFinite {
                step: chunk.start_step,
            });
        }
        // Chunks are kept ordered by start step.
        let pos = self.chunks.partition_point(|c| c.start <= chunk.start_step);
        self.chunks.insert(
            pos,
            Held {
                start: chunk.start_step,
                horizon: chunk.horizon as u64,
                actions: chunk.actions.clone(),
            },
        );
        Ok(())
    }

    /// The action for control step `step`: from the newest chunk that has
    /// started by then and still covers it.
    pub fn action_at(&self, step: u64) -> Option<&[f32]> {
        self.chunks
            .iter()
            .rev()
            .find(|c| c.start <= step && step < c.start + c.horizon)
            .map(|c| {
                let i = (step - c.start) as usize * self.action_dim;
                &c.actions[i..i + self.action_dim]
            })
    }

    /// Drops chunks no future step will use (superseded or exhausted).
    pub fn prune(&mut self, step: u64) {
        // The newest chunk started at or before `step` supersedes older ones.
        if let Some(newest) = self.chunks.iter().rposition(|c| c.start <= step) {
            self.chunks.drain(..newest);
        }
        self.chunks.retain(|c| step < c.start + c.horizon);
    }

    /// How many steps from `step` on are covered by a chunk.
    pub fn covered_from(&self, step: u64) -> u64 {
        let mut s = step;
        while self.action_at(s).is_some() {
            s += 1;
        }
        s - step
    }

    pub fn len(&self) -> usize {
        self.chunks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.chunks.is_empty()
    }

    pub fn clear(&mut self) {
        self.chunks.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(start: u64, horizon: u32, base: f32) -> ActionChunk {
        ActionChunk {
            start_step: start,
            horizon,
            action_dim: 2,
            actions: (0..horizon * 2).map(|i| base + i as f32).collect(),
            ..ActionChunk::default()
        }
    }

    #[test]
    fn switches_to_the_newer_chunk_at_the_right_index() {
        let mut q = ActionQueue::new(2);
        q.push(&chunk(0, 10, 0.0)).unwrap();
        assert_eq!(q.action_at(0), Some(&[0.0, 1.0][..]));
        assert_eq!(q.action_at(4), Some(&[8.0, 9.0][..]));
        // A chunk for step 3 arrives at step 5: from step 5 on it is used
        // at index 2.
        q.push(&chunk(3, 10, 100.0)).unwrap();
        assert_eq!(q.action_at(5), Some(&[104.0, 105.0][..]));
        assert_eq!(
            q.action_at(2),
            Some(&[4.0, 5.0][..]),
            "before its start the old chunk still applies"
        );
        q.prune(5);
        assert_eq!(q.len(), 1);
        assert_eq!(q.action_at(12), Some(&[118.0, 119.0][..]));
        assert_eq!(q.action_at(13), None);
        assert_eq!(q.covered_from(10), 3);
    }

    #[test]
    fn rejects_bad_chunks() {
        let mut q = ActionQueue::new(2);
        let mut c = chunk(0, 3, 0.0);
        c.actions.pop();
        assert!(matches!(q.push(&c), Err(QueueError::BadLength { .. })));
        let mut c = chunk(0, 3, 0.0);
        c.actions[1] = f32::NAN;
        assert_eq!(q.push(&c), Err(QueueError::NonFinite { step: 0 }));
        let mut c = chunk(0, 3, 0.0);
        c.action_dim = 3;
        assert!(matches!(q.push(&c), Err(QueueError::ActionDim { .. })));
        assert!(q.is_empty());
    }
}
