//! Fibonacci recurrent inference: when chunks are due, which
//! frames each request samples, what an earlier request already computed,
//! and how long a frame must be kept.
//!
//! Requests come at aligned steps `t_0, t_0 + L, t_0 + 2L, …`. With Fibonacci
//! offsets and `L = k_{i-2}`, `(t + L) − k_i = t − k_{i−1}`: frames sampled at
//! one request are sampled again at the next. Everything here is by absolute
//! step, so reuse is exact across any number of earlier requests.

use super::sampling::SamplingSet;

/// The request schedule of one episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schedule {
    set: SamplingSet,
    /// L, the actions executed per chunk (≥ 1).
    execute_steps: u32,
    /// The first aligned step `t_0`.
    origin: u64,
    /// The episode's first step: sampled steps before it clamp to it.
    episode_start: u64,
}

/// One sampled offset of a request: `k`, the step it resolves to after
/// clamping, and whether an earlier aligned request sampled that step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// The offset `k`, in steps before the request's step (0: the current frame).
    pub offset: u32,
    /// The absolute step it samples, clamped to the episode's first step.
    pub step: u64,
    /// Whether an earlier aligned request already sampled this step.
    pub reused: bool,
}

/// What a request at step `t` samples, per offset of K' (ascending).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestPlan {
    /// The request's absolute step `t`.
    pub step: u64,
    /// One sample per offset of K', ascending.
    pub samples: Vec<Sample>,
}

impl RequestPlan {
    /// Distinct steps sampled (clamping can map several offsets to one step).
    pub fn distinct_steps(&self) -> Vec<u64> {
        let mut steps: Vec<u64> = self.samples.iter().map(|s| s.step).collect();
        steps.sort_unstable();
        steps.dedup();
        steps
    }

    /// Distinct sampled steps that no earlier aligned request sampled: the
    /// per-frame work of this request, per camera.
    pub fn new_frames(&self) -> usize {
        let mut steps: Vec<u64> = self
            .samples
            .iter()
            .filter(|s| !s.reused)
            .map(|s| s.step)
            .collect();
        steps.sort_unstable();
        steps.dedup();
        steps.len()
    }
}

impl Schedule {
    /// A schedule whose first aligned step is the episode's first step.
    pub fn new(set: SamplingSet, execute_steps: u32, episode_start: u64) -> Self {
        Self::with_origin(set, execute_steps, episode_start, episode_start)
    }

    /// A schedule with an explicit first aligned step `origin ≥ episode_start`.
    pub fn with_origin(
        set: SamplingSet,
        execute_steps: u32,
        episode_start: u64,
        origin: u64,
    ) -> Self {
        Self {
            set,
            execute_steps: execute_steps.max(1),
            origin: origin.max(episode_start),
            episode_start,
        }
    }

    /// The sampling set K.
    pub fn set(&self) -> &SamplingSet {
        &self.set
    }

    /// L, the actions executed per chunk (≥ 1).
    pub fn execute_steps(&self) -> u32 {
        self.execute_steps
    }

    /// The first aligned step `t_0`.
    pub fn origin(&self) -> u64 {
        self.origin
    }

    /// The episode's first step; earlier sampled steps clamp to it.
    pub fn episode_start(&self) -> u64 {
        self.episode_start
    }

    /// Moves the phase: the next aligned steps are `origin, origin + L, …`.
    /// Used when a client skips an aligned step.
    pub fn realign(&mut self, origin: u64) {
        self.origin = origin.max(self.episode_start);
    }

    /// Whether a chunk is due at step `t`.
    pub fn is_aligned(&self, t: u64) -> bool {
        t >= self.origin && (t - self.origin).is_multiple_of(self.execute_steps as u64)
    }

    /// The first aligned step at or after `t`.
    pub fn next_aligned(&self, t: u64) -> u64 {
        if t <= self.origin {
            return self.origin;
        }
        let l = self.execute_steps as u64;
        self.origin + (t - self.origin).div_ceil(l) * l
    }

    /// The last aligned step at or before `t`, if any.
    fn prev_aligned(&self, t: u64) -> Option<u64> {
        (t >= self.origin).then(|| {
            let l = self.execute_steps as u64;
            self.origin + (t - self.origin) / l * l
        })
    }

    /// The step offset `k` resolves to at request `t`, clamped to the episode
    /// start (before it, the first frame repeats: zero motion).
    pub fn clamp(&self, t: u64, k: u32) -> u64 {
        t.saturating_sub(k as u64).max(self.episode_start)
    }

    /// The plan of a request at step `t` (aligned or not), assuming a frame at
    /// every step; `reused` says whether an earlier aligned request in
    /// `[origin, t)` sampled the same step.
    pub fn plan(&self, t: u64) -> RequestPlan {
        let samples = self
            .set
            .with_zero()
            .iter()
            .map(|&k| {
                let step = self.clamp(t, k);
                Sample {
                    offset: k,
                    step,
                    reused: self.sampled_before(step, t),
                }
            })
            .collect();
        RequestPlan { step: t, samples }
    }

    /// Whether some aligned request in `[origin, t)` sampled step `s`.
    fn sampled_before(&self, s: u64, t: u64) -> bool {
        if s == self.episode_start {
            // Every request with t' − max(K) ≤ start clamps an offset to the
            // start; the earliest aligned request is the origin.
            return self.origin < t && self.origin <= s + self.set.max_offset() as u64;
        }
        self.set.with_zero().iter().any(|&k| {
            let t_prev = s + k as u64;
            t_prev < t && self.is_aligned(t_prev)
        })
    }

    /// Frames sampled at one aligned request that the previous aligned
    /// request also sampled, at steady state: `H(L)`.
    pub fn reused_from_previous(&self) -> usize {
        self.set.coincidence(self.execute_steps)
    }

    /// Frames computed anew per aligned request at steady state, per camera:
    /// `|{k mod L : k ∈ K'}|` (one new frame per residue class of K').
    pub fn new_frames_per_request(&self) -> usize {
        new_frames_per_request(&self.set, self.execute_steps)
    }

    /// The last aligned step that samples a frame held over
    /// `[frame_step, hold_until)`: a frame stands for every step until the
    /// next frame arrives (sparse clients), and the episode's first frame also
    /// stands for every step before it. `hold_until = None` means no newer
    /// frame yet: it may be needed indefinitely. `None` means no aligned
    /// request will sample it; with a frame at every step this reduces to
    /// `τ + max{k ∈ K' : (τ + k − t_0) mod L = 0}` for the frame at τ.
    pub fn last_needed(&self, frame_step: u64, hold_until: Option<u64>) -> Option<u64> {
        let Some(hold_until) = hold_until else {
            return Some(u64::MAX);
        };
        let first = frame_step <= self.episode_start;
        let last_held = hold_until.checked_sub(1)?;
        self.set
            .with_zero()
            .iter()
            .filter_map(|&k| {
                // The latest aligned t whose offset k lands in the hold interval.
                let t = self.prev_aligned(last_held + k as u64)?;
                let lands = t.saturating_sub(k as u64);
                (first || (t >= k as u64 && lands >= frame_step)).then_some(t)
            })
            .max()
    }

    /// Whether any request at or after `now` (aligned or not) may sample a
    /// frame held over `[frame_step, hold_until)`: the window rule that keeps
    /// raw frames for off-schedule requests.
    pub fn in_window(&self, hold_until: Option<u64>, now: u64) -> bool {
        hold_until.is_none_or(|h| h - 1 + self.set.max_offset() as u64 >= now)
    }
}

/// `|{k mod L : k ∈ K'}|`.
pub fn new_frames_per_request(set: &SamplingSet, execute_steps: u32) -> usize {
    let l = execute_steps.max(1);
    let mut residues: Vec<u32> = set.with_zero().iter().map(|k| k % l).collect();
    residues.sort_unstable();
    residues.dedup();
    residues.len()
}

#[cfg(test)]
mod tests {
    use super::super::sampling::SamplingScheme;
    use super::*;
    use proptest::prelude::*;
    use std::collections::HashSet;

    fn fib(n: usize) -> SamplingSet {
        SamplingScheme::Fibonacci { n }.build().unwrap()
    }

    #[test]
    fn aligned_steps() {
        let s = Schedule::with_origin(fib(8), 3, 0, 2);
        assert!(!s.is_aligned(0) && s.is_aligned(2) && s.is_aligned(5) && !s.is_aligned(6));
        assert_eq!(s.next_aligned(0), 2);
        assert_eq!(s.next_aligned(3), 5);
        assert_eq!(s.next_aligned(5), 5);
    }

    #[test]
    fn fibonacci_steady_state_counts() {
        let s = Schedule::new(fib(8), 3, 0);
        assert_eq!(s.reused_from_previous(), 3);
        assert_eq!(s.new_frames_per_request(), 3);
        // L = 8: K' mod 8 = {0, 1, 2, 3, 5}.
        let s8 = Schedule::new(fib(8), 8, 0);
        assert_eq!(s8.new_frames_per_request(), 5);
        assert_eq!(s8.reused_from_previous(), 3);
        let plan = s.plan(300);
        assert_eq!(plan.new_frames(), 3);
    }

    /// The alignment identity (paper Eq. fib_alignment): with L = k_{i−2},
    /// `(t + L) − k_i = t − k_{i−1}` for every i ≥ 3 of a Fibonacci set.
    #[test]
    fn alignment_identity() {
        let k = fib(12);
        let k = k.offsets();
        for i in 2..k.len() {
            let l = k[i - 2] as u64;
            for t in [1000u64, 4321, 10_000] {
                assert_eq!((t + l) - k[i] as u64, t - k[i - 1] as u64);
            }
        }
    }

    #[test]
    fn never_needed_frames_are_found() {
        // L = 8: frames at residues 4, 6, 7 (relative to the phase) are never sampled.
        let s = Schedule::new(fib(8), 8, 0);
        let never: Vec<u64> = (100..108)
            .filter(|&tau| s.last_needed(tau, Some(tau + 1)).is_none())
            .collect();
        assert_eq!(never.len(), 3);
        // Spec rule: τ + max{k : (τ + k − t0) mod L = 0}.
        for tau in 100..140u64 {
            let spec = s
                .set()
                .with_zero()
                .iter()
                .filter(|&&k| (tau + k as u64).is_multiple_of(8))
                .map(|&k| tau + k as u64)
                .max();
            assert_eq!(s.last_needed(tau, Some(tau + 1)), spec, "tau {tau}");
        }
    }

    /// Brute force: the set of steps each aligned request samples, over an
    /// episode with a frame at every step.
    fn simulate(s: &Schedule, end: u64) -> Vec<(u64, HashSet<u64>)> {
        let mut out = Vec::new();
        let mut t = s.origin();
        while t < end {
            let steps = s
                .set()
                .with_zero()
                .iter()
                .map(|&k| t.saturating_sub(k as u64).max(s.episode_start()))
                .collect();
            out.push((t, steps));
            t += s.execute_steps() as u64;
        }
        out
    }

    fn arbitrary_set() -> impl Strategy<Value = SamplingSet> {
        prop_oneof![
            (1usize..10).prop_map(|n| SamplingScheme::Fibonacci { n }.build().unwrap()),
            (1u32..12).prop_map(|w| SamplingScheme::Dense { window: w }.build().unwrap()),
            (0u32..4, 1u32..6, 0u32..4).prop_map(|(a, b, c)| SamplingScheme::LongShort {
                short: a,
                stride: b,
                long: c
            }
            .build()
            .unwrap()),
            prop::collection::btree_set(1u32..60, 0..8)
                .prop_map(|s| SamplingSet::new(s.into_iter().collect()).unwrap()),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        /// The plan's reuse flags and new-frame counts equal a brute-force
        /// simulation that remembers every step earlier requests sampled.
        #[test]
        fn plan_matches_brute_force(set in arbitrary_set(), l in 1u32..14, start in 0u64..50, phase in 0u64..20) {
            let s = Schedule::with_origin(set, l, start, start + phase);
            let mut seen: HashSet<u64> = HashSet::new();
            for (t, steps) in simulate(&s, start + phase + 400) {
                let plan = s.plan(t);
                let new: HashSet<u64> = steps.difference(&seen).copied().collect();
                prop_assert_eq!(plan.new_frames(), new.len(), "t = {}", t);
                for sample in &plan.samples {
                    prop_assert_eq!(sample.reused, seen.contains(&sample.step), "t = {}, k = {}", t, sample.offset);
                }
                // Steady state: the closed form.
                if t >= s.origin() + s.set().max_offset() as u64 + l as u64 {
                    prop_assert_eq!(new.len(), s.new_frames_per_request());
                    let prev: HashSet<u64> = s.set().with_zero().iter().map(|&k| t - l as u64 - k as u64).collect();
                    prop_assert_eq!(steps.intersection(&prev).count(), s.reused_from_previous());
                }
                seen.extend(steps);
            }
        }

        /// Retention never drops a frame a later aligned request samples:
        /// `last_needed` is exactly the last aligned request that samples it.
        #[test]
        fn retention_is_exact(set in arbitrary_set(), l in 1u32..14, start in 0u64..30, phase in 0u64..20) {
            let s = Schedule::with_origin(set, l, start, start + phase);
            let requests = simulate(&s, start + phase + 300);
            for tau in start..start + 200 {
                let last = requests.iter().filter(|(_, st)| st.contains(&tau)).map(|(t, _)| *t).max();
                prop_assert_eq!(s.last_needed(tau, Some(tau + 1)), last, "tau = {}", tau);
            }
        }

        /// Sparse clients (frames every `gap` steps): a frame stands for the
        /// steps until the next one, and retention still keeps it for every
        /// aligned request that resolves to it.
        #[test]
        fn retention_with_gaps(set in arbitrary_set(), l in 1u32..8, gap in 1u64..7) {
            let s = Schedule::new(set, l, 0);
            let frames: Vec<u64> = (0..60).map(|i| i * gap).collect();
            let resolve = |x: u64| *frames.iter().rev().find(|&&f| f <= x).unwrap_or(&frames[0]);
            for (i, &f) in frames.iter().enumerate().take(frames.len() - 1) {
                let mut last = None;
                let mut t = s.origin();
                while t < 60 * gap + 200 {
                    if s.set().with_zero().iter().any(|&k| resolve(t.saturating_sub(k as u64)) == f) {
                        last = Some(t);
                    }
                    t += l as u64;
                }
                prop_assert_eq!(s.last_needed(f, Some(frames[i + 1])), last, "frame {}", f);
            }
        }
    }
}
