//! The shipped Rust `Link` client over Zenoh, against the same client
//! over gRPC.

use super::{seeded, PREFIX, WAIT};
use fibvla_client::link::{Link, LinkError};
use fibvla_tests::numeric::max_diff;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::TestServer;
use std::time::Instant;

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Closed loop, like a robot: send every step, wait for the chunk at
/// aligned steps. Returns the actions, obs→chunk latencies (ms) and what
/// of them the transport added (latency minus the server's own total_ms).
async fn drive(link: &mut Link, steps: u64, l: u64) -> (Vec<Vec<f32>>, Vec<f64>, Vec<f64>) {
    let (mut actions, mut latency, mut transport) = (Vec::new(), Vec::new(), Vec::new());
    for step in 0..steps {
        let sent = Instant::now();
        link.send(tiny_obs("", step)).await.unwrap();
        if step % l == 0 {
            let c = link.next_chunk(WAIT).await.unwrap();
            let ms = sent.elapsed().as_secs_f64() * 1e3;
            latency.push(ms);
            transport.push(ms - c.timing.as_ref().unwrap().total_ms);
            assert_eq!(c.start_step, step);
            actions.push(c.actions);
        }
    }
    (actions, latency, transport)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rust_link_client_over_zenoh_matches_grpc() {
    let server = TestServer::tiny("fibvla").await;
    let (mut zl, info) = Link::zenoh(
        &server.zenoh_endpoint,
        PREFIX,
        None,
        seeded("wipe the table"),
    )
    .await
    .unwrap();
    let l = info.execute_steps as u64;
    assert_eq!(l, 3);
    assert!(server.engine().has_session(zl.session_id()));
    let (mut gl, _) = Link::grpc(&server.grpc_url, None, seeded("wipe the table"))
        .await
        .unwrap();
    // Warm both paths, then reset to a fresh episode.
    drive(&mut zl, 1, l).await;
    zl.reset().await.unwrap();
    drive(&mut gl, 1, l).await;
    gl.reset().await.unwrap();
    let (z_actions, mut z_lat, mut z_tr) = drive(&mut zl, 60, l).await;
    let (g_actions, mut g_lat, mut g_tr) = drive(&mut gl, 60, l).await;
    let d = max_diff(&z_actions, &g_actions);
    assert!(d < 1e-5, "Link::zenoh and Link::grpc chunks differ by {d}");
    println!(
        "obs->chunk latency over {} chunks (tiny model, loopback): zenoh p50 {:.2} ms p95 {:.2} ms; grpc p50 {:.2} ms p95 {:.2} ms",
        z_lat.len(),
        percentile(&mut z_lat, 0.5),
        percentile(&mut z_lat, 0.95),
        percentile(&mut g_lat, 0.5),
        percentile(&mut g_lat, 0.95),
    );
    println!(
        "of which outside the engine (transport, client, decode): zenoh p50 {:.2} ms, grpc p50 {:.2} ms",
        percentile(&mut z_tr, 0.5),
        percentile(&mut g_tr, 0.5),
    );
    // Errors come back through the same link.
    let mut bad = tiny_obs("", 60);
    bad.state[0] = f32::NAN;
    zl.send(bad).await.unwrap();
    match zl.next_chunk(WAIT).await {
        Err(LinkError::Server { code, message }) => {
            assert_eq!(code, "invalid_argument");
            assert!(message.contains("state[0]"), "{message}");
        }
        other => panic!(
            "expected a server error, got {:?}",
            other.map(|c| c.start_step)
        ),
    }
    let id = zl.session_id().to_string();
    zl.close().await;
    assert!(!server.engine().has_session(&id));
    gl.close().await;
    server.stop().await;
}
