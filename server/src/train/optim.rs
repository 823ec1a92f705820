//! The optimiser recipe of the paper (scaled down): AdamW with betas
//! (0.9, 0.95), linear warm-up then cosine decay, and gradient clipping by
//! global norm.

use candle_core::backprop::GradStore;
use candle_core::{Result, Var};

/// Learning rate at `step` (0-based): linear warm-up from `peak / warmup`
/// to `peak` over `warmup` steps, then cosine decay to `floor` at `total`.
pub fn learning_rate(step: usize, warmup: usize, total: usize, peak: f64, floor: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    floor + 0.5 * (peak - floor) * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// Scales the gradients so their global L2 norm is at most `max_norm`;
/// returns the norm before clipping.
pub fn clip_grad_norm(vars: &[Var], grads: &mut GradStore, max_norm: f64) -> Result<f64> {
    let mut total = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = total.sqrt();
    if norm > max_norm && norm.is_finite() {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        let lr = |s| learning_rate(s, 10, 110, 1e-3, 1e-5);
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
    }

    #[test]
    fn clipping_bounds_the_global_norm_and_keeps_direction() {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[3f32], &dev).unwrap()).unwrap();
        // loss = 3·a0 + 4·a1 + 12·b0: gradient (3, 4, 12), norm 13.
        let loss = (a
            .as_tensor()
            .mul(&Tensor::new(&[3f32, 4.0], &dev).unwrap())
            .unwrap()
            .sum_all()
            .unwrap()
            + (b.as_tensor() * 12.0).unwrap().sum_all().unwrap())
        .unwrap();
        let mut grads = loss.backward().unwrap();
        let vars = [a.clone(), b.clone()];
        let norm = clip_grad_norm(&vars, &mut grads, 1.0).unwrap();
        assert!((norm - 13.0).abs() < 1e-5);
        let ga: Vec<f32> = grads.get(a.as_tensor()).unwrap().to_vec1().unwrap();
        let gb: Vec<f32> = grads.get(b.as_tensor()).unwrap().to_vec1().unwrap();
        let after = (ga[0].powi(2) + ga[1].powi(2) + gb[0].powi(2)).sqrt();
        assert!((after - 1.0).abs() < 1e-4, "clipped norm {after}");
        assert!((ga[0] / gb[0] - 3.0 / 12.0).abs() < 1e-5, "direction kept");
        // Below the bound nothing changes.
        let mut grads = loss.backward().unwrap();
        clip_grad_norm(&vars, &mut grads, 100.0).unwrap();
        let gb: Vec<f32> = grads.get(b.as_tensor()).unwrap().to_vec1().unwrap();
        assert_eq!(gb, vec![12.0]);
    }
}
