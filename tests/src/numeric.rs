//! Comparing action chunks from two runs.

/// The largest |a[i] - b[i]| (0 for empty slices); pairs past the shorter
/// slice are not compared.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// The largest difference between two runs' chunks, which must match in
/// count and size.
pub fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len(), "chunk counts differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            assert_eq!(x.len(), y.len(), "chunk sizes differ");
            max_abs_diff(x, y)
        })
        .fold(0f32, f32::max)
}
