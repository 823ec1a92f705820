//! Image buffers and the pixel operations every layer shares: decoding
//! client images, LeRobot's resize-with-pad (torch's bilinear kernel,
//! reimplemented so results match to ~1e-6), luma, and PNG output.

use std::io::Cursor;
use thiserror::Error;

/// Largest accepted image side, in pixels: anything bigger is a mistake or
/// an attack (a 16k×16k RGB frame is 768 MB).
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// A planar (CHW) float image, `channels` planes of `height × width`.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanarImage {
    /// Number of planes (3 for RGB, 1 for luma).
    pub channels: usize,
    /// Rows, in pixels.
    pub height: usize,
    /// Columns, in pixels.
    pub width: usize,
    /// `channels × height × width` values, plane after plane, each row-major.
    pub data: Vec<f32>,
}

impl PlanarImage {
    /// An all-zero (black) image of the given shape.
    pub fn zeros(channels: usize, height: usize, width: usize) -> Self {
        Self {
            channels,
            height,
            width,
            data: vec![0.0; channels * height * width],
        }
    }

    /// Plane `c`, `height × width` values row-major. Panics if `c >= channels`.
    pub fn plane(&self, c: usize) -> &[f32] {
        let n = self.height * self.width;
        &self.data[c * n..(c + 1) * n]
    }

    /// Plane `c`, mutably. Panics if `c >= channels`.
    pub fn plane_mut(&mut self, c: usize) -> &mut [f32] {
        let n = self.height * self.width;
        &mut self.data[c * n..(c + 1) * n]
    }

    /// HWC u8 pixels (`channels` = 3) to planar floats in [0, 1], as LeRobot
    /// datasets deliver them.
    pub fn from_rgb8(width: usize, height: usize, hwc: &[u8]) -> Self {
        let n = width * height;
        let mut data = vec![0.0f32; 3 * n];
        let (r, rest) = data.split_at_mut(n);
        let (g, b) = rest.split_at_mut(n);
        fibvla_kernels::rgb8_planes(hwc, r, g, b);
        Self {
            channels: 3,
            height,
            width,
            data,
        }
    }

    /// Planar floats in [0, 1] (clamped) to HWC u8, for PNG output.
    pub fn to_rgb8(&self) -> Vec<u8> {
        let n = self.height * self.width;
        let mut out = vec![0u8; n * 3];
        for c in 0..3.min(self.channels) {
            let plane = self.plane(c);
            for i in 0..n {
                out[i * 3 + c] = (plane[i].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        out
    }
}

/// How a client's image bytes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// JPEG, decoded.
    Jpeg,
    /// PNG, decoded.
    Png,
    /// Row-major HWC, 3 bytes per pixel.
    RawRgb,
}

impl ImageFormat {
    /// The format's wire name: `jpeg`, `png` or `raw_rgb`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Jpeg => "jpeg",
            Self::Png => "png",
            Self::RawRgb => "raw_rgb",
        }
    }
}

/// Why a client's image was refused: each variant is the client's input
/// that is wrong.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ImageError {
    /// No bytes were sent; holds the format's name.
    #[error("image is empty (no {0} bytes)")]
    Empty(&'static str),
    /// A declared side is 0 or above [`MAX_IMAGE_SIDE`].
    #[error(
        "image size {width}x{height} is invalid: each side must be between 1 and {MAX_IMAGE_SIDE}"
    )]
    BadSize {
        /// Declared width, in pixels.
        width: u32,
        /// Declared height, in pixels.
        height: u32,
    },
    /// A `raw_rgb` buffer whose length is not `width × height × 3`.
    #[error("raw_rgb has {got} bytes but {width}x{height}x3 = {expected} were expected")]
    RawLength {
        /// Declared width, in pixels.
        width: u32,
        /// Declared height, in pixels.
        height: u32,
        /// Bytes the size implies.
        expected: u64,
        /// Bytes received.
        got: usize,
    },
    /// The encoded bytes could not be decoded.
    #[error("cannot decode {format} image: {reason}")]
    Decode {
        /// The format's name.
        format: &'static str,
        /// The decoder's error.
        reason: String,
    },
    /// The decoded image's size differs from the declared one.
    #[error(
        "decoded {format} image is {actual_w}x{actual_h} but the message says {width}x{height}"
    )]
    SizeMismatch {
        /// The format's name.
        format: &'static str,
        /// Declared width, in pixels.
        width: u32,
        /// Declared height, in pixels.
        height: u32,
        /// Decoded width, in pixels.
        actual_w: u32,
        /// Decoded height, in pixels.
        actual_h: u32,
    },
}

fn check_size(width: u32, height: u32) -> Result<(), ImageError> {
    if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(ImageError::BadSize { width, height });
    }
    Ok(())
}

/// Runs a third-party codec on client bytes. The codecs assert on some
/// malformed inputs instead of returning an error (zune-jpeg 0.5.15, the
/// newest release, panics in its upsampler on a corrupt JPEG our fuzzer
/// found: `server/fuzz/seeds/image_decode/jpeg_upsampler_assert`); here such
/// a panic fails this one image with a decode error and touches nothing
/// else (the closure owns its decoder; `bytes` is only read).
fn contain_decoder_panic<T>(
    format: ImageFormat,
    decode: impl FnOnce() -> Result<T, ImageError>,
) -> Result<T, ImageError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(decode)).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(ImageError::Decode {
            format: format.name(),
            reason: format!("malformed data made the decoder fail ({what})"),
        })
    })
}

/// Decodes client bytes to planar floats in [0, 1]. `width`/`height` are
/// required for raw pixels and, when non-zero, checked for encoded images.
pub fn decode(
    format: ImageFormat,
    bytes: &[u8],
    width: u32,
    height: u32,
) -> Result<PlanarImage, ImageError> {
    if bytes.is_empty() {
        return Err(ImageError::Empty(format.name()));
    }
    match format {
        ImageFormat::RawRgb => {
            check_size(width, height)?;
            let expected = width as u64 * height as u64 * 3;
            if bytes.len() as u64 != expected {
                return Err(ImageError::RawLength {
                    width,
                    height,
                    expected,
                    got: bytes.len(),
                });
            }
            Ok(PlanarImage::from_rgb8(
                width as usize,
                height as usize,
                bytes,
            ))
        }
        ImageFormat::Jpeg | ImageFormat::Png => {
            let img_format = if format == ImageFormat::Jpeg {
                image::ImageFormat::Jpeg
            } else {
                image::ImageFormat::Png
            };
            let decode_err = |e: image::ImageError| ImageError::Decode {
                format: format.name(),
                reason: e.to_string(),
            };
            let decoded = contain_decoder_panic(format, || {
                let mut reader = image::ImageReader::with_format(Cursor::new(bytes), img_format);
                let mut limits = image::Limits::default();
                limits.max_image_width = Some(MAX_IMAGE_SIDE);
                limits.max_image_height = Some(MAX_IMAGE_SIDE);
                limits.max_alloc = Some(512 * 1024 * 1024);
                reader.limits(limits);
                reader.decode().map(|img| img.to_rgb8()).map_err(decode_err)
            })?;
            let (w, h) = decoded.dimensions();
            check_size(w, h)?;
            if (width != 0 || height != 0) && (width != w || height != h) {
                return Err(ImageError::SizeMismatch {
                    format: format.name(),
                    width,
                    height,
                    actual_w: w,
                    actual_h: h,
                });
            }
            Ok(PlanarImage::from_rgb8(
                w as usize,
                h as usize,
                decoded.as_raw(),
            ))
        }
    }
}

/// Source index and weights of torch's linear interpolation along one axis
/// (`align_corners = False`, no antialiasing, float32 arithmetic as in
/// ATen's `compute_indices_weights_linear`).
fn linear_taps(input: usize, output: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|dst| {
            let real = scale * (dst as f32 + 0.5) - 0.5;
            let real = if real < 0.0 { 0.0 } else { real };
            let i0 = (real.floor() as usize).min(input - 1);
            let lambda = (real - i0 as f32).clamp(0.0, 1.0);
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            (i0, i1, 1.0 - lambda, lambda)
        })
        .collect()
}

/// Bilinear resize of every plane, bit-for-bit torch's
/// `F.interpolate(mode="bilinear", align_corners=False)` evaluation order.
pub fn resize_bilinear(img: &PlanarImage, out_h: usize, out_w: usize) -> PlanarImage {
    if img.height == out_h && img.width == out_w {
        return img.clone();
    }
    let rows = linear_taps(img.height, out_h);
    let cols = linear_taps(img.width, out_w);
    let mut out = PlanarImage::zeros(img.channels, out_h, out_w);
    for c in 0..img.channels {
        let src = img.plane(c);
        let dst = out.plane_mut(c);
        for (y, &(y0, y1, wy0, wy1)) in rows.iter().enumerate() {
            let r0 = &src[y0 * img.width..(y0 + 1) * img.width];
            let r1 = &src[y1 * img.width..(y1 + 1) * img.width];
            for (x, &(x0, x1, wx0, wx1)) in cols.iter().enumerate() {
                let top = r0[x0] * wx0 + r0[x1] * wx1;
                let bottom = r1[x0] * wx0 + r1[x1] * wx1;
                dst[y * out_w + x] = top * wy0 + bottom * wy1;
            }
        }
    }
    out
}

/// Where a resized image sits in its padded square.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Padding {
    /// Centred, clamped to [0, 1] (openpi's, LeRobot pi0 / pi0.5).
    #[default]
    Centered,
    /// Bottom-right, the padding on the left and top, no clamp (LeRobot's
    /// SmolVLA `resize_with_pad(..., pad_value=0)`).
    TopLeft,
}

/// [`resize_with_padding`] of an image the caller gives up: one that is
/// already `out_h × out_w` comes back as it is instead of as a copy.
pub fn into_padded(img: PlanarImage, out_h: usize, out_w: usize, padding: Padding) -> PlanarImage {
    if img.height == out_h && img.width == out_w {
        return img;
    }
    resize_with_padding(&img, out_h, out_w, padding)
}

/// [`resize_with_pad`] or its SmolVLA variant.
pub fn resize_with_padding(
    img: &PlanarImage,
    out_h: usize,
    out_w: usize,
    padding: Padding,
) -> PlanarImage {
    match padding {
        Padding::Centered => resize_with_pad(img, out_h, out_w),
        Padding::TopLeft => resize_with_pad_top_left(img, out_h, out_w),
    }
}

fn resize_with_pad_top_left(img: &PlanarImage, out_h: usize, out_w: usize) -> PlanarImage {
    if img.height == out_h && img.width == out_w {
        return img.clone();
    }
    let (new_h, new_w) = fitted(img, out_h, out_w);
    let resized = resize_bilinear(img, new_h, new_w);
    let (top, left) = (out_h - new_h, out_w - new_w);
    pad_into(&resized, out_h, out_w, top, left)
}

/// The size that keeps `img`'s aspect ratio and fits `out_h × out_w`.
fn fitted(img: &PlanarImage, out_h: usize, out_w: usize) -> (usize, usize) {
    let ratio = (img.width as f64 / out_w as f64).max(img.height as f64 / out_h as f64);
    let new_h = ((img.height as f64 / ratio) as usize).clamp(1, out_h);
    let new_w = ((img.width as f64 / ratio) as usize).clamp(1, out_w);
    (new_h, new_w)
}

/// `resized` on a black `out_h × out_w` canvas with its top-left corner at
/// (`top`, `left`).
fn pad_into(
    resized: &PlanarImage,
    out_h: usize,
    out_w: usize,
    top: usize,
    left: usize,
) -> PlanarImage {
    let (new_h, new_w) = (resized.height, resized.width);
    let mut out = PlanarImage::zeros(resized.channels, out_h, out_w);
    for c in 0..resized.channels {
        let src = resized.plane(c);
        let dst = out.plane_mut(c);
        for y in 0..new_h {
            let d = (top + y) * out_w + left;
            dst[d..d + new_w].copy_from_slice(&src[y * new_w..(y + 1) * new_w]);
        }
    }
    out
}

/// LeRobot's `resize_with_pad`: keep the aspect ratio, bilinear resize so
/// the image fits `size × size`, clamp to [0, 1], pad centred with 0 (black).
pub fn resize_with_pad(img: &PlanarImage, out_h: usize, out_w: usize) -> PlanarImage {
    if img.height == out_h && img.width == out_w {
        return img.clone();
    }
    let (new_h, new_w) = fitted(img, out_h, out_w);
    let mut resized = resize_bilinear(img, new_h, new_w);
    for v in &mut resized.data {
        *v = v.clamp(0.0, 1.0);
    }
    let top = (out_h - new_h) / 2;
    let left = (out_w - new_w) / 2;
    pad_into(&resized, out_h, out_w, top, left)
}

/// BT.601 luma of a planar RGB image in [0, 1].
pub fn luma(img: &PlanarImage) -> Vec<f32> {
    let mut y = vec![0.0f32; img.height * img.width];
    fibvla_kernels::luma(img.plane(0), img.plane(1), img.plane(2), &mut y);
    y
}

/// PNG bytes of the first three planes (values in [0, 1]).
pub fn encode_png(img: &PlanarImage) -> Vec<u8> {
    let rgb = img.to_rgb8();
    let mut out = Vec::new();
    let encoder = image::codecs::png::PngEncoder::new(&mut out);
    // Writing into a Vec cannot fail for a well-formed buffer.
    let _ = image::ImageEncoder::write_image(
        encoder,
        &rgb,
        img.width as u32,
        img.height as u32,
        image::ExtendedColorType::Rgb8,
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: usize, h: usize) -> PlanarImage {
        let mut img = PlanarImage::zeros(3, h, w);
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    img.plane_mut(c)[y * w + x] = ((x * 7 + y * 3 + c * 11) % 256) as f32 / 255.0;
                }
            }
        }
        img
    }

    #[test]
    fn raw_rgb_length_is_checked() {
        let err = decode(ImageFormat::RawRgb, &[0u8; 10], 2, 2).unwrap_err();
        assert_eq!(
            err,
            ImageError::RawLength {
                width: 2,
                height: 2,
                expected: 12,
                got: 10
            }
        );
        assert!(matches!(
            decode(ImageFormat::RawRgb, &[0u8; 3], 0, 1),
            Err(ImageError::BadSize { .. })
        ));
        let img = decode(ImageFormat::RawRgb, &[255, 0, 0, 0, 0, 255], 2, 1).unwrap();
        assert_eq!(img.plane(0), &[1.0, 0.0]);
        assert_eq!(img.plane(2), &[0.0, 1.0]);
    }

    #[test]
    fn png_round_trip_and_corrupt_bytes() {
        let img = gradient(5, 4);
        let png = encode_png(&img);
        let back = decode(ImageFormat::Png, &png, 5, 4).unwrap();
        assert_eq!(back.to_rgb8(), img.to_rgb8());
        assert!(matches!(
            decode(ImageFormat::Png, &png[..png.len() / 2], 0, 0),
            Err(ImageError::Decode { .. })
        ));
        assert!(matches!(
            decode(ImageFormat::Jpeg, b"not a jpeg", 0, 0),
            Err(ImageError::Decode { .. })
        ));
        assert!(matches!(
            decode(ImageFormat::Png, &png, 6, 4),
            Err(ImageError::SizeMismatch { .. })
        ));
    }

    /// A corrupt JPEG on which zune-jpeg asserts: the fuzz target's input
    /// layout, `[format, width u16, height u16, bytes...]`.
    #[test]
    fn a_decoder_that_panics_fails_only_its_image() {
        let input = include_bytes!("../fuzz/seeds/image_decode/jpeg_upsampler_assert");
        let err = decode(ImageFormat::Jpeg, &input[5..], 0, 0).unwrap_err();
        assert!(
            matches!(&err, ImageError::Decode { format: "jpeg", reason } if reason.contains("malformed")),
            "{err}"
        );
        // The next image decodes as usual.
        let png = encode_png(&gradient(3, 2));
        assert!(decode(ImageFormat::Png, &png, 3, 2).is_ok());
    }

    #[test]
    fn resize_identity_and_constant() {
        let img = gradient(8, 8);
        assert_eq!(resize_bilinear(&img, 8, 8), img);
        let mut flat = PlanarImage::zeros(3, 6, 10);
        flat.data.iter_mut().for_each(|v| *v = 0.25);
        let r = resize_bilinear(&flat, 3, 4);
        assert!(r.data.iter().all(|&v| (v - 0.25).abs() < 1e-7));
    }

    /// Downscaling by an integer factor 2 samples the midpoint of each 2×2
    /// block (src = 2·dst + 0.5), i.e. the block mean.
    #[test]
    fn resize_halving_is_block_mean() {
        let img = gradient(8, 6);
        let r = resize_bilinear(&img, 3, 4);
        for y in 0..3 {
            for x in 0..4 {
                let p = img.plane(0);
                let mean = (p[2 * y * 8 + 2 * x]
                    + p[2 * y * 8 + 2 * x + 1]
                    + p[(2 * y + 1) * 8 + 2 * x]
                    + p[(2 * y + 1) * 8 + 2 * x + 1])
                    / 4.0;
                assert!((r.plane(0)[y * 4 + x] - mean).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn resize_with_pad_centres_and_pads_black() {
        // 40x24 into 32x32: ratio 1.25 → 32x19, 13 rows of padding (6 top, 7 bottom).
        let mut img = PlanarImage::zeros(3, 24, 40);
        img.data.iter_mut().for_each(|v| *v = 1.0);
        let out = resize_with_pad(&img, 32, 32);
        let p = out.plane(0);
        for y in 0..32 {
            let expected = if (6..25).contains(&y) { 1.0 } else { 0.0 };
            assert_eq!(p[y * 32 + 16], expected, "row {y}");
        }
    }

    #[test]
    fn luma_weights() {
        let img = decode(ImageFormat::RawRgb, &[255, 255, 255, 255, 0, 0], 2, 1).unwrap();
        let y = luma(&img);
        assert!((y[0] - 1.0).abs() < 1e-6 && (y[1] - 0.299).abs() < 1e-6);
    }

    /// The vectorised loops against the per-value formulas, bit for bit:
    /// every byte value in every channel, on a width (37 × 7 pixels) that
    /// leaves a tail after any vector width.
    #[test]
    fn pixel_loops_are_the_scalar_formulas() {
        let (w, h) = (37, 7);
        let hwc: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 256) as u8).collect();
        let img = PlanarImage::from_rgb8(w, h, &hwc);
        let y = luma(&img);
        for i in 0..w * h {
            let [r, g, b] = [0, 1, 2].map(|c| hwc[i * 3 + c] as f32 / 255.0);
            for (c, v) in [r, g, b].into_iter().enumerate() {
                assert_eq!(
                    img.plane(c)[i].to_bits(),
                    v.to_bits(),
                    "pixel {i} channel {c}"
                );
            }
            let want = 0.299 * r + 0.587 * g + 0.114 * b;
            assert_eq!(y[i].to_bits(), want.to_bits(), "luma of pixel {i}");
        }
        let every: Vec<u8> = (0..=255u8).flat_map(|v| [v, v, v]).collect();
        let img = PlanarImage::from_rgb8(256, 1, &every);
        for v in 0..256 {
            assert_eq!(img.plane(0)[v].to_bits(), (v as f32 / 255.0).to_bits());
        }
    }

    #[test]
    fn into_padded_keeps_a_fitting_image_and_resizes_another() {
        let img = gradient(6, 4);
        let same = into_padded(img.clone(), 4, 6, Padding::Centered);
        assert_eq!(same, img);
        let resized = into_padded(img.clone(), 8, 8, Padding::Centered);
        assert_eq!(resized, resize_with_pad(&img, 8, 8));
    }
}
