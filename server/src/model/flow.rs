//! Flow-matching helpers: the sinusoidal time embedding, the Euler time
//! grid, seeded Gaussian noise and the training-time draw of t.

use rand::{Rng, SeedableRng};

/// pi0's sinusoidal embedding of the flow time `t`, as LeRobot's
/// `create_sinusoidal_pos_embedding` computes it:
/// `width/2` sines then `width/2` cosines of `t · 2π / period_i`, with
/// periods log-spaced from `min_period` to `max_period`. Computed in f64 as
/// LeRobot does (the arguments reach ~1600 rad; f32 would lose ~1e-4).
pub fn time_embedding(t: f32, width: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = width / 2;
    let mut out = vec![0f32; width];
    for i in 0..half {
        let fraction = if half > 1 {
            i as f64 / (half - 1) as f64
        } else {
            0.0
        };
        let period = min_period * (max_period / min_period).powf(fraction);
        let scaling = 1.0 / period * 2.0 * std::f64::consts::PI;
        let arg = scaling * t as f64;
        out[i] = arg.sin() as f32;
        out[half + i] = arg.cos() as f32;
    }
    out
}

/// The Euler grid: `t_k = 1 + k·dt` with `dt = −1/steps`, in f64 as
/// LeRobot's loop computes it (1.0, 0.9, …, 1/steps). t = 1 is noise,
/// t = 0 data.
pub fn euler_grid(steps: usize) -> Vec<f64> {
    let dt = -1.0 / steps as f64;
    (0..steps).map(|k| 1.0 + k as f64 * dt).collect()
}

/// [`euler_grid`] stored as f32, the time the network is given.
pub fn euler_times(steps: usize) -> Vec<f32> {
    euler_grid(steps).into_iter().map(|t| t as f32).collect()
}

/// The Euler step size as the f32 LeRobot multiplies with.
pub fn euler_dt(steps: usize) -> f32 {
    (-1.0 / steps as f64) as f32
}

/// Standard-normal noise from a seed (candle's CPU RNG cannot be seeded).
/// Box–Muller over a ChaCha stream: the same seed gives the same noise on
/// every machine.
pub fn gaussian(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        // u1 in (0, 1]: ln(u1) is finite.
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = 2.0 * std::f64::consts::PI * u2;
        out.push((r * theta.cos()) as f32);
        out.push((r * theta.sin()) as f32);
    }
    out.truncate(n);
    out
}

/// A seed for one request: the session's seed mixed with the step, so a
/// session replays identically and different steps get different noise.
pub fn request_seed(session_seed: u64, step: u64) -> u64 {
    // SplitMix64 finaliser over the pair.
    let mut z = session_seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Training-time flow time `t ~ Beta(α, β)·scale + offset` (pi0: Beta(1.5, 1),
/// 0.999, 0.001), drawn with Jöhnk-free inverse sampling for β = 1:
/// `Beta(α, 1)` has CDF `x^α`, so `x = u^(1/α)`.
pub fn sample_time(rng: &mut impl Rng, alpha: f64, scale: f64, offset: f64) -> f32 {
    let u: f64 = rng.random::<f64>();
    (u.powf(1.0 / alpha) * scale + offset) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_embedding_layout() {
        let e = time_embedding(0.0, 8, 4e-3, 4.0);
        assert_eq!(&e[..4], &[0.0; 4], "sines of 0");
        assert_eq!(&e[4..], &[1.0; 4], "cosines of 0");
        // The first period is min_period: arg = t·2π/0.004.
        let t = 0.3f32;
        let e = time_embedding(t, 8, 4e-3, 4.0);
        assert!((e[0] as f64 - (t as f64 * 2.0 * std::f64::consts::PI / 4e-3).sin()).abs() < 1e-7);
        // The last period is max_period.
        assert!((e[3] as f64 - (t as f64 * 2.0 * std::f64::consts::PI / 4.0).sin()).abs() < 1e-7);
    }

    #[test]
    fn euler_grid() {
        let t = euler_times(10);
        assert_eq!(t.len(), 10);
        assert_eq!(t[0], 1.0);
        assert_eq!(t[9], 0.1f64 as f32);
        assert_eq!(euler_dt(10), -0.1f32);
    }

    #[test]
    fn noise_is_seeded_and_standard() {
        assert_eq!(gaussian(7, 5), gaussian(7, 5));
        assert_ne!(gaussian(7, 5), gaussian(8, 5));
        let n = gaussian(1, 100_000);
        let mean = n.iter().map(|&x| x as f64).sum::<f64>() / n.len() as f64;
        let var = n.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n.len() as f64;
        assert!(
            mean.abs() < 0.02 && (var - 1.0).abs() < 0.02,
            "mean {mean} var {var}"
        );
        assert_ne!(request_seed(1, 2), request_seed(1, 3));
    }
}
