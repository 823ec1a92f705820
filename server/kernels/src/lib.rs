//! The element-wise loops of the server's fused CPU kernels, on plain f32
//! slices: a polynomial `exp`, tanh-GELU, SiLU and the scaled, masked
//! softmax row; and the per-pixel loops every request's frames go through
//! (8-bit RGB to planar floats, luma). A crate of its own so that it is
//! compiled optimised even in the dev and test profiles (the workspace's
//! `Cargo.toml` says so): at our crates' opt-level 1 the loop vectoriser
//! does not run, and these loops are a tenth of a model call.
//!
//! Each loop is written once as `#[inline(always)]` scalar code and compiled
//! again inside functions that enable wider instruction sets (AVX-512, or
//! AVX2 + FMA), chosen at run time, so the compiler vectorises each copy for
//! its target. The tensor plumbing (candle custom ops, threading) lives in
//! the server's `model::fused`. [`packed`] is the exception: a matrix product
//! for few rows whose register blocking is written in intrinsics, which
//! [`attention`] runs for one head at a time.

pub mod attention;
pub mod packed;

/// `√(2/π)`.
const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 split in two so that `n·LN2_HI` is exact (Cody–Waite).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Adding and subtracting 1.5·2²³ rounds an f32 below 2²² to the
/// nearest integer, without `roundf` (which SSE2 lacks).
const ROUND: f32 = 12_582_912.0;
/// Below `LO` `exp` returns 0 (the true value is under 1.7e-38), above
/// `HI` infinity (so `x / (1 + exp(-2u))` is 0 for any huge negative x);
/// in between `2ⁿ` stays a normal f32.
const LO: f32 = -87.0;
const HI: f32 = 88.0;

/// `eˣ` to within 2 ulp on [LO, HI]: `x = n·ln2 + r`, `|r| ≤ ln2/2`,
/// `eʳ` by Cephes' degree-7 polynomial, `2ⁿ` built in the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let c = x.clamp(LO, HI);
    let rounded = c * LOG2E + ROUND;
    let n = rounded - ROUND;
    let r = c - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5; // Cephes: 5.0000001201e-1, which is 0.5 in f32
    let e = p * (r * r) + r + 1.0;
    // `rounded` holds `n` in its low mantissa bits (`ROUND`'s are
    // 0x4B40_0000), so `2ⁿ` comes from integer arithmetic on the bits: a
    // float-to-int `as` saturates and maps NaN to 0, which the compiler
    // cannot vectorise and runs lane by lane.
    let biased = rounded
        .to_bits()
        .wrapping_sub(ROUND.to_bits())
        .wrapping_add(127);
    let scale = f32::from_bits(biased << 23);
    if x < LO {
        0.0
    } else if x > HI {
        f32::INFINITY
    } else {
        e * scale
    }
}

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let u = SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x);
    x / (1.0 + exp(-2.0 * u))
}

#[inline(always)]
fn gelu_plain(src: &[f32], dst: &mut [f32]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = gelu_one(x);
    }
}

#[inline(always)]
fn gelu_mul_plain(gate: &[f32], up: &[f32], dst: &mut [f32]) {
    for ((d, &g), &u) in dst.iter_mut().zip(gate).zip(up) {
        *d = gelu_one(g) * u;
    }
}

#[inline(always)]
fn silu_mul_plain(gate: &[f32], up: &[f32], dst: &mut [f32]) {
    for ((d, &g), &u) in dst.iter_mut().zip(gate).zip(up) {
        *d = g / (1.0 + exp(-g)) * u;
    }
}

/// Eight independent lanes for the max and the sum, so the reductions
/// vectorise (a single accumulator is a serial dependency chain).
#[inline(always)]
fn softmax_in_place(row: &mut [f32]) {
    const LANES: usize = 8;
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut blocks = row.chunks_exact(LANES);
    for block in &mut blocks {
        for (m, &x) in lanes.iter_mut().zip(block) {
            *m = m.max(x);
        }
    }
    let max = blocks.remainder().iter().fold(
        lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        |m, &x| m.max(x),
    );
    for x in row.iter_mut() {
        *x = exp(*x - max);
    }
    let mut sums = [0f32; LANES];
    let mut blocks = row.chunks_exact(LANES);
    for block in &mut blocks {
        for (s, &x) in sums.iter_mut().zip(block) {
            *s += x;
        }
    }
    let sum: f32 = sums.iter().sum::<f32>() + blocks.remainder().iter().sum::<f32>();
    let inv = 1.0 / sum;
    for x in row.iter_mut() {
        *x *= inv;
    }
}

/// `softmax(scale · src + mask)`; an empty `mask` adds nothing. The
/// logits are formed in `dst`, the same two roundings as scaling and
/// adding in separate passes.
#[inline(always)]
fn scaled_softmax_row_plain(src: &[f32], scale: f32, mask: &[f32], dst: &mut [f32]) {
    if mask.is_empty() {
        for (d, &x) in dst.iter_mut().zip(src) {
            *d = x * scale;
        }
    } else {
        for ((d, &x), &m) in dst.iter_mut().zip(src).zip(mask) {
            *d = x * scale + m;
        }
    }
    softmax_in_place(dst);
}

/// Interleaved 8-bit RGB to three planes in [0, 1]: `x / 255` per value,
/// the division (not a multiply by 1/255), so every value is the one
/// LeRobot's `uint8 / 255` gives.
#[inline(always)]
fn rgb8_planes_plain(hwc: &[u8], r: &mut [f32], g: &mut [f32], b: &mut [f32]) {
    for (((px, r), g), b) in hwc.chunks_exact(3).zip(r).zip(g).zip(b) {
        *r = px[0] as f32 / 255.0;
        *g = px[1] as f32 / 255.0;
        *b = px[2] as f32 / 255.0;
    }
}

/// One plane's share of the patch matrix of a stride-`patch` patch
/// embedding: patch `n` (row-major over the `side / patch` grid) gets its
/// `patch × patch` pixels, row by row, at `dst[n · stride ..]`, each
/// mapped from [0, 1] to [−1, 1] as `v · 2 − 1` (two roundings, as the
/// tensor arithmetic gives).
#[inline(always)]
fn patch_rows_plain(plane: &[f32], side: usize, patch: usize, stride: usize, dst: &mut [f32]) {
    let grid = side / patch;
    for py in 0..grid {
        for px in 0..grid {
            let at = (py * grid + px) * stride;
            for r in 0..patch {
                let src = (py * patch + r) * side + px * patch;
                let out = &mut dst[at + r * patch..at + (r + 1) * patch];
                for (d, &v) in out.iter_mut().zip(&plane[src..src + patch]) {
                    *d = v * 2.0 - 1.0;
                }
            }
        }
    }
}

/// BT.601 luma, `0.299 r + 0.587 g + 0.114 b` in that order and without
/// fused multiply-adds (Rust never contracts them), as the scalar code.
#[inline(always)]
fn luma_plain(r: &[f32], g: &[f32], b: &[f32], dst: &mut [f32]) {
    for (((d, &r), &g), &b) in dst.iter_mut().zip(r).zip(g).zip(b) {
        *d = 0.299 * r + 0.587 * g + 0.114 * b;
    }
}

/// The instruction sets the loops are compiled for, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain x86-64 (SSE2), or another architecture.
    Baseline,
    /// AVX2 and FMA.
    Avx2Fma,
    /// AVX-512F.
    Avx512,
}

impl Isa {
    /// The name `FIBVLA_MAX_ISA` takes and the benchmarks report.
    pub fn name(self) -> &'static str {
        match self {
            Self::Baseline => "baseline",
            Self::Avx2Fma => "avx2+fma",
            Self::Avx512 => "avx512f",
        }
    }

    /// The set named `name` (`avx512f`, `avx2+fma`, `baseline`, or the
    /// short `avx512`, `avx2`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "avx512f" | "avx512" => Some(Self::Avx512),
            "avx2+fma" | "avx2" => Some(Self::Avx2Fma),
            "baseline" => Some(Self::Baseline),
            _ => None,
        }
    }

    /// The widest set this CPU has.
    pub fn detected() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Self::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Self::Avx2Fma;
            }
        }
        Self::Baseline
    }
}

/// The set the loops run with: the widest this CPU has, capped by the
/// environment variable `FIBVLA_MAX_ISA` (a name [`Isa::from_name`] takes;
/// any other value caps nothing), read once. The cap lets an AVX-512
/// machine run and measure the AVX2 paths.
pub fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        let cap = std::env::var(MAX_ISA_VAR)
            .ok()
            .and_then(|v| Isa::from_name(&v));
        let cpu = Isa::detected();
        cap.map_or(cpu, |c| c.min(cpu))
    })
}

/// The environment variable that caps [`isa`].
pub const MAX_ISA_VAR: &str = "FIBVLA_MAX_ISA";

/// `FIBVLA_MAX_ISA`'s value when it is set but names no set, so that
/// [`isa`] ignores it (for the server to warn about).
pub fn ignored_max_isa() -> Option<String> {
    std::env::var(MAX_ISA_VAR)
        .ok()
        .filter(|v| Isa::from_name(v).is_none())
}

/// Defines `$name`, which runs `$plain` compiled for [`isa`].
macro_rules! dispatch {
    ($(#[$doc:meta])* $name:ident, $plain:ident, ($($arg:ident: $ty:ty),*)) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide512($($arg: $ty),*) {
                    $plain($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn wide256($($arg: $ty),*) {
                    $plain($($arg),*)
                }
                match isa() {
                    // SAFETY: `isa` returns no set wider than the CPU has.
                    Isa::Avx512 => return unsafe { wide512($($arg),*) },
                    // SAFETY: as above.
                    Isa::Avx2Fma => return unsafe { wide256($($arg),*) },
                    Isa::Baseline => {}
                }
            }
            $plain($($arg),*)
        }
    };
}

dispatch!(
    /// `dst[i] = gelu_tanh(src[i])`.
    gelu, gelu_plain, (src: &[f32], dst: &mut [f32]));
dispatch!(
    /// `dst[i] = gelu_tanh(gate[i]) · up[i]`.
    gelu_mul, gelu_mul_plain, (gate: &[f32], up: &[f32], dst: &mut [f32]));
dispatch!(
    /// `dst[i] = silu(gate[i]) · up[i]`.
    silu_mul, silu_mul_plain, (gate: &[f32], up: &[f32], dst: &mut [f32]));
dispatch!(
    /// `dst = softmax(scale · src + mask)` over one row; an empty `mask` adds nothing.
    scaled_softmax_row,
    scaled_softmax_row_plain,
    (src: &[f32], scale: f32, mask: &[f32], dst: &mut [f32])
);

dispatch!(
    /// Pixel `i` of `hwc` (3 bytes) to `r[i]`, `g[i]`, `b[i]`, each `/ 255`,
    /// for as many pixels as the shortest of them holds.
    rgb8_planes,
    rgb8_planes_plain,
    (hwc: &[u8], r: &mut [f32], g: &mut [f32], b: &mut [f32])
);
dispatch!(
    /// Writes plane `plane` (`side × side`) into a patch matrix whose rows
    /// are `stride` long, from `dst[0]` on: patch `n`'s pixels, row by row,
    /// at `dst[n · stride ..]`, each `v · 2 − 1`. Panics when `dst` is
    /// shorter than the patches need.
    patch_rows,
    patch_rows_plain,
    (plane: &[f32], side: usize, patch: usize, stride: usize, dst: &mut [f32])
);
dispatch!(
    /// `dst[i] = 0.299 r[i] + 0.587 g[i] + 0.114 b[i]`.
    luma, luma_plain, (r: &[f32], g: &[f32], b: &[f32], dst: &mut [f32]));
