//! An `every_chunk` session that sends faster than the model answers waits
//! for its own jobs: it never fills the queue that other sessions share.

use super::cache_tests::{observation, tiny_checkpoint};
use super::*;
use crate::model::{Kernels, LoadedCheckpoint};
use candle_core::Device;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fast_every_chunk_session_does_not_crowd_out_the_others() {
    let dir = tiny_checkpoint("fibvla", &["image"]);
    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    // A slow model (every answer held back 20 ms) and a queue of 8.
    let config = EngineConfig {
        max_batch: 1,
        queue_capacity: 8,
        inject_latency_ms: 20.0,
        ..EngineConfig::default()
    };
    let engine = Engine::start(ckpt, config).unwrap();
    let open = |name: &str| OpenSession {
        instruction: name.into(),
        seed: Some(1),
        every_chunk: true,
        ..OpenSession::default()
    };
    let fast = engine.open_session(open("fast")).await.unwrap().session_id;
    let steady = engine
        .open_session(open("steady"))
        .await
        .unwrap()
        .session_id;

    // The fast sender: 120 steps (40 due requests) without waiting for a
    // chunk, as a stream whose client never reads its replies.
    let e = engine.clone();
    let sender = tokio::spawn(async move {
        let mut tickets = Vec::new();
        for t in 0..120 {
            let obs = observation(&fast, t, &["image"], 8);
            if let Some(ticket) = e.observe(obs, ChunkWhen::Due).await.expect("fast") {
                tickets.push(ticket);
            }
        }
        tickets
    });
    // Meanwhile a lock-step session is always admitted.
    for t in 0..30 {
        let obs = observation(&steady, t, &["image"], 8);
        if let Some(ticket) = engine.observe(obs, ChunkWhen::Due).await.expect("steady") {
            ticket.wait().await.expect("steady chunk");
        }
    }
    let tickets = sender.await.unwrap();
    assert_eq!(tickets.len(), 40, "every due request of the fast session");
    for ticket in tickets {
        ticket
            .wait()
            .await
            .expect("every chunk of the fast session");
    }
}
