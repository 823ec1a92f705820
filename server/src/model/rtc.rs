//! Real-time chunking (RTC): while a new chunk is denoised, the actions of
//! the previous chunk that will still run (or are already committed) steer
//! it, so the two chunks join without a jump. This is the guided variant
//! LeRobot 0.6.1 ships (`RTCProcessor.denoise_step`), reproduced to its
//! conventions so the same leftover gives the same chunk:
//!
//! - flow time runs from 1 (noise) to 0 (actions), `v = noise − action`;
//! - the one-step estimate of the clean chunk is `x̂ = x_t − t·v`;
//! - the correction is `(leftover − x̂) · w`, with no backward pass through
//!   the network (LeRobot treats `v` as constant, so the Jacobian of `x̂`
//!   with respect to `x_t` is the identity), and the velocity becomes
//!   `v − g(t)·correction`, `g` the ΠGDM weight clipped at
//!   `max_guidance_weight`;
//! - `w` is the soft prefix mask over the chunk: 1 for the first
//!   `inference_delay` steps, falling to 0 at `execution_horizon` (which is
//!   where the mask *ends*, not how many steps run), by `schedule`;
//! - the leftover lives in the normalised model space, right-padded with
//!   zeros to the chunk and to the padded action width (so padded
//!   dimensions are pulled towards 0, as in LeRobot).
//!
//! The module knows nothing of a particular backbone: a sampler calls
//! [`Guidance::steer`] on each Euler step's velocity.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// How the prefix mask falls from 1 to 0 between the inference delay and
/// the execution horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PrefixSchedule {
    /// 1 for the delayed steps, then 0: hard inpainting of what is committed.
    Zeros,
    /// 1 up to the horizon, then 0.
    Ones,
    /// Linear from 1 to 0 between delay and horizon (LeRobot's default).
    Linear,
    /// The linear ramp times `expm1(ramp)/(e − 1)`: a faster fall.
    Exp,
}

/// The knobs of the guidance, LeRobot's `RTCConfig` defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RtcParams {
    /// How the soft mask falls from 1 to 0.
    pub schedule: PrefixSchedule,
    /// β: the clip of the guidance weight (large early in denoising).
    pub max_guidance_weight: f32,
    /// Where the soft mask ends, in chunk steps (capped at the leftover's
    /// length).
    pub execution_horizon: usize,
}

impl Default for RtcParams {
    fn default() -> Self {
        Self {
            schedule: PrefixSchedule::Linear,
            max_guidance_weight: 10.0,
            execution_horizon: 10,
        }
    }
}

impl RtcParams {
    /// Checks that `max_guidance_weight` is finite and positive.
    pub fn validate(&self) -> Result<(), RtcError> {
        if !(self.max_guidance_weight.is_finite() && self.max_guidance_weight > 0.0) {
            return Err(RtcError::GuidanceWeight(self.max_guidance_weight));
        }
        Ok(())
    }
}

/// Why RTC guidance cannot be built: bad parameters, or a leftover that
/// does not fit the chunk.
#[derive(Debug, Error)]
pub enum RtcError {
    /// `max_guidance_weight` is not finite and positive (the value given).
    #[error("rtc max_guidance_weight must be finite and > 0, got {0}")]
    GuidanceWeight(f32),
    /// `actions` does not hold `steps × dims` values.
    #[error("rtc leftover has {got} values, expected {steps} steps × {dims} dims")]
    LeftoverShape {
        /// Values given.
        got: usize,
        /// Steps the leftover claims.
        steps: usize,
        /// Dims per step the leftover claims.
        dims: usize,
    },
    /// The leftover has more steps than the chunk being sampled.
    #[error("rtc leftover has {steps} steps, more than the chunk's {chunk}")]
    LeftoverTooLong {
        /// Steps of the leftover.
        steps: usize,
        /// Steps of the chunk.
        chunk: usize,
    },
    /// The leftover is wider than the model's padded action width.
    #[error("rtc leftover has {dims} action dims, more than the model's {max}")]
    LeftoverTooWide {
        /// Dims per step of the leftover.
        dims: usize,
        /// The model's padded action width.
        max: usize,
    },
    /// A leftover value is NaN or infinite (its index in `actions`).
    #[error("rtc leftover is not finite at value {0}")]
    LeftoverNotFinite(usize),
    /// A tensor operation failed while building the guidance.
    #[error("building the rtc guidance: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// One row's request for guidance: what is left of its previous chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Leftover {
    /// Row-major `[steps, dims]`, normalised model space; step 0 is the
    /// action due at this request's step.
    pub actions: Vec<f32>,
    /// Steps of the leftover (at most the chunk).
    pub steps: usize,
    /// Action dims per step (at most the model's padded action width).
    pub dims: usize,
    /// Steps that run before this chunk can arrive (d).
    pub inference_delay: usize,
    /// How the leftover steers the new chunk.
    pub params: RtcParams,
}

impl Leftover {
    fn validate(&self, chunk: usize, max_dims: usize) -> Result<(), RtcError> {
        self.params.validate()?;
        if self.actions.len() != self.steps * self.dims {
            return Err(RtcError::LeftoverShape {
                got: self.actions.len(),
                steps: self.steps,
                dims: self.dims,
            });
        }
        if self.steps > chunk {
            return Err(RtcError::LeftoverTooLong {
                steps: self.steps,
                chunk,
            });
        }
        if self.dims > max_dims {
            return Err(RtcError::LeftoverTooWide {
                dims: self.dims,
                max: max_dims,
            });
        }
        if let Some(i) = self.actions.iter().position(|a| !a.is_finite()) {
            return Err(RtcError::LeftoverNotFinite(i));
        }
        Ok(())
    }

    /// The mask over `chunk` steps, LeRobot's `get_prefix_weights(d, E, H)`
    /// with E capped at the leftover's length.
    pub fn weights(&self, chunk: usize) -> Vec<f32> {
        let end = self.params.execution_horizon.min(self.steps);
        prefix_weights(self.params.schedule, self.inference_delay, end, chunk)
    }
}

/// `get_prefix_weights(start, end, total)`, in f32 as torch computes it.
pub fn prefix_weights(
    schedule: PrefixSchedule,
    start: usize,
    end: usize,
    total: usize,
) -> Vec<f32> {
    let start = start.min(end);
    let mut w = vec![0f32; total];
    match schedule {
        PrefixSchedule::Zeros => w[..start.min(total)].fill(1.0),
        PrefixSchedule::Ones => w[..end.min(total)].fill(1.0),
        PrefixSchedule::Linear | PrefixSchedule::Exp => {
            // Leading ones, the ramp strictly between 1 and 0, trailing zeros
            // (the ramp is empty when end <= start).
            let ones = start.min(total);
            w[..ones].fill(1.0);
            let ramp = total.min(end).saturating_sub(start);
            if end > start && ramp > 0 {
                let inner = linspace_inner(ramp);
                for (k, v) in inner.into_iter().enumerate() {
                    w[ones + k] = match schedule {
                        // (e − 1) rounded once to f32, as torch divides by it.
                        PrefixSchedule::Exp => {
                            v * (v.exp_m1() / (std::f64::consts::E - 1.0) as f32)
                        }
                        _ => v,
                    };
                }
            }
        }
    }
    w
}

/// `torch.linspace(1, 0, n + 2)[1:-1]` in f32: torch fills the first half
/// from the start and the second half back from the end.
fn linspace_inner(n: usize) -> Vec<f32> {
    let steps = n + 2;
    let step = (0f32 - 1f32) / (steps - 1) as f32;
    let halfway = steps / 2;
    (1..=n)
        .map(|i| {
            if i < halfway {
                1.0 + step * i as f32
            } else {
                0.0 - step * (steps - i - 1) as f32
            }
        })
        .collect()
}

/// The ΠGDM guidance weight at flow time `t` (1 = noise), clipped at
/// `max`, in f32 as LeRobot computes it (τ = 1 − t; at τ = 0 the weight
/// is infinite and becomes `max`).
pub fn guidance_weight(t: f64, max: f32) -> f32 {
    let tau = (1.0 - t) as f32;
    let sq = (1.0 - tau) * (1.0 - tau);
    let inv_r2 = (sq + tau * tau) / sq;
    let mut c = (1.0 - tau) / tau;
    if c == f32::INFINITY {
        c = max;
    }
    let mut g = c * inv_r2;
    if g == f32::INFINITY {
        g = max;
    }
    if g.is_nan() {
        // torch's nan_to_num maps NaN to 0.
        g = 0.0;
    }
    g.min(max)
}

/// A batch's guidance, laid out once before the Euler loop.
#[derive(Debug)]
pub struct Guidance {
    /// `[B, chunk, width]`: each row's padded leftover (0 for rows without).
    target: Tensor,
    /// `[B, chunk, 1]`: each row's mask (0 for rows without).
    weights: Tensor,
    /// Per row; rows without a leftover have β = 0, so their weight is 0.
    max_weight: Vec<f32>,
}

impl Guidance {
    /// `None` when no row has a leftover: plain sampling, nothing to add.
    pub fn new(
        rows: &[Option<&Leftover>],
        chunk: usize,
        width: usize,
        device: &Device,
    ) -> Result<Option<Self>, RtcError> {
        if rows.iter().all(Option::is_none) {
            return Ok(None);
        }
        let b = rows.len();
        let mut target = vec![0f32; b * chunk * width];
        let mut weights = vec![0f32; b * chunk];
        let mut max_weight = vec![0f32; b];
        for (i, row) in rows.iter().enumerate() {
            let Some(l) = row else { continue };
            l.validate(chunk, width)?;
            for s in 0..l.steps {
                let dst = (i * chunk + s) * width;
                target[dst..dst + l.dims].copy_from_slice(&l.actions[s * l.dims..(s + 1) * l.dims]);
            }
            weights[i * chunk..(i + 1) * chunk].copy_from_slice(&l.weights(chunk));
            max_weight[i] = l.params.max_guidance_weight;
        }
        Ok(Some(Self {
            target: Tensor::from_vec(target, (b, chunk, width), device)?,
            weights: Tensor::from_vec(weights, (b, chunk, 1), device)?,
            max_weight,
        }))
    }

    /// The guided velocity at flow time `t` (the f64 grid value; the
    /// estimate uses it rounded to f32, as torch does with a Python float)
    /// for the sample `x` and the network's velocity `v` (both
    /// `[B, chunk, width]`).
    pub fn steer(&self, x: &Tensor, v: &Tensor, t: f64) -> candle_core::Result<Tensor> {
        let g: Vec<f32> = self
            .max_weight
            .iter()
            .map(|&m| if m > 0.0 { guidance_weight(t, m) } else { 0.0 })
            .collect();
        let g = Tensor::from_vec(g, (self.max_weight.len(), 1, 1), x.device())?;
        let estimate = (x - (v * t as f32 as f64)?)?;
        let correction = (&self.target - estimate)?.broadcast_mul(&self.weights)?;
        v - correction.broadcast_mul(&g)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_weights_match_the_kinetix_docstring() {
        // get_prefix_weights(start=2, end=6, total=10): 1 1 4/5 3/5 2/5 1/5 0 0 0 0
        let w = prefix_weights(PrefixSchedule::Linear, 2, 6, 10);
        let want = [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0];
        for (a, b) in w.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{w:?}");
        }
    }

    #[test]
    fn schedules_at_their_edges() {
        assert_eq!(
            prefix_weights(PrefixSchedule::Zeros, 3, 6, 8),
            [1., 1., 1., 0., 0., 0., 0., 0.]
        );
        assert_eq!(
            prefix_weights(PrefixSchedule::Ones, 3, 6, 8),
            [1., 1., 1., 1., 1., 1., 0., 0.]
        );
        // A delay past the horizon is capped at it: all ones up to the end.
        assert_eq!(
            prefix_weights(PrefixSchedule::Linear, 9, 4, 8),
            [1., 1., 1., 1., 0., 0., 0., 0.]
        );
        // No delay, no horizon: nothing is guided.
        assert_eq!(prefix_weights(PrefixSchedule::Exp, 0, 0, 4), [0.; 4]);
        let exp = prefix_weights(PrefixSchedule::Exp, 1, 5, 6);
        let lin = prefix_weights(PrefixSchedule::Linear, 1, 5, 6);
        assert_eq!(exp[0], 1.0);
        for k in 1..5 {
            assert!(exp[k] < lin[k] && exp[k] > 0.0, "{exp:?} vs {lin:?}");
        }
    }

    #[test]
    fn guidance_weight_is_clipped_at_the_noise_end() {
        assert_eq!(guidance_weight(1.0, 10.0), 10.0);
        // τ = 0.9: c = 1/9, 1/r² = (0.01 + 0.81)/0.01 = 82 → 9.11
        let g = guidance_weight(0.1, 100.0);
        assert!((g - 82.0 / 9.0).abs() < 1e-4, "{g}");
        assert_eq!(guidance_weight(0.1, 5.0), 5.0);
    }

    #[test]
    fn rows_without_a_leftover_are_left_exactly_alone() {
        let dev = Device::Cpu;
        let l = Leftover {
            actions: vec![0.5; 3 * 2],
            steps: 3,
            dims: 2,
            inference_delay: 1,
            params: RtcParams::default(),
        };
        let g = Guidance::new(&[None, Some(&l)], 4, 3, &dev)
            .unwrap()
            .unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 4, 3), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (2, 4, 3), &dev).unwrap();
        let out = g.steer(&x, &v, 0.7).unwrap();
        let (o0, v0) = (out.get(0).unwrap(), v.get(0).unwrap());
        assert_eq!(
            o0.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            v0.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        // Row 1's last step is past the mask: unchanged too; its first is not.
        let (o1, v1) = (out.get(1).unwrap(), v.get(1).unwrap());
        let last = |t: &Tensor| t.get(3).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(last(&o1), last(&v1));
        let first = |t: &Tensor| t.get(0).unwrap().to_vec1::<f32>().unwrap();
        assert_ne!(first(&o1), first(&v1));
        assert!(Guidance::new(&[None, None], 4, 3, &dev).unwrap().is_none());
    }

    #[test]
    fn bad_leftovers_name_what_is_wrong() {
        let dev = Device::Cpu;
        let mut l = Leftover {
            actions: vec![0.0; 5],
            steps: 3,
            dims: 2,
            inference_delay: 0,
            params: RtcParams::default(),
        };
        let err = |l: &Leftover| Guidance::new(&[Some(l)], 4, 3, &dev).unwrap_err();
        assert!(matches!(err(&l), RtcError::LeftoverShape { got: 5, .. }));
        l.actions = vec![0.0; 10];
        l.steps = 5;
        assert!(matches!(
            err(&l),
            RtcError::LeftoverTooLong { steps: 5, chunk: 4 }
        ));
        l.steps = 2;
        l.dims = 5;
        assert!(matches!(
            err(&l),
            RtcError::LeftoverTooWide { dims: 5, max: 3 }
        ));
        l.dims = 2;
        l.actions = vec![0.0, 1.0, f32::NAN, 0.0];
        assert!(matches!(err(&l), RtcError::LeftoverNotFinite(2)));
        l.actions = vec![0.0; 4];
        l.params.max_guidance_weight = 0.0;
        assert!(matches!(err(&l), RtcError::GuidanceWeight(w) if w == 0.0));
    }
}
