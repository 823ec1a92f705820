//! Client image bytes → `imaging::decode` → resize-with-pad and luma.
//! The body is `fibvla::fuzzing::image_decode`, where `cargo test` replays the seeds.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(init: fibvla::fuzzing::let_codec_panics_reach_their_containment(), |data: &[u8]| {
    fibvla::fuzzing::image_decode(data);
});
