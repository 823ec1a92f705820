//! Training samples built by the serving code itself: every recorded
//! episode is replayed through an engine [`Session`] (the same frame
//! stores, sampling set, CTE and state history that answer requests), and
//! the row the session prepares at step `t` is paired with the expert's
//! actions `t .. t + chunk`. Training and serving cannot drift apart.

use super::episodes::Episode;
use super::TrainError;
use crate::engine::session::{Session, SessionContext};
use crate::engine::{ImageInput, Observation, OpenSession};
use crate::imaging::ImageFormat;
use crate::model::normalize::Stats;
use crate::model::relative::to_relative;
use crate::model::PreparedRow;
use bytes::Bytes;

/// One training example.
#[derive(Clone)]
pub struct Sample {
    /// The model inputs at that step: image slots, prompt tokens, normalised
    /// states.
    pub row: PreparedRow,
    /// `chunk × action_pad` normalised target actions (zero padded dims;
    /// past the episode's end the last action is held).
    pub actions: Vec<f32>,
    /// The episode step the row was prepared at (sampling weights, loss by
    /// step).
    pub step: usize,
}

/// The unnormalised targets at step `t`: the expert's actions
/// `t .. t + chunk` (the last one held past the end), relative to the state
/// at `t` when `relative`.
pub fn targets(episode: &Episode, t: usize, chunk: usize, relative: bool) -> Vec<Vec<f32>> {
    (0..chunk)
        .map(|j| {
            let mut a = episode.actions[(t + j).min(episode.len() - 1)].clone();
            if relative {
                to_relative(&mut a, &episode.states[t]);
            }
            a
        })
        .collect()
}

/// MEAN_STD statistics of a set of rows (std floored so a constant
/// dimension normalises to 0 instead of dividing by 0).
pub fn mean_std<'a>(rows: impl Iterator<Item = &'a Vec<f32>>, dim: usize) -> Stats {
    let (mut n, mut sum, mut sq) = (0f64, vec![0f64; dim], vec![0f64; dim]);
    for r in rows {
        n += 1.0;
        for (i, &v) in r.iter().enumerate().take(dim) {
            sum[i] += v as f64;
            sq[i] += (v as f64) * (v as f64);
        }
    }
    let n = n.max(1.0);
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let std = sum
        .iter()
        .zip(&sq)
        .map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0).sqrt().max(1e-3)) as f32)
        .collect();
    Stats::MeanStd { mean, std }
}

/// Per-dimension 1st and 99th percentiles (linear between ranks, as
/// numpy's default): the statistics of LeRobot's QUANTILES normalisation
/// (pi0.5's).
pub fn quantiles<'a>(rows: impl Iterator<Item = &'a Vec<f32>>, dim: usize) -> Stats {
    let mut columns = vec![Vec::new(); dim];
    for r in rows {
        for (c, &v) in columns.iter_mut().zip(r.iter()) {
            c.push(v);
        }
    }
    let at = |c: &[f32], q: f64| -> f32 {
        if c.is_empty() {
            return 0.0;
        }
        let pos = q * (c.len() - 1) as f64;
        let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
        let frac = (pos - lo as f64) as f32;
        c[lo] + (c[hi] - c[lo]) * frac
    };
    let (mut q01, mut q99) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
    for c in &mut columns {
        c.sort_by(f32::total_cmp);
        q01.push(at(c, 0.01));
        q99.push(at(c, 0.99));
    }
    Stats::Quantiles { q01, q99 }
}

/// Replays `episode` through a fresh session, forcing a request at every
/// step, and returns one sample per step.
pub fn replay(
    index: usize,
    episode: &Episode,
    ctx: &SessionContext,
    execute_steps: u32,
) -> Result<Vec<Sample>, TrainError> {
    let id = format!("train-{index}");
    let open = OpenSession {
        instruction: episode.instruction.clone(),
        cameras: episode.cameras.iter().map(|c| c.0.clone()).collect(),
        execute_steps: Some(execute_steps),
        seed: Some(index as u64),
        client: "trainer".into(),
        session_id: Some(id.clone()),
        ..OpenSession::default()
    };
    let session_error = |step: usize, e: crate::engine::EngineError| TrainError::Replay {
        episode: index,
        step,
        why: e.to_string(),
    };
    let mut session = Session::new(id.clone(), &open, ctx).map_err(|e| session_error(0, e))?;
    let (chunk, pad) = (ctx.chunk, ctx.action_pad);
    let mut out = Vec::with_capacity(episode.len());
    for t in 0..episode.len() {
        let images = episode
            .cameras
            .iter()
            .enumerate()
            .map(|(c, (name, w, h, _))| ImageInput {
                camera: name.clone(),
                format: ImageFormat::RawRgb,
                width: *w,
                height: *h,
                data: Bytes::copy_from_slice(episode.frame(c, t)),
            })
            .collect();
        let obs = Observation {
            session_id: id.clone(),
            step: t as u64,
            images,
            state: episode.states[t].clone(),
            prompt: None,
            rtc_delay: None,
            resent: false,
        };
        let request = session
            .ingest(obs, ctx, true)
            .map_err(|e| session_error(t, e))?
            .ok_or_else(|| TrainError::Replay {
                episode: index,
                step: t,
                why: "a forced request prepared nothing".into(),
            })?;
        let mut actions = vec![0f32; chunk * pad];
        for (j, mut a) in targets(episode, t, chunk, ctx.relative_actions)
            .into_iter()
            .enumerate()
        {
            ctx.normalizer.action.normalize(&mut a);
            actions[j * pad..j * pad + a.len()].copy_from_slice(&a);
        }
        out.push(Sample {
            row: request.row,
            actions,
            step: t,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::cache_tests::{observation, tiny_checkpoint};
    use crate::engine::EngineConfig;
    use crate::model::{Kernels, LoadedCheckpoint, SlotInput};
    use candle_core::Device;
    use std::sync::Arc;

    fn context(dir: &std::path::Path, cache: bool) -> SessionContext {
        let ckpt = LoadedCheckpoint::load(dir, &Device::Cpu, Kernels::Fast).unwrap();
        let limits = EngineConfig {
            cache,
            ..EngineConfig::default()
        };
        let spec = ckpt.model.spec().clone();
        SessionContext::new(
            &spec,
            ckpt.tokenizer.map(Arc::new),
            ckpt.normalizer,
            3,
            &limits,
        )
        .unwrap()
    }

    fn pixels(slot: &SlotInput) -> (Vec<f32>, Option<Vec<f32>>) {
        match slot {
            SlotInput::Image { pixels, hindsight } => (
                pixels.data.clone(),
                hindsight.as_ref().map(|h| h.data.clone()),
            ),
            _ => panic!("expected an image slot"),
        }
    }

    /// The row the trainer learns from at step t is, bit for bit, the row
    /// a streaming client's session hands the model at aligned step t
    /// (caches on), for FibVLA's and the ablations' histories.
    #[test]
    fn training_rows_equal_serving_rows() {
        let cams = ["top"];
        for history in ["fibvla", "wo-sampling", "wo-cte", "none"] {
            let dir = tiny_checkpoint(history, &cams);
            let serve_ctx = context(dir.path(), true);
            let train_ctx = context(dir.path(), false);
            let steps = 40usize;
            let obs: Vec<_> = (0..steps as u64)
                .map(|t| observation("s", t, &cams, 8))
                .collect();
            let img = &obs[0].images[0];
            let (w, h) = (img.width, img.height);
            let episode = Episode {
                instruction: "touch the place that was marked".into(),
                cameras: vec![(
                    "top".into(),
                    w,
                    h,
                    obs.iter().flat_map(|o| o.images[0].data.to_vec()).collect(),
                )],
                states: obs.iter().map(|o| o.state.clone()).collect(),
                actions: (0..steps).map(|t| vec![t as f32; 7]).collect(),
            };
            let samples = replay(0, &episode, &train_ctx, 3).unwrap();
            assert_eq!(samples.len(), steps);

            let open = OpenSession {
                instruction: episode.instruction.clone(),
                execute_steps: Some(3),
                ..OpenSession::default()
            };
            let mut session = Session::new("s".into(), &open, &serve_ctx).unwrap();
            let mut compared = 0;
            for (t, o) in obs.into_iter().enumerate() {
                let Some(req) = session.ingest(o, &serve_ctx, false).unwrap() else {
                    continue;
                };
                assert_eq!(t % 3, 0, "{history}: requests at aligned steps");
                let trained = &samples[t].row;
                assert_eq!(req.row.tokens, trained.tokens, "{history} t={t}");
                assert_eq!(req.row.states, trained.states, "{history} t={t}");
                assert_eq!(req.row.slots.len(), trained.slots.len());
                for (a, b) in req.row.slots.iter().zip(&trained.slots) {
                    assert_eq!(pixels(a), pixels(b), "{history} t={t}");
                }
                compared += 1;
            }
            assert_eq!(compared, steps.div_ceil(3), "{history}");
        }
    }

    #[test]
    fn quantiles_interpolate_between_ranks_as_numpy_does() {
        // np.quantile(np.arange(101), [0.01, 0.99]) == [1, 99];
        // np.quantile([0, 10], [0.01, 0.99]) == [0.1, 9.9].
        let rows: Vec<Vec<f32>> = (0..=100).rev().map(|v| vec![v as f32, 0.0]).collect();
        let Stats::Quantiles { q01, q99 } = quantiles(rows.iter(), 2) else {
            panic!("quantile statistics");
        };
        assert_eq!((q01, q99), (vec![1.0, 0.0], vec![99.0, 0.0]));
        let two = [vec![10.0f32], vec![0.0]];
        let Stats::Quantiles { q01, q99 } = quantiles(two.iter(), 1) else {
            panic!("quantile statistics");
        };
        assert!((q01[0] - 0.1).abs() < 1e-6 && (q99[0] - 9.9).abs() < 1e-5);
    }

    #[test]
    fn targets_hold_the_last_action_and_are_normalised() {
        let dir = tiny_checkpoint("none", &["top"]);
        let ctx = context(dir.path(), false);
        let o = observation("s", 0, &["top"], 8);
        let img = &o.images[0];
        let episode = Episode {
            instruction: "x".into(),
            cameras: vec![("top".into(), img.width, img.height, img.data.repeat(2))],
            states: vec![o.state.clone(), o.state.clone()],
            actions: vec![vec![1.0; 7], vec![2.0; 7]],
        };
        let s = replay(0, &episode, &ctx, 3).unwrap();
        let pad = ctx.action_pad;
        // Identity stats: step 1's chunk is [2, 2, 2, ...] held to the end.
        for j in 0..ctx.chunk {
            assert_eq!(&s[1].actions[j * pad..j * pad + 7], &[2.0; 7]);
            assert!(s[1].actions[j * pad + 7..(j + 1) * pad]
                .iter()
                .all(|&v| v == 0.0));
        }
        assert_eq!(&s[0].actions[..7], &[1.0; 7]);
        assert_eq!(&s[0].actions[pad..pad + 7], &[2.0; 7]);
    }
}
