//! On a session without a model: the write-back path of stacked-frame
//! tokens (cached at the next ingest, unless the episode has ended since),
//! and the form frames are kept in (raw, or luma where that is smaller).

use super::*;
use crate::engine::types::ImageInput;
use crate::imaging::ImageFormat;
use crate::model::SlotInput;
use bytes::Bytes;
use candle_core::{DType, Device, Tensor};

fn context() -> SessionContext {
    SessionContext {
        cameras: vec!["top".into()],
        image_size: 8,
        padding: Default::default(),
        state_dim: 2,
        chunk: 10,
        action_pad: 4,
        state_tokens: 1,
        fusion: Fusion::Stack,
        set: SamplingSet::new(vec![1, 2]).unwrap(),
        cte: CteConfig::default(),
        default_execute_steps: 2,
        tokenizer: None,
        normalizer: Normalizer::identity(),
        cache: true,
        max_step_gap: 100,
        max_prompt_bytes: 64,
        vocab_size: 16,
        relative_actions: false,
        noise_scale: 1.0,
    }
}

fn observation(step: u64) -> Observation {
    observation_of_side(step, 4)
}

/// Step `step`'s observation with a `side`×`side` raw RGB frame.
fn observation_of_side(step: u64, side: u32) -> Observation {
    let len = (side * side * 3) as usize;
    Observation {
        session_id: "s".into(),
        step,
        images: vec![ImageInput {
            camera: "top".into(),
            format: ImageFormat::RawRgb,
            width: side,
            height: side,
            data: Bytes::from(
                (0..len)
                    .map(|i| (i as u64 * 7 + step * 13) as u8)
                    .collect::<Vec<_>>(),
            ),
        }],
        state: vec![0.5, step as f32],
        prompt: None,
        rtc_delay: None,
        resent: false,
    }
}

/// The written-back tokens of every slot of `req`.
fn write_back(session: &Session, req: &PreparedRequest) {
    let tokens = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
    session
        .write_back()
        .push_tokens(req.cache_tokens.iter().map(|t| FrameTokens {
            episode: req.episode,
            camera: t.camera,
            step: t.step,
            tokens: tokens.clone(),
        }));
}

fn token_slots(req: &PreparedRequest) -> usize {
    let tokens = |s: &&SlotInput| matches!(s, SlotInput::Tokens(_));
    req.row.slots.iter().filter(tokens).count()
}

#[test]
fn written_back_tokens_are_cached_at_the_next_ingest() {
    let ctx = context();
    let open = OpenSession::default();
    let mut s = Session::new("s".into(), &open, &ctx).unwrap();
    let first = s.ingest(observation(0), &ctx, true).unwrap().unwrap();
    assert_eq!(token_slots(&first), 0);
    assert_eq!(first.cache_tokens.len(), 3, "offsets 0, 1, 2 hold frame 0");
    write_back(&s, &first);
    assert!(s.held().bytes > 0);
    // Step 1 samples frames 1, 0, 0: frame 0's tokens come from the cache.
    let second = s.ingest(observation(1), &ctx, true).unwrap().unwrap();
    assert_eq!(token_slots(&second), 2);
    assert_eq!(second.cache_tokens.len(), 1);
    assert_eq!(second.cache_tokens[0].step, 1);
    assert_eq!(s.held().frames, 2);
}

#[test]
fn tokens_of_an_ended_episode_are_dropped() {
    let ctx = context();
    let open = OpenSession::default();
    let mut s = Session::new("s".into(), &open, &ctx).unwrap();
    let first = s.ingest(observation(0), &ctx, true).unwrap().unwrap();
    s.reset();
    s.ingest(observation(0), &ctx, true).unwrap().unwrap();
    // Answered after the new episode's step 0, a different frame.
    write_back(&s, &first);
    let next = s.ingest(observation(1), &ctx, true).unwrap().unwrap();
    assert_eq!(token_slots(&next), 0);
}

/// The 8 px model's luma is 256 bytes: a 4 px frame (48 bytes) is kept raw,
/// a 16 px one (768 bytes) as luma only, decoded at ingest, with the same
/// frames held; either way every request, on schedule or not, sees exactly
/// what a session recomputing from raw frames sees.
#[test]
fn frames_larger_than_their_luma_are_kept_as_luma() {
    for (side, raw_kept) in [(4u32, true), (16, false)] {
        let mut ctx = context();
        ctx.fusion = Fusion::Channels;
        let mut fresh = context();
        fresh.fusion = Fusion::Channels;
        fresh.cache = false;
        let open = OpenSession::default();
        let mut cached = Session::new("s".into(), &open, &ctx).unwrap();
        let mut recomputed = Session::new("s".into(), &open, &fresh).unwrap();
        for step in 0..30 {
            let force = step % 7 == 3;
            let a = cached.ingest(observation_of_side(step, side), &ctx, force);
            let b = recomputed.ingest(observation_of_side(step, side), &fresh, force);
            let (a, b) = (a.unwrap(), b.unwrap());
            assert_eq!(a.is_some(), b.is_some(), "step {step}");
            if let (Some(a), Some(b)) = (a, b) {
                assert_eq!(slot_bits(&a), slot_bits(&b), "{side} px, step {step}");
            }
            let raw: Vec<bool> = cached.cams[0]
                .frames
                .iter()
                .map(|(_, e)| e.raw.is_some())
                .collect();
            assert!(raw.iter().all(|&r| r == raw_kept), "{side} px, step {step}");
        }
        assert_eq!(cached.held().frames, recomputed.held().frames);
        if !raw_kept {
            let luma_only = cached.cams[0]
                .frames
                .iter()
                .all(|(_, e)| e.prepared.is_some());
            assert!(luma_only, "every frame in the window keeps its luma");
        }
    }
}

/// Every image slot's values (pixels and hindsight planes), as bits.
fn slot_bits(req: &PreparedRequest) -> Vec<u32> {
    let mut bits = Vec::new();
    for slot in &req.row.slots {
        if let SlotInput::Image { pixels, hindsight } = slot {
            bits.extend(pixels.data.iter().map(|v| v.to_bits()));
            if let Some(h) = hindsight {
                bits.extend(h.data.iter().map(|v| v.to_bits()));
            }
        }
    }
    bits
}

/// The context with the byte-level tokenizer of generated checkpoints.
fn context_with_tokenizer(dir: &std::path::Path) -> SessionContext {
    use crate::model::text::{byte_level_tokenizer_json, PromptTokenizer, TOKENIZER_FILE};
    let path = dir.join(TOKENIZER_FILE);
    std::fs::write(&path, byte_level_tokenizer_json()).unwrap();
    let mut ctx = context();
    ctx.tokenizer = Some(std::sync::Arc::new(
        PromptTokenizer::load(&path, 48).unwrap(),
    ));
    ctx.vocab_size = 259;
    ctx
}

/// Every episode starts under the instruction: after an episode prompted
/// otherwise, a reset brings back the instruction's tokens, not only its
/// text, so an episode whose prompt equals the instruction is told so.
#[test]
fn each_episode_starts_with_the_instructions_tokens() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = context_with_tokenizer(dir.path());
    let tokens = |text: &str| ctx.tokenizer.as_ref().unwrap().encode(text).unwrap();
    let open = OpenSession {
        instruction: "reach the red target".into(),
        ..Default::default()
    };
    let mut s = Session::new("s".into(), &open, &ctx).unwrap();
    let prompted = |text: &str, step: u64| Observation {
        prompt: Some(text.into()),
        ..observation(step)
    };
    let green = s.ingest(prompted("reach the green target", 0), &ctx, true);
    assert_eq!(
        green.unwrap().unwrap().row.tokens,
        tokens("reach the green target")
    );
    s.reset();
    let red = s.ingest(prompted("reach the red target", 0), &ctx, true);
    assert_eq!(
        red.unwrap().unwrap().row.tokens,
        tokens("reach the red target")
    );
    s.reset();
    let unprompted = s.ingest(observation(0), &ctx, true);
    assert_eq!(
        unprompted.unwrap().unwrap().row.tokens,
        tokens("reach the red target")
    );
}

/// After a Zenoh import the session waits for the client's resend: what
/// was sent before the client heard of the move is dropped (it comes
/// again), a resent step already seen is dropped, and anything else is
/// judged as usual.
#[test]
fn an_imported_session_takes_observations_from_the_resend_on() {
    let ctx = context();
    let mut s = Session::new("s".into(), &OpenSession::default(), &ctx).unwrap();
    for step in 0..3 {
        s.ingest(observation(step), &ctx, false).unwrap();
    }
    s.await_resend();
    let resent = |step: u64| Observation {
        resent: true,
        ..observation(step)
    };
    // Sent before the move was known: dropped, even at the next step.
    assert!(s.ingest(observation(3), &ctx, true).unwrap().is_none());
    assert!(s.ingest(observation(4), &ctx, true).unwrap().is_none());
    assert_eq!(s.next_unseen_step(), 3, "nothing was taken");
    // The resend: step 3 is due (L = 2 from step 0: 0, 2, 4 …; forced here).
    assert!(s.ingest(resent(3), &ctx, true).unwrap().is_some());
    // A resent step seen already is dropped, not refused …
    assert!(s.ingest(resent(3), &ctx, true).unwrap().is_none());
    // … while a plain repeat is still refused, naming the step.
    let Err(e) = s.ingest(observation(3), &ctx, true) else {
        panic!("a plain repeat of step 3 was taken");
    };
    assert!(e.to_string().contains("step 3"), "{e}");
    assert!(s.ingest(observation(4), &ctx, true).unwrap().is_some());
}
