//! gRPC's cases: every bad observation on a session that must stay
//! intact, oversize messages, raw bytes prost would never encode, and
//! session calls that must be refused.

use super::{with_non_utf8_prompt, Matrix};
use crate::grpc as g;
use fibvla_proto::v1 as pb;
use fibvla_tests::observation::obs_for;
use prost::bytes::BufMut;
use prost::Message;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::transport::Channel;
use tonic::{Code, Status};

/// `code` and a message naming `mentions`.
fn expect_status(got: Option<Code>, msg: &str, code: Code, mentions: &str) -> Result<(), String> {
    if got != Some(code) {
        return Err(format!("code {got:?}, expected {code:?}: {msg}"));
    }
    if !msg.contains(mentions) {
        return Err(format!("message {msg:?} does not mention {mentions:?}"));
    }
    Ok(())
}

/// The outcome of a call that must fail with `code`.
fn refused<T>(
    r: Result<T, fibvla_client::ClientError>,
    code: Code,
    mentions: &str,
) -> Result<(), String> {
    match r {
        Ok(_) => Err("accepted".into()),
        Err(e) => expect_status(e.code(), &e.to_string(), code, mentions),
    }
}

fn refused_status<T>(r: Result<T, Status>, code: Code, mentions: &str) -> Result<(), String> {
    match r {
        Ok(_) => Err("accepted".into()),
        Err(s) => expect_status(Some(s.code()), s.message(), code, mentions),
    }
}

/// Bytes as they are on the request side, protobuf on the reply side: how
/// a client sends what prost would never encode (invalid UTF-8, garbage).
#[derive(Clone, Copy, Default)]
struct RawCodec;

struct RawEncoder;

struct ChunkDecoder;

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for ChunkDecoder {
    type Item = pb::ActionChunk;
    type Error = Status;
    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<pb::ActionChunk>, Status> {
        pb::ActionChunk::decode(src)
            .map(Some)
            .map_err(|e| Status::internal(e.to_string()))
    }
}

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = pb::ActionChunk;
    type Encoder = RawEncoder;
    type Decoder = ChunkDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> ChunkDecoder {
        ChunkDecoder
    }
}

/// A generic client, ready, for calls made with `RawCodec`.
async fn raw_client(url: &str) -> Result<tonic::client::Grpc<Channel>, Status> {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .map_err(|e| Status::internal(e.to_string()))?
        .connect()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    Ok(grpc)
}

/// Raw bytes as one unary `Infer` request.
async fn raw_infer(url: &str, bytes: Vec<u8>) -> Result<pb::ActionChunk, Status> {
    let mut grpc = raw_client(url).await?;
    let path = PathAndQuery::from_static("/fibvla.v1.Policy/Infer");
    grpc.unary(tonic::Request::new(bytes), path, RawCodec)
        .await
        .map(|r| r.into_inner())
}

/// Raw bytes as the only message of a `Stream`: the stream's status.
async fn raw_stream(url: &str, bytes: Vec<u8>) -> Result<Option<pb::ActionChunk>, Status> {
    let mut grpc = raw_client(url).await?;
    let path = PathAndQuery::from_static("/fibvla.v1.Policy/Stream");
    let req = tonic::Request::new(futures::stream::iter([bytes]));
    let mut s = grpc.streaming(req, path, RawCodec).await?.into_inner();
    s.message().await
}

pub(super) async fn cases(url: &str, m: &mut Matrix) -> Vec<String> {
    const T: &str = "gRPC";
    let mut c = g::client(url).await;
    let victim = g::open(&mut c, "victim").await;
    let mut step = 0u64;
    c.infer(obs_for(&victim, step))
        .await
        .expect("victim's first step");
    let extra: Vec<g::Bad> = vec![
        g::Bad {
            name: "wrong channel count (raw RGBA bytes)",
            code: Code::InvalidArgument,
            mentions: "raw_rgb",
            make: |s, t| {
                let mut o = obs_for(s, t);
                let i = &mut o.images[0];
                (i.width, i.height) = (4, 4);
                i.data = Some(pb::image::Data::RawRgb(vec![7u8; 4 * 4 * 4].into()));
                o
            },
        },
        g::Bad {
            name: "step older than the last",
            code: Code::FailedPrecondition,
            mentions: "older than the last observed step",
            make: |s, t| obs_for(s, t - 2),
        },
        g::Bad {
            name: "empty session id",
            code: Code::NotFound,
            mentions: "session_id",
            make: |s, t| {
                let mut o = obs_for(s, t);
                o.session_id.clear();
                o
            },
        },
    ];
    for bad in g::bad_inputs().into_iter().chain(extra) {
        step += 1;
        let r = refused(
            c.infer((bad.make)(&victim, step)).await,
            bad.code,
            bad.mentions,
        );
        // The session is intact: the same step, well formed, works.
        let after = c
            .infer(obs_for(&victim, step))
            .await
            .map(drop)
            .map_err(|e| format!("the next good step failed: {e}"));
        m.check(T, bad.name, r.and(after));
    }
    // Past grpc.max_message_bytes (16 MiB): RESOURCE_EXHAUSTED naming the
    // limit; past twice the limit tonic refuses a unary call before the
    // handler sees it (OUT_OF_RANGE), a stream is mapped as below it.
    let big = |h: u32| {
        let mut o = obs_for(&victim, step + 1);
        o.images[0].data = Some(pb::image::Data::RawRgb(
            vec![0u8; 4096 * h as usize * 3].into(),
        ));
        (o.images[0].width, o.images[0].height) = (4096, h);
        o
    };
    m.check(
        T,
        "oversize message (18 MiB)",
        refused(
            c.infer(big(1500)).await,
            Code::ResourceExhausted,
            "max_message_bytes",
        ),
    );
    m.check(
        T,
        "oversize message (48 MiB)",
        refused(
            c.infer(big(4096)).await,
            Code::OutOfRange,
            "message length too large",
        ),
    );
    let r = async {
        let (tx, mut rx) = c.stream().await.map_err(|e| e.to_string())?;
        tx.send(big(4096)).await.map_err(|e| e.to_string())?;
        refused(
            rx.next().await,
            Code::ResourceExhausted,
            "grpc.max_message_bytes",
        )
    }
    .await;
    m.check(T, "oversize message (48 MiB) in a stream", r);
    // What prost would never encode: raw request bytes.
    let good = obs_for(&victim, step + 1);
    let bytes = good.encode_to_vec();
    for (name, payload, mentions) in [
        ("invalid UTF-8 prompt", with_non_utf8_prompt(&good), "UTF-8"),
        (
            "malformed protobuf (wire type 7)",
            vec![0x0f, 0x01, 0x02],
            "malformed Observation",
        ),
        (
            "truncated protobuf",
            bytes[..bytes.len() / 2].to_vec(),
            "malformed Observation",
        ),
    ] {
        m.check(
            T,
            name,
            refused_status(
                raw_infer(url, payload).await,
                Code::InvalidArgument,
                mentions,
            ),
        );
    }
    m.check(
        T,
        "empty message",
        refused_status(
            raw_infer(url, Vec::new()).await,
            Code::NotFound,
            "session_id",
        ),
    );
    m.check(
        T,
        "invalid UTF-8 prompt in a stream",
        refused_status(
            raw_stream(url, with_non_utf8_prompt(&good)).await,
            Code::InvalidArgument,
            "UTF-8",
        ),
    );
    // A bad observation ends a stream with its status.
    let r = async {
        let (tx, mut rx) = c.stream().await.map_err(|e| e.to_string())?;
        let mut o = obs_for(&victim, step + 1);
        o.state[0] = f32::NAN;
        tx.send(o).await.map_err(|e| e.to_string())?;
        refused(rx.next().await, Code::InvalidArgument, "state[0]")
    }
    .await;
    m.check(T, "NaN state in a stream", r);
    // Session lifecycle calls.
    let bad_open = |o: pb::OpenSessionRequest| {
        let url = url.to_string();
        async move { g::client(&url).await.open_session(o).await }
    };
    m.check(
        T,
        "open with an unknown camera",
        refused(
            bad_open(pb::OpenSessionRequest {
                cameras: vec!["nope".into()],
                ..Default::default()
            })
            .await,
            Code::InvalidArgument,
            "nope",
        ),
    );
    m.check(
        T,
        "open with execute_steps = 0",
        refused(
            bad_open(pb::OpenSessionRequest {
                execute_steps: Some(0),
                ..Default::default()
            })
            .await,
            Code::InvalidArgument,
            "execute_steps",
        ),
    );
    m.check(
        T,
        "reset an unknown session",
        refused(
            c.reset("does-not-exist").await,
            Code::NotFound,
            "no open session",
        ),
    );
    m.check(
        T,
        "close an unknown session",
        refused(
            c.close("does-not-exist").await,
            Code::NotFound,
            "no open session",
        ),
    );
    vec![victim.id]
}
