//! A raw websocket frame → the openpi msgpack decoder → a fresh session.
//! The body is `fibvla::fuzzing::openpi_msgpack`, where `cargo test` replays the seeds.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(init: fibvla::fuzzing::let_codec_panics_reach_their_containment(), |data: &[u8]| {
    fibvla::fuzzing::openpi_msgpack(data);
});
