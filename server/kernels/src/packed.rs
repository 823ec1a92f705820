//! A matrix product against a weight packed once: `y = x · Wᵀ + b` with
//! `x [rows, inp]`, `W [out, inp]` as checkpoints store it. The action
//! expert multiplies its ~51 rows by every weight ten times per request; a
//! general gemm repacks the weight on each call (or reads a transposed one
//! slowly), which at that row count costs as much as the arithmetic. (Where
//! gemm runs its AVX2 kernels the many-row layers use it too.)
//!
//! [`pack`] lays the weight out in panels of [`PANEL`] output columns, each
//! panel `inp` steps of [`PANEL`] contiguous floats. The kernel walks the
//! panels; for every six rows of `x` it keeps a 6 × 16 block of sums in
//! registers (6 × 32 on AVX-512, two panels at a time) over [`DEPTH`] steps
//! of `k`, loading one step of the panels and broadcasting six inputs per
//! step. That slice of the panels (16 or 32 KiB) stays in L1 while all row
//! blocks pass over it, so the weight is read from memory once per call.
//! Each sum runs over `k` in order from the bias (one fused multiply-add per
//! step on the vector paths).

use std::marker::PhantomData;
use std::ops::Range;

/// Output columns per panel: two AVX2 vectors, or one AVX-512 vector.
pub const PANEL: usize = 16;

/// Rows of `x` whose sums one kernel call keeps in registers.
const ROWS: usize = 6;

/// Steps of `k` per pass over the panels: a panel's slice of the weight
/// (`PANEL · DEPTH` floats, 16 KiB) and six rows' slice of `x` (6 KiB) stay
/// in L1 while the row blocks pass over them. Sums carry over between
/// passes in `y`, so each still runs over `k` in order.
const DEPTH: usize = 256;

/// Floats [`pack`] returns for a weight `[out, inp]`: whole panels, the
/// last one padded with zeros.
///
/// # Panics
/// When that count overflows `usize` (no weight could hold it).
pub fn packed_len(out: usize, inp: usize) -> usize {
    out.div_ceil(PANEL)
        .checked_mul(PANEL * inp)
        .expect("packed matmul: weight too large to pack")
}

/// `w [out, inp]` (row-major) in panels: `packed[(p·inp + k)·PANEL + c] =
/// w[(p·PANEL + c)·inp + k]`, zero where `p·PANEL + c ≥ out`.
pub fn pack(w: &[f32], out: usize, inp: usize) -> Vec<f32> {
    assert_eq!(
        Some(w.len()),
        out.checked_mul(inp),
        "pack: weight is not [{out}, {inp}]"
    );
    let mut packed = Vec::new();
    pack_rows(w, inp, out, inp, &mut packed);
    packed
}

/// [`pack`] of the `[out, inp]` matrix whose row `o` is
/// `src[o·stride..][..inp]` (one head's columns of wider rows), into `dst`.
pub fn pack_rows(src: &[f32], stride: usize, out: usize, inp: usize, dst: &mut Vec<f32>) {
    assert!(inp > 0, "pack: weight [{out}, 0] has no inputs");
    assert!(
        out == 0 || fits(src.len(), out, stride, inp),
        "pack: {} floats hold no {out} rows of {inp} at stride {stride}",
        src.len()
    );
    dst.clear();
    dst.resize(packed_len(out, inp), 0.0);
    for (p, panel) in dst.chunks_exact_mut(PANEL * inp).enumerate() {
        for c in 0..PANEL.min(out - p * PANEL) {
            let row = &src[(p * PANEL + c) * stride..][..inp];
            for (k, &v) in row.iter().enumerate() {
                panel[k * PANEL + c] = v;
            }
        }
    }
}

/// [`pack`] of a transpose: the `[out, inp]` weight whose column `k` is
/// `src[k·stride..][..out]`, row `k` of an `[inp, out]` matrix (attention's
/// values, multiplied by the probabilities), into `dst`.
pub fn pack_transposed(src: &[f32], stride: usize, out: usize, inp: usize, dst: &mut Vec<f32>) {
    assert!(inp > 0, "pack: weight [{out}, 0] has no inputs");
    assert!(
        out == 0 || fits(src.len(), inp, stride, out),
        "pack: {} floats hold no {inp} rows of {out} at stride {stride}",
        src.len()
    );
    dst.clear();
    dst.resize(packed_len(out, inp), 0.0);
    for (p, panel) in dst.chunks_exact_mut(PANEL * inp).enumerate() {
        let cols = PANEL.min(out - p * PANEL);
        for (k, step) in panel.chunks_exact_mut(PANEL).enumerate() {
            step[..cols].copy_from_slice(&src[k * stride + p * PANEL..][..cols]);
        }
    }
}

/// Whether `len` floats hold `rows` rows of `width`, `stride` apart.
fn fits(len: usize, rows: usize, stride: usize, width: usize) -> bool {
    width <= stride
        && (rows - 1)
            .checked_mul(stride)
            .and_then(|n| n.checked_add(width))
            .is_some_and(|n| n <= len)
}

/// Whole panels of a row-major output `y [rows, out]`, borrowed mutably:
/// the columns [`packed_matmul`] writes. [`Self::split`] cuts them into
/// disjoint ranges that threads fill at once, each reading only its own
/// panels of the weight.
pub struct Columns<'a> {
    y: *mut f32,
    len: usize,
    out: usize,
    panels: Range<usize>,
    _y: PhantomData<&'a mut [f32]>,
}

// SAFETY: a `Columns` is the only handle on its panels' columns of `y`
// (`all` borrows `y` mutably, `split` hands out disjoint ranges), so moving
// it to another thread is moving a `&mut` to those elements.
unsafe impl Send for Columns<'_> {}

impl<'a> Columns<'a> {
    /// Every column of `y`, `out` floats per row.
    ///
    /// # Panics
    /// When `out` is 0 or does not divide `y.len()`.
    pub fn all(y: &'a mut [f32], out: usize) -> Self {
        assert!(
            out > 0 && y.len().is_multiple_of(out),
            "packed matmul: y is not [_, {out}]"
        );
        Self {
            y: y.as_mut_ptr(),
            len: y.len(),
            out,
            panels: 0..out.div_ceil(PANEL),
            _y: PhantomData,
        }
    }

    /// The panels these columns cover.
    pub fn panels(&self) -> Range<usize> {
        self.panels.clone()
    }

    /// At most `n` parts, as even as pairs of panels allow (an AVX-512 step
    /// fills two), none empty unless there are no panels at all.
    pub fn split(self, n: usize) -> Vec<Self> {
        let pairs = self.panels.len().div_ceil(2);
        let n = n.clamp(1, pairs.max(1));
        let mut parts = Vec::with_capacity(n);
        let mut start = self.panels.start;
        for i in 0..n {
            let end = (self.panels.start + 2 * (pairs * (i + 1) / n)).min(self.panels.end);
            parts.push(Self {
                panels: start..end,
                _y: PhantomData,
                ..self
            });
            start = end;
        }
        parts
    }
}

/// `y[r, o] = bias[o] + Σₖ x[r, k] · w[o, k]` for every row `x` holds
/// (`x.len() / inp`) and the columns `y` covers, from `packed` =
/// [`pack`]`(w, out, inp)`. Runs the widest code [`crate::isa`] allows.
///
/// # Panics
/// When the lengths do not fit `inp`, `out` and each other.
pub fn packed_matmul(
    x: &[f32],
    inp: usize,
    packed: &[f32],
    out: usize,
    bias: Option<&[f32]>,
    y: Columns,
) {
    assert!(
        inp > 0 && x.len().is_multiple_of(inp),
        "packed matmul: x is not [_, {inp}]"
    );
    let rows = x.len() / inp;
    assert_eq!(
        packed.len(),
        packed_len(out, inp),
        "packed matmul: weight is not packed [{out}, {inp}]"
    );
    // `Columns::all` checked that `out` divides `y`'s length, so this is exact.
    assert!(
        y.out == out && y.len / out == rows,
        "packed matmul: y is not [{rows}, {out}]"
    );
    if let Some(b) = bias {
        assert_eq!(b.len(), out, "packed matmul: bias is not [{out}]");
    }
    let job = Job {
        x,
        inp,
        rows,
        packed,
        out,
        bias,
        y: y.y,
    };
    #[cfg(target_arch = "x86_64")]
    match crate::isa() {
        // SAFETY: `isa` names no set wider than the CPU has; the lengths
        // are checked above and `y` owns its panels' columns.
        crate::Isa::Avx512 => return unsafe { x86::matmul_avx512(&job, y.panels) },
        // SAFETY: as above.
        crate::Isa::Avx2Fma => return unsafe { x86::matmul_avx2(&job, y.panels) },
        crate::Isa::Baseline => {}
    }
    // SAFETY: as above.
    unsafe { matmul_plain(&job, y.panels) }
}

/// One product's operands, checked by [`packed_matmul`].
struct Job<'a> {
    x: &'a [f32],
    inp: usize,
    rows: usize,
    packed: &'a [f32],
    out: usize,
    bias: Option<&'a [f32]>,
    y: *mut f32,
}

/// The same sums in plain Rust, one output at a time (no fused multiply-add:
/// without FMA hardware `mul_add` is a library call).
///
/// # Safety
/// `job.y` holds `rows · out` floats and the caller owns `panels`' columns.
unsafe fn matmul_plain(job: &Job, panels: Range<usize>) {
    let (inp, out) = (job.inp, job.out);
    for (r, xr) in job.x.chunks_exact(inp).enumerate() {
        for o in panels.start * PANEL..(panels.end * PANEL).min(out) {
            let panel = &job.packed[(o / PANEL) * PANEL * inp..];
            let c = o % PANEL;
            let mut acc = job.bias.map_or(0.0, |b| b[o]);
            for (k, &xv) in xr.iter().enumerate() {
                acc += xv * panel[k * PANEL + c];
            }
            *job.y.add(r * out + o) = acc;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Job, DEPTH, PANEL, ROWS};
    use std::arch::x86_64::*;
    use std::ops::Range;

    /// The first `n` floats of `src` (a partial panel's bias) in a full
    /// panel, zeros after.
    fn padded(src: &[f32], n: usize) -> [f32; PANEL] {
        let mut v = [0.0; PANEL];
        v[..n].copy_from_slice(&src[..n]);
        v
    }

    /// Up to [`ROWS`] rows of `x` against `DEPTH` steps of `panels` (1 or 2)
    /// adjacent panels: where they start, the bias their sums start from
    /// (both panels' columns, zeros past `out`), and their [`Tile`].
    #[derive(Clone, Copy)]
    struct Block {
        x: *const f32,
        w: *const f32,
        y: *mut f32,
        rows: usize,
        panels: usize,
        bias: [f32; 2 * PANEL],
        t: Tile,
    }

    /// Calls `f` for every block of `panels`, `step` panels at a time (a last
    /// odd one alone), panel by panel: each panel's sums are finished over
    /// all of `k` while its slice of the weight is still in L1.
    fn blocks(job: &Job, panels: Range<usize>, step: usize, mut f: impl FnMut(Block)) {
        let Job {
            x,
            inp,
            rows,
            packed,
            out,
            bias,
            y,
        } = *job;
        let bias_of = |q: usize| match bias {
            Some(b) if q * PANEL < out => padded(&b[q * PANEL..], PANEL.min(out - q * PANEL)),
            _ => [0.0; PANEL],
        };
        let mut p = panels.start;
        while p < panels.end {
            let n = step.min(panels.end - p);
            let cols = (n * PANEL).min(out - p * PANEL);
            let mut b = [0.0; 2 * PANEL];
            b[..PANEL].copy_from_slice(&bias_of(p));
            if n == 2 {
                b[PANEL..].copy_from_slice(&bias_of(p + 1));
            }
            for k0 in (0..inp).step_by(DEPTH) {
                let t = Tile {
                    inp,
                    depth: DEPTH.min(inp - k0),
                    out,
                    cols,
                    carry: k0 > 0,
                };
                for r in (0..rows).step_by(ROWS) {
                    // In bounds: `packed_matmul` checked every length.
                    f(Block {
                        x: x[r * inp + k0..].as_ptr(),
                        w: packed[(p * inp + k0) * PANEL..].as_ptr(),
                        y: y.wrapping_add(r * out + p * PANEL),
                        rows: ROWS.min(rows - r),
                        panels: n,
                        bias: b,
                        t,
                    });
                }
            }
            p += n;
        }
    }

    /// Runs `$call` with the const `$R` equal to `$n` (1 to [`ROWS`]).
    macro_rules! with_rows {
        ($n:expr, $R:ident => $call:expr) => {
            with_rows!(@arms $n, $R => $call; 6, 5, 4, 3, 2)
        };
        (@arms $n:expr, $R:ident => $call:expr; $($rows:literal),*) => {
            match $n {
                $($rows => {
                    const $R: usize = $rows;
                    $call
                })*
                _ => {
                    const $R: usize = 1;
                    $call
                }
            }
        };
    }

    /// # Safety
    /// The CPU has AVX2 and FMA; `job` is as [`super::packed_matmul`]
    /// checks it, and the caller owns `panels`' columns of `job.y`.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn matmul_avx2(job: &Job, panels: Range<usize>) {
        // SAFETY: the block lies within `job`'s checked operands and the
        // caller's columns; the CPU has what `block_avx2` enables.
        blocks(job, panels, 1, |b| unsafe {
            with_rows!(b.rows, R => block_avx2::<R>(b))
        });
    }

    /// `R` rows of `x` (row stride `inp`) against `depth` steps of one
    /// panel, sums from the bias (or, when `carry`, from what `y` holds),
    /// written to the first `cols` columns of `R` rows of `y` (row stride `out`).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block_avx2<const R: usize>(b: Block) {
        let Block { x, w, y, t, .. } = b;
        let init = [
            _mm256_loadu_ps(b.bias.as_ptr()),
            _mm256_loadu_ps(b.bias.as_ptr().add(8)),
        ];
        let mut acc = [init; R];
        if t.carry {
            for (i, a) in acc.iter_mut().enumerate() {
                let row = y.add(i * t.out);
                *a = if t.cols == PANEL {
                    [_mm256_loadu_ps(row), _mm256_loadu_ps(row.add(8))]
                } else {
                    let v = t.load(row);
                    [
                        _mm256_loadu_ps(v.as_ptr()),
                        _mm256_loadu_ps(v.as_ptr().add(8)),
                    ]
                };
            }
        }
        for k in 0..t.depth {
            let w0 = _mm256_loadu_ps(w.add(k * PANEL));
            let w1 = _mm256_loadu_ps(w.add(k * PANEL + 8));
            for (i, a) in acc.iter_mut().enumerate() {
                let xv = _mm256_broadcast_ss(&*x.add(i * t.inp + k));
                a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
                a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
            }
        }
        for (i, a) in acc.iter().enumerate() {
            let row = y.add(i * t.out);
            if t.cols == PANEL {
                _mm256_storeu_ps(row, a[0]);
                _mm256_storeu_ps(row.add(8), a[1]);
            } else {
                let mut v = [0.0f32; 2 * PANEL];
                _mm256_storeu_ps(v.as_mut_ptr(), a[0]);
                _mm256_storeu_ps(v.as_mut_ptr().add(8), a[1]);
                t.store(&v, row);
            }
        }
    }

    /// # Safety
    /// The CPU has AVX-512F; otherwise as [`matmul_avx2`].
    #[target_feature(enable = "avx512f")]
    pub unsafe fn matmul_avx512(job: &Job, panels: Range<usize>) {
        // Two panels at a time (two vectors per row).
        // SAFETY: as in `matmul_avx2`.
        blocks(job, panels, 2, |b| unsafe {
            if b.panels == 2 {
                with_rows!(b.rows, R => block_avx512::<R, 2>(b))
            } else {
                with_rows!(b.rows, R => block_avx512::<R, 1>(b))
            }
        });
    }

    /// `R` rows of `x` against `depth` steps of `P` adjacent panels (`P` ≤ 2,
    /// one vector each), as [`block_avx2`] does with one.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block_avx512<const R: usize, const P: usize>(b: Block) {
        let Block { x, w, y, t, .. } = b;
        let init = [
            _mm512_loadu_ps(b.bias.as_ptr()),
            _mm512_loadu_ps(b.bias.as_ptr().add(PANEL)),
        ];
        let mut acc = [init; R];
        if t.carry {
            for (i, a) in acc.iter_mut().enumerate() {
                let row = y.add(i * t.out);
                *a = if t.cols == P * PANEL {
                    [
                        _mm512_loadu_ps(row),
                        _mm512_loadu_ps(row.add((P - 1) * PANEL)),
                    ]
                } else {
                    let v = t.load(row);
                    [
                        _mm512_loadu_ps(v.as_ptr()),
                        _mm512_loadu_ps(v.as_ptr().add(PANEL)),
                    ]
                };
            }
        }
        // Only a block of two panels has a second one to point at.
        let w1 = if P == 2 { w.add(PANEL * t.inp) } else { w };
        for k in 0..t.depth {
            let v0 = _mm512_loadu_ps(w.add(k * PANEL));
            let v1 = if P == 2 {
                _mm512_loadu_ps(w1.add(k * PANEL))
            } else {
                v0
            };
            for (i, a) in acc.iter_mut().enumerate() {
                let xv = _mm512_set1_ps(*x.add(i * t.inp + k));
                a[0] = _mm512_fmadd_ps(xv, v0, a[0]);
                if P == 2 {
                    a[1] = _mm512_fmadd_ps(xv, v1, a[1]);
                }
            }
        }
        for (i, a) in acc.iter().enumerate() {
            let row = y.add(i * t.out);
            if t.cols == P * PANEL {
                _mm512_storeu_ps(row, a[0]);
                if P == 2 {
                    _mm512_storeu_ps(row.add(PANEL), a[1]);
                }
            } else {
                let mut v = [0.0f32; 2 * PANEL];
                _mm512_storeu_ps(v.as_mut_ptr(), a[0]);
                _mm512_storeu_ps(v.as_mut_ptr().add(PANEL), a[1]);
                t.store(&v, row);
            }
        }
    }

    /// Where a block's rows of sums live: `x`'s and `y`'s row strides, the
    /// steps of `k` this pass runs, the columns of `y` it owns, and whether
    /// earlier passes left partial sums there.
    #[derive(Clone, Copy)]
    struct Tile {
        inp: usize,
        depth: usize,
        out: usize,
        cols: usize,
        carry: bool,
    }

    impl Tile {
        /// The block's columns of one row of `y`, zeros after them.
        ///
        /// # Safety
        /// `row` points at `cols` floats.
        #[inline(always)]
        unsafe fn load(self, row: *const f32) -> [f32; 2 * PANEL] {
            let mut v = [0.0; 2 * PANEL];
            std::ptr::copy_nonoverlapping(row, v.as_mut_ptr(), self.cols);
            v
        }

        /// The first `cols` of `v` to one row of `y`.
        ///
        /// # Safety
        /// `row` points at `cols` writable floats.
        #[inline(always)]
        unsafe fn store(self, v: &[f32; 2 * PANEL], row: *mut f32) {
            std::ptr::copy_nonoverlapping(v.as_ptr(), row, self.cols);
        }
    }
}
