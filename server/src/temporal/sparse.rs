//! What the sampling set becomes for a client that sends a frame only when
//! it wants a chunk, every `R` control steps (openpi's `replan_steps`).
//!
//! The stores answer offset `k` at request step `t` with the newest frame
//! at or before `t − k`. With frames only at multiples of `R`, that frame is
//! `R·⌈k/R⌉` steps old in steady state: offsets below `R` all collapse onto
//! the previous request's frame, and several offsets may share one frame
//! (their CTE pair then shows no motion). Streaming clients (gRPC `Stream`,
//! Zenoh) send every frame, so for them every offset is exact.

use serde::Serialize;

/// The steady-state mapping of each offset for a client with `R` steps
/// between frames (from the `⌈k_max/R⌉`-th request on; earlier requests
/// clamp to the episode's first frame as every client's do).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SparseMapping {
    /// R, the control steps a client executes between frames it sends.
    pub steps_per_request: u32,
    /// The model's offsets K'.
    pub offsets: Vec<u32>,
    /// How old the frame each offset resolves to is, in steps.
    pub effective: Vec<u32>,
    /// Offsets whose frame is exactly `k` steps old.
    pub exact: usize,
    /// Different frames the offsets resolve to.
    pub distinct_frames: usize,
}

impl SparseMapping {
    /// `steps_per_request` of 0 is treated as 1 (a frame every step).
    pub fn new(offsets: &[u32], steps_per_request: u32) -> Self {
        let r = steps_per_request.max(1);
        let effective: Vec<u32> = offsets.iter().map(|&k| k.div_ceil(r) * r).collect();
        let exact = offsets
            .iter()
            .zip(&effective)
            .filter(|(k, e)| k == e)
            .count();
        let mut frames = effective.clone();
        frames.sort_unstable();
        frames.dedup();
        Self {
            steps_per_request: r,
            offsets: offsets.to_vec(),
            effective,
            exact,
            distinct_frames: frames.len(),
        }
    }

    /// True when the client's frames give the model its full history.
    pub fn is_complete(&self) -> bool {
        self.exact == self.offsets.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::temporal::StepStore;
    use proptest::prelude::*;

    #[test]
    fn fibonacci_offsets_at_openpis_default_replan() {
        let m = SparseMapping::new(&[1, 2, 3, 5, 8, 13, 21, 34], 5);
        assert_eq!(m.effective, vec![5, 5, 5, 5, 10, 15, 25, 35]);
        assert_eq!(m.exact, 1);
        assert_eq!(m.distinct_frames, 5);
        assert!(!m.is_complete());
    }

    #[test]
    fn a_frame_every_step_is_the_full_history() {
        let m = SparseMapping::new(&[1, 2, 3, 5, 8], 1);
        assert_eq!(m.effective, m.offsets);
        assert!(m.is_complete());
        assert_eq!(
            SparseMapping::new(&[1, 2, 3], 0),
            SparseMapping::new(&[1, 2, 3], 1)
        );
    }

    proptest! {
        /// The closed form equals what a store holding a frame every `r`
        /// steps answers at a steady-state request.
        #[test]
        fn closed_form_equals_the_store(
            mut offsets in proptest::collection::vec(1u32..80, 1..10),
            r in 1u32..12,
            requests_after_warmup in 0u64..5,
        ) {
            offsets.sort_unstable();
            offsets.dedup();
            let kmax = *offsets.last().unwrap() as u64;
            let r64 = r as u64;
            let t = (kmax.div_ceil(r64) + 1 + requests_after_warmup) * r64;
            let mut store = StepStore::new();
            for s in (0..=t).step_by(r as usize) {
                store.push(s, ()).unwrap();
            }
            let from_store: Vec<u32> = offsets
                .iter()
                .map(|&k| (t - store.resolve_offset(t, k).unwrap().0) as u32)
                .collect();
            prop_assert_eq!(SparseMapping::new(&offsets, r).effective, from_store);
        }
    }
}
