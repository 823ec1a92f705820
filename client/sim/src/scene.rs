//! What every environment shares about cameras and drawing the arm.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::arm::{PlanarArm, PlanarArmConfig};
use super::env::CameraSpec;
use super::geom::Vec2;
use super::render::{Canvas, View};

/// Name of the overhead camera that sees the whole workspace.
pub const TOP_CAMERA: &str = "top";
/// Name of the optional camera centred on the end-effector.
pub const WRIST_CAMERA: &str = "wrist";

/// The top camera sees the workspace [-1, 1]² plus a margin so objects at
/// the border are drawn whole.
const TOP_HALF_EXTENT: f32 = 1.1;
/// The wrist camera is axis-aligned, centred on the end-effector, zoomed in.
const WRIST_HALF_EXTENT: f32 = 0.4;
/// Smallest and largest image side accepted (tiny images cannot show the
/// objects; huge ones are a typo, and would make episodes enormous).
const MIN_SIDE: u32 = 16;
const MAX_SIDE: u32 = 1024;

/// Image size and camera set of an environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneCameraConfig {
    /// Width of every camera's image, in pixels (16..=1024).
    pub width: u32,
    /// Height of every camera's image, in pixels (16..=1024).
    pub height: u32,
    /// Adds the `wrist` camera after `top`.
    pub wrist: bool,
}

impl Default for SceneCameraConfig {
    fn default() -> Self {
        Self {
            width: 64,
            height: 64,
            wrist: false,
        }
    }
}

impl SceneCameraConfig {
    /// Checks both image sides are within 16..=1024 pixels.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |s: u32| (MIN_SIDE..=MAX_SIDE).contains(&s);
        if ok(self.width) && ok(self.height) {
            Ok(())
        } else {
            Err(format!(
                "camera size {}x{} outside {MIN_SIDE}..={MAX_SIDE}",
                self.width, self.height
            ))
        }
    }

    /// The cameras this config gives: `top`, then `wrist` if enabled.
    pub fn specs(&self) -> Vec<CameraSpec> {
        self.views(Vec2::default())
            .into_iter()
            .map(|(name, _)| CameraSpec {
                name: name.to_string(),
                width: self.width,
                height: self.height,
            })
            .collect()
    }

    fn views(&self, ee: Vec2) -> Vec<(&'static str, View)> {
        let mut v = vec![(
            TOP_CAMERA,
            View {
                centre: Vec2::default(),
                half_extent: TOP_HALF_EXTENT,
            },
        )];
        if self.wrist {
            v.push((
                WRIST_CAMERA,
                View {
                    centre: ee,
                    half_extent: WRIST_HALF_EXTENT,
                },
            ));
        }
        v
    }

    /// Renders every camera by running the same scene-drawing closure
    /// through each camera's view.
    pub fn render(&self, ee: Vec2, draw: impl Fn(&mut Canvas)) -> Vec<(String, RgbImage)> {
        self.views(ee)
            .into_iter()
            .map(|(name, view)| {
                let mut img = RgbImage::new(self.width, self.height);
                draw(&mut Canvas::new(&mut img, view));
                (name.to_string(), img)
            })
            .collect()
    }
}

/// Colours of the scene's fixed parts. Chosen by luma (image's Rec. 709
/// weights) so that each object stays distinct in the grey image the
/// server's motion encoding works on; the palette tests enforce the gaps.
pub const BACKGROUND: [u8; 3] = [28, 28, 34]; // luma ≈ 28
/// Colour of the arm's links.
pub const LINK: [u8; 3] = [50, 55, 65]; // luma ≈ 55

const LINK_WIDTH: f32 = 0.07;
/// Radius of the end-effector dot, in workspace units.
pub const EE_RADIUS: f32 = 0.07;

/// Draws the arm: links (optional) then the end-effector dot on top.
pub fn draw_arm(
    c: &mut Canvas,
    cfg: &PlanarArmConfig,
    arm: &PlanarArm,
    links: bool,
    ee_colour: [u8; 3],
) {
    if links {
        let elbow = arm.elbow(cfg);
        c.line(cfg.base, elbow, LINK_WIDTH, LINK);
        c.line(elbow, arm.ee, LINK_WIDTH, LINK);
    }
    c.disc(arm.ee, EE_RADIUS, ee_colour);
}

#[cfg(test)]
pub(crate) mod palette_check {
    use image::{Luma, Pixel, Rgb};

    /// Smallest luma gap between any two colours, by the image crate's own
    /// conversion (what a consumer calling `to_luma8` gets).
    pub fn min_luma_gap(colours: &[[u8; 3]]) -> i32 {
        let luma: Vec<i32> = colours
            .iter()
            .map(|c| {
                let Luma([l]) = Rgb(*c).to_luma();
                l as i32
            })
            .collect();
        let mut gap = i32::MAX;
        for i in 0..luma.len() {
            for j in i + 1..luma.len() {
                gap = gap.min((luma[i] - luma[j]).abs());
            }
        }
        gap
    }
}
