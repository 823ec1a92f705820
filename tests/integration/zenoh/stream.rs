//! Streamed episodes on `/obs`: chunks at the aligned steps equal to
//! gRPC's, the implicit open, reset and close ordered after the
//! observations before them, independent sessions, bursts.

use super::{
    close, grpc_chunks, info, key, next, open, peer, protobuf, put_obs, reset, seeded, subscribe,
    Sub, WAIT,
};
use fibvla::transport::zenoh::api as zenoh;
use fibvla_client::synthetic::{observation, Encoding as ImageEncoding};
use fibvla_proto::v1 as pb;
use fibvla_tests::numeric::max_diff;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::TestServer;
use prost::Message;
use std::time::Duration;
use zenoh::qos::CongestionControl;

/// Streams `steps` observations for `session` as fast as the link takes
/// them and collects `expect` chunks (then waits briefly for strays).
async fn stream(
    z: &zenoh::Session,
    session: &str,
    steps: u64,
    expect: usize,
    actions: &Sub,
    errors: &Sub,
) -> Vec<pb::ActionChunk> {
    let publisher = z
        .declare_publisher(key(session, "obs"))
        .encoding(protobuf())
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    for step in 0..steps {
        publisher
            .put(tiny_obs(session, step).encode_to_vec())
            .await
            .unwrap();
    }
    let mut chunks = Vec::new();
    while chunks.len() < expect {
        match next::<pb::ActionChunk>(actions, WAIT).await {
            Some((c, enc)) => {
                assert_eq!(enc, "application/protobuf;fibvla.v1.ActionChunk");
                chunks.push(c);
            }
            None => panic!(
                "{session}: {} of {expect} chunks within {WAIT:?}",
                chunks.len()
            ),
        }
    }
    if let Some((c, _)) = next::<pb::ActionChunk>(actions, Duration::from_millis(500)).await {
        panic!("{session}: an unexpected chunk at step {}", c.start_step);
    }
    if let Ok(Some(e)) = errors.try_recv() {
        let e = pb::ErrorReply::decode(&*e.payload().to_bytes()).unwrap();
        panic!("{session}: unexpected error {e:?}");
    }
    chunks
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streamed_observations_get_chunks_at_aligned_steps_equal_to_grpc() {
    let server = TestServer::tiny("fibvla").await;
    assert!(
        server.zenoh_endpoint.starts_with("tcp/127.0.0.1:"),
        "{}",
        server.zenoh_endpoint
    );
    let z = peer(&server.zenoh_endpoint).await;
    let s = "stream-1";
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    let info = info(&z).await;
    let opened = open(&z, s, seeded("stack the blocks")).await.unwrap();
    assert_eq!(opened.session_id, s);
    let l = opened.info.as_ref().unwrap().execute_steps as u64;
    assert_eq!(l, info.execute_steps as u64);
    assert_eq!(l, 3);
    let expected: Vec<u64> = (0..100).step_by(l as usize).collect();
    let chunks = stream(&z, s, 100, expected.len(), &actions, &errors).await;
    let starts: Vec<u64> = chunks.iter().map(|c| c.start_step).collect();
    assert_eq!(starts, expected);
    for c in &chunks {
        assert_eq!(c.session_id, s);
        assert_eq!(
            (c.horizon, c.action_dim, c.execute_steps as u64),
            (50, 7, l)
        );
        assert_eq!(c.actions.len(), 350);
        assert!(c.aligned);
        assert_eq!(c.next_step, c.start_step + l);
        assert!(c.actions.iter().all(|v| v.is_finite()));
        assert!(c.timing.as_ref().unwrap().total_ms > 0.0);
    }
    // The same observations and seed over gRPC give the same actions.
    let zenoh_actions: Vec<Vec<f32>> = chunks.into_iter().map(|c| c.actions).collect();
    let reference = grpc_chunks(&server.grpc_url, "stack the blocks", 100).await;
    let d = max_diff(&zenoh_actions, &reference);
    assert!(d < 1e-4, "Zenoh and gRPC chunks differ by {d}");
    let metrics = server.engine().metrics().render();
    assert!(
        metrics.contains("fibvla_requests_total{transport=\"zenoh\",code=\"ok\"}"),
        "zenoh requests are not counted:\n{metrics}"
    );
    z.close().await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn implicit_open_on_first_observation() {
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    let s = "implicit-1";
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    info(&z).await; // the subscriptions have reached the server
    assert!(!server.engine().has_session(s));
    let mut first = tiny_obs(s, 0);
    first.prompt = Some("pick up the cup".into());
    let mut t = Vec::new();
    put_obs(&z, s, &first, None).await;
    for step in 1..7 {
        put_obs(&z, s, &tiny_obs(s, step), None).await;
    }
    // An implicitly opened session is a robot's (newest wins): a due step
    // may be superseded, and the chunk that replaced it says so.
    while t.last() != Some(&6) {
        let (c, _) = next::<pb::ActionChunk>(&actions, WAIT)
            .await
            .expect("a chunk");
        t.extend(c.superseded_steps.iter().copied());
        t.push(c.start_step);
    }
    assert_eq!(t, [0, 3, 6]);
    assert!(errors.try_recv().unwrap().is_none());
    let summary = server
        .engine()
        .session_summary(s)
        .await
        .expect("opened implicitly");
    assert_eq!(summary.execute_steps, 3);
    z.close().await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reset_and_close_come_after_the_observations_sent_before_them() {
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    let s = "order-1";
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    open(&z, s, seeded("ordered")).await.unwrap();
    let publisher = z
        .declare_publisher(key(s, "obs"))
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    let drain = |sub: &Sub| {
        let mut starts = Vec::new();
        while let Ok(Some(sample)) = sub.try_recv() {
            starts.push(
                pb::ActionChunk::decode(&*sample.payload().to_bytes())
                    .unwrap()
                    .start_step,
            );
        }
        starts
    };
    // A whole episode, then at once a reset: the reset waits for every
    // observation before it, and its reply comes after their chunks.
    for step in 0..30 {
        publisher
            .put(tiny_obs(s, step).encode_to_vec())
            .await
            .unwrap();
    }
    reset(&z, s).await.unwrap();
    assert_eq!(drain(&actions), (0..30).step_by(3).collect::<Vec<u64>>());
    // The next episode starts at step 0 again, then a close right away.
    for step in 0..20 {
        publisher
            .put(tiny_obs(s, step).encode_to_vec())
            .await
            .unwrap();
    }
    close(&z, s).await.unwrap();
    assert_eq!(drain(&actions), (0..20).step_by(3).collect::<Vec<u64>>());
    // Nothing sent before the close reopened the session afterwards.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(!server.engine().has_session(s));
    if let Ok(Some(e)) = errors.try_recv() {
        let e = pb::ErrorReply::decode(&*e.payload().to_bytes()).unwrap();
        panic!("an observation was refused: {e:?}");
    }
    z.close().await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_sessions_stay_independent() {
    let server = TestServer::tiny("fibvla").await;
    // Reference: session A alone.
    let za = peer(&server.zenoh_endpoint).await;
    let (r_actions, r_errors) = (
        subscribe(&za, "ind-ref", "actions").await,
        subscribe(&za, "ind-ref", "error").await,
    );
    open(&za, "ind-ref", seeded("task a")).await.unwrap();
    let alone = stream(&za, "ind-ref", 30, 10, &r_actions, &r_errors).await;
    // The same episode for A while B, another peer, streams other
    // observations (and a bad one) alongside.
    let a_actions = subscribe(&za, "ind-a", "actions").await;
    let a_errors = subscribe(&za, "ind-a", "error").await;
    open(&za, "ind-a", seeded("task a")).await.unwrap();
    let zb = peer(&server.zenoh_endpoint).await;
    let b_actions = subscribe(&zb, "ind-b", "actions").await;
    let b_errors = subscribe(&zb, "ind-b", "error").await;
    open(&zb, "ind-b", seeded("task b")).await.unwrap();
    let other = tokio::spawn(async move {
        for step in 0..60 {
            let mut o = observation(
                "ind-b",
                step,
                &["image".into(), "wrist_image".into()],
                8,
                (80, 60),
                ImageEncoding::Png,
            );
            o.state = vec![5.0; 8];
            if step == 31 {
                let mut bad = o.clone();
                bad.state[0] = f32::NAN;
                put_obs(&zb, "ind-b", &bad, None).await;
            }
            put_obs(&zb, "ind-b", &o, None).await;
        }
        let mut starts = Vec::new();
        while starts.len() < 20 {
            let (c, _) = next::<pb::ActionChunk>(&b_actions, WAIT)
                .await
                .unwrap_or_else(|| panic!("B got chunks {starts:?}, then none within {WAIT:?}"));
            assert_eq!(c.session_id, "ind-b");
            starts.push(c.start_step);
        }
        let (e, _) = next::<pb::ErrorReply>(&b_errors, WAIT)
            .await
            .expect("B's error");
        (starts, e, zb)
    });
    let together = stream(&za, "ind-a", 30, 10, &a_actions, &a_errors).await;
    let (b_starts, b_error, zb) = other.await.unwrap();
    assert_eq!(b_starts, (0..60).step_by(3).collect::<Vec<u64>>());
    assert_eq!(
        (b_error.code.as_str(), b_error.step),
        ("invalid_argument", 31),
        "{b_error:?}"
    );
    assert!(together.iter().all(|c| c.session_id == "ind-a"));
    let d = max_diff(
        &alone.into_iter().map(|c| c.actions).collect::<Vec<_>>(),
        &together.into_iter().map(|c| c.actions).collect::<Vec<_>>(),
    );
    assert!(
        d < 1e-4,
        "session A's chunks changed by {d} while B streamed"
    );
    za.close().await.unwrap();
    zb.close().await.unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bursts_of_chunks_are_never_dropped() {
    // Eight sessions on one peer replay 21 steps each at once: chunks leave
    // the server in bursts (batches of up to engine.max_batch = 8, one
    // chunk per session) over one link, and every one must arrive. (56
    // requests in all stay within the engine's queue_capacity of 64, so
    // none is refused as overloaded.)
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    let names: Vec<String> = (0..8).map(|i| format!("burst-{i}")).collect();
    let mut subs = Vec::new();
    for s in &names {
        subs.push((
            subscribe(&z, s, "actions").await,
            subscribe(&z, s, "error").await,
        ));
        open(&z, s, seeded("burst")).await.unwrap();
    }
    let mut publishers = Vec::new();
    for s in &names {
        let p = z
            .declare_publisher(key(s, "obs"))
            .congestion_control(CongestionControl::Block);
        publishers.push(p.await.unwrap());
    }
    for step in 0..21 {
        for (s, p) in names.iter().zip(&publishers) {
            p.put(tiny_obs(s, step).encode_to_vec()).await.unwrap();
        }
    }
    for (s, (actions, errors)) in names.iter().zip(&subs) {
        let mut starts = Vec::new();
        while starts.len() < 7 {
            match next::<pb::ActionChunk>(actions, WAIT).await {
                Some((c, _)) => starts.push(c.start_step),
                None => {
                    let e = errors
                        .try_recv()
                        .unwrap()
                        .map(|e| pb::ErrorReply::decode(&*e.payload().to_bytes()));
                    panic!("{s}: chunks {starts:?}, then none within {WAIT:?} (error: {e:?})")
                }
            }
        }
        assert_eq!(starts, (0..21).step_by(3).collect::<Vec<u64>>(), "{s}");
        assert!(errors.try_recv().unwrap().is_none(), "{s}: an error");
    }
    z.close().await.unwrap();
    server.stop().await;
}

/// A Zenoh session opened implicitly by its first observation is a robot's:
/// replayed at once to a model held to 40 ms, its due requests that wait
/// are replaced by newer ones, and every due step is either answered or
/// listed by the chunk that replaced it, the last one always answered, with
/// no error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_faster_than_the_model_gets_the_newest_chunks_and_no_error() {
    let mut config = fibvla_tests::test_config(&fibvla_tests::checkpoint(
        &fibvla_tests::CkptSpec::tiny("fibvla"),
    ));
    config.engine.inject_latency_ms = 40.0;
    let server = TestServer::start(config).await;
    let z = peer(&server.zenoh_endpoint).await;
    let s = "newest-wins";
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    let publisher = z
        .declare_publisher(key(s, "obs"))
        .encoding(protobuf())
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    for step in 0..60 {
        publisher
            .put(tiny_obs(s, step).encode_to_vec())
            .await
            .unwrap();
    }
    let mut accounted = Vec::new();
    let mut answered = 0;
    while accounted.last() != Some(&57) {
        let Some((c, _)) = next::<pb::ActionChunk>(&actions, WAIT).await else {
            panic!("{s}: steps {accounted:?}, then no chunk within {WAIT:?}");
        };
        accounted.extend(c.superseded_steps.iter().copied());
        accounted.push(c.start_step);
        answered += 1;
    }
    assert_eq!(accounted, (0..60).step_by(3).collect::<Vec<u64>>());
    assert!(
        answered < accounted.len(),
        "the replay never outran the model"
    );
    assert!(errors.try_recv().unwrap().is_none(), "an error");
    z.close().await.unwrap();
    server.stop().await;
}
