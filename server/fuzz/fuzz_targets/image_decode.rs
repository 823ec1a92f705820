//! Client image bytes → `imaging::decode` → resize-with-pad and luma, the
//! path every transport's frames take (`engine::session::prepare_frame`).
//!
//! Input: `[format, width u16 LE, height u16 LE, bytes...]`; format is
//! byte 0 mod 3 (JPEG, PNG, raw RGB), a declared size of 0×0 means "not
//! given" as on the wire.
#![no_main]

use fibvla::imaging::{self, ImageFormat};
use fibvla_fuzz::{check_image, IMAGE_SIZE};
use libfuzzer_sys::fuzz_target;

fuzz_target!(init: fibvla_fuzz::let_codec_panics_reach_their_containment(), |data: &[u8]| {
    let Some((head, bytes)) = data.split_first_chunk::<5>() else {
        return;
    };
    let format = match head[0] % 3 {
        0 => ImageFormat::Jpeg,
        1 => ImageFormat::Png,
        _ => ImageFormat::RawRgb,
    };
    let width = u16::from_le_bytes([head[1], head[2]]) as u32;
    let height = u16::from_le_bytes([head[3], head[4]]) as u32;
    let Ok(img) = imaging::decode(format, bytes, width, height) else {
        return;
    };
    check_image(&img);
    if width != 0 || height != 0 {
        assert_eq!((img.width as u32, img.height as u32), (width, height));
    }
    let pixels = imaging::resize_with_pad(&img, IMAGE_SIZE, IMAGE_SIZE);
    check_image(&pixels);
    assert_eq!((pixels.width, pixels.height), (IMAGE_SIZE, IMAGE_SIZE));
    assert_eq!(imaging::luma(&pixels).len(), IMAGE_SIZE * IMAGE_SIZE);
});
