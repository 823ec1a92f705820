//! The reliability suite (docs/reliability.md): one server with every
//! transport, a healthy gRPC session streaming a fixed episode in lock-step
//! while a matrix of bad inputs fires at gRPC, Zenoh, openpi and HTTP. Each
//! case must get its documented error; afterwards the server is ready, no
//! session is left behind, and the healthy session's chunks equal a clean
//! run of the same episode bit for bit. The cases live in one module per
//! door; the soak and fault tests in `soak`.

mod grpc;
mod http;
mod openpi;
mod soak;
mod zenoh;

use crate::grpc as g;
use fibvla_client::PolicyClient;
use fibvla_proto::v1 as pb;
use fibvla_tests::http1;
use fibvla_tests::numeric::max_abs_diff;
use fibvla_tests::observation::obs_for;
use fibvla_tests::{checkpoint, test_config, CkptSpec, TestServer};
use prost::Message;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Bounds only against hangs.
const IO_TIMEOUT: Duration = Duration::from_secs(60);

/// Every case's outcome, reported together so one run shows all misses.
#[derive(Default)]
struct Matrix {
    rows: Vec<(&'static str, String, Result<(), String>)>,
}

impl Matrix {
    fn check(&mut self, transport: &'static str, case: impl Into<String>, r: Result<(), String>) {
        self.rows.push((transport, case.into(), r));
    }

    fn count(&self, transport: &str) -> usize {
        self.rows.iter().filter(|r| r.0 == transport).count()
    }

    fn assert_all_documented(&self) {
        for (t, case, r) in &self.rows {
            eprintln!(
                "{t:7} {case:45} {}",
                if r.is_ok() { "ok" } else { "FAILED" }
            );
        }
        let failed: Vec<String> = self
            .rows
            .iter()
            .filter_map(|(t, c, r)| r.as_ref().err().map(|e| format!("{t} / {c}: {e}")))
            .collect();
        assert!(
            failed.is_empty(),
            "cases off their documented error:\n{}",
            failed.join("\n")
        );
    }
}

/// A valid observation's encoding followed by field 5 (`prompt`) holding
/// bytes that are not UTF-8: still well-formed protobuf framing.
fn with_non_utf8_prompt(o: &pb::Observation) -> Vec<u8> {
    let mut b = o.encode_to_vec();
    b.extend_from_slice(&[0x2a, 0x03, b'o', 0xff, 0xfe]);
    b
}

/// Streams `steps` observations of session `s` in lock-step (waiting for
/// each due chunk, as a robot does), or, with `until`, at least `steps` and
/// on until `until` is set; returns the steps sent and every chunk, each
/// checked to come exactly at its aligned step.
pub(crate) async fn lockstep(
    c: &mut PolicyClient,
    s: &fibvla_client::Session,
    steps: u64,
    until: Option<Arc<AtomicBool>>,
) -> (u64, Vec<pb::ActionChunk>) {
    try_lockstep(c, s, steps, until)
        .await
        .unwrap_or_else(|(t, e)| panic!("{}: step {t}: {e}", s.id))
}

/// `lockstep` that hands back the step and the reason it stopped.
pub(crate) async fn try_lockstep(
    c: &mut PolicyClient,
    s: &fibvla_client::Session,
    steps: u64,
    until: Option<Arc<AtomicBool>>,
) -> Result<(u64, Vec<pb::ActionChunk>), (u64, String)> {
    let l = s.info.execute_steps as u64;
    let (tx, mut rx) = c.stream().await.map_err(|e| (0, e.to_string()))?;
    let mut chunks = Vec::new();
    let mut t = 0u64;
    loop {
        let more = until.as_ref().is_some_and(|u| !u.load(Ordering::SeqCst));
        // Stop at an episode length that ends right after a chunk.
        if t >= steps && !more && t.is_multiple_of(l) {
            break;
        }
        tx.send(obs_for(s, t))
            .await
            .map_err(|e| (t, e.to_string()))?;
        if t.is_multiple_of(l) {
            let chunk = tokio::time::timeout(IO_TIMEOUT, rx.next())
                .await
                .map_err(|_| (t, "no chunk in time".to_string()))?
                .map_err(|e| (t, e.to_string()))?
                .ok_or((t, "the stream ended".to_string()))?;
            if (chunk.start_step, chunk.aligned, chunk.next_step) != (t, true, t + l) {
                return Err((
                    t,
                    format!(
                        "chunk out of schedule: start {} aligned {} next {}",
                        chunk.start_step, chunk.aligned, chunk.next_step
                    ),
                ));
            }
            chunks.push(chunk);
        }
        t += 1;
    }
    drop(tx);
    match tokio::time::timeout(IO_TIMEOUT, rx.next()).await {
        Ok(Ok(None)) => Ok((t, chunks)),
        other => Err((t, format!("after the episode: {other:?}"))),
    }
}

/// Compares two runs bit for bit, naming the first difference.
pub(crate) fn assert_bit_identical(got: &[pb::ActionChunk], want: &[pb::ActionChunk], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: chunk counts differ");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert_eq!(a.start_step, b.start_step, "{what}: chunk {i}");
        let bits = |c: &pb::ActionChunk| c.actions.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        if bits(a) != bits(b) {
            let d = max_abs_diff(&a.actions, &b.actions);
            panic!(
                "{what}: chunk {i} (step {}) differs from the clean run (max |diff| {d})",
                a.start_step
            );
        }
    }
}

/// Equal within `tol` (for runs whose rows were batched with others').
pub(crate) fn assert_close(
    got: &[pb::ActionChunk],
    want: &[pb::ActionChunk],
    tol: f32,
    what: &str,
) {
    assert_eq!(got.len(), want.len(), "{what}: chunk counts differ");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert_eq!(a.start_step, b.start_step, "{what}: chunk {i}");
        assert_eq!(a.actions.len(), b.actions.len(), "{what}: chunk {i}");
        let d = max_abs_diff(&a.actions, &b.actions);
        assert!(
            d <= tol,
            "{what}: chunk {i} (step {}) differs by {d}",
            a.start_step
        );
    }
}

/// Waits (bounded) until the engine holds exactly `ids`; the sessions
/// left over otherwise.
async fn sessions_settle(server: &TestServer, ids: &[&str]) -> Result<(), Vec<String>> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let mut open: Vec<String> = server
            .engine()
            .list_sessions()
            .into_iter()
            .map(|s| s.session_id)
            .collect();
        open.sort();
        let mut want: Vec<String> = ids.iter().map(|s| s.to_string()).collect();
        want.sort();
        if open == want {
            return Ok(());
        }
        if Instant::now() > deadline {
            return Err(open);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reliability_bad_input_matrix_leaves_a_healthy_session_bit_identical() {
    // One row per model call: a batch shared with other sessions' rows may
    // change the last bits of a chunk (the gRPC tests bound that by 1e-4);
    // unbatched, the healthy session must match its clean run bit for bit.
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    config.engine.max_batch = 1;
    let server = TestServer::start(config).await;
    assert!(
        !server.zenoh_endpoint.is_empty()
            && !server.openpi_url.is_empty()
            && !server.http_url.is_empty()
    );
    let baseline = server.engine().list_sessions().len();
    assert_eq!(baseline, 0);
    // The healthy session streams in lock-step for as long as the bad
    // traffic lasts (at least 30 steps).
    let mut c = g::client(&server.grpc_url).await;
    let healthy = g::open(&mut c, "healthy").await;
    let done = Arc::new(AtomicBool::new(false));
    let (url, h, d) = (server.grpc_url.clone(), healthy.clone(), done.clone());
    let streamer = tokio::spawn(async move {
        let mut c = g::client(&url).await;
        lockstep(&mut c, &h, 30, Some(d)).await
    });

    let mut m = Matrix::default();
    let victims = grpc::cases(&server.grpc_url, &mut m).await;
    zenoh::cases(&server, &mut m).await;
    openpi::cases(&server, &mut m).await;
    http::cases(&server, &healthy.id, &mut m).await;
    done.store(true, Ordering::SeqCst);
    let (steps, during) = streamer.await.expect("the healthy session's stream");

    for t in ["gRPC", "Zenoh", "openpi", "HTTP"] {
        assert!(m.count(t) >= 5, "only {} {t} cases", m.count(t));
    }
    assert!(m.rows.len() >= 30, "only {} cases", m.rows.len());
    eprintln!(
        "{} bad-input cases; the healthy session streamed {steps} steps meanwhile",
        m.rows.len()
    );
    m.assert_all_documented();

    // The server is up and ready, and held only what it should.
    let (status, _, _) = http1::get(&format!("{}/readyz", server.http_url)).await;
    assert_eq!(status, 200, "/readyz after the bad inputs");
    for v in &victims {
        c.close(v).await.expect("close a victim");
    }
    if let Err(left) = sessions_settle(&server, &[healthy.id.as_str()]).await {
        panic!("sessions left behind by the bad inputs: {left:?}");
    }
    c.close(&healthy.id)
        .await
        .expect("close the healthy session");
    assert_eq!(server.engine().list_sessions().len(), baseline);

    // The clean run: a fresh session, the same seed and episode, nothing else.
    let clean_session = g::open(&mut c, "healthy").await;
    let (clean_steps, clean) = lockstep(&mut c, &clean_session, steps, None).await;
    assert_eq!(clean_steps, steps);
    assert_bit_identical(&during, &clean, "the healthy session");
    c.close(&clean_session.id).await.expect("close");
    server.stop().await;
}
