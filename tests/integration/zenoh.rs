//! Zenoh over real loopback sessions: streamed episodes (chunks exactly at
//! the aligned steps, the same actions as gRPC), the queryables, bad
//! payloads answered on `/error`, API keys as attachments, independent
//! sessions, the shipped Rust `Link` client, and Python `eclipse-zenoh`
//! peers (an independent one and the shipped simulator example). This
//! module holds the plain peer the tests drive the server with.

mod auth;
pub(crate) mod bad_input;
mod link;
mod python;
mod queries;
mod stream;

use crate::grpc as g;
use fibvla::transport::zenoh::api as zenoh;
use fibvla_proto::v1 as pb;
use prost::Message;
use std::time::Duration;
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

/// `/reset` of a session: its empty reply, or its `ErrorReply`.
pub(crate) async fn reset(z: &zenoh::Session, session: &str) -> Result<Vec<u8>, pb::ErrorReply> {
    get(
        z,
        &key(session, "reset"),
        None,
        None,
        "fibvla.v1.ResetSessionResponse",
    )
    .await
}

/// `/close` of a session: its empty reply, or its `ErrorReply`.
pub(crate) async fn close(z: &zenoh::Session, session: &str) -> Result<Vec<u8>, pb::ErrorReply> {
    get(
        z,
        &key(session, "close"),
        None,
        None,
        "fibvla.v1.CloseSessionResponse",
    )
    .await
}

/// A seeded session that answers every due step (the tests replay
/// episodes at once and compare every chunk).
pub(crate) fn seeded(instruction: &str) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        instruction: instruction.into(),
        seed: Some(1),
        every_chunk: Some(true),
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

/// `o` on the session's `/obs` key, as protobuf.
pub(crate) async fn put_obs(
    z: &zenoh::Session,
    session: &str,
    o: &pb::Observation,
    attachment: Option<&str>,
) {
    put(z, session, o.encode_to_vec(), protobuf(), attachment).await;
}

pub(crate) fn protobuf() -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema("fibvla.v1.Observation")
}

/// The reference: the same observations streamed over gRPC to a fresh
/// session opened with the same seed and instruction.
async fn grpc_chunks(url: &str, instruction: &str, steps: u64) -> Vec<Vec<f32>> {
    let mut c = g::client(url).await;
    let s = g::open(&mut c, instruction).await;
    g::stream_all(&mut c, &s, steps).await
}
