//! Zenoh over real loopback sessions: streamed episodes (chunks exactly at
//! the aligned steps, the same actions as gRPC), the queryables, bad
//! payloads answered on `/error`, API keys as attachments, independent
//! sessions, the shipped Rust `Link` client, and Python `eclipse-zenoh`
//! peers (an independent one and the shipped simulator example).

use fibvla::transport::zenoh::api as zenoh;
use fibvla_client::link::{Link, LinkError};
use fibvla_client::synthetic::{observation, Encoding as ImageEncoding};
use fibvla_client::{ConnectOptions, PolicyClient};
use fibvla_proto::v1 as pb;
use fibvla_tests::{checkpoint, repo_root, run_python, test_config, CkptSpec, TestServer};
use prost::Message;
use std::time::{Duration, Instant};
use zenoh::bytes::Encoding;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

pub(crate) const PREFIX: &str = "fibvla";
pub(crate) const WAIT: Duration = Duration::from_secs(60);
pub(crate) type Sub = Subscriber<FifoChannelHandler<Sample>>;

pub(crate) fn key(session: &str, op: &str) -> String {
    format!("{PREFIX}/{session}/{op}")
}

/// A plain zenoh peer (no router) connected to the server over loopback.
pub(crate) async fn peer(endpoint: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""peer""#.to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("listen/endpoints", "[]".into()),
        ("connect/endpoints", format!(r#"["{endpoint}"]"#)),
    ] {
        c.insert_json5(k, &v).unwrap();
    }
    zenoh::open(c).await.expect("zenoh peer opens")
}

/// One query; the single reply's payload, or its `ErrorReply`. Also
/// checks that exactly one reply came and that it is labelled `expect`.
pub(crate) async fn get(
    z: &zenoh::Session,
    key: &str,
    payload: Option<Vec<u8>>,
    attachment: Option<&str>,
    expect: &str,
) -> Result<Vec<u8>, pb::ErrorReply> {
    let mut g = z.get(key).timeout(WAIT);
    if let Some(p) = payload {
        g = g.payload(p);
    }
    if let Some(a) = attachment {
        g = g.attachment(a.to_string());
    }
    let replies = g.await.expect("get");
    let reply = replies
        .recv_async()
        .await
        .unwrap_or_else(|_| panic!("no reply on {key}"));
    assert!(
        replies.recv_async().await.is_err(),
        "more than one reply on {key}"
    );
    match reply.result() {
        Ok(s) => {
            assert_eq!(
                s.encoding().to_string(),
                format!("application/protobuf;{expect}"),
                "{key}"
            );
            Ok(s.payload().to_bytes().to_vec())
        }
        Err(e) => {
            assert_eq!(
                e.encoding().to_string(),
                "application/protobuf;fibvla.v1.ErrorReply",
                "{key}"
            );
            Err(pb::ErrorReply::decode(&*e.payload().to_bytes()).expect("an ErrorReply"))
        }
    }
}

pub(crate) fn decode<M: Message + Default>(bytes: Vec<u8>) -> M {
    M::decode(bytes.as_slice()).expect("a protobuf reply")
}

pub(crate) async fn info(z: &zenoh::Session) -> pb::PolicyInfo {
    let key = format!("{PREFIX}/info");
    decode(
        get(z, &key, None, None, "fibvla.v1.PolicyInfo")
            .await
            .unwrap(),
    )
}

pub(crate) async fn open(
    z: &zenoh::Session,
    session: &str,
    req: pb::OpenSessionRequest,
) -> Result<pb::OpenSessionResponse, pb::ErrorReply> {
    let bytes = req.encode_to_vec();
    get(
        z,
        &key(session, "open"),
        Some(bytes),
        None,
        "fibvla.v1.OpenSessionResponse",
    )
    .await
    .map(decode)
}

pub(crate) fn seeded(instruction: &str) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        instruction: instruction.into(),
        seed: Some(1),
        ..Default::default()
    }
}

pub(crate) async fn infer(
    z: &zenoh::Session,
    session: &str,
    o: &pb::Observation,
) -> Result<pb::ActionChunk, pb::ErrorReply> {
    get(
        z,
        &key(session, "infer"),
        Some(o.encode_to_vec()),
        None,
        "fibvla.v1.ActionChunk",
    )
    .await
    .map(decode)
}

pub(crate) fn obs(session: &str, step: u64) -> pb::Observation {
    let cameras = ["image".to_string(), "wrist_image".to_string()];
    observation(session, step, &cameras, 8, (64, 48), ImageEncoding::Jpeg)
}

pub(crate) async fn subscribe(z: &zenoh::Session, session: &str, op: &str) -> Sub {
    z.declare_subscriber(key(session, op))
        .await
        .expect("subscriber")
}

/// The next sample on `sub` within `wait`, decoded; None on timeout.
pub(crate) async fn next<M: Message + Default>(sub: &Sub, wait: Duration) -> Option<(M, String)> {
    let s = tokio::time::timeout(wait, sub.recv_async())
        .await
        .ok()?
        .expect("subscriber alive");
    let m = M::decode(&*s.payload().to_bytes()).expect("a protobuf sample");
    Some((m, s.encoding().to_string()))
}

/// Publishes `o` on the session's `/obs` key, reliably (Block).
pub(crate) async fn put(
    z: &zenoh::Session,
    session: &str,
    payload: Vec<u8>,
    encoding: Encoding,
    attachment: Option<&str>,
) {
    let mut p = z
        .put(key(session, "obs"), payload)
        .encoding(encoding)
        .congestion_control(CongestionControl::Block);
    if let Some(a) = attachment {
        p = p.attachment(a.to_string());
    }
    p.await.expect("put");
}

pub(crate) fn protobuf() -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema("fibvla.v1.Observation")
}

fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len(), "chunk counts differ");
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| {
            assert_eq!(x.len(), y.len(), "chunk sizes differ");
            x.iter().zip(y).map(|(p, q)| (p - q).abs())
        })
        .fold(0f32, f32::max)
}

async fn grpc(url: &str) -> PolicyClient {
    PolicyClient::connect(url, ConnectOptions::default())
        .await
        .expect("gRPC connect")
}

/// The reference: the same observations streamed over gRPC to a fresh
/// session opened with the same seed and instruction.
async fn grpc_chunks(url: &str, instruction: &str, steps: u64) -> Vec<Vec<f32>> {
    let mut c = grpc(url).await;
    let s = c.open_session(seeded(instruction)).await.unwrap();
    let (tx, mut rx) = c.stream().await.unwrap();
    let id = s.id.clone();
    let send = tokio::spawn(async move {
        for step in 0..steps {
            tx.send(obs(&id, step)).await.unwrap();
        }
    });
    let mut out = Vec::new();
    while let Some(chunk) = rx.next().await.unwrap() {
        out.push(chunk.actions);
    }
    send.await.unwrap();
    out
}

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
            .put(obs(session, step).encode_to_vec())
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
async fn queryables_info_open_infer_reset_close() {
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    // info: what gRPC GetInfo says.
    let zi = info(&z).await;
    let gi = grpc(&server.grpc_url).await.info().await.unwrap();
    assert_eq!(zi, gi);
    assert_eq!(zi.cameras, ["image", "wrist_image"]);
    assert_eq!(
        (
            zi.state_dim,
            zi.action_dim,
            zi.chunk_length,
            zi.execute_steps
        ),
        (8, 7, 50, 3)
    );
    assert_eq!(zi.offsets, [1, 2, 3, 5, 8, 13, 21, 34]);

    // open: the key names the session; options apply; no second open.
    let s = "q-1";
    let o = open(&z, s, seeded("open the drawer")).await.unwrap();
    assert_eq!(o.session_id, s);
    assert!(server.engine().has_session(s));
    let e = open(&z, s, seeded("again")).await.unwrap_err();
    assert_eq!(e.code, "failed_precondition", "{e:?}");
    assert!(e.message.contains("already open"), "{e:?}");
    let o2 = open(
        &z,
        "q-2",
        pb::OpenSessionRequest {
            execute_steps: Some(2),
            ..seeded("short horizon")
        },
    )
    .await
    .unwrap();
    assert_eq!(o2.info.unwrap().execute_steps, 2);
    let c = infer(&z, "q-2", &obs("q-2", 0)).await.unwrap();
    assert_eq!((c.execute_steps, c.next_step), (2, 2));
    let e = open(
        &z,
        "q-3",
        pb::OpenSessionRequest {
            cameras: vec!["thermal".into()],
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(e.message.contains("thermal"), "{e:?}");
    let e = get(&z, &key("q-3", "open"), Some(vec![0xff; 3]), None, "")
        .await
        .unwrap_err();
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(e.message.contains("OpenSessionRequest"), "{e:?}");
    assert!(!server.engine().has_session("q-3"));

    // infer: on and off the schedule, as over gRPC.
    for (step, aligned, next) in [
        (0u64, true, 3u64),
        (1, false, 3),
        (2, false, 3),
        (7, true, 10),
    ] {
        let c = infer(&z, s, &obs(s, step)).await.unwrap();
        assert_eq!(c.start_step, step);
        assert_eq!((c.aligned, c.next_step), (aligned, next), "step {step}");
        assert_eq!(c.actions.len(), 350);
    }
    // The session's body may leave session_id empty: the key names it.
    let mut anon = obs("", 8);
    anon.session_id.clear();
    assert_eq!(infer(&z, s, &anon).await.unwrap().start_step, 8);

    // reset: the history is gone (step 0 again is accepted) and the same
    // seed gives the same chunk, equal to gRPC's for the same input.
    let reset = get(
        &z,
        &key(s, "reset"),
        None,
        None,
        "fibvla.v1.ResetSessionResponse",
    )
    .await;
    assert_eq!(reset.unwrap(), Vec::<u8>::new());
    let a = infer(&z, s, &obs(s, 0)).await.unwrap();
    get(
        &z,
        &key(s, "reset"),
        None,
        None,
        "fibvla.v1.ResetSessionResponse",
    )
    .await
    .unwrap();
    let b = infer(&z, s, &obs(s, 0)).await.unwrap();
    assert_eq!(a.actions, b.actions);
    let mut g = grpc(&server.grpc_url).await;
    let gs = g.open_session(seeded("open the drawer")).await.unwrap();
    let gc = g.infer(obs(&gs.id, 0)).await.unwrap();
    assert_eq!(a.actions, gc.actions, "Zenoh /infer and gRPC Infer differ");

    // close: then everything about the session is not_found.
    let closed = get(
        &z,
        &key(s, "close"),
        None,
        None,
        "fibvla.v1.CloseSessionResponse",
    )
    .await;
    assert_eq!(closed.unwrap(), Vec::<u8>::new());
    assert!(!server.engine().has_session(s));
    let e = infer(&z, s, &obs(s, 1)).await.unwrap_err();
    assert_eq!(
        (e.code.as_str(), e.session_id.as_str(), e.step),
        ("not_found", s, 1),
        "{e:?}"
    );
    for op in ["close", "reset"] {
        let e = get(&z, &key(s, op), None, None, "").await.unwrap_err();
        assert_eq!(e.code, "not_found", "{op}: {e:?}");
    }

    // infer on a session never opened: not_found, and it stays unopened.
    let e = infer(&z, "ghost", &obs("ghost", 0)).await.unwrap_err();
    assert_eq!(e.code, "not_found", "{e:?}");
    assert!(e.message.contains("no open session \"ghost\""), "{e:?}");
    assert_eq!(e.session_id, "ghost");
    assert!(!server.engine().has_session("ghost"));

    // Keys that do not name one valid session are refused, not fanned out.
    let e = get(
        &z,
        &format!("{PREFIX}/*/infer"),
        Some(obs("x", 0).encode_to_vec()),
        None,
        "",
    )
    .await
    .unwrap_err();
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(
        e.message.contains("fibvla/*/infer") && e.message.contains("wildcards"),
        "{e:?}"
    );
    let e = get(&z, &key("a+b", "open"), None, None, "")
        .await
        .unwrap_err();
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(e.message.contains("session name"), "{e:?}");
    // A body naming another session than its key.
    let e = infer(&z, "q-2", &obs("q-other", 1)).await.unwrap_err();
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(e.message.contains("session_id"), "{e:?}");
    z.close().await.unwrap();
    server.stop().await;
}

/// One bad observation streamed on `/obs`: the code, what the message
/// names, and the step the `ErrorReply` carries.
pub(crate) struct Bad {
    pub(crate) name: &'static str,
    pub(crate) code: &'static str,
    pub(crate) mentions: &'static str,
    pub(crate) step: u64,
    pub(crate) payload: Vec<u8>,
    pub(crate) encoding: Encoding,
}

pub(crate) fn bad_inputs(s: &str, step: u64) -> Vec<Bad> {
    let mut nan = obs(s, step);
    nan.state[2] = f32::NAN;
    let mut missing = obs(s, step);
    missing.images.pop();
    let mut truncated = obs(s, step);
    if let Some(pb::image::Data::Jpeg(b)) = &truncated.images[0].data {
        let cut = b.slice(..b.len() / 2);
        truncated.images[0].data = Some(pb::image::Data::Jpeg(cut));
    }
    let bad = |name, code, mentions, step, m: pb::Observation| Bad {
        name,
        code,
        mentions,
        step,
        payload: m.encode_to_vec(),
        encoding: protobuf(),
    };
    vec![
        Bad {
            name: "not protobuf",
            code: "invalid_argument",
            mentions: "not a protobuf fibvla.v1.Observation",
            step: 0,
            payload: vec![0xff, 0xff, 0xff, 0x01],
            encoding: Encoding::ZENOH_BYTES,
        },
        Bad {
            name: "json encoding",
            code: "invalid_argument",
            mentions: "application/json",
            step: 0,
            payload: b"{\"step\": 1}".to_vec(),
            encoding: Encoding::APPLICATION_JSON,
        },
        bad("nan state", "invalid_argument", "state[2]", step, nan),
        bad(
            "missing camera",
            "invalid_argument",
            "missing",
            step,
            missing,
        ),
        bad(
            "truncated jpeg",
            "invalid_argument",
            "images[0]",
            step,
            truncated,
        ),
        bad(
            "other session",
            "invalid_argument",
            "session_id",
            step,
            obs("someone-else", step),
        ),
        bad(
            "repeated step",
            "failed_precondition",
            "repeats",
            step - 1,
            obs(s, step - 1),
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_payloads_get_an_error_reply_and_the_session_goes_on() {
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    let s = "bad-1";
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    open(&z, s, seeded("robust")).await.unwrap();
    let mut chunks = Vec::new();
    for step in 0..10u64 {
        put(&z, s, obs(s, step).encode_to_vec(), protobuf(), None).await;
        if step % 3 == 0 {
            let (c, _) = next::<pb::ActionChunk>(&actions, WAIT)
                .await
                .unwrap_or_else(|| panic!("no chunk for step {step}"));
            assert_eq!(c.start_step, step);
            chunks.push(c.actions);
        }
        if step == 0 {
            continue;
        }
        // Between good steps, every kind of bad one: each answered on
        // /error with its code, a message naming the problem, its step.
        let b = &bad_inputs(s, step + 1)[(step as usize - 1) % 7];
        put(&z, s, b.payload.clone(), b.encoding.clone(), None).await;
        let (e, enc) = next::<pb::ErrorReply>(&errors, WAIT)
            .await
            .unwrap_or_else(|| panic!("{}: no ErrorReply", b.name));
        assert_eq!(enc, "application/protobuf;fibvla.v1.ErrorReply");
        assert_eq!(e.code, b.code, "{}: {e:?}", b.name);
        assert!(
            e.message.contains(b.mentions),
            "{}: {e:?} does not mention {:?}",
            b.name,
            b.mentions
        );
        assert_eq!(
            (e.session_id.as_str(), e.step),
            (s, b.step),
            "{}: {e:?}",
            b.name
        );
    }
    assert_eq!(chunks.len(), 4);
    assert!(
        next::<pb::ActionChunk>(&actions, Duration::from_millis(300))
            .await
            .is_none()
    );
    // The bad observations left no trace: a clean run gives the same actions.
    let clean = grpc_chunks(&server.grpc_url, "robust", 10).await;
    let d = max_diff(&chunks, &clean);
    assert!(
        d < 1e-4,
        "chunks after bad inputs differ from a clean run by {d}"
    );

    // A key that names no valid session: the error goes to that key's /error.
    let odd = "a+b";
    let odd_errors = subscribe(&z, odd, "error").await;
    info(&z).await; // the subscription has reached the server
    put(&z, odd, obs(odd, 0).encode_to_vec(), protobuf(), None).await;
    let (e, _) = next::<pb::ErrorReply>(&odd_errors, WAIT)
        .await
        .expect("an error for a+b");
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(
        e.message.contains("fibvla/a+b/obs") && e.message.contains("session name"),
        "{e:?}"
    );
    assert!(!server.engine().has_session(odd));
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
    let mut first = obs(s, 0);
    first.prompt = Some("pick up the cup".into());
    let mut t = Vec::new();
    put(&z, s, first.encode_to_vec(), protobuf(), None).await;
    for step in 1..7 {
        put(&z, s, obs(s, step).encode_to_vec(), protobuf(), None).await;
    }
    for _ in 0..3 {
        let (c, _) = next::<pb::ActionChunk>(&actions, WAIT)
            .await
            .expect("a chunk");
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
        publisher.put(obs(s, step).encode_to_vec()).await.unwrap();
    }
    let reset = get(
        &z,
        &key(s, "reset"),
        None,
        None,
        "fibvla.v1.ResetSessionResponse",
    )
    .await;
    reset.unwrap();
    assert_eq!(drain(&actions), (0..30).step_by(3).collect::<Vec<u64>>());
    // The next episode starts at step 0 again, then a close right away.
    for step in 0..20 {
        publisher.put(obs(s, step).encode_to_vec()).await.unwrap();
    }
    let closed = get(
        &z,
        &key(s, "close"),
        None,
        None,
        "fibvla.v1.CloseSessionResponse",
    )
    .await;
    closed.unwrap();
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
async fn api_key_is_enforced_through_the_attachment() {
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    config.auth.api_keys = vec!["s3cret-key".into()];
    // Also: a port picked by the server (tcp/IP:0), reported back.
    config.zenoh.listen = vec!["tcp/127.0.0.1:0".into()];
    let server = TestServer::start(config).await;
    let port = server.zenoh_endpoint.rsplit(':').next().unwrap();
    assert_ne!(port.parse::<u16>().unwrap(), 0, "{}", server.zenoh_endpoint);
    let z = peer(&server.zenoh_endpoint).await;
    let info_key = format!("{PREFIX}/info");
    let e = get(&z, &info_key, None, None, "").await.unwrap_err();
    assert_eq!(e.code, "unauthenticated", "{e:?}");
    assert!(
        e.message.contains("missing API key") && e.message.contains("attachment"),
        "{e:?}"
    );
    let e = get(&z, &info_key, None, Some("Bearer wrong"), "")
        .await
        .unwrap_err();
    assert_eq!(e.code, "unauthenticated", "{e:?}");
    assert!(e.message.contains("invalid API key"), "{e:?}");
    for good in ["Bearer s3cret-key", "s3cret-key"] {
        get(&z, &info_key, None, Some(good), "fibvla.v1.PolicyInfo")
            .await
            .unwrap();
    }
    // Queries without the key open nothing.
    let s = "auth-1";
    let req = seeded("locked").encode_to_vec();
    let e = get(&z, &key(s, "open"), Some(req.clone()), None, "")
        .await
        .unwrap_err();
    assert_eq!(
        (e.code.as_str(), e.session_id.as_str()),
        ("unauthenticated", s),
        "{e:?}"
    );
    let e = get(
        &z,
        &key(s, "infer"),
        Some(obs(s, 0).encode_to_vec()),
        Some("Bearer nope"),
        "",
    )
    .await
    .unwrap_err();
    assert_eq!(e.code, "unauthenticated", "{e:?}");
    assert!(!server.engine().has_session(s));
    // Observations without the key: an error, no implicit open, no chunk.
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    get(
        &z,
        &info_key,
        None,
        Some("s3cret-key"),
        "fibvla.v1.PolicyInfo",
    )
    .await
    .unwrap();
    put(&z, s, obs(s, 0).encode_to_vec(), protobuf(), None).await;
    let (e, _) = next::<pb::ErrorReply>(&errors, WAIT)
        .await
        .expect("an unauthenticated error");
    assert_eq!(e.code, "unauthenticated", "{e:?}");
    put(
        &z,
        s,
        obs(s, 0).encode_to_vec(),
        protobuf(),
        Some("Bearer wrong"),
    )
    .await;
    let (e, _) = next::<pb::ErrorReply>(&errors, WAIT)
        .await
        .expect("an invalid-key error");
    assert!(e.message.contains("invalid API key"), "{e:?}");
    assert!(
        next::<pb::ActionChunk>(&actions, Duration::from_millis(500))
            .await
            .is_none()
    );
    assert!(!server.engine().has_session(s));
    // With the key: opened, streamed, answered.
    put(
        &z,
        s,
        obs(s, 0).encode_to_vec(),
        protobuf(),
        Some("Bearer s3cret-key"),
    )
    .await;
    let (c, _) = next::<pb::ActionChunk>(&actions, WAIT)
        .await
        .expect("a chunk with the key");
    assert_eq!(c.start_step, 0);
    let chunk = get(
        &z,
        &key(s, "infer"),
        Some(obs(s, 1).encode_to_vec()),
        Some("Bearer s3cret-key"),
        "fibvla.v1.ActionChunk",
    )
    .await;
    assert_eq!(decode::<pb::ActionChunk>(chunk.unwrap()).start_step, 1);
    // The shipped client: refused without the key, works with it.
    let refused = Link::zenoh(&server.zenoh_endpoint, PREFIX, None, seeded("x")).await;
    match refused {
        Err(LinkError::Server { code, .. }) => assert_eq!(code, "unauthenticated"),
        Err(e) => panic!("expected an unauthenticated error, got {e}"),
        Ok(_) => panic!("opened a session without the API key"),
    }
    let (mut link, info) = Link::zenoh(
        &server.zenoh_endpoint,
        PREFIX,
        Some("s3cret-key".into()),
        seeded("x"),
    )
    .await
    .unwrap();
    assert_eq!(info.execute_steps, 3);
    link.send(obs("", 0)).await.unwrap();
    assert_eq!(link.next_chunk(WAIT).await.unwrap().start_step, 0);
    link.close().await;
    let metrics = server.engine().metrics().render();
    let line = metrics
        .lines()
        .find(|l| {
            l.starts_with("fibvla_requests_total{transport=\"zenoh\",code=\"unauthenticated\"}")
        })
        .unwrap_or_else(|| panic!("no unauthenticated count:\n{metrics}"));
    let n: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
    assert!(n >= 7.0, "{line}");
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
                put(&zb, "ind-b", bad.encode_to_vec(), protobuf(), None).await;
            }
            put(&zb, "ind-b", o.encode_to_vec(), protobuf(), None).await;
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
            p.put(obs(s, step).encode_to_vec()).await.unwrap();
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
        link.send(obs("", step)).await.unwrap();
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
    let mut bad = obs("", 60);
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
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_eclipse_zenoh_peer_streams_an_episode() {
    let server = TestServer::tiny("fibvla").await;
    let script = repo_root().join("tests/python/zenoh_peer.py");
    let endpoint = server.zenoh_endpoint.clone();
    let out = tokio::task::spawn_blocking(move || {
        run_python(
            &script,
            &["--server", &endpoint, "--steps", "30", "--session", "py-1"],
            Duration::from_secs(180),
        )
    })
    .await
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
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
    let mut c = grpc(&server.grpc_url).await;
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
    let script = repo_root().join("client/python/zenoh_sim.py");
    let endpoint = server.zenoh_endpoint.clone();
    let out = tokio::task::spawn_blocking(move || {
        run_python(
            &script,
            &[
                "--server",
                &endpoint,
                "--steps",
                "20",
                "--session",
                "sim-py",
            ],
            Duration::from_secs(180),
        )
    })
    .await
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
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
