//! The fuzz targets' bodies (`server/fuzz`, docs/fuzzing.md), kept in the
//! crate so that every build type-checks them and `cargo test` replays the
//! committed seeds through them. Compiled for tests and under `cfg(fuzzing)`,
//! which cargo-fuzz sets; never in a release build.
//!
//! A decoding *error* is a normal outcome; a panic is a finding.

use crate::config::OpenpiConfig;
use crate::engine::session::{Session, SessionContext};
use crate::engine::{Observation, OpenSession, PolicyInfo};
use crate::imaging::{self, ImageFormat, PlanarImage};
use crate::model::config::Fusion;
use crate::model::normalize::Normalizer;
use crate::temporal::cte::CteConfig;
use crate::temporal::SamplingSet;
use crate::transport::openpi::{observation, KeyMap};
use crate::transport::proto;
use bytes::Bytes;
use fibvla_proto::v1 as pb;
use prost::Message;
use std::sync::OnceLock;

/// The model's cameras, named as LIBERO's openpi keys resolve to.
const CAMERAS: [&str; 2] = ["image", "wrist_image"];
const STATE_DIM: usize = 8;
/// Model resolution: small, so that each execution stays cheap.
const IMAGE_SIZE: usize = 16;
const CHUNK: usize = 10;

/// A fuzz target's body: one input, any outcome but a panic.
pub type Target = fn(&[u8]);

/// The fuzz targets, by the names `scripts/fuzz.sh` builds.
pub const TARGETS: [(&str, Target); 3] = [
    ("image_decode", image_decode),
    ("proto_observation", proto_observation),
    ("openpi_msgpack", openpi_msgpack),
];

/// Client image bytes → `imaging::decode` → resize-with-pad and luma, the
/// path every transport's frames take.
///
/// Input: `[format, width u16 LE, height u16 LE, bytes...]`; the format is
/// byte 0 mod 3 (JPEG, PNG, raw RGB); a declared 0×0 means "not given", as
/// on the wire.
pub fn image_decode(data: &[u8]) {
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
}

/// Raw bytes → prost decode of `fibvla.v1.Observation` (what tonic's codec
/// and the Zenoh transport do) → `transport::proto::observation` → a fresh
/// session's validation and preprocessing.
pub fn proto_observation(data: &[u8]) {
    let Ok(msg) = pb::Observation::decode(data) else {
        return;
    };
    // The gRPC service's size check reads this; it must not overflow.
    std::hint::black_box(msg.encoded_len());
    let Ok(obs) = proto::observation(msg) else {
        return;
    };
    ingest(obs);
}

/// A raw websocket frame → the openpi msgpack decoder → the observation
/// parser with the LIBERO key map (numpy arrays, nested keys, prompt) → a
/// fresh session's validation and preprocessing.
pub fn openpi_msgpack(data: &[u8]) {
    let frame = Bytes::copy_from_slice(data);
    let Ok(parsed) = observation::parse(&frame, key_map(), STATE_DIM) else {
        return;
    };
    assert_eq!(parsed.state.len(), STATE_DIM);
    ingest(Observation {
        session_id: "fuzz".into(),
        step: 0,
        images: parsed.images,
        state: parsed.state,
        prompt: parsed.prompt,
        rtc_delay: None,
        resent: false,
    });
}

fn context() -> &'static SessionContext {
    static CTX: OnceLock<SessionContext> = OnceLock::new();
    CTX.get_or_init(|| SessionContext {
        cameras: CAMERAS.iter().map(|c| c.to_string()).collect(),
        image_size: IMAGE_SIZE,
        padding: Default::default(),
        state_dim: STATE_DIM,
        chunk: CHUNK,
        action_pad: 32,
        state_tokens: 1,
        // Channels fusion runs the CTE path (luma, motion masks) as well.
        fusion: Fusion::Channels,
        set: SamplingSet::new(vec![1, 2, 3, 5]).expect("a valid sampling set"),
        cte: CteConfig::default(),
        default_execute_steps: 5,
        tokenizer: None,
        normalizer: Normalizer::identity(),
        cache: true,
        max_step_gap: 10_000,
        max_prompt_bytes: 4096,
        vocab_size: 1024,
        // Also runs the relative-action origin lookup on every request.
        relative_actions: true,
        noise_scale: 1.0,
    })
}

/// The served model's info, as the openpi key mapping resolves against it.
fn policy_info() -> PolicyInfo {
    PolicyInfo {
        model: "fuzz".into(),
        version: "0".into(),
        cameras: CAMERAS.iter().map(|c| c.to_string()).collect(),
        image_width: IMAGE_SIZE as u32,
        image_height: IMAGE_SIZE as u32,
        state_dim: STATE_DIM as u32,
        action_dim: 7,
        chunk_length: CHUNK as u32,
        execute_steps: 5,
        offsets: vec![1, 2, 3, 5],
        sampling_scheme: "fibonacci".into(),
        fusion: "channels".into(),
        state_history: false,
        reused_from_previous: 0,
        new_frames_per_request: 1,
        max_batch: 1,
    }
}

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

/// Feeds one observation to a fresh session (all cameras declared) as a
/// unary request would.
fn ingest(obs: Observation) {
    let ctx = context();
    let open = OpenSession {
        client: "fuzz".into(),
        ..OpenSession::default()
    };
    let mut session = Session::new("fuzz".into(), &open, ctx).expect("the fuzz session opens");
    if let Ok(Some(req)) = session.ingest(obs, ctx, true) {
        std::hint::black_box(req);
    }
}

/// The invariants of a decoded image: the declared shape, values in [0, 1].
fn check_image(img: &PlanarImage) {
    assert_eq!(img.channels, 3);
    assert_eq!(img.data.len(), 3 * img.width * img.height);
    assert!(img.data.iter().all(|v| (0.0..=1.0).contains(v)));
}

/// Source paths of the third-party image codecs. `imaging::decode` contains
/// their panics (some assert on malformed input instead of returning an
/// error) and turns them into decode errors.
const CODEC_SOURCES: [&str; 4] = ["/zune-jpeg-", "/zune-core-", "/png-", "/image-0."];

/// libFuzzer's panic hook aborts at the panic, before any `catch_unwind`
/// can act, so a codec panic that `imaging::decode` contains would still
/// count as a crash. This hook (the targets' `init`) lets panics raised in
/// the codecs' sources unwind to that containment; every other panic still
/// aborts through libFuzzer's hook, and a codec panic that escapes
/// containment aborts in libFuzzer's own `catch_unwind`.
pub fn let_codec_panics_reach_their_containment() {
    let fuzzer_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let in_codec = info
            .location()
            .is_some_and(|l| CODEC_SOURCES.iter().any(|c| l.file().contains(c)));
        if !in_codec {
            fuzzer_hook(info);
        }
    }));
}

#[cfg(test)]
mod tests {
    use super::TARGETS;
    use std::path::Path;

    /// Every committed seed runs through its target without a panic: the
    /// regression inputs of past findings stay fixed in every `cargo test`,
    /// not only when the instrumented build has time to run.
    #[test]
    fn every_committed_seed_runs_through_its_target() {
        let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds");
        for (name, target) in TARGETS {
            let dir = seeds.join(name);
            let mut files: Vec<_> = std::fs::read_dir(&dir)
                .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
                .map(|entry| entry.expect("a readable seed entry").path())
                .collect();
            files.sort();
            assert!(
                !files.is_empty(),
                "no seeds for {name} in {}",
                dir.display()
            );
            for file in files {
                let data = std::fs::read(&file).expect("a readable seed");
                let outcome = std::panic::catch_unwind(|| target(&data));
                assert!(
                    outcome.is_ok(),
                    "{name} panicked on seed {}",
                    file.display()
                );
            }
        }
    }
}
