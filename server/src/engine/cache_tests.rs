//! The cache invariant: a session that uses every cache returns
//! bit-identical chunks to one that recomputes everything from the raw
//! frames, for every sampling scheme and fusion, over 200-step episodes with
//! aligned and off-schedule requests and a reset in the middle; and the
//! per-request work equals the schedule's prediction.

use super::*;
use crate::imaging::ImageFormat;
use crate::model::config::HistoryConfig;
use crate::model::make::{make_checkpoint, MakeOptions, Preset};
use crate::model::{Kernels, LoadedCheckpoint};
use bytes::Bytes;
use candle_core::Device;
use rand::{Rng, SeedableRng};

pub(crate) fn tiny_checkpoint(history: &str, cameras: &[&str]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = MakeOptions::new(Preset::Tiny, 3);
    opts.history = HistoryConfig::preset(history).unwrap();
    opts.cameras = cameras.iter().map(|c| c.to_string()).collect();
    opts.chunk = 10;
    make_checkpoint(&opts, dir.path()).unwrap();
    dir
}

pub(crate) fn engine(dir: &std::path::Path, cache: bool) -> Engine {
    let ckpt = LoadedCheckpoint::load(dir, &Device::Cpu, Kernels::Fast).unwrap();
    let config = EngineConfig {
        cache,
        max_batch: 1,
        ..EngineConfig::default()
    };
    Engine::start(ckpt, config).unwrap()
}

/// A 40×30 scene (non-square: resize-with-pad runs) with a square that
/// moves every few steps, as raw RGB; camera 0's is 80×60, so its raw frame
/// is larger than the tiny model's luma and the luma stands in for it, while
/// camera 1's stays raw.
pub(crate) fn scene(step: u64, camera: usize) -> ImageInput {
    let scale = if camera == 0 { 2 } else { 1 };
    let (w, h) = (40 * scale, 30 * scale);
    let mut px = vec![30u8; (w * h * 3) as usize];
    let pos = (((step / 3) % 30) as u32 + camera as u32 * 2) * scale;
    for y in 8 * scale..16 * scale {
        for x in pos..(pos + 8 * scale).min(w) {
            let i = ((y * w + x) * 3) as usize;
            px[i] = 220;
            px[i + 1] = 180;
            px[i + 2] = 40;
        }
    }
    ImageInput {
        camera: String::new(),
        format: ImageFormat::RawRgb,
        width: w,
        height: h,
        data: Bytes::from(px),
    }
}

pub(crate) fn observation(
    session: &str,
    step: u64,
    cameras: &[&str],
    state_dim: usize,
) -> Observation {
    Observation {
        session_id: session.into(),
        step,
        images: cameras
            .iter()
            .enumerate()
            .map(|(i, c)| ImageInput {
                camera: c.to_string(),
                ..scene(step, i)
            })
            .collect(),
        state: (0..state_dim)
            .map(|d| ((step as f32) * 0.1 + d as f32).sin())
            .collect(),
        prompt: None,
        rtc_delay: None,
        resent: false,
    }
}

pub(crate) async fn open(e: &Engine) -> String {
    e.open_session(OpenSession {
        instruction: "touch the place that was marked".into(),
        seed: Some(11),
        ..OpenSession::default()
    })
    .await
    .unwrap()
    .session_id
}

/// Runs the same episode on a cached and an uncached engine and compares.
async fn check_invariant(history: &str) {
    let dir = tiny_checkpoint(history, &["image", "wrist"]);
    check_invariant_in(dir.path(), history, history != "none").await;
}

/// [`check_invariant`] on any checkpoint with cameras `image` and `wrist`
/// and 8 state values; `history` labels the failures.
pub(crate) async fn check_invariant_in(dir: &std::path::Path, history: &str, expect_reuse: bool) {
    let cams = ["image", "wrist"];
    let (cached, fresh) = (engine(dir, true), engine(dir, false));
    let (a, b) = (open(&cached).await, open(&fresh).await);
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let (mut chunks, mut reused) = (0, 0);
    for i in 0..200u64 {
        if i == 100 {
            cached.reset_session(&a).await.unwrap();
            fresh.reset_session(&b).await.unwrap();
        }
        // Steps restart after the reset; sometimes a client skips a step.
        let step = if i < 100 { i } else { (i - 100) * 2 };
        let when = if rng.random_bool(0.15) {
            ChunkWhen::Always
        } else {
            ChunkWhen::Due
        };
        let ta = cached
            .observe(observation(&a, step, &cams, 8), when)
            .await
            .unwrap();
        let tb = fresh
            .observe(observation(&b, step, &cams, 8), when)
            .await
            .unwrap();
        assert_eq!(
            ta.is_some(),
            tb.is_some(),
            "{history}: step {step} due on one engine only"
        );
        if let (Some(ta), Some(tb)) = (ta, tb) {
            let (ca, cb) = (ta.wait().await.unwrap(), tb.wait().await.unwrap());
            assert_eq!(ca.start_step, cb.start_step);
            let bits = |c: &Chunk| c.actions.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&ca),
                bits(&cb),
                "{history}: chunk at step {step} differs (aligned {})",
                ca.aligned
            );
            assert_eq!(cb.cache.frames_reused, 0, "no cache, no reuse");
            chunks += 1;
            reused += ca.cache.frames_reused;
        }
    }
    assert!(chunks > 60, "{history}: only {chunks} chunks");
    if expect_reuse {
        assert!(reused > 0, "{history}: the cached engine reused nothing");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cached_equals_recomputed_for_every_scheme() {
    for history in [
        "none",
        "fibvla",
        "fibvla-slot",
        "wo-cte",
        "wo-sampling",
        "logarithmic",
        "long-short",
        "dense10",
    ] {
        check_invariant(history).await;
    }
}

/// Streamed aligned requests do exactly the new work the schedule predicts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn work_per_request_matches_the_schedule() {
    for history in ["fibvla", "logarithmic", "long-short", "wo-sampling"] {
        let dir = tiny_checkpoint(history, &["image"]);
        check_work_in(dir.path(), &["image"], history).await;
    }
}

/// With a frame at every step, an aligned request computes one motion mask
/// per camera, its newest pair: the session folded the others into the
/// hindsight image while it waited for the request's frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn aligned_requests_fold_only_the_newest_pair() {
    for history in ["fibvla", "fibvla-slot"] {
        let cams = ["image", "wrist"];
        let dir = tiny_checkpoint(history, &cams);
        let e = engine(dir.path(), true);
        let id = open(&e).await;
        let mut chunks = 0;
        for step in 0..60u64 {
            let obs = observation(&id, step, &cams, e.info().state_dim as usize);
            if let Some(t) = e.observe(obs, ChunkWhen::Due).await.unwrap() {
                let c = t.wait().await.unwrap();
                if step > 0 {
                    assert_eq!(c.cache.pairs_computed, 2, "{history}: step {step}");
                    chunks += 1;
                }
            }
        }
        assert!(chunks >= 19, "{history}: {chunks} chunks");
        e.shutdown();
    }
}

/// Streams 150 steps to the checkpoint in `dir` (history read from it) and
/// checks each chunk's computed and reused frames against the schedule.
pub(crate) async fn check_work_in(dir: &std::path::Path, cams: &[&str], label: &str) {
    let e = engine(dir, true);
    let id = open(&e).await;
    let set = LoadedCheckpoint::load(dir, &Device::Cpu, Kernels::Fast)
        .unwrap()
        .model
        .spec()
        .config
        .history
        .sampling_set()
        .unwrap();
    let schedule = Schedule::new(set, e.info().execute_steps, 0);
    let state_dim = e.info().state_dim as usize;
    for step in 0..150u64 {
        let obs = observation(&id, step, cams, state_dim);
        if let Some(t) = e.observe(obs, ChunkWhen::Due).await.unwrap() {
            assert!(
                schedule.is_aligned(step),
                "{label}: chunk at unaligned step {step}"
            );
            let c = t.wait().await.unwrap();
            let plan = schedule.plan(step);
            assert_eq!(
                c.cache.frames_computed as usize,
                plan.new_frames() * cams.len(),
                "{label}: step {step}"
            );
            assert_eq!(
                (c.cache.frames_computed + c.cache.frames_reused) as usize,
                plan.distinct_steps().len() * cams.len(),
                "{label}: step {step}"
            );
            if step >= 60 {
                assert_eq!(
                    c.cache.frames_computed as usize,
                    schedule.new_frames_per_request() * cams.len(),
                    "{label}: step {step}"
                );
            }
        } else {
            assert!(
                !schedule.is_aligned(step),
                "{label}: no chunk at aligned step {step}"
            );
        }
    }
    e.shutdown();
}

/// A checkpoint whose fibvla.json says `relative_actions` answers, for the
/// same weights, noise and inputs, the absolute checkpoint's actions plus
/// the request's raw state in the shared dims (the remaining dims as is).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn relative_actions_get_the_state_added_back() {
    let cams = ["top"];
    let absolute = tiny_checkpoint("fibvla", &cams);
    let relative = tiny_checkpoint("fibvla", &cams);
    let path = relative.path().join(crate::model::config::HISTORY_FILE);
    let mut history: HistoryConfig =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    history.relative_actions = true;
    std::fs::write(&path, serde_json::to_string(&history).unwrap()).unwrap();
    let (ea, er) = (engine(absolute.path(), true), engine(relative.path(), true));
    let (a, r) = (open(&ea).await, open(&er).await);
    let state_dim = 8;
    for step in [0u64, 3, 6] {
        let ca = ea
            .infer(observation(&a, step, &cams, state_dim))
            .await
            .unwrap();
        let cr = er
            .infer(observation(&r, step, &cams, state_dim))
            .await
            .unwrap();
        let state = observation(&a, step, &cams, state_dim).state;
        let ad = ca.action_dim as usize;
        assert_eq!(ad, 7, "the tiny checkpoint's action dim");
        for (j, (x, y)) in ca.actions.chunks(ad).zip(cr.actions.chunks(ad)).enumerate() {
            for d in 0..ad {
                assert_eq!(y[d], x[d] + state[d], "step {step} action {j} dim {d}");
            }
        }
    }
}
