//! HTTP on a real socket while a client streams: every endpoint, /metrics
//! through an independent OpenMetrics parser, and the dashboard in a real
//! headless Chromium (Playwright).

use fibvla_client::synthetic::{observation, Encoding};
use fibvla_client::{ConnectOptions, PolicyClient};
use fibvla_proto::v1 as pb;
use fibvla_tests::{http1, repo_root, run_python, scratch, TestServer};
use std::time::Duration;

/// Streams an episode in the background at ~30 Hz.
fn stream_in_background(url: String, steps: u64) -> tokio::task::JoinHandle<usize> {
    tokio::spawn(async move {
        let mut c = PolicyClient::connect(&url, ConnectOptions::default())
            .await
            .unwrap();
        let s = c
            .open_session(pb::OpenSessionRequest {
                instruction: "watch me".into(),
                ..Default::default()
            })
            .await
            .unwrap();
        let (tx, mut rx) = c.stream().await.unwrap();
        let send = tokio::spawn(async move {
            for step in 0..steps {
                let o = observation(
                    &s.id,
                    step,
                    &s.info.cameras,
                    s.info.state_dim as usize,
                    (96, 72),
                    Encoding::Jpeg,
                );
                if tx.send(o).await.is_err() {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(33)).await;
            }
        });
        let mut n = 0;
        while let Ok(Some(_)) = rx.next().await {
            n += 1;
        }
        send.await.unwrap();
        n
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn endpoints_metrics_and_dashboard_while_a_session_streams() {
    let server = TestServer::tiny("fibvla").await;
    let streamer = stream_in_background(server.grpc_url.clone(), 600);
    let base = server.http_url.clone();
    // Wait for the session's first requests.
    let mut id = String::new();
    for _ in 0..200 {
        let (_, _, body) = http1::get(&format!("{base}/api/sessions")).await;
        let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
        if let Some(s) = v["sessions"].as_array().and_then(|a| a.first()) {
            if s["requests"].as_u64().unwrap_or(0) >= 2 {
                id = s["session_id"].as_str().unwrap().to_string();
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(!id.is_empty(), "the streaming session never showed up");
    // A request is counted when it is made, a chunk when the model answers:
    // on a loaded machine the second chunk can lag the second request.
    let chunks_total = |text: &str| -> f64 {
        text.lines()
            .filter(|l| l.starts_with("fibvla_chunks_total"))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    };
    for _ in 0..200 {
        let (_, _, body) = http1::get(&format!("{base}/metrics")).await;
        if chunks_total(&String::from_utf8_lossy(&body)) >= 2.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(http1::get(&format!("{base}/healthz")).await.0, 200);
    assert_eq!(http1::get(&format!("{base}/readyz")).await.0, 200);
    let (s, ct, png) = http1::get(&format!(
        "{base}/api/sessions/{id}/hindsight.png?camera=image"
    ))
    .await;
    assert_eq!((s, ct.as_str()), (200, "image/png"));
    assert!(png.starts_with(b"\x89PNG"));
    let (s, _, body) = http1::get(&format!("{base}/api/sessions/unknown")).await;
    assert_eq!(s, 404);
    assert!(String::from_utf8_lossy(&body).contains("\"code\":\"not_found\""));

    // An independent parser of the exposition format.
    let script = repo_root().join("tests/python/metrics_check.py");
    let url = format!("{base}/metrics");
    let out = tokio::task::spawn_blocking(move || {
        run_python(&script, &["--url", &url], Duration::from_secs(60))
    })
    .await
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["problems"], serde_json::json!([]), "{v}");
    assert!(v["chunks"].as_f64().unwrap() >= 2.0);

    // The dashboard in headless Chromium while the session streams.
    let shot = scratch().join("dashboard.png");
    let script = repo_root().join("tests/browser/dashboard_test.py");
    let page = format!("{base}/");
    let shot_arg = shot.display().to_string();
    let out = tokio::task::spawn_blocking(move || {
        run_python(
            &script,
            &[
                "--url",
                &page,
                "--session-wait",
                "30",
                "--screenshot",
                &shot_arg,
                "--expect-session",
            ],
            Duration::from_secs(120),
        )
    })
    .await
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(v["ok"], true, "{v}");
    assert!(v["session_rows"].as_u64().unwrap() >= 1, "{v}");
    assert!(v["charts"]["latency"].as_u64().unwrap() >= 2, "{v}");
    assert!(!v["hindsight"].as_array().unwrap().is_empty());
    assert!(shot.exists());
    if let Some(dir) = std::env::var_os("FIBVLA_KEEP_SCREENSHOT") {
        let _ = std::fs::copy(&shot, std::path::Path::new(&dir).join("dashboard.png"));
    }
    streamer.abort();
    server.stop().await;
}
