//! Synthetic camera frames (a gradient with a moving square) for the CLI
//! and tests: exercises decoding, resizing and the motion encoding.

use fibvla_proto::v1 as pb;
use std::io::Cursor;

/// How [`image()`] puts a frame into a protobuf image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Encoding {
    /// JPEG (lossy).
    Jpeg,
    /// PNG (lossless).
    Png,
    /// Uncompressed RGB, 8 bits per channel, row-major (`raw_rgb`).
    Raw,
}

/// An RGB frame for `step`, `width × height`.
pub fn frame(step: u64, width: u32, height: u32, seed: u32) -> image::RgbImage {
    let side = (width.min(height) / 6).max(2);
    let span = width.saturating_sub(side).max(1) as u64;
    let x0 = ((step * 3 + seed as u64 * 7) % span) as u32;
    let y0 = height / 3;
    image::RgbImage::from_fn(width, height, |x, y| {
        if x >= x0 && x < x0 + side && y >= y0 && y < y0 + side {
            image::Rgb([230, 200, 40])
        } else {
            image::Rgb([
                (x * 255 / width.max(1)) as u8 / 3,
                (y * 255 / height.max(1)) as u8 / 3,
                60,
            ])
        }
    })
}

/// The frame as a protobuf image in the given encoding.
pub fn image(camera: &str, img: &image::RgbImage, enc: Encoding) -> pb::Image {
    let (w, h) = img.dimensions();
    let data = match enc {
        Encoding::Raw => pb::image::Data::RawRgb(img.as_raw().clone().into()),
        Encoding::Png | Encoding::Jpeg => {
            let mut out = Cursor::new(Vec::new());
            let fmt = if enc == Encoding::Png {
                image::ImageFormat::Png
            } else {
                image::ImageFormat::Jpeg
            };
            // Encoding an in-memory RGB buffer cannot fail.
            let _ = img.write_to(&mut out, fmt);
            let bytes = out.into_inner().into();
            if enc == Encoding::Png {
                pb::image::Data::Png(bytes)
            } else {
                pb::image::Data::Jpeg(bytes)
            }
        }
    };
    pb::Image {
        camera: camera.to_string(),
        width: w,
        height: h,
        data: Some(data),
    }
}

/// A full observation for `step` with every camera and a smooth state.
pub fn observation(
    session_id: &str,
    step: u64,
    cameras: &[String],
    state_dim: usize,
    size: (u32, u32),
    enc: Encoding,
) -> pb::Observation {
    pb::Observation {
        session_id: session_id.to_string(),
        step,
        images: cameras
            .iter()
            .enumerate()
            .map(|(i, c)| image(c, &frame(step, size.0, size.1, i as u32), enc))
            .collect(),
        state: (0..state_dim)
            .map(|d| ((step as f32) * 0.05 + d as f32).sin())
            .collect(),
        prompt: None,
        rtc_delay: None,
        resent: false,
    }
}
