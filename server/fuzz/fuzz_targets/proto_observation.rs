//! Raw bytes → prost decode of `fibvla.v1.Observation` → a fresh session.
//! The body is `fibvla::fuzzing::proto_observation`, where `cargo test` replays the seeds.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(init: fibvla::fuzzing::let_codec_panics_reach_their_containment(), |data: &[u8]| {
    fibvla::fuzzing::proto_observation(data);
});
