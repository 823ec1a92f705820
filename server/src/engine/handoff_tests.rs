//! Handoff: a session moved to another engine mid-episode, through the wire
//! form the gRPC door sends, continues bit for bit as if it had stayed;
//! the old engine tells its late requests where it went; a bad import is
//! refused naming the part and leaves no session behind.

use super::cache_tests::{observation, tiny_checkpoint};
use super::rtc::RtcConfig;
use super::*;
use crate::model::{Kernels, LoadedCheckpoint};
use crate::transport::proto;
use candle_core::Device;
use fibvla_proto::v1 as pb;
use prost::Message;
use std::time::Duration;

const CAMS: [&str; 2] = ["image", "wrist"];

fn engine(dir: &std::path::Path) -> Engine {
    let ckpt = LoadedCheckpoint::load(dir, &Device::Cpu, Kernels::Fast).unwrap();
    let config = EngineConfig {
        max_batch: 1,
        rtc: RtcConfig {
            enabled: true,
            ..RtcConfig::default()
        },
        ..EngineConfig::default()
    };
    Engine::start(ckpt, config).unwrap()
}

async fn open(e: &Engine, id: &str) {
    e.open_session(OpenSession {
        instruction: "touch the place that was marked".into(),
        seed: Some(5),
        session_id: Some(id.into()),
        ..OpenSession::default()
    })
    .await
    .unwrap();
}

/// Step `step`'s observation: a new prompt from step 4 on, RTC delay 2.
fn obs(id: &str, step: u64) -> Observation {
    let mut o = observation(id, step, &CAMS, 8);
    if step >= 4 {
        o.prompt = Some("now the other one".into());
    }
    o.rtc_delay = Some(2);
    o
}

/// The chunks of `steps`, each as its actions' bits.
async fn run(e: &Engine, id: &str, steps: std::ops::Range<u64>) -> Vec<(u64, Vec<u32>)> {
    let mut out = Vec::new();
    for step in steps {
        if let Some(t) = e.observe(obs(id, step), ChunkWhen::Due).await.unwrap() {
            let c = t.wait().await.unwrap();
            out.push((
                c.start_step,
                c.actions.iter().map(|v| v.to_bits()).collect(),
            ));
        }
    }
    out
}

/// Moves `id` from `from` to `to` the way the gRPC door does: snapshot,
/// protobuf on the wire, import, commit. Returns the encoded size.
async fn move_session(from: &Engine, to: &Engine, id: &str) -> usize {
    let leaving = from.begin_move(id, Duration::from_secs(10)).await.unwrap();
    let bytes = proto::session_state(leaving.snapshot(), &from.info().model).encode_to_vec();
    let state = pb::SessionState::decode(&bytes[..]).unwrap();
    let (snap, model) = proto::session_snapshot(state).unwrap();
    to.import_session(snap, &model, Door::Grpc).unwrap();
    leaving.commit("b");
    bytes.len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_moved_session_continues_bit_exact_and_its_old_replica_says_where() {
    let dir = tiny_checkpoint("fibvla", &CAMS);
    let (reference, a, b) = (engine(dir.path()), engine(dir.path()), engine(dir.path()));
    // Moves before the first observation, at a due step, between due
    // steps, and late (the history window full).
    for (n, at) in [0u64, 6, 7, 20].into_iter().enumerate() {
        let id = format!("s{n}");
        open(&reference, &id).await;
        open(&a, &id).await;
        let expected = run(&reference, &id, 0..30).await;
        let mut got = run(&a, &id, 0..at).await;
        let bytes = move_session(&a, &b, &id).await;
        assert!(bytes > 0);
        // The old engine names where the session went and where to go on.
        let e = a.observe(obs(&id, at), ChunkWhen::Due).await.err();
        let moved = EngineError::Moved {
            session: id.clone(),
            next_step: at,
            replica: "b".into(),
        };
        assert_eq!(e, Some(moved.clone()), "moved at {at}");
        assert_eq!(a.reset_session(&id).await.err(), Some(moved.clone()));
        assert_eq!(a.close_session(&id).err(), Some(moved));
        assert!(!a.has_session(&id));
        got.extend(run(&b, &id, at..30).await);
        assert_eq!(got, expected, "moved at step {at}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_import_is_refused_naming_the_part_and_leaves_nothing() {
    let dir = tiny_checkpoint("fibvla", &CAMS);
    let (a, b) = (engine(dir.path()), engine(dir.path()));
    open(&a, "s").await;
    run(&a, "s", 0..5).await;
    let leaving = a.begin_move("s", Duration::from_secs(10)).await.unwrap();
    let good = leaving.snapshot();
    drop(leaving);
    // Not committed: the session is still served where it was.
    assert!(a.observe(obs("s", 5), ChunkWhen::Due).await.is_ok());

    let field = |e: EngineError| match e {
        EngineError::InvalidArgument { field, .. } => field,
        other => panic!("{other:?}"),
    };
    let e = b
        .import_session(good.clone(), "another-model", Door::Grpc)
        .unwrap_err();
    assert_eq!(field(e), "model");
    let mut snap = good.clone();
    snap.states[0].1.pop();
    assert_eq!(
        field(
            b.import_session(snap, &a.info().model, Door::Grpc)
                .unwrap_err()
        ),
        "states[0]"
    );
    let mut snap = good.clone();
    match &mut snap.frames[0].1 {
        StoredFrame::Raw(img) => img.camera = "elbow".into(),
        StoredFrame::Prepared { camera, .. } => *camera = "elbow".into(),
    }
    let e = b
        .import_session(snap, &a.info().model, Door::Grpc)
        .unwrap_err();
    assert_eq!(field(e), "frames[0].camera");
    // Camera 0's frames are larger than the model's luma: they travel as
    // luma, the newest with its pixels.
    let prepared = |snap: &SessionSnapshot| {
        snap.frames
            .iter()
            .rposition(|(_, f)| matches!(f, StoredFrame::Prepared { .. }))
            .unwrap()
    };
    let mut snap = good.clone();
    let newest = prepared(&snap);
    if let StoredFrame::Prepared { luma, .. } = &mut snap.frames[newest].1 {
        luma.pop();
    }
    let e = b
        .import_session(snap, &a.info().model, Door::Grpc)
        .unwrap_err();
    assert_eq!(field(e), format!("frames[{newest}].prepared"));
    let mut snap = good.clone();
    if let StoredFrame::Prepared { pixels, .. } = &mut snap.frames[newest].1 {
        *pixels = None;
    }
    let e = b
        .import_session(snap, &a.info().model, Door::Grpc)
        .unwrap_err();
    assert_eq!(field(e), "frames");
    let mut snap = good.clone();
    snap.frames.swap(0, 1);
    assert!(matches!(
        b.import_session(snap, &a.info().model, Door::Grpc),
        Err(EngineError::FailedPrecondition(_) | EngineError::InvalidArgument { .. })
    ));
    let mut snap = good.clone();
    if let Some(c) = &mut snap.last_chunk {
        c.actions.pop();
    }
    assert_eq!(
        field(
            b.import_session(snap, &a.info().model, Door::Grpc)
                .unwrap_err()
        ),
        "last_chunk"
    );
    assert_eq!(b.session_count(), 0, "nothing half-imported");
    // A taken id, and a draining replica.
    b.import_session(good.clone(), &a.info().model, Door::Grpc)
        .unwrap();
    assert!(matches!(
        b.import_session(good.clone(), &a.info().model, Door::Grpc),
        Err(EngineError::FailedPrecondition(_))
    ));
    b.close_session("s").unwrap();
    b.begin_drain();
    assert!(matches!(
        b.import_session(good, &a.info().model, Door::Grpc),
        Err(EngineError::Unavailable(_))
    ));
}
