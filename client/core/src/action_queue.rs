//! Turns action chunks into one action per control tick. Chunks arrive
//! late (inference takes time); the queue keeps executing the older chunk
//! and switches to a newer one at the right index, so a chunk started at
//! step t that arrives at tick t + 2 is executed from its third action.
//!
//! How a new chunk joins the one running is a [`Merge`]: at its index
//! (the default), from its first fresh step (real-time chunking: the steps
//! before it were frozen while the model ran), or blended with the actions
//! it overlaps, as LeRobot's asynchronous client does.

use fibvla_proto::v1::ActionChunk;
use std::collections::VecDeque;
use thiserror::Error;

/// Why [`ActionQueue::push`] refused a chunk; a refused chunk leaves the
/// queue as it was.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum QueueError {
    /// The chunk's `actions` do not hold `horizon × action_dim` values.
    #[error("chunk at step {step} has {got} values, expected horizon {horizon} x action_dim {action_dim}")]
    BadLength {
        /// The chunk's start step.
        step: u64,
        /// How many values its `actions` hold.
        got: usize,
        /// Its horizon (actions, one per control step).
        horizon: u32,
        /// Its action dimension (values per action).
        action_dim: u32,
    },
    /// The chunk's action dimension is not the one the queue was made for.
    #[error("chunk action_dim {got} differs from the queue's {expected}")]
    ActionDim {
        /// The chunk's `action_dim`.
        got: u32,
        /// The queue's, as given to [`ActionQueue::new`].
        expected: usize,
    },
    /// The chunk holds a NaN or an infinite value.
    #[error("chunk at step {step} contains a non-finite action value")]
    NonFinite {
        /// The chunk's start step.
        step: u64,
    },
}

/// How a new chunk's actions join those already queued for the same steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Merge {
    /// The newest chunk that has started wins: a late chunk joins at its
    /// index.
    #[default]
    Index,
    /// Real-time chunking: the queued actions run up to the chunk's first
    /// fresh step (see [`ActionQueue::push_fresh_from`]), the chunk after.
    Rtc,
    /// LeRobot's `weighted_average`: 0.3 · queued + 0.7 · new.
    WeightedAverage,
    /// LeRobot's `latest_only`: the new action (as `Index`).
    LatestOnly,
    /// LeRobot's `average`: 0.5 · queued + 0.5 · new.
    Average,
    /// LeRobot's `conservative`: 0.7 · queued + 0.3 · new.
    Conservative,
}

impl Merge {
    /// The weight of the queued action in a blend, `None` for no blend.
    fn queued_weight(self) -> Option<f32> {
        match self {
            Merge::Index | Merge::Rtc | Merge::LatestOnly => None,
            Merge::WeightedAverage => Some(0.3),
            Merge::Average => Some(0.5),
            Merge::Conservative => Some(0.7),
        }
    }
}

impl Merge {
    /// Every merge, in the order `from_str`'s error lists their names.
    pub const ALL: [Merge; 6] = [
        Merge::Index,
        Merge::Rtc,
        Merge::WeightedAverage,
        Merge::LatestOnly,
        Merge::Average,
        Merge::Conservative,
    ];

    /// The name `from_str` takes.
    pub fn name(self) -> &'static str {
        match self {
            Merge::Index => "index",
            Merge::Rtc => "rtc",
            Merge::WeightedAverage => "weighted_average",
            Merge::LatestOnly => "latest_only",
            Merge::Average => "average",
            Merge::Conservative => "conservative",
        }
    }
}

impl std::str::FromStr for Merge {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Merge::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            format!("unknown merge {s:?}: index, rtc, weighted_average, latest_only, average or conservative")
        })
    }
}

#[derive(Debug, Clone)]
struct Held {
    start: u64,
    horizon: u64,
    actions: Vec<f32>,
}

/// The chunks received in an episode, ordered by start step and held until
/// [`ActionQueue::prune`] drops them; gives the action for each control
/// step ([`ActionQueue::action_at`]).
#[derive(Debug, Clone)]
pub struct ActionQueue {
    action_dim: usize,
    merge: Merge,
    chunks: VecDeque<Held>,
}

impl ActionQueue {
    /// An empty queue for actions of `action_dim` values, merging by
    /// [`Merge::Index`].
    pub fn new(action_dim: usize) -> Self {
        Self::with_merge(action_dim, Merge::Index)
    }

    /// An empty queue for actions of `action_dim` values, merging new
    /// chunks by `merge`.
    pub fn with_merge(action_dim: usize, merge: Merge) -> Self {
        Self {
            action_dim,
            merge,
            chunks: VecDeque::new(),
        }
    }

    /// How this queue merges a new chunk with the actions queued.
    pub fn merge(&self) -> Merge {
        self.merge
    }

    /// Adds a chunk (validated: an action is never made up or NaN). Under
    /// [`Merge::Rtc`] every action of it counts as fresh.
    pub fn push(&mut self, chunk: &ActionChunk) -> Result<(), QueueError> {
        self.push_fresh_from(chunk, chunk.start_step)
    }

    /// Adds a chunk whose actions before step `fresh` were computed to
    /// match those already queued (real-time chunking's inference delay):
    /// under [`Merge::Rtc`] the queued ones keep running up to `fresh`
    /// where there are any. Other merges ignore `fresh`.
    pub fn push_fresh_from(&mut self, chunk: &ActionChunk, fresh: u64) -> Result<(), QueueError> {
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
        let mut held = Held {
            start: chunk.start_step,
            horizon: chunk.horizon as u64,
            actions: chunk.actions.clone(),
        };
        match (self.merge, self.merge.queued_weight()) {
            (Merge::Rtc, _) => self.keep_queued_until(&mut held, fresh),
            (_, Some(w)) => self.blend_with_queued(&mut held, w),
            _ => {}
        }
        // Chunks are kept ordered by start step.
        let pos = self.chunks.partition_point(|c| c.start <= held.start);
        self.chunks.insert(pos, held);
        Ok(())
    }

    /// The chunk's actions before `fresh` become the queued ones, where a
    /// queued action exists (else the chunk's own run).
    fn keep_queued_until(&self, held: &mut Held, fresh: u64) {
        let d = self.action_dim;
        for step in held.start..fresh.min(held.start + held.horizon) {
            if let Some(queued) = self.action_at(step) {
                let i = (step - held.start) as usize * d;
                held.actions[i..i + d].copy_from_slice(queued);
            }
        }
    }

    /// Each of the chunk's actions that overlaps a queued one becomes
    /// `w · queued + (1 − w) · new`.
    fn blend_with_queued(&self, held: &mut Held, w: f32) {
        let d = self.action_dim;
        for step in held.start..held.start + held.horizon {
            if let Some(queued) = self.action_at(step) {
                let i = (step - held.start) as usize * d;
                for (new, old) in held.actions[i..i + d].iter_mut().zip(queued) {
                    *new = w * old + (1.0 - w) * *new;
                }
            }
        }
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

    /// The start step of the chunk [`ActionQueue::action_at`] takes the
    /// action for `step` from.
    pub fn source_at(&self, step: u64) -> Option<u64> {
        self.chunks
            .iter()
            .rev()
            .find(|c| c.start <= step && step < c.start + c.horizon)
            .map(|c| c.start)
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

    /// How many chunks are held (not actions or steps).
    pub fn len(&self) -> usize {
        self.chunks.len()
    }

    /// Whether no chunk is held: [`ActionQueue::action_at`] is `None` for
    /// every step.
    pub fn is_empty(&self) -> bool {
        self.chunks.is_empty()
    }

    /// Drops every chunk, e.g. for a new episode.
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
    fn rtc_keeps_the_queued_actions_until_the_first_fresh_step() {
        let mut q = ActionQueue::with_merge(2, Merge::Rtc);
        q.push(&chunk(0, 10, 0.0)).unwrap();
        // Asked at step 3, fresh from step 5 (two steps of delay).
        q.push_fresh_from(&chunk(3, 10, 100.0), 5).unwrap();
        assert_eq!(q.action_at(3), Some(&[6.0, 7.0][..]), "queued");
        assert_eq!(q.action_at(4), Some(&[8.0, 9.0][..]), "queued");
        assert_eq!(q.action_at(5), Some(&[104.0, 105.0][..]), "fresh");
        q.prune(5);
        assert_eq!(q.action_at(12), Some(&[118.0, 119.0][..]));
        // Nothing queued to keep: the chunk's own actions.
        let mut q = ActionQueue::with_merge(2, Merge::Rtc);
        q.push_fresh_from(&chunk(3, 4, 10.0), 5).unwrap();
        assert_eq!(q.action_at(3), Some(&[10.0, 11.0][..]));
    }

    #[test]
    fn blends_overlapping_steps_as_lerobot_aggregates() {
        for (name, w) in [
            ("weighted_average", 0.3f32),
            ("average", 0.5),
            ("conservative", 0.7),
        ] {
            let mut q = ActionQueue::with_merge(2, name.parse().unwrap());
            q.push(&chunk(0, 4, 0.0)).unwrap();
            q.push(&chunk(2, 4, 100.0)).unwrap();
            // Step 2: queued [4, 5], new [100, 101].
            let want = [w * 4.0 + (1.0 - w) * 100.0, w * 5.0 + (1.0 - w) * 101.0];
            assert_eq!(q.action_at(2), Some(&want[..]), "{name}");
            assert_eq!(
                q.action_at(1),
                Some(&[2.0, 3.0][..]),
                "{name}: before the chunk"
            );
            // Step 4 was not queued: the new action alone.
            assert_eq!(q.action_at(4), Some(&[104.0, 105.0][..]), "{name}");
        }
        let mut q = ActionQueue::with_merge(2, "latest_only".parse().unwrap());
        q.push(&chunk(0, 4, 0.0)).unwrap();
        q.push(&chunk(2, 4, 100.0)).unwrap();
        assert_eq!(q.action_at(2), Some(&[100.0, 101.0][..]));
        assert!("bogus"
            .parse::<Merge>()
            .unwrap_err()
            .contains("weighted_average"));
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
