//! The session listing never waits and never loses a busy session.

use super::cache_tests::{observation, tiny_checkpoint};
use super::*;
use crate::model::{Kernels, LoadedCheckpoint};
use candle_core::Device;

/// A session that is busy ingesting (its lock held) stays in the listing
/// with its last listed summary, instead of blinking out of the dashboard.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_busy_session_stays_listed_with_its_last_summary() {
    let dir = tiny_checkpoint("fibvla", &["image"]);
    let ckpt = LoadedCheckpoint::load(dir.path(), &Device::Cpu, Kernels::Fast).unwrap();
    let e = Engine::start(ckpt, EngineConfig::default()).unwrap();
    let id = e
        .open_session(OpenSession::default())
        .await
        .unwrap()
        .session_id;
    let t = e.observe(observation(&id, 0, &["image"], 8), ChunkWhen::Due);
    t.await.unwrap().unwrap().wait().await.unwrap();
    let listed = e.list_sessions();
    assert_eq!(listed.len(), 1);
    assert_eq!(listed[0].steps_seen, 1);
    let handle = e.session(&id).unwrap();
    let busy = handle.lock().await;
    let while_busy = e.list_sessions();
    assert_eq!(while_busy.len(), 1, "the busy session is still listed");
    assert_eq!(while_busy[0].session_id, id);
    assert_eq!(while_busy[0].steps_seen, 1);
    drop(busy);
}
