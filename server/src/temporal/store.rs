//! Rolling stores keyed by absolute control step: one per camera for frames,
//! one for the proprioceptive state history.
//!
//! A store answers "what was seen at step s" with the newest entry at or
//! before s (a sparse client's frame stands for the steps until the next one)
//! and, before the first entry, with the first entry (clamping to the episode
//! start). Eviction is the caller's retention rule; the newest entry is never
//! evicted.

use std::collections::VecDeque;
use thiserror::Error;

/// Why an observation's step cannot be stored: steps must strictly increase.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum StepError {
    /// The step equals the newest stored step.
    #[error("step {step} repeats the previous step {last}: each step is observed once")]
    Duplicate {
        /// The step given.
        step: u64,
        /// The newest stored step.
        last: u64,
    },
    /// The step is older than the newest stored step.
    #[error("step {step} is older than the last observed step {last}: steps must increase")]
    OutOfOrder {
        /// The step given.
        step: u64,
        /// The newest stored step.
        last: u64,
    },
}

/// Entries ascending by step.
#[derive(Debug, Clone)]
pub struct StepStore<T> {
    entries: VecDeque<(u64, T)>,
}

impl<T> Default for StepStore<T> {
    fn default() -> Self {
        Self {
            entries: VecDeque::new(),
        }
    }
}

impl<T> StepStore<T> {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Checks that `step` may follow the newest entry.
    pub fn check_next(&self, step: u64) -> Result<(), StepError> {
        match self.latest_step() {
            Some(last) if step == last => Err(StepError::Duplicate { step, last }),
            Some(last) if step < last => Err(StepError::OutOfOrder { step, last }),
            _ => Ok(()),
        }
    }

    /// Appends an entry; steps must strictly increase.
    pub fn push(&mut self, step: u64, value: T) -> Result<(), StepError> {
        self.check_next(step)?;
        self.entries.push_back((step, value));
        Ok(())
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the store has no entries.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Step of the newest entry; `None` when empty.
    pub fn latest_step(&self) -> Option<u64> {
        self.entries.back().map(|(s, _)| *s)
    }

    /// Step of the oldest entry; `None` when empty.
    pub fn first_step(&self) -> Option<u64> {
        self.entries.front().map(|(s, _)| *s)
    }

    /// Removes every entry (a new episode).
    pub fn clear(&mut self) {
        self.entries.clear();
    }

    /// Index of the entry that stands for step `s`: the newest at or before
    /// `s`, else the first (clamping before the episode start).
    pub fn resolve_index(&self, s: u64) -> Option<usize> {
        if self.entries.is_empty() {
            return None;
        }
        // partition_point: number of entries with step <= s.
        let after = self.entries.partition_point(|(step, _)| *step <= s);
        Some(after.saturating_sub(1))
    }

    /// The entry standing for step `s`, with its own step.
    pub fn resolve(&self, s: u64) -> Option<(u64, &T)> {
        self.resolve_index(s).map(|i| {
            let (step, v) = &self.entries[i];
            (*step, v)
        })
    }

    /// The entry standing for `t − k`, clamped at 0 and at the first entry.
    pub fn resolve_offset(&self, t: u64, k: u32) -> Option<(u64, &T)> {
        self.resolve(t.saturating_sub(k as u64))
    }

    /// Entry `index` (0: oldest) with its step.
    pub fn get(&self, index: usize) -> Option<(u64, &T)> {
        self.entries.get(index).map(|(s, v)| (*s, v))
    }

    /// Entry `index` (0: oldest) with its step, mutably.
    pub fn get_mut(&mut self, index: usize) -> Option<(u64, &mut T)> {
        self.entries.get_mut(index).map(|(s, v)| (*s, v))
    }

    /// The step of the entry after `index` (where its hold interval ends).
    pub fn hold_until(&self, index: usize) -> Option<u64> {
        self.entries.get(index + 1).map(|(s, _)| *s)
    }

    /// Every entry with its step, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = (u64, &T)> {
        self.entries.iter().map(|(s, v)| (*s, v))
    }

    /// Applies `f(step, hold_until, value)` to every entry, mutably (e.g. to
    /// drop cached derived data past its last use).
    pub fn for_each_mut(&mut self, mut f: impl FnMut(u64, Option<u64>, &mut T)) {
        let n = self.entries.len();
        for i in 0..n {
            let next = self.entries.get(i + 1).map(|(s, _)| *s);
            let (step, value) = &mut self.entries[i];
            f(*step, next, value);
        }
    }

    /// Drops the entries at the front for which `keep(step, hold_until, value)`
    /// is false, stopping at the first kept one (entries are only ever
    /// evicted oldest first, so lookups of kept steps never change). The
    /// newest entry is always kept. Returns how many were dropped.
    pub fn evict_front(&mut self, mut keep: impl FnMut(u64, Option<u64>, &T) -> bool) -> usize {
        let mut dropped = 0;
        while self.entries.len() > 1 {
            let next = self.entries[1].0;
            let (step, value) = &self.entries[0];
            if keep(*step, Some(next), value) {
                break;
            }
            self.entries.pop_front();
            dropped += 1;
        }
        dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_duplicates_and_out_of_order() {
        let mut s = StepStore::new();
        s.push(3, 'a').unwrap();
        assert_eq!(
            s.push(3, 'b'),
            Err(StepError::Duplicate { step: 3, last: 3 })
        );
        assert_eq!(
            s.push(2, 'b'),
            Err(StepError::OutOfOrder { step: 2, last: 3 })
        );
        assert!(s.push(3, 'b').unwrap_err().to_string().contains("step 3"));
        s.push(7, 'c').unwrap();
        assert_eq!(s.len(), 2);
    }

    #[test]
    fn resolves_with_hold_and_clamp() {
        let mut s = StepStore::new();
        for (i, c) in [(5, 'a'), (8, 'b'), (9, 'c')] {
            s.push(i, c).unwrap();
        }
        assert_eq!(s.resolve(0), Some((5, &'a')), "clamped to the first entry");
        assert_eq!(s.resolve(5), Some((5, &'a')));
        assert_eq!(s.resolve(7), Some((5, &'a')), "held until the next entry");
        assert_eq!(s.resolve(8), Some((8, &'b')));
        assert_eq!(s.resolve(100), Some((9, &'c')));
        assert_eq!(s.resolve_offset(9, 20), Some((5, &'a')));
        assert_eq!(s.hold_until(0), Some(8));
        assert_eq!(s.hold_until(2), None);
    }

    #[test]
    fn eviction_keeps_the_newest_and_goes_oldest_first() {
        let mut s = StepStore::new();
        for i in 0..10u64 {
            s.push(i, i).unwrap();
        }
        let dropped = s.evict_front(|step, _, _| step >= 4);
        assert_eq!(dropped, 4);
        assert_eq!(s.first_step(), Some(4));
        let dropped = s.evict_front(|_, _, _| false);
        assert_eq!(dropped, 5);
        assert_eq!(s.len(), 1);
        assert_eq!(s.first_step(), Some(9));
    }
}
