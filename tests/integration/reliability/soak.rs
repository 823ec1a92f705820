//! Bounded load + soak with injected faults (docs/reliability.md):
//! `FIBVLA_SOAK_SESSIONS` (32) gRPC sessions stream lock-step episodes
//! over loopback for `FIBVLA_SOAK_SECS` (20 here, 300 for the full run)
//! while a client vanishes mid-stream and a slow consumer stops reading;
//! the server restarting under a streaming client; a Zenoh router going
//! away and coming back.

use super::{assert_bit_identical, assert_close, lockstep, try_lockstep, IO_TIMEOUT};
use crate::grpc as g;
use crate::zenoh as z;
use fibvla::transport::zenoh::api as zenoh;
use fibvla_proto::v1 as pb;
use fibvla_tests::http1;
use fibvla_tests::observation::{obs_for, tiny_obs};
use fibvla_tests::{checkpoint, free_port, test_config, CkptSpec, TestServer};
use prost::Message;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::Code;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// This process's resident set (server and clients together), in KiB.
fn vm_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .expect("VmRSS in /proc/self/status")
}

/// One soak session: lock-step episodes of `EPISODE` steps, reset between
/// them, until `stop`; every episode's chunks must equal the first's
/// (same seed, same observations, after a reset).
const EPISODE: u64 = 30;

async fn soak_session(
    url: String,
    i: usize,
    stop: Arc<AtomicBool>,
    progress: Arc<AtomicU64>,
) -> (u64, u64) {
    let mut c = g::client(&url).await;
    let s = g::open(&mut c, &format!("soak {i}")).await;
    let (_, first) = lockstep(&mut c, &s, EPISODE, None).await;
    let (mut episodes, mut chunks) = (1u64, first.len() as u64);
    progress.fetch_add(1, Ordering::SeqCst);
    while !stop.load(Ordering::SeqCst) {
        c.reset(&s.id)
            .await
            .unwrap_or_else(|e| panic!("{}: reset: {e}", s.id));
        let (_, again) = lockstep(&mut c, &s, EPISODE, None).await;
        // Rows batched with other sessions' may differ in the last bits.
        assert_close(
            &again,
            &first,
            1e-4,
            &format!("{} episode {episodes}", s.id),
        );
        episodes += 1;
        chunks += again.len() as u64;
        progress.fetch_add(1, Ordering::SeqCst);
    }
    c.close(&s.id)
        .await
        .unwrap_or_else(|e| panic!("{}: close: {e}", s.id));
    (episodes, chunks)
}

/// Waits (bounded) for `progress` to pass `target`.
async fn progress_reaches(progress: &AtomicU64, target: u64, what: &str) {
    let deadline = Instant::now() + IO_TIMEOUT;
    while progress.load(Ordering::SeqCst) < target {
        assert!(
            Instant::now() < deadline,
            "{what}: {} of {target} episodes",
            progress.load(Ordering::SeqCst)
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reliability_soak_sessions_stream_through_a_vanishing_client_and_a_slow_consumer() {
    let secs = env_u64("FIBVLA_SOAK_SECS", 20);
    let n = env_u64("FIBVLA_SOAK_SESSIONS", 32) as usize;
    // The allocator as `fibvla serve` sets it (the server runs in this
    // process, the resident set measured is this process's).
    fibvla::allocator::tune();
    let server = TestServer::tiny("fibvla").await;
    let stop = Arc::new(AtomicBool::new(false));
    let progress = Arc::new(AtomicU64::new(0));
    let started = Instant::now();
    let clients: Vec<_> = (0..n)
        .map(|i| {
            let (url, stop, progress) = (server.grpc_url.clone(), stop.clone(), progress.clone());
            tokio::spawn(soak_session(url, i, stop, progress))
        })
        .collect();
    // Warm-up: every session has finished an episode.
    progress_reaches(&progress, n as u64, "warm-up").await;
    let rss_warm = vm_rss_kib();
    let mut rss_max = rss_warm;

    // A client vanishes mid-stream: its connection drops with a chunk due.
    // Documented policy: a gRPC session outlives its stream (until Close
    // or engine.session_ttl_s), so it can go on at its next step.
    let mut c = g::client(&server.grpc_url).await;
    let vanished = g::open(&mut c, "vanishing").await;
    {
        let mut gone = g::client(&server.grpc_url).await;
        let (tx, mut rx) = gone.stream().await.expect("stream");
        for t in 0..10 {
            tx.send(obs_for(&vanished, t)).await.expect("send");
        }
        rx.next().await.expect("the first chunk").expect("a chunk");
        // Dropping tx, rx and the client closes the connection.
    }
    let (tx, mut rx) = c.stream().await.expect("a new stream");
    for t in 10..19 {
        tx.send(obs_for(&vanished, t)).await.expect("send");
    }
    drop(tx);
    let mut starts = Vec::new();
    while let Some(chunk) = rx.next().await.expect("the session goes on") {
        starts.push(chunk.start_step);
    }
    assert_eq!(
        starts,
        [12, 15, 18],
        "the vanished client's session after reconnecting"
    );
    c.close(&vanished.id)
        .await
        .expect("close the vanished session");

    // A slow consumer: streams observations and never reads a chunk.
    let slow = g::open(&mut c, "slow consumer").await;
    let mut slow_client = g::client(&server.grpc_url).await;
    let (slow_tx, slow_rx) = slow_client.stream().await.expect("stream");
    let s2 = slow.clone();
    let flood = tokio::spawn(async move {
        for t in 0..3000 {
            if slow_tx.send(obs_for(&s2, t)).await.is_err() {
                break;
            }
        }
        slow_tx
    });
    // Everyone else still finishes episodes while it sits there.
    let before = progress.load(Ordering::SeqCst);
    progress_reaches(
        &progress,
        before + 2 * n as u64,
        "while a consumer is stalled",
    )
    .await;

    // The rest of the soak, sampling memory (every 10 s into the series
    // printed at the end).
    let rss_faults = vm_rss_kib();
    let mut series = vec![(started.elapsed().as_secs(), rss_faults)];
    while started.elapsed() < Duration::from_secs(secs) {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let rss = vm_rss_kib();
        rss_max = rss_max.max(rss);
        let t = started.elapsed().as_secs();
        if t >= series.last().map_or(0, |&(s, _)| s) + 10 {
            series.push((t, rss));
        }
    }
    let rss_steady_end = vm_rss_kib();
    flood.abort();
    drop((slow_rx, slow_client));
    c.close(&slow.id)
        .await
        .expect("close the slow consumer's session");
    stop.store(true, Ordering::SeqCst);
    let mut episodes = 0;
    let mut chunks = 0;
    for h in clients {
        let (e, k) = h.await.expect("a soak session failed");
        assert!(e >= 3, "a session finished only {e} episodes");
        episodes += e;
        chunks += k;
    }
    let rss_end = vm_rss_kib();
    let elapsed = started.elapsed().as_secs_f64();
    eprintln!(
        "soak: {n} sessions, {elapsed:.0} s, {episodes} episodes, {chunks} chunks, 0 errors; \
         VmRSS after warm-up {} MiB, with the faults in place {} MiB, before teardown {} MiB, \
         max {} MiB, end {} MiB",
        rss_warm / 1024,
        rss_faults / 1024,
        rss_steady_end / 1024,
        rss_max.max(rss_end) / 1024,
        rss_end / 1024
    );
    let series: Vec<String> = series
        .iter()
        .map(|(t, kib)| format!("{t}s {:.1}", *kib as f64 / 1024.0))
        .collect();
    eprintln!("soak: VmRSS (MiB) over time: {}", series.join(", "));
    // Flat after warm-up: a generous bound on growth, not a measurement.
    let growth = rss_end.saturating_sub(rss_warm);
    assert!(
        growth <= (rss_warm / 2).max(128 * 1024),
        "VmRSS grew by {} MiB after warm-up ({} → {} MiB)",
        growth / 1024,
        rss_warm / 1024,
        rss_end / 1024
    );
    assert!(
        server.engine().list_sessions().is_empty(),
        "sessions left: {:?}",
        server.engine().list_sessions()
    );
    let (status, _, _) = http1::get(&format!("{}/readyz", server.http_url)).await;
    assert_eq!(status, 200);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reliability_server_restart_clients_reconnect_and_start_a_new_episode() {
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    config.grpc.listen = format!("127.0.0.1:{}", free_port());
    let server = TestServer::start(config.clone()).await;
    let url = server.grpc_url.clone();
    let mut c = g::client(&url).await;
    let s = g::open(&mut c, "restart").await;
    let (_, reference) = lockstep(&mut c, &s, 30, None).await;
    c.reset(&s.id).await.expect("reset");

    // Streaming when the server goes: the client sees the stream fail.
    let until = Arc::new(AtomicBool::new(false));
    let (u, s2, url2) = (until.clone(), s.clone(), url.clone());
    let streaming = tokio::spawn(async move {
        let mut c = g::client(&url2).await;
        try_lockstep(&mut c, &s2, 3, Some(u)).await
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    tokio::time::timeout(IO_TIMEOUT, server.stop())
        .await
        .expect("shutdown with a stream open finishes");
    let cut = streaming.await.expect("the streaming task");
    assert!(cut.is_err(), "the stream outlived the server: {cut:?}");

    // A new server on the same port.
    let server = TestServer::start(config).await;
    assert_eq!(server.grpc_url, url);
    // The same channel reconnects; the old session is gone with the old
    // server, so the client opens a new one and starts at step 0.
    let e = c.infer(obs_for(&s, 100)).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::NotFound), "{e}");
    assert!(e.to_string().contains("no open session"), "{e}");
    let s = g::open(&mut c, "restart").await;
    let (_, again) = lockstep(&mut c, &s, 30, None).await;
    assert_bit_identical(&again, &reference, "the episode after the restart");
    c.close(&s.id).await.expect("close");
    server.stop().await;
}

/// A Zenoh router in this process, listening on `endpoint`. Reopening
/// right after a close may find the port still held: retried (bounded).
async fn router(endpoint: &str) -> zenoh::Session {
    let deadline = Instant::now() + IO_TIMEOUT;
    loop {
        let mut c = zenoh::Config::default();
        for (k, v) in [
            ("mode", r#""router""#.to_string()),
            ("scouting/multicast/enabled", "false".into()),
            ("scouting/gossip/enabled", "false".into()),
            ("listen/endpoints", format!(r#"["{endpoint}"]"#)),
            ("connect/endpoints", "[]".into()),
        ] {
            c.insert_json5(k, &v).expect("router config");
        }
        match zenoh::open(c).await {
            Ok(r) => return r,
            Err(e) if Instant::now() < deadline => {
                eprintln!("router on {endpoint}: {e}; retrying");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("router on {endpoint}: {e}"),
        }
    }
}

/// A Zenoh client joining the router.
async fn zenoh_client(endpoint: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""client""#.to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("connect/endpoints", format!(r#"["{endpoint}"]"#)),
    ] {
        c.insert_json5(k, &v).expect("client config");
    }
    zenoh::open(c).await.expect("zenoh client opens")
}

/// Waits (bounded) until `/info` answers through the router again.
async fn info_answers(zc: &zenoh::Session) {
    let deadline = Instant::now() + IO_TIMEOUT;
    loop {
        let replies = zc
            .get(format!("{}/info", z::PREFIX))
            .timeout(Duration::from_secs(1))
            .await
            .expect("get");
        if let Ok(r) = replies.recv_async().await {
            if r.result().is_ok() {
                return;
            }
        }
        assert!(
            Instant::now() < deadline,
            "/info never answered through the router"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Publishes an episode on `/obs` in lock-step; the chunks.
async fn zenoh_episode(
    zc: &zenoh::Session,
    s: &str,
    actions: &z::Sub,
    errors: &z::Sub,
) -> Vec<pb::ActionChunk> {
    let mut out = Vec::new();
    for t in 0..30u64 {
        z::put_obs(zc, s, &tiny_obs(s, t), None).await;
        if t.is_multiple_of(3) {
            let (c, _) = z::next::<pb::ActionChunk>(actions, IO_TIMEOUT)
                .await
                .unwrap_or_else(|| panic!("{s}: no chunk for step {t}"));
            assert_eq!((c.start_step, c.aligned), (t, true), "{s}");
            out.push(c);
        }
    }
    if let Ok(Some(e)) = errors.try_recv() {
        let e = pb::ErrorReply::decode(&*e.payload().to_bytes()).expect("an ErrorReply");
        panic!("{s}: unexpected error {e:?}");
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reliability_zenoh_router_goes_away_and_comes_back() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let r = router(&endpoint).await;
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    config.zenoh.mode = "client".into();
    config.zenoh.connect = vec![endpoint.clone()];
    config.zenoh.listen = vec![];
    let server = TestServer::start(config).await;
    let zc = zenoh_client(&endpoint).await;
    let s = "through-router";
    let actions = z::subscribe(&zc, s, "actions").await;
    let errors = z::subscribe(&zc, s, "error").await;
    info_answers(&zc).await;
    z::open(&zc, s, z::seeded("router")).await.expect("open");
    let before = zenoh_episode(&zc, s, &actions, &errors).await;

    r.close().await.expect("router closes");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let r = router(&endpoint).await;
    // Both the server and the client reconnect on their own.
    info_answers(&zc).await;
    assert!(
        server.engine().has_session(s),
        "the session outlives the router"
    );
    z::reset(&zc, s)
        .await
        .expect("reset through the new router");
    let after = zenoh_episode(&zc, s, &actions, &errors).await;
    assert_bit_identical(&after, &before, "the episode after the router came back");
    z::close(&zc, s).await.expect("close");
    zc.close().await.expect("client closes");
    server.stop().await;
    r.close().await.expect("router closes");
}
