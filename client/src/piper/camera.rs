//! Camera sources for the bridge: a trait that yields one RGB frame per
//! observation step, and a synthetic test-pattern source (tests, `--sim`,
//! bring-up without cameras). Real cameras plug in behind the same trait.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use fibvla_proto::v1 as pb;

use crate::synthetic;

#[derive(Debug, Error)]
pub enum CameraError {
    #[error("camera {camera}: {reason}")]
    Grab { camera: String, reason: String },
    #[error("invalid camera config: {0}")]
    Invalid(String),
}

/// One `[[camera]]` entry of the Piper config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// The model's camera name (one of the served policy's `cameras`).
    pub name: String,
    #[serde(default)]
    pub source: SourceConfig,
    #[serde(default = "default_width")]
    pub width: u32,
    #[serde(default = "default_height")]
    pub height: u32,
}

/// Where a camera's frames come from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SourceConfig {
    /// A gradient with a moving square (`synthetic::frame`), one per camera.
    #[default]
    TestPattern,
}

/// How frames travel to the server.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoding {
    /// Smallest on the wire; lossy.
    #[default]
    Jpeg,
    Png,
    /// Exact pixels, `width × height × 3` bytes per frame.
    Raw,
}

impl From<ImageEncoding> for synthetic::Encoding {
    fn from(e: ImageEncoding) -> Self {
        match e {
            ImageEncoding::Jpeg => synthetic::Encoding::Jpeg,
            ImageEncoding::Png => synthetic::Encoding::Png,
            ImageEncoding::Raw => synthetic::Encoding::Raw,
        }
    }
}

fn default_width() -> u32 {
    224
}
fn default_height() -> u32 {
    224
}

/// Largest accepted side; bigger frames only cost bandwidth (the server resizes).
const MAX_SIDE: u32 = 4096;

impl CameraConfig {
    pub fn test_pattern(name: &str, width: u32, height: u32) -> Self {
        Self {
            name: name.to_string(),
            source: SourceConfig::TestPattern,
            width,
            height,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.name.is_empty() {
            return Err("camera: name must not be empty".into());
        }
        if !(1..=MAX_SIDE).contains(&self.width) || !(1..=MAX_SIDE).contains(&self.height) {
            return Err(format!(
                "camera {}: {}x{} must be within 1..={MAX_SIDE} per side",
                self.name, self.width, self.height
            ));
        }
        Ok(())
    }
}

/// A camera the bridge reads once per observation step.
pub trait CameraSource: Send {
    /// The model's camera name.
    fn name(&self) -> &str;
    /// The frame to send with observation `step` (the latest one, for a live camera).
    fn grab(&mut self, step: u64) -> Result<image::RgbImage, CameraError>;
}

/// Synthetic frames that change every step, so the server's history caches
/// and motion encoding see something move.
pub struct TestPattern {
    name: String,
    width: u32,
    height: u32,
    seed: u32,
}

impl TestPattern {
    pub fn new(name: &str, width: u32, height: u32, seed: u32) -> Self {
        Self {
            name: name.to_string(),
            width,
            height,
            seed,
        }
    }
}

impl CameraSource for TestPattern {
    fn name(&self) -> &str {
        &self.name
    }

    fn grab(&mut self, step: u64) -> Result<image::RgbImage, CameraError> {
        Ok(synthetic::frame(step, self.width, self.height, self.seed))
    }
}

/// Opens every configured camera, in config order.
pub fn open_cameras(cfg: &[CameraConfig]) -> Result<Vec<Box<dyn CameraSource>>, CameraError> {
    cfg.iter()
        .enumerate()
        .map(|(i, c)| {
            c.validate().map_err(CameraError::Invalid)?;
            let seed = u32::try_from(i).unwrap_or(u32::MAX);
            let cam: Box<dyn CameraSource> = match c.source {
                SourceConfig::TestPattern => {
                    Box::new(TestPattern::new(&c.name, c.width, c.height, seed))
                }
            };
            Ok(cam)
        })
        .collect()
}

/// One frame of `cam` for `step`, encoded for the wire.
pub fn grab_image(
    cam: &mut dyn CameraSource,
    step: u64,
    enc: ImageEncoding,
) -> Result<pb::Image, CameraError> {
    let img = cam.grab(step)?;
    Ok(synthetic::image(cam.name(), &img, enc.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_pattern_frames_move_and_encode() {
        let cfg = [
            CameraConfig::test_pattern("cam_high", 64, 48),
            CameraConfig::test_pattern("cam_wrist", 32, 32),
        ];
        let mut cams = open_cameras(&cfg).unwrap();
        assert_eq!(cams[1].name(), "cam_wrist");
        let a = cams[0].grab(0).unwrap();
        let b = cams[0].grab(5).unwrap();
        assert_eq!(a.dimensions(), (64, 48));
        assert_ne!(a, b, "the pattern must change between steps");
        let raw = grab_image(cams[1].as_mut(), 3, ImageEncoding::Raw).unwrap();
        assert_eq!(
            (raw.camera.as_str(), raw.width, raw.height),
            ("cam_wrist", 32, 32)
        );
        match raw.data {
            Some(pb::image::Data::RawRgb(d)) => assert_eq!(d.len(), 32 * 32 * 3),
            other => panic!("{other:?}"),
        }
        let jpeg = grab_image(cams[0].as_mut(), 3, ImageEncoding::Jpeg).unwrap();
        assert!(
            matches!(jpeg.data, Some(pb::image::Data::Jpeg(ref d)) if d.starts_with(&[0xFF, 0xD8]))
        );
    }

    #[test]
    fn bad_sizes_are_refused() {
        for (w, h) in [(0, 10), (10, 0), (5000, 10)] {
            let c = CameraConfig::test_pattern("c", w, h);
            assert!(open_cameras(&[c]).is_err(), "{w}x{h}");
        }
        let unnamed = CameraConfig::test_pattern("", 8, 8);
        assert!(unnamed.validate().is_err());
    }
}
