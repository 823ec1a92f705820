//! Logarithmic hindsight sampling: which past steps the model sees.
//!
//! A sampling set `K = {k_1 < … < k_N}` holds positive offsets into the past;
//! `K' = {0} ∪ K` adds the current step. The schemes are the paper's method
//! (`fibonacci`, `logarithmic`) and its baselines (`long_short`, `dense`,
//! `none`).

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The largest offset any scheme may produce: a bound on history memory.
pub const MAX_OFFSET: u32 = 100_000;
/// The most offsets a sampling set may hold.
pub const MAX_OFFSETS: usize = 64;

/// A scheme and its parameters, as written in configs and on the CLI.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "scheme", rename_all = "snake_case", deny_unknown_fields)]
pub enum SamplingScheme {
    /// The distinct Fibonacci numbers 1, 2, 3, 5, 8, 13, …
    Fibonacci {
        /// Number of offsets, N.
        n: usize,
    },
    /// `k_i = floor(q_min · r^i)`, i = 1, 2, …, duplicates dropped, until `n`
    /// distinct offsets. The sparse constraint is enforced unless
    /// `allow_violation` is set.
    Logarithmic {
        /// Smallest scale: `k_1 = floor(q_min · r)`.
        q_min: f64,
        /// Growth ratio between successive offsets (> 1).
        r: f64,
        /// Number of distinct offsets, N.
        n: usize,
        /// Accept a set that breaks the sparse constraint.
        #[serde(default)]
        allow_violation: bool,
    },
    /// `1..=short`, then `short + stride·j` for j = 1..=long.
    LongShort {
        /// Length of the dense recent window, in steps.
        short: u32,
        /// Spacing of the long-range offsets, in steps.
        stride: u32,
        /// Number of long-range offsets.
        long: u32,
    },
    /// `1..=window`: a continuous window (TraceVLA / HiF-VLA style).
    Dense {
        /// Window length, in steps.
        window: u32,
    },
    /// No history: plain pi0.
    None,
}

impl SamplingScheme {
    /// The scheme's name as used in configs, the CLI and `PolicyInfo`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Fibonacci { .. } => "fibonacci",
            Self::Logarithmic { .. } => "logarithmic",
            Self::LongShort { .. } => "long_short",
            Self::Dense { .. } => "dense",
            Self::None => "none",
        }
    }

    /// Builds the sampling set, validating parameters and the sparse
    /// constraint where the scheme promises it.
    pub fn build(&self) -> Result<SamplingSet, SamplingError> {
        let offsets = match *self {
            Self::Fibonacci { n } => fibonacci(n)?,
            Self::Logarithmic {
                q_min,
                r,
                n,
                allow_violation,
            } => {
                let offsets = logarithmic(q_min, r, n)?;
                if !allow_violation {
                    check_sparse_constraint(&offsets)?;
                }
                offsets
            }
            Self::LongShort {
                short,
                stride,
                long,
            } => long_short(short, stride, long)?,
            Self::Dense { window } => dense(window)?,
            Self::None => Vec::new(),
        };
        SamplingSet::new(offsets)
    }
}

/// Why a sampling configuration was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SamplingError {
    /// A scheme parameter is out of range.
    #[error("sampling parameter {name} = {value} is out of range: {why}")]
    BadParameter {
        /// The parameter's name.
        name: &'static str,
        /// The value given.
        value: String,
        /// The range it must be in.
        why: &'static str,
    },
    /// An offset breaks the sparse constraint `k_i >= k_{i-1} + k_{i-2}`.
    #[error(
        "sparse constraint violated at i = {index}: k_{index} = {k} < k_{prev1_index} + k_{prev2_index} = {prev1} + {prev2} \
         (set allow_violation to use this set anyway)",
        prev1_index = .index - 1,
        prev2_index = .index - 2
    )]
    SparseConstraint {
        /// The 1-based index i of the offending offset k_i (k_0 = 0).
        index: usize,
        /// The offending offset k_i, in steps.
        k: u32,
        /// k_{i-1}, in steps.
        prev1: u32,
        /// k_{i-2}, in steps.
        prev2: u32,
    },
    /// The offsets (given) are not strictly increasing and positive.
    #[error("sampling offsets must be strictly increasing and positive, got {0:?}")]
    NotIncreasing(Vec<u32>),
    /// The set has more offsets (given) than the maximum.
    #[error("sampling set has {0} offsets, more than the maximum {MAX_OFFSETS}")]
    TooMany(usize),
}

fn bad(name: &'static str, value: impl ToString, why: &'static str) -> SamplingError {
    SamplingError::BadParameter {
        name,
        value: value.to_string(),
        why,
    }
}

fn check_count(n: usize) -> Result<(), SamplingError> {
    if n > MAX_OFFSETS {
        return Err(bad("n", n, "at most 64 offsets"));
    }
    Ok(())
}

fn fibonacci(n: usize) -> Result<Vec<u32>, SamplingError> {
    check_count(n)?;
    // Distinct Fibonacci numbers: 1, 2, 3, 5, … (the duplicate 1 dropped).
    let (mut a, mut b) = (1u64, 2u64);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        if a > MAX_OFFSET as u64 {
            return Err(bad("n", n, "Fibonacci offsets beyond 100000 steps"));
        }
        out.push(a as u32);
        (a, b) = (b, a + b);
    }
    Ok(out)
}

fn logarithmic(q_min: f64, r: f64, n: usize) -> Result<Vec<u32>, SamplingError> {
    check_count(n)?;
    if !(q_min.is_finite() && q_min > 0.0) {
        return Err(bad("q_min", q_min, "must be a positive number"));
    }
    if !(r.is_finite() && r > 1.0) {
        return Err(bad("r", r, "the growth rate must be > 1"));
    }
    let mut out: Vec<u32> = Vec::with_capacity(n);
    let mut i = 1i32;
    while out.len() < n {
        let k = (q_min * r.powi(i)).floor();
        if k > MAX_OFFSET as f64 {
            return Err(bad("n", n, "logarithmic offsets beyond 100000 steps"));
        }
        let k = k as u32;
        if k > 0 && out.last().is_none_or(|&last| k > last) {
            out.push(k);
        }
        i += 1;
    }
    Ok(out)
}

fn long_short(short: u32, stride: u32, long: u32) -> Result<Vec<u32>, SamplingError> {
    if stride == 0 && long > 0 {
        return Err(bad("stride", stride, "must be positive"));
    }
    let count = short as usize + long as usize;
    check_count(count)?;
    let max = short as u64 + stride as u64 * long as u64;
    if max > MAX_OFFSET as u64 {
        return Err(bad("long", long, "offsets beyond 100000 steps"));
    }
    let mut out: Vec<u32> = (1..=short).collect();
    out.extend((1..=long).map(|j| short + stride * j));
    Ok(out)
}

fn dense(window: u32) -> Result<Vec<u32>, SamplingError> {
    check_count(window as usize)?;
    Ok((1..=window).collect())
}

/// Checks `k_i >= k_{i-1} + k_{i-2}` for i >= 2 with `k_0 = 0` (the paper's
/// Eq. 6 / Definition "sparse sampling constraint"), naming the first
/// offending index.
pub fn check_sparse_constraint(offsets: &[u32]) -> Result<(), SamplingError> {
    // with_zero[i] = k_i, with k_0 = 0.
    let with_zero: Vec<u32> = std::iter::once(0).chain(offsets.iter().copied()).collect();
    for i in 2..with_zero.len() {
        let (k, prev1, prev2) = (with_zero[i], with_zero[i - 1], with_zero[i - 2]);
        if (k as u64) < prev1 as u64 + prev2 as u64 {
            return Err(SamplingError::SparseConstraint {
                index: i,
                k,
                prev1,
                prev2,
            });
        }
    }
    Ok(())
}

/// A validated sampling set K (ascending positive offsets).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SamplingSet {
    /// K' = {0} ∪ K, ascending; `with_zero[0] == 0`.
    with_zero: Vec<u32>,
}

impl SamplingSet {
    /// Validates that the offsets are positive and strictly increasing.
    pub fn new(offsets: Vec<u32>) -> Result<Self, SamplingError> {
        if offsets.len() > MAX_OFFSETS {
            return Err(SamplingError::TooMany(offsets.len()));
        }
        let increasing = offsets.windows(2).all(|w| w[0] < w[1]);
        if !increasing || offsets.first() == Some(&0) || offsets.last() > Some(&MAX_OFFSET) {
            return Err(SamplingError::NotIncreasing(offsets));
        }
        let mut with_zero = Vec::with_capacity(offsets.len() + 1);
        with_zero.push(0);
        with_zero.extend(offsets);
        Ok(Self { with_zero })
    }

    /// The empty set (plain pi0).
    pub fn none() -> Self {
        Self { with_zero: vec![0] }
    }

    /// K, without the 0.
    pub fn offsets(&self) -> &[u32] {
        &self.with_zero[1..]
    }

    /// K' = {0} ∪ K, ascending.
    pub fn with_zero(&self) -> &[u32] {
        &self.with_zero
    }

    /// N = |K|.
    pub fn len(&self) -> usize {
        self.with_zero.len() - 1
    }

    /// Whether the set has no offsets (no history).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The oldest offset (0 for the empty set): how far back history reaches.
    pub fn max_offset(&self) -> u32 {
        *self.with_zero.last().unwrap_or(&0)
    }

    /// Whether the set meets the sparse constraint.
    pub fn sparse_constraint_ok(&self) -> bool {
        check_sparse_constraint(self.offsets()).is_ok()
    }

    /// The coincidence count `H(Δ) = |{(j, i) : j > i, x_j − x_i = Δ}|` over K'.
    pub fn coincidence(&self, delta: u32) -> usize {
        coincidence(&self.with_zero, delta)
    }

    /// `max H(Δ)` over Δ ∈ K (0 for the empty set).
    pub fn max_coincidence(&self) -> usize {
        self.offsets()
            .iter()
            .map(|&d| self.coincidence(d))
            .max()
            .unwrap_or(0)
    }
}

/// `H(Δ)` over an ascending sequence (the paper's Definition "coincidence
/// count"). Two pointers: O(len) per Δ.
pub fn coincidence(ascending: &[u32], delta: u32) -> usize {
    if delta == 0 {
        return 0;
    }
    let (mut i, mut j, mut count) = (0usize, 0usize, 0usize);
    while j < ascending.len() {
        let diff = ascending[j] as u64 - ascending[i] as u64;
        match diff.cmp(&(delta as u64)) {
            std::cmp::Ordering::Less => j += 1,
            std::cmp::Ordering::Greater => i += 1,
            std::cmp::Ordering::Equal => {
                count += 1;
                j += 1;
            }
        }
        if i >= j && j < ascending.len() {
            j = i + 1;
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn h_brute(xs: &[u32], d: u32) -> usize {
        let mut c = 0;
        for j in 0..xs.len() {
            for i in 0..j {
                if xs[j] - xs[i] == d {
                    c += 1;
                }
            }
        }
        c
    }

    #[test]
    fn fibonacci_offsets_are_the_distinct_fibonacci_numbers() {
        let set = SamplingScheme::Fibonacci { n: 8 }.build().unwrap();
        assert_eq!(set.offsets(), &[1, 2, 3, 5, 8, 13, 21, 34]);
        assert!(set.sparse_constraint_ok());
        assert_eq!(set.max_coincidence(), 3);
        assert_eq!(set.coincidence(34), 1);
        assert_eq!(set.coincidence(21), 2);
    }

    #[test]
    fn logarithmic_names_the_offending_index() {
        // floor(1.5^i) = 1, 2, 3, 5, 7: 7 < 5 + 3 at i = 5.
        let err = SamplingScheme::Logarithmic {
            q_min: 1.0,
            r: 1.5,
            n: 8,
            allow_violation: false,
        }
        .build()
        .unwrap_err();
        assert_eq!(
            err,
            SamplingError::SparseConstraint {
                index: 5,
                k: 7,
                prev1: 5,
                prev2: 3
            }
        );
        assert!(err.to_string().contains("i = 5"), "{err}");
    }

    #[test]
    fn logarithmic_allowed_violation_and_dedup() {
        let set = SamplingScheme::Logarithmic {
            q_min: 1.0,
            r: 1.2,
            n: 5,
            allow_violation: true,
        }
        .build()
        .unwrap();
        // 1.2, 1.44, 1.728, 2.07, 2.49, 2.98, 3.58, 4.29, 5.16 → 1, 2, 3, 4, 5.
        assert_eq!(set.offsets(), &[1, 2, 3, 4, 5]);
        assert!(!set.sparse_constraint_ok());
    }

    #[test]
    fn logarithmic_with_fast_growth_meets_the_constraint() {
        let set = SamplingScheme::Logarithmic {
            q_min: 1.0,
            r: 2.0,
            n: 6,
            allow_violation: false,
        }
        .build()
        .unwrap();
        assert_eq!(set.offsets(), &[2, 4, 8, 16, 32, 64]);
    }

    #[test]
    fn long_short_and_dense_and_none() {
        let ls = SamplingScheme::LongShort {
            short: 3,
            stride: 5,
            long: 2,
        }
        .build()
        .unwrap();
        assert_eq!(ls.offsets(), &[1, 2, 3, 8, 13]);
        let d = SamplingScheme::Dense { window: 4 }.build().unwrap();
        assert_eq!(d.offsets(), &[1, 2, 3, 4]);
        let none = SamplingScheme::None.build().unwrap();
        assert!(none.is_empty());
        assert_eq!(none.with_zero(), &[0]);
        assert_eq!(none.max_coincidence(), 0);
    }

    #[test]
    fn bad_parameters_are_named() {
        let e = SamplingScheme::Logarithmic {
            q_min: 1.0,
            r: 0.9,
            n: 3,
            allow_violation: false,
        }
        .build()
        .unwrap_err();
        assert!(e.to_string().contains("r = 0.9"), "{e}");
        let e = SamplingScheme::Fibonacci { n: 1000 }.build().unwrap_err();
        assert!(e.to_string().contains("n = 1000"), "{e}");
        assert!(SamplingSet::new(vec![3, 2]).is_err());
        assert!(SamplingSet::new(vec![0, 2]).is_err());
    }

    #[test]
    fn config_round_trips_through_toml() {
        let s: SamplingScheme = toml::from_str("scheme = \"fibonacci\"\nn = 8\n").unwrap();
        assert_eq!(s, SamplingScheme::Fibonacci { n: 8 });
        let s: SamplingScheme = toml::from_str("scheme = \"none\"").unwrap();
        assert_eq!(s, SamplingScheme::None);
    }

    /// Sequences meeting the sparse constraint: k_0 = 0, each next term at
    /// least the sum of the previous two (and > the previous), plus slack that
    /// is often zero so the Fibonacci boundary is hit.
    fn sparse_sequence() -> impl Strategy<Value = Vec<u32>> {
        prop::collection::vec(
            prop_oneof![3 => Just(0u32), 1 => 0u32..3, 1 => 0u32..40],
            1..12,
        )
        .prop_map(|slack| {
            let mut xs = vec![0u32];
            for s in slack {
                let n = xs.len();
                let floor = xs[n - 1] + if n >= 2 { xs[n - 2] } else { 0 };
                xs.push(floor.max(xs[n - 1] + 1) + s);
            }
            xs
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn coincidence_matches_brute_force(xs in prop::collection::btree_set(0u32..200, 1..15), d in 1u32..200) {
            let xs: Vec<u32> = xs.into_iter().collect();
            prop_assert_eq!(coincidence(&xs, d), h_brute(&xs, d));
        }

        /// The paper's proposition: H(Δ) ≤ 3 for every sequence meeting the
        /// sparse constraint, with equality only at the Fibonacci boundary
        /// (some x_i = x_{i-1} + x_{i-2}) and Δ ∈ S.
        #[test]
        fn coincidence_is_at_most_three_under_the_sparse_constraint(xs in sparse_sequence()) {
            prop_assert!(check_sparse_constraint(&xs[1..]).is_ok());
            let tight = (2..xs.len()).any(|i| xs[i] == xs[i - 1] + xs[i - 2]);
            for d in 1..=*xs.last().unwrap() {
                let h = coincidence(&xs, d);
                prop_assert!(h <= 3, "H({}) = {} for {:?}", d, h, xs);
                if h == 3 {
                    prop_assert!(tight && xs.contains(&d), "H({}) = 3 off the boundary for {:?}", d, xs);
                }
            }
        }
    }

    /// The bound is tight: Fibonacci sets reach 3, and the constraint matters
    /// (a dense window exceeds it).
    #[test]
    fn bound_is_reached_and_needs_the_constraint() {
        let fib = SamplingScheme::Fibonacci { n: 10 }.build().unwrap();
        assert_eq!(fib.max_coincidence(), 3);
        let dense = SamplingScheme::Dense { window: 10 }.build().unwrap();
        assert_eq!(dense.coincidence(1), 10);
    }
}
