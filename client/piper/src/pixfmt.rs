//! Camera pixel formats to the RGB the observations carry: packed YUYV
//! (4:2:2, BT.601 limited range, what UVC cameras and the RealSense colour
//! stream deliver uncompressed) and MJPEG (one JPEG per frame, often without
//! Huffman tables). Pure functions, so they are tested without a camera.

use image::RgbImage;
use thiserror::Error;

/// Why a camera buffer could not be turned into RGB.
#[derive(Debug, Error, PartialEq)]
pub enum PixelError {
    /// The YUYV buffer is smaller than its size and stride need (or the height is 0).
    #[error("YUYV frame {width}x{height} (stride {stride}) needs {need} bytes, got {got}")]
    ShortYuyv {
        /// Frame width, pixels.
        width: u32,
        /// Frame height, pixels.
        height: u32,
        /// Bytes per row.
        stride: usize,
        /// Bytes the frame needs.
        need: usize,
        /// Bytes the buffer has.
        got: usize,
    },
    /// YUYV packs pixel pairs, so the width must be even.
    #[error("YUYV frames need an even width, got {0}")]
    OddWidth(u32),
    /// The MJPEG buffer did not decode as a JPEG.
    #[error("MJPEG frame: {0}")]
    Jpeg(String),
}

/// BT.601 limited range ("studio swing", Y 16..235, Cb/Cr 16..240) to RGB.
pub fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let y = 1.164 * (f32::from(y) - 16.0);
    let u = f32::from(cb) - 128.0;
    let v = f32::from(cr) - 128.0;
    let px = |x: f32| x.round().clamp(0.0, 255.0) as u8;
    [
        px(y + 1.596 * v),
        px(y - 0.392 * u - 0.813 * v),
        px(y + 2.017 * u),
    ]
}

/// Packed `Y0 Cb Y1 Cr` (two pixels share the chroma) rows of `stride`
/// bytes (V4L2's `bytesperline`, at least `2 × width`).
pub fn yuyv_to_rgb(
    data: &[u8],
    width: u32,
    height: u32,
    stride: usize,
) -> Result<RgbImage, PixelError> {
    if !width.is_multiple_of(2) {
        return Err(PixelError::OddWidth(width));
    }
    let row = width as usize * 2;
    let stride = stride.max(row);
    let need = stride * (height as usize).saturating_sub(1) + row;
    if height == 0 || data.len() < need {
        return Err(PixelError::ShortYuyv {
            width,
            height,
            stride,
            need,
            got: data.len(),
        });
    }
    let mut out = Vec::with_capacity(width as usize * height as usize * 3);
    for line in data.chunks(stride).take(height as usize) {
        for q in line[..row].chunks_exact(4) {
            out.extend_from_slice(&ycbcr_to_rgb(q[0], q[1], q[3]));
            out.extend_from_slice(&ycbcr_to_rgb(q[2], q[1], q[3]));
        }
    }
    RgbImage::from_raw(width, height, out).ok_or_else(|| PixelError::Jpeg("size".into()))
}

/// Whether a JPEG's header (up to the scan) defines Huffman tables.
fn has_huffman_tables(jpeg: &[u8]) -> bool {
    let mut i = 2; // after SOI
    while i + 4 <= jpeg.len() && jpeg[i] == 0xFF {
        match jpeg[i + 1] {
            0xC4 => return true,
            0xDA => return false, // start of scan: the header is over
            0xFF => i += 1,       // fill byte
            _ => i += 2 + usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]])),
        }
    }
    false
}

/// The APP0 "AVI1" marker of Motion-JPEG: tells the decoder to use the
/// standard tables (JPEG Annex K.3) that such frames leave out.
const AVI1_APP0: [u8; 9] = [0xFF, 0xE0, 0x00, 0x07, b'A', b'V', b'I', b'1', 0x00];

/// One MJPEG frame to RGB; frames without Huffman tables get the standard ones.
pub fn decode_mjpeg(data: &[u8]) -> Result<RgbImage, PixelError> {
    if data.len() < 4 || data[..2] != [0xFF, 0xD8] {
        return Err(PixelError::Jpeg("no JPEG start-of-image marker".into()));
    }
    let patched;
    let jpeg = if has_huffman_tables(data) {
        data
    } else {
        patched = [&data[..2], &AVI1_APP0[..], &data[2..]].concat();
        &patched[..]
    };
    image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .map(|i| i.to_rgb8())
        .map_err(|e| PixelError::Jpeg(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bt601_values_match_the_formula_by_hand() {
        // R = 1.164(Y-16) + 1.596(Cr-128), G = 1.164(Y-16) - 0.392(Cb-128)
        // - 0.813(Cr-128), B = 1.164(Y-16) + 2.017(Cb-128), rounded, clamped.
        assert_eq!(ycbcr_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(ycbcr_to_rgb(235, 128, 128), [255, 255, 255]); // 254.9
                                                                  // 1.164·110 = 128.04: R 128.04+35.112, G 128.04+10.976-17.886, B 128.04-56.476
        assert_eq!(ycbcr_to_rgb(126, 100, 150), [163, 121, 72]);
        // Studio red: R 75.66+178.752 = 254.4, G and B slightly below 0.
        assert_eq!(ycbcr_to_rgb(81, 90, 240), [254, 0, 0]);
        // 1.164·(-16) = -18.6: all clamp to 0 below black.
        assert_eq!(ycbcr_to_rgb(0, 128, 128), [0, 0, 0]);
    }

    #[test]
    fn yuyv_pairs_share_chroma_and_rows_honour_the_stride() {
        // 2x2 pixels, stride 6 (2 padding bytes per row).
        let data = [
            235, 128, 16, 128, 0xAA, 0xAA, // white, black (grey chroma)
            126, 100, 81, 150, 0xAA, 0xAA, // both with Cb 100, Cr 150
        ];
        let img = yuyv_to_rgb(&data, 2, 2, 6).unwrap();
        assert_eq!(img.dimensions(), (2, 2));
        assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]);
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(0, 1).0, [163, 121, 72]);
        // Y 81 with Cb 100, Cr 150: 75.66+35.112, 75.66+10.976-17.886, 75.66-56.476
        assert_eq!(img.get_pixel(1, 1).0, [111, 69, 19]);
        // The last row needs no padding after it.
        assert!(yuyv_to_rgb(&data[..10], 2, 2, 6).is_ok());
        assert!(matches!(
            yuyv_to_rgb(&data[..9], 2, 2, 6),
            Err(PixelError::ShortYuyv { need: 10, .. })
        ));
        assert_eq!(yuyv_to_rgb(&data, 3, 1, 6), Err(PixelError::OddWidth(3)));
    }

    fn encode_jpeg(img: &RgbImage) -> Vec<u8> {
        let mut out = vec![];
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
            .encode_image(img)
            .unwrap();
        out
    }

    /// Removes every DHT segment, as many UVC cameras send their frames.
    fn strip_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut i = 2;
        while jpeg[i] == 0xFF && jpeg[i + 1] != 0xDA {
            let len = 2 + usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
            if jpeg[i + 1] != 0xC4 {
                out.extend_from_slice(&jpeg[i..i + len]);
            }
            i += len;
        }
        out.extend_from_slice(&jpeg[i..]);
        out
    }

    #[test]
    fn mjpeg_frames_decode_with_or_without_huffman_tables() {
        let img = RgbImage::from_fn(32, 16, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 16) as u8, if x < 16 { 200 } else { 40 }])
        });
        let full = encode_jpeg(&img);
        assert!(has_huffman_tables(&full));
        let decoded = decode_mjpeg(&full).unwrap();
        assert_eq!(decoded.dimensions(), (32, 16));
        let err: f64 = decoded
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / img.as_raw().len() as f64;
        assert!(err < 6.0, "mean error {err}");

        let bare = strip_huffman_tables(&full);
        assert!(bare.len() < full.len() && !has_huffman_tables(&bare));
        assert!(
            image::load_from_memory_with_format(&bare, image::ImageFormat::Jpeg).is_err(),
            "a plain decoder needs the tables"
        );
        assert_eq!(decode_mjpeg(&bare).unwrap(), decoded);

        assert!(matches!(
            decode_mjpeg(b"not a jpeg"),
            Err(PixelError::Jpeg(_))
        ));
    }
}
