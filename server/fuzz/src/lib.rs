//! Shared harness of the fuzz targets: a session of a small model contract,
//! built without a checkpoint, into which decoded observations are fed so
//! that the engine's validation and preprocessing (image decoding, resize,
//! motion masks) run on fuzzer input exactly as in the server.

use fibvla::engine::session::{Session, SessionContext};
use fibvla::engine::{Observation, OpenSession, PolicyInfo};
use fibvla::imaging::PlanarImage;
use fibvla::model::config::Fusion;
use fibvla::model::normalize::Normalizer;
use fibvla::temporal::cte::CteConfig;
use fibvla::temporal::SamplingSet;
use std::sync::OnceLock;

/// The model's cameras, named as LIBERO's openpi keys resolve to.
pub const CAMERAS: [&str; 2] = ["image", "wrist_image"];
pub const STATE_DIM: usize = 8;
/// Model resolution: small, so that each execution stays cheap.
pub const IMAGE_SIZE: usize = 16;
const CHUNK: usize = 10;

fn context() -> &'static SessionContext {
    static CTX: OnceLock<SessionContext> = OnceLock::new();
    CTX.get_or_init(|| SessionContext {
        cameras: CAMERAS.iter().map(|c| c.to_string()).collect(),
        image_size: IMAGE_SIZE,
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
    })
}

/// The served model's info, as the openpi key mapping resolves against it.
pub fn policy_info() -> PolicyInfo {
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

/// Feeds one observation to a fresh session (all cameras declared) as a
/// unary request would. Errors are expected; panics are findings.
pub fn ingest(obs: Observation) {
    let ctx = context();
    let open = OpenSession {
        instruction: String::new(),
        cameras: Vec::new(),
        execute_steps: None,
        seed: None,
        client: "fuzz".into(),
        session_id: None,
    };
    let mut session = Session::new("fuzz".into(), &open, ctx).expect("the fuzz session opens");
    if let Ok(Some(req)) = session.ingest(obs, ctx, true) {
        std::hint::black_box(req);
    }
}

/// The invariants of a decoded image: the declared shape, values in [0, 1].
pub fn check_image(img: &PlanarImage) {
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
