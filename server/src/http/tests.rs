//! Handler tests without a socket (tower `oneshot`).

use super::router;
use crate::engine::cache_tests::{engine, observation, tiny_checkpoint};
use crate::engine::{ChunkWhen, OpenSession};
use crate::transport::auth::ApiKeys;
use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use tower::ServiceExt;

async fn get(app: &axum::Router, uri: &str, auth: Option<&str>) -> (StatusCode, String, Vec<u8>) {
    let mut req = Request::builder().uri(uri);
    if let Some(a) = auth {
        req = req.header(header::AUTHORIZATION, a);
    }
    let resp = app
        .clone()
        .oneshot(req.body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = resp.status();
    let ctype = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let body = axum::body::to_bytes(resp.into_body(), 1 << 24)
        .await
        .unwrap()
        .to_vec();
    (status, ctype, body)
}

fn json(body: &[u8]) -> serde_json::Value {
    serde_json::from_slice(body).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn endpoints_answer_while_a_session_runs() {
    let dir = tiny_checkpoint("fibvla", &["image", "wrist"]);
    let e = engine(dir.path(), true);
    let app = router(e.clone(), ApiKeys::default());

    let (s, _, body) = get(&app, "/healthz", None).await;
    assert_eq!((s, body.as_slice()), (StatusCode::OK, &b"ok\n"[..]));
    let (s, ct, body) = get(&app, "/readyz", None).await;
    assert_eq!(
        s,
        StatusCode::SERVICE_UNAVAILABLE,
        "not ready before warm-up"
    );
    assert!(ct.starts_with("application/json"));
    assert_eq!(json(&body)["code"], "unavailable");
    e.warm_up().await.unwrap();
    assert_eq!(get(&app, "/readyz", None).await.0, StatusCode::OK);

    let (s, _, body) = get(&app, "/api/info", None).await;
    assert_eq!(s, StatusCode::OK);
    let info = json(&body);
    assert_eq!(info["cameras"], serde_json::json!(["image", "wrist"]));
    assert_eq!(
        info["offsets"],
        serde_json::json!([1, 2, 3, 5, 8, 13, 21, 34])
    );
    assert_eq!(info["fusion"], "channels");

    let id = e
        .open_session(OpenSession {
            instruction: "touch it".into(),
            client: "test".into(),
            ..OpenSession::default()
        })
        .await
        .unwrap()
        .session_id;
    let (s, _, body) = get(
        &app,
        &format!("/api/sessions/{id}/hindsight.png?camera=image"),
        None,
    )
    .await;
    assert_eq!(s, StatusCode::NOT_FOUND, "no hindsight before a request");
    assert_eq!(json(&body)["code"], "not_found");
    for step in 0..10 {
        if let Some(t) = e
            .observe(
                observation(&id, step, &["image", "wrist"], 8),
                ChunkWhen::Due,
            )
            .await
            .unwrap()
        {
            t.wait().await.unwrap();
        }
    }
    let (s, _, body) = get(&app, "/api/sessions", None).await;
    assert_eq!(s, StatusCode::OK);
    let list = json(&body);
    assert_eq!(list["sessions"].as_array().unwrap().len(), 1);
    let (s, _, body) = get(&app, &format!("/api/sessions/{id}"), None).await;
    assert_eq!(s, StatusCode::OK);
    let one = json(&body);
    assert_eq!(one["steps_seen"], 10);
    assert_eq!(one["requests"], 4);
    assert_eq!(
        one["hindsight_cameras"],
        serde_json::json!(["image", "wrist"])
    );
    assert!(one["last_timing"]["total_ms"].as_f64().unwrap() > 0.0);

    let (s, ct, png) = get(
        &app,
        &format!("/api/sessions/{id}/hindsight.png?camera=wrist"),
        None,
    )
    .await;
    assert_eq!((s, ct.as_str()), (StatusCode::OK, "image/png"));
    let img = image::load_from_memory(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (32, 32));
    assert!(
        img.pixels().any(|p| p.0 != [0, 0, 0]),
        "the moving square leaves a trail"
    );
    let (s, _, body) = get(
        &app,
        &format!("/api/sessions/{id}/hindsight.png?camera=thermal"),
        None,
    )
    .await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(json(&body)["error"].as_str().unwrap().contains("thermal"));

    let (s, _, body) = get(&app, "/api/sessions/nope", None).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    assert_eq!(json(&body)["code"], "not_found");
    assert_eq!(
        get(&app, "/no/such/route", None).await.0,
        StatusCode::NOT_FOUND
    );

    let (s, ct, body) = get(&app, "/metrics", None).await;
    assert_eq!(s, StatusCode::OK);
    assert!(ct.starts_with("application/openmetrics-text"));
    let text = String::from_utf8(body).unwrap();
    assert!(
        text.contains("fibvla_stage_duration_seconds_count{stage=\"total\"} 4"),
        "{text}"
    );
    assert!(text.contains("fibvla_chunks_total{aligned=\"true\"} 4"));
    assert!(text.trim_end().ends_with("# EOF"));

    let (s, _, body) = get(&app, "/api/dashboard?window=60", None).await;
    assert_eq!(s, StatusCode::OK);
    let d = json(&body);
    assert_eq!(d["ready"], true);
    assert_eq!(d["sessions"].as_array().unwrap().len(), 1);
    let n = d["series"]["t_ms"].as_array().unwrap().len();
    assert_eq!(
        d["series"]["latency_ms"]["total"]["p99"]
            .as_array()
            .unwrap()
            .len(),
        n
    );
    assert!(d["series"]["latency_ms"]["total"]["p50"]
        .as_array()
        .unwrap()
        .iter()
        .any(|v| !v.is_null()));

    let (s, ct, body) = get(&app, "/", None).await;
    assert_eq!(s, StatusCode::OK);
    assert!(ct.starts_with("text/html"));
    let html = String::from_utf8(body).unwrap();
    assert!(
        html.contains("dashboard.js") && !html.contains("https://"),
        "assets are served locally"
    );
    for asset in ["/dashboard.js", "/dashboard.css"] {
        assert_eq!(get(&app, asset, None).await.0, StatusCode::OK, "{asset}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_keys_guard_everything_but_health() {
    let dir = tiny_checkpoint("none", &["image"]);
    let e = engine(dir.path(), true);
    e.warm_up().await.unwrap();
    let app = router(e, ApiKeys::new(&["k3y".into()]));
    for open in ["/healthz", "/readyz", "/", "/dashboard.js"] {
        assert_eq!(
            get(&app, open, None).await.0,
            StatusCode::OK,
            "{open} stays open"
        );
    }
    for guarded in ["/metrics", "/api/info", "/api/sessions", "/api/dashboard"] {
        let (s, _, body) = get(&app, guarded, None).await;
        assert_eq!(s, StatusCode::UNAUTHORIZED, "{guarded}");
        assert_eq!(json(&body)["code"], "unauthenticated");
        assert_eq!(
            get(&app, guarded, Some("Bearer wrong")).await.0,
            StatusCode::UNAUTHORIZED
        );
        assert_eq!(
            get(&app, guarded, Some("Bearer k3y")).await.0,
            StatusCode::OK,
            "{guarded}"
        );
    }
    assert_eq!(
        get(&app, "/api/info?key=k3y", None).await.0,
        StatusCode::OK,
        "the dashboard's ?key="
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_draining_replica_is_not_ready_refuses_new_sessions_and_serves_open_ones() {
    let dir = tiny_checkpoint("fibvla", &["image", "wrist"]);
    let e = engine(dir.path(), true);
    let app = router(e.clone(), ApiKeys::default());
    e.warm_up().await.unwrap();
    let open = || OpenSession {
        instruction: "touch it".into(),
        client: "test".into(),
        ..OpenSession::default()
    };
    let id = e.open_session(open()).await.unwrap().session_id;

    e.begin_drain();
    let (s, _, body) = get(&app, "/readyz", None).await;
    assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
    assert!(json(&body)["error"].as_str().unwrap().contains("draining"));
    // What HAProxy's `http-check disable-on-404` reads.
    assert_eq!(
        get(&app, "/readyz?draining=404", None).await.0,
        StatusCode::NOT_FOUND
    );
    let (s, _, body) = get(&app, "/readyz?draining=200", None).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    assert!(json(&body)["error"].as_str().unwrap().contains("draining"));

    let refused = e.open_session(open()).await.unwrap_err();
    assert_eq!(refused.code(), crate::engine::ErrorCode::Unavailable);
    assert!(refused.to_string().contains("draining"), "{refused}");
    // The open session is still answered, every step as before.
    let t = e
        .observe(
            observation(&id, 0, &["image", "wrist"], 8),
            ChunkWhen::Always,
        )
        .await
        .unwrap()
        .expect("a forced request");
    assert_eq!(t.wait().await.unwrap().start_step, 0);
    assert_eq!(e.session_count(), 1);
}
