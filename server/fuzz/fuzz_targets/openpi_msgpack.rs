//! Raw websocket frame → the openpi msgpack decoder → the observation
//! parser with the LIBERO key map (numpy arrays, nested keys, prompt) →
//! the engine's validation and preprocessing in a fresh session.
#![no_main]

use bytes::Bytes;
use fibvla::config::OpenpiConfig;
use fibvla::engine::Observation;
use fibvla::transport::openpi::{observation, KeyMap};
use fibvla_fuzz::{policy_info, STATE_DIM};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

fn key_map() -> &'static KeyMap {
    static MAP: OnceLock<KeyMap> = OnceLock::new();
    MAP.get_or_init(|| {
        let config = OpenpiConfig {
            preset: "libero".into(),
            ..OpenpiConfig::default()
        };
        KeyMap::resolve(&config, &policy_info()).expect("the LIBERO preset resolves")
    })
}

fuzz_target!(init: fibvla_fuzz::let_codec_panics_reach_their_containment(), |data: &[u8]| {
    let frame = Bytes::copy_from_slice(data);
    let Ok(parsed) = observation::parse(&frame, key_map(), STATE_DIM) else {
        return;
    };
    assert_eq!(parsed.state.len(), STATE_DIM);
    fibvla_fuzz::ingest(Observation {
        session_id: "fuzz".into(),
        step: 0,
        images: parsed.images,
        state: parsed.state,
        prompt: parsed.prompt,
    });
});
