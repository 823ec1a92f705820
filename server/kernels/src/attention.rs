//! One attention head without a mask, `softmax(scale · q kᵀ) v`, through
//! [`packed`](crate::packed)'s product: the keys packed as a weight of `tk`
//! outputs, the values (transposed) as one of `d`. For the vision tower's
//! many small heads (256 tokens of 64 or 72 dimensions), which a general
//! batched matmul runs as products too small to pay for its packing, each
//! split over every thread. Here one thread runs a whole head, from
//! buffers it keeps between heads.

use crate::packed::{pack_rows, pack_transposed, packed_matmul, Columns};

/// A head's rows in a wider matrix: row `r` is `data[r·stride..][..d]`.
#[derive(Debug, Clone, Copy)]
pub struct HeadRows<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub stride: usize,
}

/// What [`attend`] writes between its products, kept by the caller so
/// that a thread running many heads allocates once.
#[derive(Debug, Default)]
pub struct Scratch {
    queries: Vec<f32>,
    keys: Vec<f32>,
    scores: Vec<f32>,
    probs: Vec<f32>,
    values: Vec<f32>,
}

/// `out [q.rows, d] = softmax(scale · q kᵀ) v`. Each score sums over the
/// `d` dimensions in order from 0, each row of probabilities is
/// [`crate::scaled_softmax_row`]'s, and each output sums over the keys in
/// order: the arithmetic of the two matmuls and the softmax between them.
///
/// # Panics
/// When `k` and `v` differ in rows, `out` is not `q.rows · d` long, or a
/// head's rows do not fit its data.
pub fn attend(
    q: HeadRows,
    k: HeadRows,
    v: HeadRows,
    d: usize,
    scale: f32,
    out: &mut [f32],
    s: &mut Scratch,
) {
    let (tq, tk) = (q.rows, k.rows);
    assert_eq!(tk, v.rows, "attention: {tk} keys but {} values", v.rows);
    assert_eq!(out.len(), tq * d, "attention: out is not [{tq}, {d}]");
    if tq == 0 {
        return;
    }
    s.queries.clear();
    for r in 0..tq {
        s.queries.extend_from_slice(&q.data[r * q.stride..][..d]);
    }
    pack_rows(k.data, k.stride, tk, d, &mut s.keys);
    s.scores.resize(tq * tk, 0.0);
    packed_matmul(
        &s.queries,
        d,
        &s.keys,
        tk,
        None,
        Columns::all(&mut s.scores, tk),
    );
    s.probs.resize(tq * tk, 0.0);
    for (src, dst) in s.scores.chunks_exact(tk).zip(s.probs.chunks_exact_mut(tk)) {
        crate::scaled_softmax_row(src, scale, &[], dst);
    }
    pack_transposed(v.data, v.stride, d, tk, &mut s.values);
    packed_matmul(&s.probs, tk, &s.values, d, None, Columns::all(out, d));
}
