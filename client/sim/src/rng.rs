//! A tiny seeded PRNG (SplitMix64).
//!
//! The simulators use their own generator instead of `rand::StdRng` because
//! recorded datasets store episode seeds: a seed must replay the same episode
//! after a `rand` upgrade (whose `StdRng` algorithm is explicitly not stable).

/// SplitMix64: a statistically decent, fast 64-bit generator.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimRng {
    state: u64,
}

/// The SplitMix64 finaliser: a bijective bit mixer.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SimRng {
    /// A generator whose stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// An independent stream for one purpose (layout, cue, noise, ...) of one
    /// seed, so that drawing more numbers for one purpose never shifts another.
    pub fn derive(seed: u64, stream: u64) -> Self {
        Self::new(mix(seed ^ mix(stream.wrapping_add(0x9E37_79B9_7F4A_7C15))))
    }

    /// The next 64 uniformly distributed bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.state)
    }

    /// Uniform in [0, 1), from the top 24 bits (exactly representable in f32).
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in 0..n (n ≥ 1). The modulo bias is < 2^-60 for small n.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Standard normal (Box–Muller; one of the pair is discarded for
    /// simplicity, which keeps the stream stateless between calls).
    pub fn normal(&mut self) -> f32 {
        // 1 - unit() is in (0, 1], so the log is finite.
        let u1 = 1.0 - self.unit() as f64;
        let u2 = self.unit() as f64;
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_streams_differ() {
        let draw = |seed| {
            let mut r = SimRng::new(seed);
            [r.next_u64(), r.next_u64(), r.next_u64()]
        };
        assert_eq!(draw(7), draw(7));
        assert_ne!(draw(7), draw(8));
        assert_ne!(
            SimRng::derive(7, 1).next_u64(),
            SimRng::derive(7, 2).next_u64()
        );
    }

    #[test]
    fn known_first_value_is_stable() {
        // SplitMix64's reference output for seed 0; a change here would
        // silently change every recorded dataset's episodes.
        assert_eq!(SimRng::new(0).next_u64(), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn unit_range_and_normal_moments() {
        let mut r = SimRng::new(3);
        let n = 20_000;
        let xs: Vec<f32> = (0..n).map(|_| r.unit()).collect();
        assert!(xs.iter().all(|&x| (0.0..1.0).contains(&x)));
        let zs: Vec<f32> = (0..n).map(|_| r.normal()).collect();
        let mean = zs.iter().sum::<f32>() / n as f32;
        let var = zs.iter().map(|z| (z - mean).powi(2)).sum::<f32>() / n as f32;
        assert!(mean.abs() < 0.05, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
        assert!((0..100).all(|_| r.below(3) < 3));
    }
}
