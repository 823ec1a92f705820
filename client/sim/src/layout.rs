//! Random layouts of objects with a minimum pairwise separation.

use super::geom::{Rect, Vec2};
use super::rng::SimRng;

/// Rejection-sampling attempts per point before the whole layout restarts.
const TRIES_PER_POINT: usize = 200;
/// Restarts before falling back to the deterministic spread layout.
const RESTARTS: usize = 50;

/// `N` points uniformly in `region`, pairwise at least `min_sep` apart.
///
/// Rejection sampling with a bounded budget: `reset` must not loop forever,
/// so if the budget runs out (only for configs near infeasibility) a spread
/// layout along the region's longer axis is returned. Configs validate with
/// [`spread_is_feasible`], which guarantees that fallback is itself valid.
pub fn sample_separated<const N: usize>(
    region: &Rect,
    min_sep: f32,
    rng: &mut SimRng,
) -> [Vec2; N] {
    for _ in 0..RESTARTS {
        let mut pts = [Vec2::default(); N];
        let mut placed = 0;
        for _ in 0..TRIES_PER_POINT * N {
            let p = region.sample(rng);
            if pts[..placed].iter().all(|q| q.dist(p) >= min_sep) {
                pts[placed] = p;
                placed += 1;
                if placed == N {
                    return pts;
                }
            }
        }
    }
    spread(region)
}

/// `N` points evenly spaced along the region's longer mid-line, ends included.
fn spread<const N: usize>(region: &Rect) -> [Vec2; N] {
    let mut pts = [Vec2::default(); N];
    let (w, h) = (region.max.x - region.min.x, region.max.y - region.min.y);
    let mid = Vec2::new(
        (region.min.x + region.max.x) / 2.0,
        (region.min.y + region.max.y) / 2.0,
    );
    for (i, p) in pts.iter_mut().enumerate() {
        let f = if N > 1 {
            i as f32 / (N - 1) as f32
        } else {
            0.5
        };
        *p = if w >= h {
            Vec2::new(region.min.x + f * w, mid.y)
        } else {
            Vec2::new(mid.x, region.min.y + f * h)
        };
    }
    pts
}

/// Whether `n` points at `min_sep` fit along the region's longer side (a
/// sufficient condition for a layout to exist).
pub fn spread_is_feasible(region: &Rect, n: usize, min_sep: f32) -> bool {
    let long = (region.max.x - region.min.x).max(region.max.y - region.min.y);
    region.is_valid() && min_sep >= 0.0 && long >= min_sep * n.saturating_sub(1) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_are_inside_and_separated() {
        let region = Rect::new(-0.75, -0.55, 0.75, 0.45);
        for seed in 0..300 {
            let pts: [Vec2; 3] = sample_separated(&region, 0.5, &mut SimRng::new(seed));
            for (i, p) in pts.iter().enumerate() {
                assert!(region.contains(*p));
                for q in &pts[i + 1..] {
                    assert!(p.dist(*q) >= 0.5);
                }
            }
        }
    }

    #[test]
    fn infeasible_budget_falls_back_to_a_valid_spread() {
        // Exactly feasible only along the long side: rejection almost never
        // succeeds, the fallback must still satisfy the separation.
        let region = Rect::new(0.0, 0.0, 1.0, 0.0);
        assert!(spread_is_feasible(&region, 3, 0.5));
        let pts: [Vec2; 3] = sample_separated(&region, 0.5, &mut SimRng::new(1));
        assert!(pts[0].dist(pts[1]) >= 0.5 - 1e-6 && pts[1].dist(pts[2]) >= 0.5 - 1e-6);
        assert!(!spread_is_feasible(&region, 3, 0.6));
    }
}
