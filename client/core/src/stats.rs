//! Latency percentiles, as the simulator runner and the Piper bridge report
//! them.

use serde::Serialize;

/// Nearest-rank percentiles of a sample; all zero when it is empty. Each
/// value is one of the samples, in their unit (ms, s, steps, …).
#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    /// The 50th percentile (the median).
    pub p50: f64,
    /// The 90th percentile.
    pub p90: f64,
    /// The 99th percentile.
    pub p99: f64,
    /// The largest sample.
    pub max: f64,
}

impl Percentiles {
    /// The percentiles of `samples`, taken in any order.
    pub fn of(samples: &[f64]) -> Self {
        let mut s = samples.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| {
            if s.is_empty() {
                0.0
            } else {
                s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1]
            }
        };
        Self {
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            max: s.last().copied().unwrap_or(0.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles() {
        let p = Percentiles::of(&[3.0, 1.0, 2.0, 4.0]);
        assert_eq!((p.p50, p.p99, p.max), (2.0, 4.0, 4.0));
    }
}
