//! Channel-wise temporal encoding (CTE): sampled frames → a
//! motion-history "hindsight" image whose R, G, B channels are the Near, Mid
//! and Far ranges of the past.
//!
//! For K' ascending (`k_0 = 0 < k_1 < … < k_N`), pair i compares the frames
//! at `t − k_i` and `t − k_{i+1}`: `D(i) = |I_i − I_{i+1}|`, `Ψ(i) = D(i) > ξ`.
//! Within a range of pairs `[lo, hi)`: `H = 0`, then for i from hi − 1 down
//! to lo, `H = τ` where `Ψ(i)`, else `max(0, H − δ)`. The result at `lo`
//! is bright where motion is recent and dim where it is older.

use crate::imaging::PlanarImage;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// CTE parameters. Luma is in [0, 1], so the defaults mean: a pixel moved if
/// its luma changed by more than 0.04 (≈ 10/255, above JPEG noise), motion in
/// the newest pair of a range is 1.0 (full intensity) and each older pair
/// dims it by 0.25.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CteConfig {
    /// ξ: the motion threshold on |Δ luma|.
    pub xi: f32,
    /// τ: the intensity of the newest motion.
    pub tau: f32,
    /// δ: the decay per pair of age.
    pub delta: f32,
    /// Pair indices where Mid and Far start (`[mid_start, far_start]`); empty
    /// means thirds: Near = the first ⌈N/3⌉ pairs, Mid = up to ⌈2N/3⌉, Far = the rest.
    pub split: Vec<usize>,
}

impl Default for CteConfig {
    fn default() -> Self {
        Self {
            xi: 0.04,
            tau: 1.0,
            delta: 0.25,
            split: Vec::new(),
        }
    }
}

/// Why a CTE configuration or input was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CteError {
    /// A parameter (`xi`, `tau`, `delta`) is out of range.
    #[error("cte.{name} = {value} is invalid: {why}")]
    BadParameter {
        /// The parameter's name.
        name: &'static str,
        /// The value given.
        value: String,
        /// The range it must be in.
        why: &'static str,
    },
    /// `split` is not two pair indices with `mid_start <= far_start <= pairs`.
    #[error(
        "cte.split {split:?} does not fit {pairs} pairs: need mid_start <= far_start <= {pairs}"
    )]
    BadSplit {
        /// The split given.
        split: Vec<usize>,
        /// Number of frame pairs (|K'| − 1).
        pairs: usize,
    },
    /// The number of frames is not |K'|.
    #[error("CTE needs {expected} frames (|K'|), got {got}")]
    FrameCount {
        /// Frames needed, |K'|.
        expected: usize,
        /// Frames given.
        got: usize,
    },
    /// A frame (or motion mask) does not have `height × width` pixels.
    #[error("frame {index} has {got} pixels, expected {expected}")]
    FrameSize {
        /// Its position in the input.
        index: usize,
        /// Pixels expected.
        expected: usize,
        /// Pixels it has.
        got: usize,
    },
}

/// The pair ranges `[0, mid) [mid, far) [far, pairs)` for Near/Mid/Far.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ranges {
    /// First pair of the Mid range (end of Near).
    pub mid_start: usize,
    /// First pair of the Far range (end of Mid).
    pub far_start: usize,
    /// Number of pairs, |K'| − 1 (end of Far).
    pub pairs: usize,
}

impl Ranges {
    /// The pair range of channel `c`: 0 Near, 1 Mid, 2 (or more) Far.
    pub fn channel(&self, c: usize) -> std::ops::Range<usize> {
        match c {
            0 => 0..self.mid_start,
            1 => self.mid_start..self.far_start,
            _ => self.far_start..self.pairs,
        }
    }
}

impl CteConfig {
    /// Checks each parameter's range and the split's shape; the first
    /// problem found is the error.
    pub fn validate(&self) -> Result<(), CteError> {
        let bad = |name, value: f32, why| CteError::BadParameter {
            name,
            value: value.to_string(),
            why,
        };
        if !(self.xi.is_finite() && self.xi >= 0.0) {
            return Err(bad("xi", self.xi, "must be a finite number >= 0"));
        }
        if !(self.tau.is_finite() && self.tau > 0.0 && self.tau <= 1.0) {
            return Err(bad("tau", self.tau, "must be in (0, 1]"));
        }
        if !(self.delta.is_finite() && self.delta >= 0.0) {
            return Err(bad("delta", self.delta, "must be a finite number >= 0"));
        }
        if !(self.split.is_empty() || self.split.len() == 2) {
            return Err(CteError::BadSplit {
                split: self.split.clone(),
                pairs: 0,
            });
        }
        Ok(())
    }

    /// The Near/Mid/Far pair ranges for `pairs = N` pairs.
    pub fn ranges(&self, pairs: usize) -> Result<Ranges, CteError> {
        let (mid_start, far_start) = match self.split.as_slice() {
            [] => (pairs.div_ceil(3), (2 * pairs).div_ceil(3)),
            [m, f] if m <= f && *f <= pairs => (*m, *f),
            _ => {
                return Err(CteError::BadSplit {
                    split: self.split.clone(),
                    pairs,
                })
            }
        };
        Ok(Ranges {
            mid_start,
            far_start,
            pairs,
        })
    }
}

/// `Ψ(i)` of one pair, one byte per pixel (0 or 1).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MotionMask(pub Vec<u8>);

impl MotionMask {
    /// `|a − b| > ξ` per pixel.
    pub fn between(newer: &[f32], older: &[f32], xi: f32) -> Self {
        Self(
            newer
                .iter()
                .zip(older)
                .map(|(a, b)| u8::from((a - b).abs() > xi))
                .collect(),
        )
    }

    /// No motion at all (the pair of a frame with itself).
    pub fn still(pixels: usize) -> Self {
        Self(vec![0; pixels])
    }

    /// Number of pixels that moved.
    pub fn moving_pixels(&self) -> usize {
        self.0.iter().map(|&v| v as usize).sum()
    }
}

/// The hindsight image from the pairs' motion masks, newest pair first
/// (`masks[i]` = Ψ(i)). Returns a 3-plane image with values in [0, τ].
pub fn hindsight_from_masks(
    masks: &[&MotionMask],
    height: usize,
    width: usize,
    cfg: &CteConfig,
) -> Result<PlanarImage, CteError> {
    match masks.split_first() {
        Some((newest, older)) => PendingHindsight::new(older, height, width, cfg)?.finish(newest),
        None => {
            cfg.ranges(0)?;
            Ok(PlanarImage::zeros(3, height, width))
        }
    }
}

/// A hindsight image folded over every pair but the newest. The fold runs
/// from the oldest pair toward the newest, so Ψ(0), the only pair that needs
/// the request's own frame, is its last pass: everything else can be done
/// while the session waits for that frame, and [`PendingHindsight::finish`]
/// gives bit for bit what [`hindsight_from_masks`] gives from all the masks.
#[derive(Debug, Clone)]
pub struct PendingHindsight {
    image: PlanarImage,
    /// The channel whose range holds Ψ(0) (None: no channel has pairs).
    newest_channel: Option<usize>,
    tau: f32,
    delta: f32,
}

impl PendingHindsight {
    /// Folds Ψ(1)…Ψ(N − 1) of a step with N pairs (`older[i]` = Ψ(i + 1)).
    pub fn new(
        older: &[&MotionMask],
        height: usize,
        width: usize,
        cfg: &CteConfig,
    ) -> Result<Self, CteError> {
        check_pixels(older.iter().map(|m| m.0.len()), 1, height * width)?;
        let ranges = cfg.ranges(older.len() + 1)?;
        let mut image = PlanarImage::zeros(3, height, width);
        let mut newest_channel = None;
        for c in 0..3 {
            let range = ranges.channel(c);
            if range.contains(&0) {
                newest_channel = Some(c);
            }
            let plane = image.plane_mut(c);
            // H(hi) = 0, H(i) from H(i + 1), down to the range's start (or
            // to pair 1, leaving Ψ(0) for `finish`).
            for i in (range.start.max(1)..range.end).rev() {
                fold(plane, &older[i - 1].0, cfg.tau, cfg.delta);
            }
        }
        Ok(Self {
            image,
            newest_channel,
            tau: cfg.tau,
            delta: cfg.delta,
        })
    }

    /// The hindsight image, with Ψ(0) folded in last.
    pub fn finish(mut self, newest: &MotionMask) -> Result<PlanarImage, CteError> {
        check_pixels([newest.0.len()], 0, self.image.height * self.image.width)?;
        if let Some(c) = self.newest_channel {
            fold(self.image.plane_mut(c), &newest.0, self.tau, self.delta);
        }
        Ok(self.image)
    }

    /// Bytes the folded planes hold.
    pub fn bytes(&self) -> usize {
        self.image.data.len() * std::mem::size_of::<f32>()
    }
}

/// Every input (a frame or a mask; the first is input `first`) has
/// `expected` pixels, else the first that does not is named.
fn check_pixels(
    lens: impl IntoIterator<Item = usize>,
    first: usize,
    expected: usize,
) -> Result<(), CteError> {
    match lens
        .into_iter()
        .enumerate()
        .find(|&(_, got)| got != expected)
    {
        Some((i, got)) => Err(CteError::FrameSize {
            index: first + i,
            expected,
            got,
        }),
        None => Ok(()),
    }
}

/// One step of a range's recursion: τ where the pair moved, else the older
/// value dimmed by δ (never below 0).
fn fold(plane: &mut [f32], mask: &[u8], tau: f32, delta: f32) {
    for (h, &moving) in plane.iter_mut().zip(mask) {
        *h = if moving != 0 {
            tau
        } else {
            (*h - delta).max(0.0)
        };
    }
}

/// The hindsight image straight from luma frames in K' order (`frames[i]` is
/// the frame at `t − k_i`, newest first). The engine caches masks per pair
/// and calls [`hindsight_from_masks`]; this is the from-scratch reference.
pub fn hindsight(
    frames: &[&[f32]],
    height: usize,
    width: usize,
    cfg: &CteConfig,
) -> Result<PlanarImage, CteError> {
    check_pixels(frames.iter().map(|f| f.len()), 0, height * width)?;
    let masks: Vec<MotionMask> = frames
        .windows(2)
        .map(|w| MotionMask::between(w[0], w[1], cfg.xi))
        .collect();
    let refs: Vec<&MotionMask> = masks.iter().collect();
    hindsight_from_masks(&refs, height, width, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: usize = 16;
    const H: usize = 16;

    /// A frame with a bright 3×3 square at (x, y) on a dark background.
    fn square_at(x: usize, y: usize) -> Vec<f32> {
        let mut f = vec![0.1f32; W * H];
        for dy in 0..3 {
            for dx in 0..3 {
                f[(y + dy) * W + x + dx] = 0.9;
            }
        }
        f
    }

    #[test]
    fn static_scene_gives_zero() {
        let frame = square_at(4, 4);
        let frames: Vec<&[f32]> = vec![&frame; 9];
        let out = hindsight(&frames, H, W, &CteConfig::default()).unwrap();
        assert!(out.data.iter().all(|&v| v == 0.0));
    }

    /// A square that moved only between the frames of pair `moved_pair`
    /// (frames are newest first) lights its old and new positions.
    fn single_motion(pairs: usize, moved_pair: usize) -> Vec<Vec<f32>> {
        (0..=pairs)
            .map(|i| {
                if i <= moved_pair {
                    square_at(8, 8)
                } else {
                    square_at(2, 2)
                }
            })
            .collect()
    }

    #[test]
    fn newest_motion_is_tau_and_older_motion_decays() {
        let cfg = CteConfig {
            split: vec![8, 8], // one range (Near) holding all 8 pairs
            ..CteConfig::default()
        };
        for n in 0..8 {
            let frames = single_motion(8, n);
            let refs: Vec<&[f32]> = frames.iter().map(|f| f.as_slice()).collect();
            let out = hindsight(&refs, H, W, &cfg).unwrap();
            let expected = (cfg.tau - n as f32 * cfg.delta).max(0.0);
            let r = out.plane(0);
            assert!(
                (r[9 * W + 9] - expected).abs() < 1e-6,
                "pair {n}: {}",
                r[9 * W + 9]
            );
            assert!(
                (r[3 * W + 3] - expected).abs() < 1e-6,
                "old position, pair {n}"
            );
            assert_eq!(r[0], 0.0, "background");
            assert!(out.plane(1).iter().chain(out.plane(2)).all(|&v| v == 0.0));
        }
    }

    #[test]
    fn each_channel_carries_its_own_range() {
        // 8 pairs, thirds: Near [0,3), Mid [3,6), Far [6,8).
        let cfg = CteConfig::default();
        let ranges = cfg.ranges(8).unwrap();
        assert_eq!((ranges.mid_start, ranges.far_start), (3, 6));
        for (pair, channel, age) in [
            (0, 0, 0),
            (2, 0, 2),
            (3, 1, 0),
            (5, 1, 2),
            (6, 2, 0),
            (7, 2, 1),
        ] {
            let frames = single_motion(8, pair);
            let refs: Vec<&[f32]> = frames.iter().map(|f| f.as_slice()).collect();
            let out = hindsight(&refs, H, W, &cfg).unwrap();
            for c in 0..3 {
                let v = out.plane(c)[9 * W + 9];
                let want = if c == channel {
                    cfg.tau - age as f32 * cfg.delta
                } else {
                    0.0
                };
                assert!(
                    (v - want).abs() < 1e-6,
                    "pair {pair} channel {c}: {v} != {want}"
                );
            }
        }
    }

    #[test]
    fn recent_motion_overrides_older_in_a_range() {
        // Motion in pair 2 and pair 0 of one range: pair 0 wins (τ).
        let frames = [
            square_at(8, 8),
            square_at(5, 5),
            square_at(5, 5),
            square_at(2, 2),
        ];
        let refs: Vec<&[f32]> = frames.iter().map(|f| f.as_slice()).collect();
        let cfg = CteConfig {
            split: vec![3, 3],
            ..CteConfig::default()
        };
        let out = hindsight(&refs, H, W, &cfg).unwrap();
        assert_eq!(out.plane(0)[9 * W + 9], 1.0);
        // Only pair 2 moved at (3,3): it's two pairs older than the newest.
        assert!((out.plane(0)[3 * W + 3] - 0.5).abs() < 1e-6);
    }

    /// The module's formula written out per pixel: for each channel's
    /// range, H = 0, then i from hi − 1 down to lo.
    fn by_the_formula(masks: &[MotionMask], pixels: usize, cfg: &CteConfig) -> Vec<f32> {
        let ranges = cfg.ranges(masks.len()).unwrap();
        let mut out = vec![0.0f32; 3 * pixels];
        for c in 0..3 {
            for p in 0..pixels {
                let mut h = 0.0f32;
                for i in ranges.channel(c).rev() {
                    h = if masks[i].0[p] != 0 {
                        cfg.tau
                    } else {
                        (h - cfg.delta).max(0.0)
                    };
                }
                out[c * pixels + p] = h;
            }
        }
        out
    }

    proptest::proptest! {
        /// Folding the older pairs ahead and the newest one last is the
        /// formula, bit for bit, for any pair count and split.
        #[test]
        fn pending_then_newest_is_the_formula(
            bits in proptest::collection::vec(proptest::collection::vec(0u8..2, 12), 0..11),
            split in proptest::option::of((0usize..11, 0usize..11)),
            delta in 0.05f32..0.6,
        ) {
            let masks: Vec<MotionMask> = bits.into_iter().map(MotionMask).collect();
            let pairs = masks.len();
            let split = match split {
                Some((a, b)) if a.min(b) <= pairs && a.max(b) <= pairs => vec![a.min(b), a.max(b)],
                _ => Vec::new(),
            };
            let cfg = CteConfig { split, delta, ..CteConfig::default() };
            let refs: Vec<&MotionMask> = masks.iter().collect();
            let got = hindsight_from_masks(&refs, 3, 4, &cfg).unwrap();
            let want = by_the_formula(&masks, 12, &cfg);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            proptest::prop_assert_eq!(bits(&got.data), bits(&want));
            if let Some((newest, older)) = refs.split_first() {
                let pending = PendingHindsight::new(older, 3, 4, &cfg).unwrap();
                proptest::prop_assert_eq!(bits(&pending.finish(newest).unwrap().data), bits(&want));
            }
        }
    }

    #[test]
    fn bad_config_and_inputs_are_named() {
        let cfg = CteConfig {
            tau: 2.0,
            ..CteConfig::default()
        };
        assert!(cfg.validate().unwrap_err().to_string().contains("tau"));
        let cfg = CteConfig {
            split: vec![5, 2],
            ..CteConfig::default()
        };
        assert!(matches!(cfg.ranges(8), Err(CteError::BadSplit { .. })));
        let a = vec![0.0; 4];
        let b = vec![0.0; 5];
        assert!(matches!(
            hindsight(&[&a, &b], 2, 2, &CteConfig::default()),
            Err(CteError::FrameSize { index: 1, .. })
        ));
    }
}
