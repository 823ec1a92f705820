//! Python `eclipse-zenoh` peers: an independent one and the shipped
//! simulator example.

use crate::grpc as g;
use fibvla_proto::v1 as pb;
use fibvla_tests::numeric::max_diff;
use fibvla_tests::{repo_root, run_python, TestServer};
use std::time::Duration;

/// What the independent Python peer sends: a 40x30 raw RGB frame with a
/// block that moves 2 px per step, state 0.1 * step (as in grpc_peer.py).
fn python_observation(session: &str, step: u64, info: &pb::PolicyInfo) -> pb::Observation {
    let (w, h) = (40usize, 30usize);
    let mut px = vec![0u8; w * h * 3];
    let x0 = (step as usize * 2) % (w - 6);
    for y in 10..16 {
        for x in x0..x0 + 6 {
            px[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[0xe0, 0xc0, 0x30]);
        }
    }
    pb::Observation {
        session_id: session.into(),
        step,
        images: info
            .cameras
            .iter()
            .map(|c| pb::Image {
                camera: c.clone(),
                width: w as u32,
                height: h as u32,
                data: Some(pb::image::Data::RawRgb(px.clone().into())),
            })
            .collect(),
        state: vec![(0.1 * step as f64) as f32; info.state_dim as usize],
        prompt: None,
        rtc_delay: None,
        resent: false,
    }
}

/// Runs a Python peer of the repository against `endpoint`; the JSON
/// report on its last line of output.
async fn python_peer(script: &str, endpoint: &str, args: &[&str]) -> serde_json::Value {
    let script = repo_root().join(script);
    let mut argv = vec!["--server".to_string(), endpoint.to_string()];
    argv.extend(args.iter().map(|a| a.to_string()));
    let out = tokio::task::spawn_blocking(move || {
        let argv: Vec<&str> = argv.iter().map(String::as_str).collect();
        run_python(&script, &argv, Duration::from_secs(180))
    })
    .await
    .unwrap();
    serde_json::from_str(out.lines().last().unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_eclipse_zenoh_peer_streams_an_episode() {
    let server = TestServer::tiny("fibvla").await;
    let v = python_peer(
        "tests/python/zenoh_peer.py",
        &server.zenoh_endpoint,
        &["--steps", "30", "--session", "py-1"],
    )
    .await;
    assert_eq!(v["info"]["execute_steps"], 3, "{v}");
    assert_eq!(
        v["info"]["cameras"],
        serde_json::json!(["image", "wrist_image"])
    );
    assert_eq!(
        v["chunk_steps"],
        serde_json::json!([0, 3, 6, 9, 12, 15, 18, 21, 24, 27]),
        "{v}"
    );
    assert_eq!(
        v["chunk_encoding"],
        "application/protobuf;fibvla.v1.ActionChunk"
    );
    assert_eq!(v["bad_code"], "invalid_argument", "{v}");
    assert!(
        v["bad_message"]
            .as_str()
            .unwrap()
            .contains("not a protobuf"),
        "{v}"
    );
    assert_eq!(v["nan_code"], "invalid_argument", "{v}");
    assert!(
        v["nan_message"].as_str().unwrap().contains("state[0]"),
        "{v}"
    );
    assert_eq!(v["unknown_code"], "not_found", "{v}");
    assert_eq!(v["closed"], true);
    assert!(!server.engine().has_session("py-1"));
    // The Python peer's first chunk equals the gRPC result for the same
    // inputs and seed.
    let mut c = g::client(&server.grpc_url).await;
    let s = c
        .open_session(pb::OpenSessionRequest {
            instruction: "python peer".into(),
            seed: Some(7),
            ..Default::default()
        })
        .await
        .unwrap();
    let reference = c
        .infer(python_observation(&s.id, 0, &s.info))
        .await
        .unwrap();
    let py: Vec<f32> = v["first_actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    let d = max_diff(&[py], &[reference.actions]);
    assert!(
        d < 1e-5,
        "the Python peer's first chunk differs from gRPC's by {d}"
    );
    println!("python peer obs->chunk latency: {}", v["latency_ms"]);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shipped_python_sim_example_runs_an_episode() {
    let server = TestServer::tiny("fibvla").await;
    let v = python_peer(
        "client/python/zenoh_sim.py",
        &server.zenoh_endpoint,
        &["--steps", "20", "--session", "sim-py"],
    )
    .await;
    assert_eq!(v["steps"], 20, "{v}");
    assert_eq!(v["errors"], serde_json::json!([]), "{v}");
    // Chunks at 0, 3, ..., 18.
    assert_eq!(v["chunks_received"], 7, "{v}");
    assert!(
        !server.engine().has_session("sim-py"),
        "the example closes its session"
    );
    server.stop().await;
}
