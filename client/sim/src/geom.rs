//! 2-D points and axis-aligned regions in normalised workspace coordinates
//! (x right, y up; the visible workspace is [-1, 1]²).

use serde::{Deserialize, Serialize};
use std::ops::{Add, Mul, Sub};

use super::rng::SimRng;

/// A point or displacement in workspace coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vec2 {
    /// Horizontal coordinate, positive to the right.
    pub x: f32,
    /// Vertical coordinate, positive upward.
    pub y: f32,
}

impl Vec2 {
    /// The vector `(x, y)`.
    pub const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }

    /// Euclidean length.
    pub fn length(self) -> f32 {
        self.x.hypot(self.y)
    }

    /// Euclidean distance to `other`.
    pub fn dist(self, other: Vec2) -> f32 {
        (self - other).length()
    }

    /// Whether both coordinates are finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

impl Add for Vec2 {
    type Output = Vec2;
    fn add(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x + o.x, self.y + o.y)
    }
}

impl Sub for Vec2 {
    type Output = Vec2;
    fn sub(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x - o.x, self.y - o.y)
    }
}

impl Mul<f32> for Vec2 {
    type Output = Vec2;
    fn mul(self, s: f32) -> Vec2 {
        Vec2::new(self.x * s, self.y * s)
    }
}

/// An axis-aligned rectangle `[min.x, max.x] × [min.y, max.y]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    /// Lower-left corner (smallest x and y).
    pub min: Vec2,
    /// Upper-right corner (largest x and y).
    pub max: Vec2,
}

impl Rect {
    /// The rectangle from `(x0, y0)` (lower left) to `(x1, y1)` (upper right).
    pub const fn new(x0: f32, y0: f32, x1: f32, y1: f32) -> Self {
        Self {
            min: Vec2::new(x0, y0),
            max: Vec2::new(x1, y1),
        }
    }

    /// Whether the corners are finite and `min <= max` on both axes.
    pub fn is_valid(&self) -> bool {
        self.min.is_finite()
            && self.max.is_finite()
            && self.min.x <= self.max.x
            && self.min.y <= self.max.y
    }

    /// Whether `p` lies inside or on the border.
    pub fn contains(&self, p: Vec2) -> bool {
        (self.min.x..=self.max.x).contains(&p.x) && (self.min.y..=self.max.y).contains(&p.y)
    }

    /// Whether `other` lies entirely inside `self` (borders included).
    pub fn contains_rect(&self, other: &Rect) -> bool {
        self.contains(other.min) && self.contains(other.max)
    }

    /// The point of the rectangle nearest to `p` (per-axis clamp).
    pub fn clamp(&self, p: Vec2) -> Vec2 {
        Vec2::new(
            p.x.clamp(self.min.x, self.max.x),
            p.y.clamp(self.min.y, self.max.y),
        )
    }

    /// The four corners: lower left, lower right, upper left, upper right.
    pub fn corners(&self) -> [Vec2; 4] {
        [
            self.min,
            Vec2::new(self.max.x, self.min.y),
            Vec2::new(self.min.x, self.max.y),
            self.max,
        ]
    }

    /// The distance from `p` to the farthest point of the rectangle.
    pub fn max_dist_from(&self, p: Vec2) -> f32 {
        self.corners().iter().map(|c| c.dist(p)).fold(0.0, f32::max)
    }

    /// The shortest distance between a point of `self` and one of `other`.
    pub fn gap(&self, other: &Rect) -> f32 {
        let dx = (self.min.x - other.max.x)
            .max(other.min.x - self.max.x)
            .max(0.0);
        let dy = (self.min.y - other.max.y)
            .max(other.min.y - self.max.y)
            .max(0.0);
        dx.hypot(dy)
    }

    /// A point drawn uniformly from the rectangle.
    pub fn sample(&self, rng: &mut SimRng) -> Vec2 {
        Vec2::new(
            rng.range(self.min.x, self.max.x),
            rng.range(self.min.y, self.max.y),
        )
    }
}
