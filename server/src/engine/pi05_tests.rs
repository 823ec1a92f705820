//! pi0.5 served by the engine: its prompt holds the discretised state, so
//! every request's tokens are made from that request's state.

use super::cache_tests::observation;
use super::session::{Session, SessionContext};
use super::{ChunkWhen, Engine, EngineConfig, OpenSession};
use crate::model::config::{HistoryConfig, Policy};
use crate::model::make::{make_checkpoint, MakeOptions, Preset};
use crate::model::{Kernels, LoadedCheckpoint};
use candle_core::Device;
use std::sync::Arc;

const CAMERAS: [&str; 2] = ["image", "wrist"];

fn pi05_checkpoint() -> tempfile::TempDir {
    pi05_with_history(HistoryConfig::preset("none").unwrap())
}

fn pi05_with_history(history: HistoryConfig) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = MakeOptions::new(Preset::Tiny, 5);
    opts.policy = Policy::Pi05;
    opts.history = history;
    opts.cameras = CAMERAS.iter().map(|c| c.to_string()).collect();
    opts.chunk = 10;
    make_checkpoint(&opts, dir.path()).unwrap();
    dir
}

fn open(instruction: &str) -> OpenSession {
    OpenSession {
        instruction: instruction.into(),
        client: "test".into(),
        seed: Some(1),
        ..OpenSession::default()
    }
}

#[test]
fn each_request_tokenizes_its_own_state_into_the_prompt() {
    let dir = pi05_checkpoint();
    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let tok = Arc::new(
        ckpt.tokenizer
            .expect("a generated checkpoint ships a tokenizer"),
    );
    assert!(tok.holds_state());
    let ctx = SessionContext::new(
        ckpt.model.spec(),
        Some(tok.clone()),
        ckpt.normalizer.clone(),
        3,
        &EngineConfig::default(),
    )
    .unwrap();
    let mut s = Session::new("s".into(), &open("pick up the cup"), &ctx).unwrap();
    for step in 0..2 {
        let obs = observation("s", step, &CAMERAS, ctx.state_dim);
        let mut state = obs.state.clone();
        let req = s
            .ingest(obs, &ctx, true)
            .unwrap()
            .expect("a forced request");
        ctx.normalizer.state.normalize(&mut state);
        let want = tok.encode_pi05("pick up the cup", &state).unwrap();
        assert_eq!(req.row.tokens, want, "step {step}");
        assert!(!want.is_empty());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_served_chunk_follows_the_state_through_the_prompt() {
    let dir = pi05_checkpoint();
    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let engine = Engine::start(
        ckpt,
        EngineConfig {
            max_batch: 1,
            ..EngineConfig::default()
        },
    )
    .unwrap();
    engine.warm_up().await.unwrap();
    let chunk = |state_shift: f32| {
        let engine = engine.clone();
        async move {
            let id = engine
                .open_session(open("pick up the cup"))
                .await
                .unwrap()
                .session_id;
            let mut obs = observation(&id, 0, &CAMERAS, 8);
            for v in &mut obs.state {
                *v += state_shift;
            }
            let t = engine
                .observe(obs, ChunkWhen::Always)
                .await
                .unwrap()
                .unwrap();
            t.wait().await.unwrap().actions
        }
    };
    let a = chunk(0.0).await;
    assert_eq!(
        a,
        chunk(0.0).await,
        "same seed, state and images: same chunk"
    );
    // pi0.5 has no state token: only the prompt carries the state.
    assert_ne!(a, chunk(0.5).await, "the state must reach the model");
    engine.shutdown();
}

/// FibVLA's history on pi0.5 (the hindsight image by channel and slot
/// fusion, Fibonacci offsets, past states in the prompt): the caches give
/// the chunks recomputation gives, bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fibvla_history_on_pi05_is_cached_exactly() {
    for preset in ["fibvla", "fibvla-slot"] {
        let dir = pi05_with_history(HistoryConfig::preset(preset).unwrap());
        super::cache_tests::check_invariant_in(dir.path(), &format!("pi05 {preset}"), true).await;
    }
}

/// Each aligned pi0.5 request computes only the frames the schedule says
/// are new, for every camera.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pi05_work_per_request_matches_the_schedule() {
    let dir = pi05_with_history(HistoryConfig::preset("fibvla").unwrap());
    super::cache_tests::check_work_in(dir.path(), &CAMERAS, "pi05 fibvla").await;
}

/// With state history, a pi0.5 request's prompt holds the state at every
/// offset of the sampling set (each resolved and normalised as pi0's
/// state tokens are), and a change to a past state alone changes the chunk.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn past_states_ride_in_the_pi05_prompt_and_reach_the_model() {
    let dir = pi05_with_history(HistoryConfig::preset("fibvla").unwrap());
    let mut ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let tok = Arc::new(ckpt.tokenizer.take().expect("a tokenizer"));
    let ctx = SessionContext::new(
        ckpt.model.spec(),
        Some(tok.clone()),
        ckpt.normalizer.clone(),
        3,
        &EngineConfig::default(),
    )
    .unwrap();
    let offsets = ctx.set.with_zero().to_vec();
    assert!(offsets.len() > 2);
    let mut s = Session::new("s".into(), &open("pick up the cup"), &ctx).unwrap();
    let mut seen = Vec::new();
    for step in 0..6u64 {
        let obs = observation("s", step, &CAMERAS, ctx.state_dim);
        let mut state = obs.state.clone();
        ctx.normalizer.state.normalize(&mut state);
        seen.push(state);
        let req = s
            .ingest(obs, &ctx, true)
            .unwrap()
            .expect("a forced request");
        // Offsets before the episode's start clamp to its first state.
        let at = |k: u32| seen[step.saturating_sub(k as u64) as usize].as_slice();
        let past: Vec<(u32, &[f32])> = offsets[1..].iter().map(|&k| (k, at(k))).collect();
        let want = tok
            .encode_pi05_history("pick up the cup", at(0), &past)
            .unwrap();
        assert_eq!(req.row.tokens, want, "step {step}");
    }

    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let engine = Engine::start(
        ckpt,
        EngineConfig {
            max_batch: 1,
            ..EngineConfig::default()
        },
    )
    .unwrap();
    let chunk = |shift_step: Option<u64>| {
        let engine = engine.clone();
        async move {
            let id = engine
                .open_session(open("pick up the cup"))
                .await
                .unwrap()
                .session_id;
            let mut last = Vec::new();
            for step in 0..3 {
                let mut obs = observation(&id, step, &CAMERAS, 8);
                if Some(step) == shift_step {
                    obs.state[0] += 0.5;
                }
                if let Some(t) = engine.observe(obs, ChunkWhen::Always).await.unwrap() {
                    last = t.wait().await.unwrap().actions;
                }
            }
            last
        }
    };
    let plain = chunk(None).await;
    assert_eq!(plain, chunk(None).await, "deterministic");
    assert_ne!(
        plain,
        chunk(Some(1)).await,
        "a past state must reach the model"
    );
    engine.shutdown();
}

/// A prompt whose past states do not fit pi0.5's token budget is refused,
/// naming the prompt, instead of being cut.
#[test]
fn a_pi05_prompt_over_its_budget_is_refused() {
    let dir = pi05_with_history(HistoryConfig::preset("fibvla").unwrap());
    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let tok = ckpt.tokenizer.expect("a tokenizer");
    let long = "x".repeat(2000);
    let e = tok
        .encode_pi05_history(&long, &[0.0; 8], &[(1, &[0.0; 8])])
        .unwrap_err()
        .to_string();
    assert!(e.contains("tokenizer_max_length"), "{e}");
}
