//! Anti-aliased 2-D primitives drawn in workspace coordinates.
//!
//! Coverage is a clamped signed distance at the pixel centre (one pixel of
//! soft edge): cheap, deterministic, and smooth enough that sub-pixel motion
//! changes the image, which the server's motion encoding relies on.

use image::{Rgb, RgbImage};

use super::geom::Vec2;

/// The world window a camera sees: `centre ± half_extent` on the shorter
/// image side (pixels are square).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// World point at the image centre, in workspace units.
    pub centre: Vec2,
    /// Half the world width seen across the shorter image side, in workspace
    /// units.
    pub half_extent: f32,
}

/// Draws into an image through a [`View`].
pub struct Canvas<'a> {
    img: &'a mut RgbImage,
    /// Pixels per world unit.
    scale: f32,
    /// World point at the image centre, and the image centre in pixels.
    centre: Vec2,
    px_centre: Vec2,
}

impl<'a> Canvas<'a> {
    /// A canvas drawing into `img` as seen through `view`.
    pub fn new(img: &'a mut RgbImage, view: View) -> Self {
        let (w, h) = (img.width() as f32, img.height() as f32);
        Self {
            scale: w.min(h) / (2.0 * view.half_extent),
            centre: view.centre,
            px_centre: Vec2::new(w / 2.0, h / 2.0),
            img,
        }
    }

    /// World → continuous pixel coordinates (y flips: image rows go down).
    fn to_px(&self, p: Vec2) -> Vec2 {
        Vec2::new(
            self.px_centre.x + (p.x - self.centre.x) * self.scale,
            self.px_centre.y - (p.y - self.centre.y) * self.scale,
        )
    }

    /// Fills the whole image with `colour`.
    pub fn clear(&mut self, colour: [u8; 3]) {
        for px in self.img.pixels_mut() {
            *px = Rgb(colour);
        }
    }

    /// A filled disc of world radius `radius`.
    pub fn disc(&mut self, centre: Vec2, radius: f32, colour: [u8; 3]) {
        let c = self.to_px(centre);
        let r = radius * self.scale;
        self.fill(c, c, r, colour);
    }

    /// A thick segment with round caps, world `width` across.
    pub fn line(&mut self, a: Vec2, b: Vec2, width: f32, colour: [u8; 3]) {
        let (a, b) = (self.to_px(a), self.to_px(b));
        self.fill(a, b, width * self.scale / 2.0, colour);
    }

    /// Fills the pixels within `r` of segment `a`–`b` (a disc when a == b).
    fn fill(&mut self, a: Vec2, b: Vec2, r: f32, colour: [u8; 3]) {
        if !(a.is_finite() && b.is_finite() && r.is_finite()) || r <= 0.0 {
            return;
        }
        let (w, h) = (self.img.width() as i64, self.img.height() as i64);
        // Bounding box of the shape plus the soft edge, clipped to the image.
        let x0 = ((a.x.min(b.x) - r - 1.0).floor() as i64).max(0);
        let x1 = ((a.x.max(b.x) + r + 1.0).ceil() as i64).min(w - 1);
        let y0 = ((a.y.min(b.y) - r - 1.0).floor() as i64).max(0);
        let y1 = ((a.y.max(b.y) + r + 1.0).ceil() as i64).min(h - 1);
        let ab = b - a;
        let len2 = ab.x * ab.x + ab.y * ab.y;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                let t = if len2 > 0.0 {
                    (((p.x - a.x) * ab.x + (p.y - a.y) * ab.y) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let d = p.dist(a + ab * t);
                let cover = (r + 0.5 - d).clamp(0.0, 1.0);
                if cover > 0.0 {
                    // In range: x, y were clipped to the image above.
                    let px = self.img.get_pixel_mut(x as u32, y as u32);
                    *px = Rgb(blend(px.0, colour, cover));
                }
            }
        }
    }
}

fn blend(under: [u8; 3], over: [u8; 3], alpha: f32) -> [u8; 3] {
    let mut out = [0u8; 3];
    for i in 0..3 {
        let v = under[i] as f32 * (1.0 - alpha) + over[i] as f32 * alpha;
        out[i] = v.round().clamp(0.0, 255.0) as u8;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn canvas_test(f: impl FnOnce(&mut Canvas)) -> RgbImage {
        let mut img = RgbImage::new(64, 64);
        let mut c = Canvas::new(
            &mut img,
            View {
                centre: Vec2::new(0.0, 0.0),
                half_extent: 1.0,
            },
        );
        c.clear([10, 10, 10]);
        f(&mut c);
        img
    }

    #[test]
    fn disc_covers_its_centre_and_not_far_pixels() {
        let img = canvas_test(|c| c.disc(Vec2::new(0.5, 0.5), 0.1, [200, 0, 0]));
        // (0.5, 0.5) → pixel (48, 16): top right quadrant.
        assert_eq!(img.get_pixel(48, 16).0, [200, 0, 0]);
        assert_eq!(img.get_pixel(16, 48).0, [10, 10, 10]);
        assert_eq!(img.get_pixel(48, 26).0, [10, 10, 10]);
    }

    #[test]
    fn line_is_thick_and_offscreen_shapes_are_ignored() {
        let img = canvas_test(|c| {
            c.line(Vec2::new(-0.8, 0.0), Vec2::new(0.8, 0.0), 0.1, [0, 200, 0]);
            c.disc(Vec2::new(50.0, -50.0), 3.0, [255, 255, 255]);
            c.disc(Vec2::new(f32::NAN, 0.0), 3.0, [255, 255, 255]);
        });
        assert_eq!(img.get_pixel(32, 32).0, [0, 200, 0]);
        assert_eq!(img.get_pixel(32, 31).0, [0, 200, 0]);
        assert_eq!(img.get_pixel(32, 40).0, [10, 10, 10]);
        assert_eq!(img.get_pixel(1, 32).0, [10, 10, 10]);
    }
}
