//! The reliability suite (docs/reliability.md): one server with every
//! transport, a healthy gRPC session streaming a fixed episode in lock-step
//! while a matrix of bad inputs fires at gRPC, Zenoh, openpi and HTTP. Each
//! case must get its documented error; afterwards the server is ready, no
//! session is left behind, and the healthy session's chunks equal a clean
//! run of the same episode bit for bit. The soak and fault tests live in
//! `soak.rs`.

mod soak;

use crate::grpc as g;
use crate::openpi as op;
use crate::zenoh as z;
use fibvla_client::PolicyClient;
use fibvla_proto::v1 as pb;
use fibvla_tests::{checkpoint, test_config, CkptSpec, TestServer};
use prost::bytes::BufMut;
use prost::Message;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::{Code, Status};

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

/// Raw bytes as one unary `Infer` request.
async fn raw_infer(url: &str, bytes: Vec<u8>) -> Result<pb::ActionChunk, Status> {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .map_err(|e| Status::internal(e.to_string()))?
        .connect()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    let path = PathAndQuery::from_static("/fibvla.v1.Policy/Infer");
    grpc.unary(tonic::Request::new(bytes), path, RawCodec)
        .await
        .map(|r| r.into_inner())
}

/// Raw bytes as the only message of a `Stream`: the stream's status.
async fn raw_stream(url: &str, bytes: Vec<u8>) -> Result<Option<pb::ActionChunk>, Status> {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .map_err(|e| Status::internal(e.to_string()))?
        .connect()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|e| Status::unavailable(e.to_string()))?;
    let path = PathAndQuery::from_static("/fibvla.v1.Policy/Stream");
    let req = tonic::Request::new(futures::stream::iter([bytes]));
    let mut s = grpc.streaming(req, path, RawCodec).await?.into_inner();
    s.message().await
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
        tx.send(g::obs(s, t))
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
            let d = a
                .actions
                .iter()
                .zip(&b.actions)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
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
        let d = a
            .actions
            .iter()
            .zip(&b.actions)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(
            d <= tol,
            "{what}: chunk {i} (step {}) differs by {d}",
            a.start_step
        );
    }
}

async fn grpc_cases(url: &str, m: &mut Matrix) -> Vec<String> {
    const T: &str = "gRPC";
    let mut c = g::client(url).await;
    let victim = g::open(&mut c, "victim").await;
    let mut step = 0u64;
    c.infer(g::obs(&victim, step))
        .await
        .expect("victim's first step");
    let extra: Vec<g::Bad> = vec![
        g::Bad {
            name: "wrong channel count (raw RGBA bytes)",
            code: Code::InvalidArgument,
            mentions: "raw_rgb",
            make: |s, t| {
                let mut o = g::obs(s, t);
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
            make: |s, t| g::obs(s, t - 2),
        },
        g::Bad {
            name: "empty session id",
            code: Code::NotFound,
            mentions: "session_id",
            make: |s, t| {
                let mut o = g::obs(s, t);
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
            .infer(g::obs(&victim, step))
            .await
            .map(drop)
            .map_err(|e| format!("the next good step failed: {e}"));
        m.check(T, bad.name, r.and(after));
    }
    // Past grpc.max_message_bytes (16 MiB): RESOURCE_EXHAUSTED naming the
    // limit; past twice the limit tonic refuses a unary call before the
    // handler sees it (OUT_OF_RANGE), a stream is mapped as below it.
    let big = |h: u32| {
        let mut o = g::obs(&victim, step + 1);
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
    let good = g::obs(&victim, step + 1);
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
        let mut o = g::obs(&victim, step + 1);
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

/// msgpack, as much as the openpi cases need (openpi_client's
/// msgpack_numpy layout: bin keys for ndarray fields, str dtype).
enum Mp<'a> {
    Map(Vec<(Mp<'a>, Mp<'a>)>),
    Str(&'a [u8]),
    Bin(&'a [u8]),
    Arr(Vec<Mp<'a>>),
    Uint(u32),
    True,
}

impl Mp<'_> {
    fn pack(&self, out: &mut Vec<u8>) {
        match self {
            Mp::Map(kv) => {
                out.push(0x80 | kv.len() as u8);
                for (k, v) in kv {
                    k.pack(out);
                    v.pack(out);
                }
            }
            Mp::Str(s) => {
                out.extend_from_slice(&[0xd9, s.len() as u8]);
                out.extend_from_slice(s);
            }
            Mp::Bin(b) => {
                out.push(0xc6);
                out.extend_from_slice(&(b.len() as u32).to_be_bytes());
                out.extend_from_slice(b);
            }
            Mp::Arr(a) => {
                out.push(0x90 | a.len() as u8);
                a.iter().for_each(|x| x.pack(out));
            }
            Mp::Uint(n) => {
                out.push(0xce);
                out.extend_from_slice(&n.to_be_bytes());
            }
            Mp::True => out.push(0xc3),
        }
    }
}

fn ndarray<'a>(data: &'a [u8], dtype: &'a str, shape: &[u32]) -> Mp<'a> {
    Mp::Map(vec![
        (Mp::Bin(b"__ndarray__"), Mp::True),
        (Mp::Bin(b"data"), Mp::Bin(data)),
        (Mp::Bin(b"dtype"), Mp::Str(dtype.as_bytes())),
        (
            Mp::Bin(b"shape"),
            Mp::Arr(shape.iter().map(|&n| Mp::Uint(n)).collect()),
        ),
    ])
}

/// A LIBERO-layout observation with 8x8 images, packed; `image`, `state`
/// and `prompt` replace the good values when given.
fn openpi_obs(image: Option<Mp<'_>>, state: Option<&[f64]>, prompt: &[u8]) -> Vec<u8> {
    let px = [128u8; 8 * 8 * 3];
    let state: Vec<u8> = state
        .unwrap_or(&[0.0; 8])
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let n = (state.len() / 8) as u32;
    let msg = Mp::Map(vec![
        (
            Mp::Str(b"observation/image"),
            image.unwrap_or_else(|| ndarray(&px, "|u1", &[8, 8, 3])),
        ),
        (
            Mp::Str(b"observation/wrist_image"),
            ndarray(&px, "|u1", &[8, 8, 3]),
        ),
        (Mp::Str(b"observation/state"), ndarray(&state, "<f8", &[n])),
        (Mp::Str(b"prompt"), Mp::Str(prompt)),
    ]);
    let mut out = Vec::new();
    msg.pack(&mut out);
    out
}

/// One bad binary frame on a fresh openpi connection: openpi's answer is
/// one text frame `invalid_argument: …` then close 1011.
async fn openpi_refusal(addr: &str, frame: &[u8], mentions: &str) -> Result<(), String> {
    let run = async {
        let (status, _, mut ws) = op::RawWs::connect(addr, "").await;
        if status != 101 {
            return Err(format!("upgrade answered {status}"));
        }
        ws.expect_metadata().await;
        ws.send(op::OP_BINARY, frame).await;
        let (h, payload) = ws.frame().await;
        let text = String::from_utf8_lossy(&payload).to_string();
        if h != op::FIN | op::OP_TEXT {
            return Err(format!(
                "expected a text frame, got header {h:#x}: {text:?}"
            ));
        }
        if !(text.starts_with("invalid_argument: ") && text.contains(mentions)) {
            return Err(format!("{text:?} does not mention {mentions:?}"));
        }
        let close = ws.expect_close().await;
        if close != (1011, fibvla::transport::openpi::ERROR_REASON.to_string()) {
            return Err(format!("closed with {close:?}"));
        }
        Ok(())
    };
    tokio::time::timeout(IO_TIMEOUT, run)
        .await
        .unwrap_or_else(|_| Err("no answer in time".into()))
}

async fn openpi_cases(server: &TestServer, m: &mut Matrix) {
    const T: &str = "openpi";
    // The Python cases (a plain `websockets` client with openpi_client's
    // msgpack_numpy) run meanwhile.
    let url = server.openpi_url.clone();
    let python =
        tokio::spawn(
            async move { op::python("openpi_errors.py", vec!["--url".into(), url]).await },
        );
    let addr = op::host_port(&server.openpi_url);
    let mut good = openpi_obs(None, None, b"pick up the bowl");
    let inf_state = [f64::INFINITY, 0., 0., 0., 0., 0., 0., 0.];
    let rgba = [1u8; 8 * 8 * 4];
    let huge = [0u8; 12];
    good.push(0xc0);
    let trailing = good;
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "invalid UTF-8 prompt (msgpack str)",
            openpi_obs(None, None, &[b'o', 0xff, 0xfe]),
            "str is not valid UTF-8",
        ),
        (
            "empty binary frame",
            Vec::new(),
            "not valid msgpack: truncated at byte 0",
        ),
        (
            "wrong channel count (8x8x4)",
            openpi_obs(Some(ndarray(&rgba, "|u1", &[8, 8, 4])), None, b"x"),
            "observation/image: image of shape [8, 8, 4]",
        ),
        (
            "zero-size image",
            openpi_obs(Some(ndarray(&[], "|u1", &[0, 8, 3])), None, b"x"),
            "observation/image: image of 8x0 pixels",
        ),
        (
            "huge dimensions, few bytes",
            openpi_obs(
                Some(ndarray(&huge, "|u1", &[100_000, 100_000, 3])),
                None,
                b"x",
            ),
            "observation/image: bad ndarray",
        ),
        (
            "unknown dtype",
            openpi_obs(Some(ndarray(&huge, "<c16", &[1, 1, 3])), None, b"x"),
            "observation/image: bad ndarray",
        ),
        (
            "inf state",
            openpi_obs(None, Some(&inf_state), b"x"),
            "observation/state[0]: inf is not a finite number",
        ),
        (
            "trailing bytes after the message",
            trailing,
            "1 bytes after the end",
        ),
    ];
    for (name, frame, mentions) in cases {
        m.check(T, name, openpi_refusal(&addr, &frame, mentions).await);
    }
    // A plain GET without the upgrade.
    let http = server.openpi_url.replace("ws://", "http://");
    let (status, _, _) = fibvla_tests::http_get(&format!("{http}/")).await;
    m.check(
        T,
        "plain HTTP GET without an upgrade",
        if (400..500).contains(&status) {
            Ok(())
        } else {
            Err(format!("status {status}"))
        },
    );
    let v = python.await.expect("openpi_errors.py");
    for (case, mentions) in op::ERROR_CASES {
        let r = &v[case];
        let text = r["text"].as_str().unwrap_or_default();
        let ok = if !(text.starts_with("invalid_argument: ") && text.contains(mentions)) {
            Err(format!("{r} does not mention {mentions:?}"))
        } else if r["close_code"] != 1011
            || r["close_reason"] != fibvla::transport::openpi::ERROR_REASON
        {
            Err(format!("closed with {r}"))
        } else {
            Ok(())
        };
        m.check(T, format!("{case} (Python websockets)"), ok);
    }
}

/// One observation on `/obs` must be answered on `/error` with `code`, a
/// message naming `mentions`, and `step`.
async fn zenoh_refusal(
    errors: &z::Sub,
    code: &str,
    mentions: &str,
    session: &str,
    step: u64,
) -> Result<(), String> {
    let Some((e, enc)) = z::next::<pb::ErrorReply>(errors, IO_TIMEOUT).await else {
        return Err("no ErrorReply on /error".into());
    };
    if enc != "application/protobuf;fibvla.v1.ErrorReply" {
        return Err(format!("encoding {enc}"));
    }
    if e.code != code || !e.message.contains(mentions) {
        return Err(format!("{e:?}: expected {code} mentioning {mentions:?}"));
    }
    if (e.session_id.as_str(), e.step) != (session, step) {
        return Err(format!("{e:?}: expected session {session:?} step {step}"));
    }
    Ok(())
}

async fn zenoh_cases(server: &TestServer, m: &mut Matrix) {
    const T: &str = "Zenoh";
    let zs = z::peer(&server.zenoh_endpoint).await;
    let s = "rel-victim";
    let actions = z::subscribe(&zs, s, "actions").await;
    let errors = z::subscribe(&zs, s, "error").await;
    z::open(&zs, s, z::seeded("victim"))
        .await
        .expect("open the zenoh victim");
    let good = |step| z::obs(s, step).encode_to_vec();
    z::put(&zs, s, good(0), z::protobuf(), None).await;
    z::next::<pb::ActionChunk>(&actions, IO_TIMEOUT)
        .await
        .expect("the first chunk");
    let mut step = 0u64;
    let extra = |step: u64| {
        let mut rgba = z::obs(s, step);
        let i = &mut rgba.images[0];
        (i.width, i.height) = (4, 4);
        i.data = Some(pb::image::Data::RawRgb(vec![7u8; 4 * 4 * 4].into()));
        let mut bad_prompt = z::obs(s, step);
        bad_prompt.prompt = None;
        let mut far = z::obs(s, step + 1_000_000);
        far.prompt = None;
        vec![
            z::Bad {
                name: "invalid UTF-8 prompt",
                code: "invalid_argument",
                mentions: "UTF-8",
                step: 0,
                payload: with_non_utf8_prompt(&bad_prompt),
                encoding: z::protobuf(),
            },
            z::Bad {
                name: "empty payload",
                code: "invalid_argument",
                mentions: "camera \"image\" is missing",
                step: 0,
                payload: Vec::new(),
                encoding: z::protobuf(),
            },
            z::Bad {
                name: "wrong channel count (raw RGBA bytes)",
                code: "invalid_argument",
                mentions: "raw_rgb",
                step,
                payload: rgba.encode_to_vec(),
                encoding: z::protobuf(),
            },
            z::Bad {
                name: "step far in the future",
                code: "invalid_argument",
                mentions: "largest gap",
                step: step + 1_000_000,
                payload: far.encode_to_vec(),
                encoding: z::protobuf(),
            },
        ]
    };
    let kinds = z::bad_inputs(s, 1).len() + extra(1).len();
    for i in 0..kinds {
        step += 1;
        let mut all = z::bad_inputs(s, step);
        all.extend(extra(step));
        let b = &all[i];
        z::put(&zs, s, b.payload.clone(), b.encoding.clone(), None).await;
        let r = zenoh_refusal(&errors, b.code, b.mentions, s, b.step).await;
        // The session goes on: this step, well formed, is taken.
        z::put(&zs, s, good(step), z::protobuf(), None).await;
        let after = if step.is_multiple_of(3) {
            match z::next::<pb::ActionChunk>(&actions, IO_TIMEOUT).await {
                Some((c, _)) if c.start_step == step => Ok(()),
                other => Err(format!(
                    "after it, step {step} got {:?}",
                    other.map(|c| c.0.start_step)
                )),
            }
        } else {
            Ok(())
        };
        m.check(T, format!("/obs: {}", b.name), r.and(after));
    }
    // A bad first observation on a name never opened: refused, and no
    // session is left behind by the implicit open.
    let fresh = "rel-never-opened";
    let fresh_errors = z::subscribe(&zs, fresh, "error").await;
    z::info(&zs).await; // the subscription has reached the server
    let mut nan = z::obs(fresh, 0);
    nan.state[1] = f32::NAN;
    z::put(&zs, fresh, nan.encode_to_vec(), z::protobuf(), None).await;
    let r = zenoh_refusal(&fresh_errors, "invalid_argument", "state[1]", fresh, 0).await;
    let leaked = server.engine().has_session(fresh);
    m.check(
        T,
        "/obs: bad first observation (implicit open)",
        r.and(if leaked {
            Err("the refused observation left a session open".into())
        } else {
            Ok(())
        }),
    );
    // A key that is no session name.
    let odd = "a+b";
    let odd_errors = z::subscribe(&zs, odd, "error").await;
    z::info(&zs).await;
    z::put(
        &zs,
        odd,
        z::obs(odd, 0).encode_to_vec(),
        z::protobuf(),
        None,
    )
    .await;
    m.check(
        T,
        "/obs: key that is not a session name",
        zenoh_refusal(&odd_errors, "invalid_argument", "session name", odd, 0).await,
    );
    // Queries.
    let query = |r: Result<pb::ActionChunk, pb::ErrorReply>, code: &str, mentions: &str| match r {
        Ok(_) => Err("accepted".to_string()),
        Err(e) if e.code == code && e.message.contains(mentions) => Ok(()),
        Err(e) => Err(format!("{e:?}: expected {code} mentioning {mentions:?}")),
    };
    let r = z::infer(&zs, "rel-unknown", &z::obs("rel-unknown", 0)).await;
    m.check(
        T,
        "/infer: unknown session",
        query(r, "not_found", "no open session"),
    );
    let mut nan = z::obs(s, step + 1);
    nan.state[0] = f32::INFINITY;
    let r = z::infer(&zs, s, &nan).await;
    m.check(
        T,
        "/infer: inf state",
        query(r, "invalid_argument", "state[0]"),
    );
    let r = z::get(
        &zs,
        &z::key(s, "infer"),
        Some(vec![0x0f, 0x01]),
        None,
        "fibvla.v1.ActionChunk",
    )
    .await
    .map(|_| pb::ActionChunk::default());
    m.check(
        T,
        "/infer: malformed protobuf",
        query(r, "invalid_argument", "not a protobuf"),
    );
    let r = z::get(
        &zs,
        &z::key("rel-bad-open", "open"),
        Some(vec![0xff, 0xff]),
        None,
        "fibvla.v1.OpenSessionResponse",
    )
    .await
    .map(|_| pb::ActionChunk::default());
    m.check(
        T,
        "/open: malformed protobuf",
        query(r, "invalid_argument", "not a protobuf"),
    );
    let r = z::get(
        &zs,
        &z::key("rel-unknown", "reset"),
        None,
        None,
        "fibvla.v1.ResetSessionResponse",
    )
    .await
    .map(|_| pb::ActionChunk::default());
    m.check(
        T,
        "/reset: unknown session",
        query(r, "not_found", "no open session"),
    );
    // Nothing else arrived for the victim.
    let stray = z::next::<pb::ErrorReply>(&errors, Duration::from_millis(300)).await;
    m.check(
        T,
        "no stray errors",
        stray.map_or(Ok(()), |(e, _)| Err(format!("{e:?}"))),
    );
    z::get(
        &zs,
        &z::key(s, "close"),
        None,
        None,
        "fibvla.v1.CloseSessionResponse",
    )
    .await
    .expect("close the zenoh victim");
    if server.engine().has_session(fresh) {
        server.engine().close_session(fresh).ok();
    }
    zs.close().await.expect("zenoh close");
}

/// One HTTP/1.1 request, raw; the status and body.
async fn http(addr: &str, request: &[u8]) -> (u16, String) {
    let run = async {
        let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
        // The server may answer and close before taking a large body.
        let _ = s.write_all(request).await;
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf).await;
        let text = String::from_utf8_lossy(&buf).to_string();
        let status = text
            .split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or(0);
        let body = text
            .split_once("\r\n\r\n")
            .map(|(_, b)| b.to_string())
            .unwrap_or_default();
        (status, body)
    };
    tokio::time::timeout(IO_TIMEOUT, run)
        .await
        .expect("an HTTP answer in time")
}

async fn http_cases(server: &TestServer, healthy: &str, m: &mut Matrix) {
    const T: &str = "HTTP";
    let addr = server.http_url.trim_start_matches("http://").to_string();
    let get = |path: &str| {
        format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").into_bytes()
    };
    let mut big = format!(
        "POST /api/info HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
        8 << 20
    )
    .into_bytes();
    big.extend(std::iter::repeat_n(b'x', 8 << 20));
    let hindsight_cam = format!("/api/sessions/{healthy}/hindsight.png?camera=thermal");
    let cases: Vec<(&str, Vec<u8>, u16, &str)> = vec![
        ("unknown session", get("/api/sessions/does-not-exist"), 404, "no open session"),
        (
            "hindsight of an unknown session",
            get("/api/sessions/does-not-exist/hindsight.png"),
            404,
            "no open session",
        ),
        ("hindsight of an unknown camera", get(&hindsight_cam), 400, "thermal"),
        ("invalid UTF-8 in a session id", get("/api/sessions/%FF%FE"), 400, "UTF-8"),
        ("bad query value", get("/api/dashboard?window=abc"), 400, "window"),
        ("unknown route", get("/api/nope"), 404, "no route for /api/nope"),
        (
            "POST to a GET route",
            b"POST /api/sessions HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: 0\r\n\r\n".to_vec(),
            405,
            "",
        ),
        (
            "DELETE a session",
            format!("DELETE /api/sessions/{healthy} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").into_bytes(),
            405,
            "",
        ),
        ("oversize body (8 MiB) to a route without one", big, 405, ""),
        ("malformed request line", b"NOT HTTP AT ALL\r\n\r\n".to_vec(), 400, ""),
    ];
    for (name, req, status, mentions) in cases {
        let (got, body) = http(&addr, &req).await;
        let r = if got != status {
            Err(format!("status {got}, expected {status}: {body:?}"))
        } else if !body.contains(mentions) {
            Err(format!("{body:?} does not mention {mentions:?}"))
        } else {
            Ok(())
        };
        m.check(T, name, r);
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
    let victims = grpc_cases(&server.grpc_url, &mut m).await;
    zenoh_cases(&server, &mut m).await;
    openpi_cases(&server, &mut m).await;
    http_cases(&server, &healthy.id, &mut m).await;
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
    let (status, _, _) = fibvla_tests::http_get(&format!("{}/readyz", server.http_url)).await;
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
