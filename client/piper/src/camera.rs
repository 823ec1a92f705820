//! Camera sources for the bridge: a trait that yields one RGB frame per
//! observation step, a synthetic test-pattern source (tests, `--sim`,
//! bring-up without cameras) and, with the `v4l2` feature, V4L2 devices
//! (`v4l2`).

use serde::{Deserialize, Serialize};
use thiserror::Error;

use fibvla_proto::v1 as pb;

use fibvla_client::synthetic;

/// Why a camera could not be opened or read.
#[derive(Debug, Error)]
pub enum CameraError {
    /// Opening or capturing failed.
    #[error("camera {camera}: {reason}")]
    Grab {
        /// The camera's name.
        camera: String,
        /// What failed.
        reason: String,
    },
    /// A `[[camera]]` entry fails its checks.
    #[error("invalid camera config: {0}")]
    Invalid(String),
    #[error("camera {camera}: {device} is a V4L2 camera, and this build has no V4L2 support (build fibvla-piper with `--features v4l2`, on Linux)")]
    /// A V4L2 source was configured, but this build cannot capture from it.
    NoV4l2 {
        /// The camera's name.
        camera: String,
        /// The configured device.
        device: String,
    },
}

/// One `[[camera]]` entry of the Piper config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// The model's camera name (one of the served policy's `cameras`).
    pub name: String,
    /// Where its frames come from (default: the test pattern).
    #[serde(default)]
    pub source: SourceConfig,
    /// Width of the frames sent, pixels (default 224); captures of another
    /// size are resized to it.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Height of the frames sent, pixels (default 224).
    #[serde(default = "default_height")]
    pub height: u32,
    /// Frame rate asked of a live camera (the newest frame is sent each step).
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// What to ask a V4L2 camera for; `auto`: MJPEG, else YUYV.
    #[serde(default)]
    pub pixel_format: PixelFormat,
}

/// The pixel format asked of a V4L2 camera (`pixel_format` in `[[camera]]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelFormat {
    /// MJPEG if the camera offers it, else YUYV.
    #[default]
    Auto,
    /// Motion JPEG: each buffer is a JPEG.
    Mjpeg,
    /// YUYV 4:2:2 (needs an even width).
    Yuyv,
}

/// Where a camera's frames come from. In TOML either a string,
/// `"test-pattern"` or `"v4l2:/dev/video0"`, or a table,
/// `{ kind = "test_pattern" }` or `{ kind = "v4l2", device = "/dev/video0" }`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SourceSpec", into = "String")]
pub enum SourceConfig {
    /// A gradient with a moving square (`synthetic::frame`), one per camera.
    #[default]
    TestPattern,
    /// A V4L2 capture device (needs the `v4l2` feature).
    V4l2 {
        /// Device path, e.g. `/dev/video0`.
        device: String,
    },
}

#[derive(Deserialize)]
#[serde(untagged)]
enum SourceSpec {
    Text(String),
    Table(SourceTable),
}

#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum SourceTable {
    TestPattern,
    V4l2 { device: String },
}

impl TryFrom<SourceSpec> for SourceConfig {
    type Error = String;

    fn try_from(s: SourceSpec) -> Result<Self, String> {
        match s {
            SourceSpec::Text(t) => t.parse(),
            SourceSpec::Table(SourceTable::TestPattern) => Ok(Self::TestPattern),
            SourceSpec::Table(SourceTable::V4l2 { device }) => format!("v4l2:{device}").parse(),
        }
    }
}

impl std::str::FromStr for SourceConfig {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once(':') {
            None if s == "test-pattern" => Ok(Self::TestPattern),
            Some(("v4l2", dev)) if dev.starts_with('/') => Ok(Self::V4l2 {
                device: dev.to_string(),
            }),
            _ => Err(format!(
                "camera source {s:?}: expected \"test-pattern\" or \"v4l2:/dev/videoN\""
            )),
        }
    }
}

impl std::fmt::Display for SourceConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TestPattern => f.write_str("test-pattern"),
            Self::V4l2 { device } => write!(f, "v4l2:{device}"),
        }
    }
}

impl From<SourceConfig> for String {
    fn from(s: SourceConfig) -> Self {
        s.to_string()
    }
}

/// How frames travel to the server.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageEncoding {
    /// Smallest on the wire; lossy.
    #[default]
    Jpeg,
    /// Lossless, larger.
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
fn default_fps() -> u32 {
    30
}

/// Largest accepted side; bigger frames only cost bandwidth (the server resizes).
const MAX_SIDE: u32 = 4096;

impl CameraConfig {
    /// A `width` × `height` test-pattern camera named `name`, at the default fps.
    pub fn test_pattern(name: &str, width: u32, height: u32) -> Self {
        Self {
            name: name.to_string(),
            source: SourceConfig::TestPattern,
            width,
            height,
            fps: default_fps(),
            pixel_format: PixelFormat::Auto,
        }
    }

    /// Checks a non-empty name, 1..=4096 pixels per side, 1..=240 fps, and an even width for YUYV.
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
        if !(1..=240).contains(&self.fps) {
            return Err(format!(
                "camera {}: fps = {} must be in 1..=240",
                self.name, self.fps
            ));
        }
        if self.pixel_format == PixelFormat::Yuyv && !self.width.is_multiple_of(2) {
            return Err(format!("camera {}: YUYV needs an even width", self.name));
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
    /// `width` × `height` frames named `name`; `seed` makes cameras differ.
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
            let cam: Box<dyn CameraSource> = match &c.source {
                SourceConfig::TestPattern => {
                    Box::new(TestPattern::new(&c.name, c.width, c.height, seed))
                }
                SourceConfig::V4l2 { device } => open_v4l2(c, device)?,
            };
            Ok(cam)
        })
        .collect()
}

#[cfg(all(feature = "v4l2", target_os = "linux"))]
fn open_v4l2(c: &CameraConfig, device: &str) -> Result<Box<dyn CameraSource>, CameraError> {
    Ok(Box::new(super::v4l2::V4l2Camera::open(c, device)?))
}

#[cfg(not(all(feature = "v4l2", target_os = "linux")))]
fn open_v4l2(c: &CameraConfig, device: &str) -> Result<Box<dyn CameraSource>, CameraError> {
    Err(CameraError::NoV4l2 {
        camera: c.name.clone(),
        device: device.to_string(),
    })
}

/// Every camera of `cfg` with its source replaced by the test pattern
/// (`fibvla-piper bridge --test-pattern`: bring-up without cameras).
pub fn test_patterns(cfg: &[CameraConfig]) -> Vec<CameraConfig> {
    cfg.iter()
        .map(|c| CameraConfig {
            source: SourceConfig::TestPattern,
            ..c.clone()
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

    #[derive(Deserialize)]
    struct One {
        camera: CameraConfig,
    }

    fn parse(toml_text: &str) -> Result<CameraConfig, String> {
        toml::from_str::<One>(toml_text)
            .map(|o| o.camera)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn sources_parse_as_strings_or_tables() {
        let v4l2 = SourceConfig::V4l2 {
            device: "/dev/video4".into(),
        };
        let c = parse("[camera]\nname = \"c\"\nsource = \"v4l2:/dev/video4\"\nwidth = 640\nheight = 480\nfps = 15\npixel_format = \"yuyv\"\n").unwrap();
        assert_eq!(c.source, v4l2);
        assert_eq!(
            (c.width, c.height, c.fps, c.pixel_format),
            (640, 480, 15, PixelFormat::Yuyv)
        );
        let t = parse(
            "[camera]\nname = \"c\"\nsource = { kind = \"v4l2\", device = \"/dev/video4\" }\n",
        )
        .unwrap();
        assert_eq!(t.source, v4l2);
        assert_eq!((t.fps, t.pixel_format), (30, PixelFormat::Auto));
        for text in ["\"test-pattern\"", "{ kind = \"test_pattern\" }"] {
            let c = parse(&format!("[camera]\nname = \"c\"\nsource = {text}\n")).unwrap();
            assert_eq!(c.source, SourceConfig::TestPattern, "{text}");
        }
        assert_eq!(
            parse("[camera]\nname = \"c\"\n").unwrap().source,
            SourceConfig::TestPattern
        );
        for bad in [
            "\"v4l2:video0\"",
            "\"webcam\"",
            "\"v4l2:\"",
            "{ kind = \"v4l2\" }",
            "{ kind = \"usb\" }",
        ] {
            assert!(
                parse(&format!("[camera]\nname = \"c\"\nsource = {bad}\n")).is_err(),
                "{bad}"
            );
        }
        assert!(parse("[camera]\nname = \"c\"\npixel_format = \"h264\"\n").is_err());
        // Written back as the string form.
        assert_eq!(
            toml::to_string(&c)
                .unwrap()
                .lines()
                .find(|l| l.starts_with("source")),
            Some("source = \"v4l2:/dev/video4\"")
        );
    }

    #[test]
    fn a_missing_v4l2_device_is_named_in_the_error() {
        let mut c = CameraConfig::test_pattern("cam_wrist", 64, 48);
        c.source = "v4l2:/dev/video-missing-9".parse().unwrap();
        let msg = match open_cameras(&[c.clone()]) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("opened a missing camera"),
        };
        assert!(
            msg.contains("/dev/video-missing-9") && msg.contains("cam_wrist"),
            "{msg}"
        );
        let swapped = test_patterns(&[c]);
        assert_eq!(swapped[0].source, SourceConfig::TestPattern);
        assert_eq!(swapped[0].name, "cam_wrist");
        assert!(open_cameras(&swapped).is_ok());
    }

    #[test]
    fn bad_sizes_are_refused() {
        for (w, h) in [(0, 10), (10, 0), (5000, 10)] {
            let c = CameraConfig::test_pattern("c", w, h);
            assert!(open_cameras(&[c]).is_err(), "{w}x{h}");
        }
        let unnamed = CameraConfig::test_pattern("", 8, 8);
        assert!(unnamed.validate().is_err());
        let mut slow = CameraConfig::test_pattern("c", 8, 8);
        slow.fps = 0;
        assert!(slow.validate().is_err());
    }
}
