//! The optimiser: AdamW with betas (0.9, 0.95) on plain `f32` buffers, a
//! warm-up / stable / decay learning-rate schedule, gradient clipping by
//! global norm and an exponential moving average of the weights.
//!
//! Our own AdamW rather than candle-nn's because a stopped run must continue
//! bit for bit: every moment, the step count and the EMA are plain vectors
//! here, saved and restored by [`super::state`]. Working on flat buffers
//! also spares a candle op (and an allocation) per parameter and update.

/// Learning rate at `step` (0-based): linear warm-up from `peak / warmup`
/// to `peak` over `warmup` steps, `peak` until `decay_start`, then cosine
/// decay to `floor` at `total`. `decay_start = warmup` is warm-up then
/// cosine; a later start (warmup-stable-decay) lets a run be extended:
/// raising `total` and `decay_start` together changes no step already taken.
pub fn learning_rate(
    step: usize,
    warmup: usize,
    decay_start: usize,
    total: usize,
    peak: f64,
    floor: f64,
) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let start = decay_start.max(warmup);
    if step < start {
        return peak;
    }
    let span = total.saturating_sub(start).max(1) as f64;
    let progress = ((step - start) as f64 / span).min(1.0);
    floor + 0.5 * (peak - floor) * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// Scales `grads` so their global L2 norm is at most `max_norm`; returns
/// the norm before clipping.
pub fn clip_grad_norm(grads: &mut [Vec<f32>], max_norm: f64) -> f64 {
    let total: f64 = grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&x| (x as f64) * (x as f64))
        .sum();
    let norm = total.sqrt();
    if norm > max_norm && norm.is_finite() {
        let scale = (max_norm / (norm + 1e-6)) as f32;
        for x in grads.iter_mut().flat_map(|g| g.iter_mut()) {
            *x *= scale;
        }
    }
    norm
}

/// AdamW's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamParams {
    /// Decay rate of the first-moment (mean) estimate.
    pub beta1: f64,
    /// Decay rate of the second-moment (uncentred variance) estimate.
    pub beta2: f64,
    /// Added to the denominator's square root, for stability.
    pub eps: f64,
    /// Decoupled weight decay, applied as `w ← w · (1 − lr · weight_decay)`.
    pub weight_decay: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

/// Decoupled-weight-decay Adam over a list of flat parameter buffers.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    /// The hyper-parameters.
    pub params: AdamParams,
    /// Updates taken so far (the bias corrections' exponent).
    pub t: u64,
    /// First-moment estimates, one buffer per parameter buffer.
    pub m: Vec<Vec<f32>>,
    /// Second-moment estimates, one buffer per parameter buffer.
    pub v: Vec<Vec<f32>>,
}

impl AdamW {
    /// A fresh optimiser (zero moments, `t = 0`) for buffers of the given lengths.
    pub fn new(params: AdamParams, sizes: &[usize]) -> Self {
        Self {
            params,
            t: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        }
    }

    /// One update of `theta` (same layout as `grads`) at learning rate `lr`.
    pub fn step(&mut self, theta: &mut [Vec<f32>], grads: &[Vec<f32>], lr: f64) {
        self.t += 1;
        let p = self.params;
        let (b1, b2) = (p.beta1 as f32, p.beta2 as f32);
        let c1 = 1.0 / (1.0 - p.beta1.powi(self.t as i32)) as f32;
        let c2 = 1.0 / (1.0 - p.beta2.powi(self.t as i32)) as f32;
        let decay = (1.0 - lr * p.weight_decay) as f32;
        let (lr, eps) = (lr as f32, p.eps as f32);
        for (((w, g), m), v) in theta
            .iter_mut()
            .zip(grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            for i in 0..w.len() {
                let gi = g[i];
                m[i] = b1 * m[i] + (1.0 - b1) * gi;
                v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                let (mh, vh) = (m[i] * c1, v[i] * c2);
                w[i] = w[i] * decay - lr * mh / (vh.sqrt() + eps);
            }
        }
    }
}

/// An exponential moving average of the weights with the usual warm-up of
/// its decay, `min(max, (1 + n) / (10 + n))` after `n` updates, so early
/// averages are not dominated by the random initialisation.
#[derive(Debug, Clone, PartialEq)]
pub struct Ema {
    /// Upper bound of the decay.
    pub max_decay: f64,
    /// Updates taken so far, `n`.
    pub updates: u64,
    /// The averaged weights, in the layout of the trained ones.
    pub weights: Vec<Vec<f32>>,
}

impl Ema {
    /// An average starting at `theta`, with no updates yet.
    pub fn new(max_decay: f64, theta: &[Vec<f32>]) -> Self {
        Self {
            max_decay,
            updates: 0,
            weights: theta.to_vec(),
        }
    }

    /// The decay the next update uses: `min(max_decay, (1 + n) / (10 + n))`.
    pub fn decay(&self) -> f64 {
        let n = self.updates as f64;
        ((1.0 + n) / (10.0 + n)).min(self.max_decay)
    }

    /// Folds `theta` into the average with the current decay, then counts
    /// the update.
    pub fn update(&mut self, theta: &[Vec<f32>]) {
        let d = self.decay() as f32;
        self.updates += 1;
        for (e, w) in self.weights.iter_mut().zip(theta) {
            for (a, &b) in e.iter_mut().zip(w) {
                *a = d * *a + (1.0 - d) * b;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_holds_then_decays_to_the_floor() {
        // decay_start = warmup: warm-up then cosine.
        let lr = |s| learning_rate(s, 10, 10, 110, 1e-3, 1e-5);
        assert!((lr(0) - 1e-4).abs() < 1e-12);
        assert!((lr(9) - 1e-3).abs() < 1e-12);
        assert!((lr(10) - 1e-3).abs() < 1e-12, "cosine starts at the peak");
        assert!(
            (lr(60) - (1e-5 + 0.5 * (1e-3 - 1e-5))).abs() < 1e-9,
            "half way"
        );
        assert!((lr(110) - 1e-5).abs() < 1e-12 && (lr(500) - 1e-5).abs() < 1e-12);
        for s in 10..110 {
            assert!(lr(s + 1) <= lr(s), "monotone decay at {s}");
        }
        // Warmup-stable-decay: the peak until the decay starts; extending
        // the run (later start, later end) leaves earlier steps unchanged.
        let wsd = |s| learning_rate(s, 10, 80, 110, 1e-3, 1e-5);
        let longer = |s| learning_rate(s, 10, 180, 210, 1e-3, 1e-5);
        for s in 10..80 {
            assert_eq!(wsd(s), 1e-3);
            assert_eq!(wsd(s), longer(s));
        }
        assert!((wsd(95) - (1e-5 + 0.5 * (1e-3 - 1e-5))).abs() < 1e-9);
        assert!((wsd(110) - 1e-5).abs() < 1e-12);
    }

    #[test]
    fn clipping_bounds_the_global_norm_and_keeps_direction() {
        let mut g = vec![vec![3f32, 4.0], vec![12.0]];
        let norm = clip_grad_norm(&mut g, 1.0);
        assert!((norm - 13.0).abs() < 1e-9);
        let after = (g[0][0].powi(2) + g[0][1].powi(2) + g[1][0].powi(2)).sqrt();
        assert!((after - 1.0).abs() < 1e-5, "clipped norm {after}");
        assert!(
            (g[0][0] / g[1][0] - 3.0 / 12.0).abs() < 1e-6,
            "direction kept"
        );
        let mut g = vec![vec![12f32]];
        clip_grad_norm(&mut g, 100.0);
        assert_eq!(g, vec![vec![12.0]], "below the bound nothing changes");
    }

    /// The update of the textbook formulas, in f64, for a few steps.
    #[test]
    fn adamw_follows_the_formulas() {
        let p = AdamParams {
            weight_decay: 0.1,
            ..AdamParams::default()
        };
        let mut opt = AdamW::new(p, &[2]);
        let mut w = vec![vec![1.0f32, -2.0]];
        let (mut m, mut v, mut r) = ([0f64; 2], [0f64; 2], [1.0f64, -2.0]);
        for t in 1..=5 {
            let g = [0.5 * t as f64, -0.25];
            opt.step(&mut w, &[g.iter().map(|&x| x as f32).collect()], 1e-2);
            for i in 0..2 {
                m[i] = 0.9 * m[i] + 0.1 * g[i];
                v[i] = 0.95 * v[i] + 0.05 * g[i] * g[i];
                let mh = m[i] / (1.0 - 0.9f64.powi(t));
                let vh = v[i] / (1.0 - 0.95f64.powi(t));
                r[i] = r[i] * (1.0 - 1e-2 * 0.1) - 1e-2 * mh / (vh.sqrt() + 1e-8);
            }
        }
        for i in 0..2 {
            assert!(
                (w[0][i] as f64 - r[i]).abs() < 1e-5,
                "{} vs {}",
                w[0][i],
                r[i]
            );
        }
        assert_eq!(opt.t, 5);
    }

    #[test]
    fn ema_warms_up_its_decay_and_averages() {
        let mut e = Ema::new(0.999, &[vec![0.0f32]]);
        assert!((e.decay() - 0.1).abs() < 1e-12, "first decay (1+0)/(10+0)");
        e.update(&[vec![1.0]]);
        assert!((e.weights[0][0] - 0.9).abs() < 1e-6);
        for _ in 0..100_000 {
            e.update(&[vec![1.0]]);
        }
        assert!((e.decay() - 0.999).abs() < 1e-12, "capped");
        assert!((e.weights[0][0] - 1.0).abs() < 1e-4);
    }
}
