//! The bench's clients, one per transport, each behind the same three
//! calls: open a session, one observation → chunk round trip, close.
//! Every reply carries the engine's own time for the request, so the
//! transport's share is the round trip minus it.

use anyhow::{anyhow, bail, Context, Result};
use bytes::Bytes;
use fibvla::transport::zenoh::api as zenoh;
use fibvla_proto::v1 as pb;
use futures::{SinkExt, StreamExt};
use pb::policy_client::PolicyClient;
use prost::Message as _;
use rmpv::Value;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message as WsMessage;

/// How long one reply may take before the bench gives up (hangs only).
const WAIT: Duration = Duration::from_secs(120);

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    Grpc,
    Zenoh,
    Openpi,
}

impl Transport {
    pub fn name(self) -> &'static str {
        match self {
            Self::Grpc => "grpc",
            Self::Zenoh => "zenoh",
            Self::Openpi => "openpi",
        }
    }
}

/// Where a running server listens.
#[derive(Debug, Clone)]
pub struct Endpoints {
    /// `http://HOST:PORT`
    pub grpc: String,
    /// `tcp/HOST:PORT`
    pub zenoh: String,
    /// `ws://HOST:PORT`
    pub openpi: String,
    pub zenoh_prefix: String,
}

/// The frames every client sends, prepared before anything is timed: raw
/// RGB per camera for gRPC and Zenoh, and the same pixels as whole openpi
/// observation frames (msgpack-numpy, LIBERO keys).
pub struct Payloads {
    pub side: u32,
    /// `[variant][camera]`, `side * side * 3` bytes each.
    pub raw: Vec<Vec<Bytes>>,
    /// `[variant]`: one openpi request frame.
    pub openpi: Vec<Bytes>,
    pub state: Vec<f32>,
}

impl Payloads {
    pub fn new(side: u32, variants: usize, cameras: usize, state_dim: usize) -> Self {
        let state = vec![0.1; state_dim];
        let raw: Vec<Vec<Bytes>> = (0..variants as u64)
            .map(|v| {
                (0..cameras as u32)
                    .map(|c| Bytes::from(super::moving_rgb(v, side, c).into_raw()))
                    .collect()
            })
            .collect();
        let openpi = raw
            .iter()
            .map(|cams| Bytes::from(openpi_request(cams, side, &state)))
            .collect();
        Self {
            side,
            raw,
            openpi,
            state,
        }
    }

    fn variant(&self, step: u64) -> usize {
        step as usize % self.raw.len().max(1)
    }

    /// The bytes one observation carries on the wire, images included.
    pub fn observation_bytes(&self) -> usize {
        self.raw
            .first()
            .map_or(0, |c| c.iter().map(Bytes::len).sum())
    }
}

/// openpi's msgpack-numpy array: a map with bin keys, as
/// `msgpack_numpy.packb` writes it.
fn ndarray(data: &[u8], dtype: &str, shape: &[u32]) -> Value {
    let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("__ndarray__"), Value::Boolean(true)),
        (key("data"), Value::Binary(data.to_vec())),
        (key("dtype"), Value::from(dtype)),
        (
            key("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
        ),
    ])
}

/// One LIBERO-layout openpi observation: uint8 HWC images, float32 state.
fn openpi_request(cameras: &[Bytes], side: u32, state: &[f32]) -> Vec<u8> {
    let keys = ["observation/image", "observation/wrist_image"];
    let mut entries: Vec<(Value, Value)> = keys
        .iter()
        .zip(cameras)
        .map(|(k, img)| (Value::from(*k), ndarray(img, "|u1", &[side, side, 3])))
        .collect();
    let state_bytes: Vec<u8> = state.iter().flat_map(|v| v.to_le_bytes()).collect();
    entries.push((
        Value::from("observation/state"),
        ndarray(&state_bytes, "<f4", &[state.len() as u32]),
    ));
    entries.push((
        Value::from("prompt"),
        Value::from("put the bowl on the plate"),
    ));
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, &Value::Map(entries));
    out
}

/// One round trip as the client saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub round_trip_ms: f64,
    /// The engine's own total for the request (arrival at the engine →
    /// chunk complete), as the server reported it.
    pub engine_ms: f64,
}

impl Reply {
    /// What the server's transports and the wire added to the engine's time.
    pub fn overhead_ms(&self) -> f64 {
        self.round_trip_ms - self.engine_ms
    }
}

type GrpcStream = (
    tokio::sync::mpsc::Sender<pb::Observation>,
    tonic::Streaming<pb::ActionChunk>,
);
type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;
type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// One session of one client.
pub enum Client {
    Grpc {
        client: PolicyClient<tonic::transport::Channel>,
        session: String,
        stream: GrpcStream,
    },
    Zenoh {
        z: zenoh::Session,
        key: String,
        chunks: Sub,
        errors: Sub,
    },
    Openpi {
        ws: Ws,
    },
}

/// The OpenSessionRequest of a bench session: every step is due (L = 1),
/// so every observation has a reply and none queues unseen in front of a
/// timed one.
fn open_request(seed: u64) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        instruction: "put the bowl on the plate".into(),
        cameras: vec![],
        execute_steps: Some(1),
        seed: Some(seed),
        ..Default::default()
    }
}

/// A Zenoh peer on loopback with scouting off (what the integration tests
/// use); the bench gives each client one of its own.
pub async fn zenoh_peer(endpoint: &str) -> Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""peer""#.to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("listen/endpoints", "[]".into()),
        ("connect/endpoints", format!(r#"["{endpoint}"]"#)),
    ] {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow!("zenoh config {k}: {e}"))?;
    }
    zenoh::open(c)
        .await
        .map_err(|e| anyhow!("zenoh peer to {endpoint}: {e}"))
}

async fn zenoh_query(z: &zenoh::Session, key: &str, payload: Vec<u8>) -> Result<Vec<u8>> {
    let replies = z
        .get(key)
        .payload(payload)
        .timeout(WAIT)
        .await
        .map_err(|e| anyhow!("zenoh get {key}: {e}"))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| anyhow!("no reply on {key}"))?;
    match reply.result() {
        Ok(s) => Ok(s.payload().to_bytes().to_vec()),
        Err(e) => {
            let err = pb::ErrorReply::decode(&*e.payload().to_bytes()).unwrap_or_default();
            bail!("{key}: {} {}", err.code, err.message)
        }
    }
}

impl Client {
    /// Opens session `name` (Zenoh uses it as the key; gRPC and openpi get
    /// the server's id).
    pub async fn open(
        transport: Transport,
        at: &Endpoints,
        peer: Option<&zenoh::Session>,
        name: &str,
        seed: u64,
    ) -> Result<Self> {
        match transport {
            Transport::Grpc => {
                let mut client = PolicyClient::connect(at.grpc.clone())
                    .await
                    .with_context(|| format!("connecting to {}", at.grpc))?;
                let opened = client.open_session(open_request(seed)).await?.into_inner();
                let (tx, rx) = tokio::sync::mpsc::channel(4);
                let inbound = client
                    .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await?
                    .into_inner();
                Ok(Self::Grpc {
                    client,
                    session: opened.session_id,
                    stream: (tx, inbound),
                })
            }
            Transport::Zenoh => {
                let z = peer.ok_or_else(|| anyhow!("no zenoh peer"))?.clone();
                let key = format!("{}/{name}", at.zenoh_prefix);
                let sub = |what: &str| {
                    let z = z.clone();
                    let k = format!("{key}/{what}");
                    async move {
                        z.declare_subscriber(k.clone())
                            .await
                            .map_err(|e| anyhow!("subscribing to {k}: {e}"))
                    }
                };
                let chunks = sub("actions").await?;
                let errors = sub("error").await?;
                zenoh_query(
                    &z,
                    &format!("{key}/open"),
                    open_request(seed).encode_to_vec(),
                )
                .await?;
                Ok(Self::Zenoh {
                    z,
                    key,
                    chunks,
                    errors,
                })
            }
            Transport::Openpi => {
                let (mut ws, _) =
                    tokio_tungstenite::connect_async_with_config(at.openpi.as_str(), None, true)
                        .await
                        .with_context(|| format!("connecting to {}", at.openpi))?;
                // The metadata frame comes first.
                match tokio::time::timeout(WAIT, ws.next()).await {
                    Ok(Some(Ok(WsMessage::Binary(_)))) => Ok(Self::Openpi { ws }),
                    other => bail!("openpi: no metadata frame ({other:?})"),
                }
            }
        }
    }

    /// Sends the observation of `step` and waits for its chunk.
    pub async fn request(&mut self, step: u64, p: &Payloads) -> Result<Reply> {
        let v = p.variant(step);
        let observation = |session: &str| pb::Observation {
            session_id: session.to_string(),
            step,
            images: super::CAMERAS
                .iter()
                .zip(&p.raw[v])
                .map(|(c, data)| pb::Image {
                    camera: c.to_string(),
                    width: p.side,
                    height: p.side,
                    data: Some(pb::image::Data::RawRgb(data.clone())),
                })
                .collect(),
            state: p.state.clone(),
            prompt: None,
            rtc_delay: None,
            resent: false,
        };
        match self {
            Self::Grpc {
                session, stream, ..
            } => {
                let obs = observation(session);
                let t = Instant::now();
                stream
                    .0
                    .send(obs)
                    .await
                    .map_err(|_| anyhow!("gRPC stream closed"))?;
                let chunk = tokio::time::timeout(WAIT, stream.1.message())
                    .await
                    .context("gRPC chunk timed out")??
                    .ok_or_else(|| anyhow!("gRPC stream ended"))?;
                Ok(chunk_reply(t, &chunk, step)?)
            }
            Self::Zenoh {
                z,
                key,
                chunks,
                errors,
            } => {
                // Encoded before the clock starts, as openpi's frame is.
                let payload = observation("").encode_to_vec();
                let t = Instant::now();
                z.put(format!("{key}/obs"), payload)
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .await
                    .map_err(|e| anyhow!("zenoh put: {e}"))?;
                let wait = async {
                    tokio::select! {
                        s = chunks.recv_async() => {
                            let s = s.map_err(|e| anyhow!("zenoh actions: {e}"))?;
                            Ok(pb::ActionChunk::decode(&*s.payload().to_bytes())?)
                        }
                        s = errors.recv_async() => {
                            let s = s.map_err(|e| anyhow!("zenoh error: {e}"))?;
                            let e = pb::ErrorReply::decode(&*s.payload().to_bytes())?;
                            Err(anyhow!("zenoh: {} {}", e.code, e.message))
                        }
                    }
                };
                let chunk = tokio::time::timeout(WAIT, wait)
                    .await
                    .context("zenoh chunk timed out")??;
                Ok(chunk_reply(t, &chunk, step)?)
            }
            Self::Openpi { ws } => {
                let frame = p.openpi[v].clone();
                let t = Instant::now();
                ws.send(WsMessage::Binary(frame)).await?;
                loop {
                    let msg = tokio::time::timeout(WAIT, ws.next())
                        .await
                        .context("openpi reply timed out")?
                        .ok_or_else(|| anyhow!("openpi connection closed"))??;
                    match msg {
                        WsMessage::Binary(b) => {
                            let engine_ms = openpi_engine_ms(&b)?;
                            return Ok(Reply {
                                round_trip_ms: t.elapsed().as_secs_f64() * 1e3,
                                engine_ms,
                            });
                        }
                        WsMessage::Text(e) => bail!("openpi error frame: {e}"),
                        WsMessage::Close(c) => bail!("openpi closed: {c:?}"),
                        _ => continue,
                    }
                }
            }
        }
    }

    pub async fn close(self) {
        match self {
            Self::Grpc {
                mut client,
                session,
                stream,
            } => {
                drop(stream);
                let _ = client
                    .close_session(pb::CloseSessionRequest {
                        session_id: session,
                    })
                    .await;
            }
            Self::Zenoh { z, key, .. } => {
                let _ = zenoh_query(&z, &format!("{key}/close"), Vec::new()).await;
            }
            Self::Openpi { mut ws } => {
                let _ = ws.close(None).await;
            }
        }
    }
}

fn chunk_reply(sent: Instant, chunk: &pb::ActionChunk, step: u64) -> Result<Reply> {
    let round_trip_ms = sent.elapsed().as_secs_f64() * 1e3;
    if chunk.start_step != step {
        bail!(
            "chunk for step {} while waiting for {step}",
            chunk.start_step
        );
    }
    let timing = chunk
        .timing
        .as_ref()
        .ok_or_else(|| anyhow!("chunk without timing"))?;
    Ok(Reply {
        round_trip_ms,
        engine_ms: timing.total_ms,
    })
}

/// `policy_timing.infer_ms` of an openpi reply: the engine's own total.
pub fn openpi_engine_ms(frame: &[u8]) -> Result<f64> {
    let v = rmpv::decode::read_value(&mut &frame[..]).context("openpi reply is not msgpack")?;
    let get = |m: &Value, k: &str| -> Option<Value> {
        m.as_map()?
            .iter()
            .find(|(key, _)| key.as_str() == Some(k))
            .map(|(_, v)| v.clone())
    };
    if get(&v, "actions").is_none() {
        bail!("openpi reply without actions");
    }
    get(&v, "policy_timing")
        .and_then(|t| get(&t, "infer_ms"))
        .and_then(|ms| ms.as_f64())
        .ok_or_else(|| anyhow!("openpi reply without policy_timing.infer_ms"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overhead_is_round_trip_minus_engine() {
        let r = Reply {
            round_trip_ms: 12.5,
            engine_ms: 11.75,
        };
        assert_eq!(r.overhead_ms(), 0.75);
    }

    #[test]
    fn openpi_reply_timing_is_read() {
        let reply = Value::Map(vec![
            (Value::from("actions"), Value::Nil),
            (
                Value::from("policy_timing"),
                Value::Map(vec![(Value::from("infer_ms"), Value::F64(4.25))]),
            ),
            (
                Value::from("server_timing"),
                Value::Map(vec![(Value::from("infer_ms"), Value::F64(9.0))]),
            ),
        ]);
        let mut b = Vec::new();
        rmpv::encode::write_value(&mut b, &reply).unwrap();
        assert_eq!(openpi_engine_ms(&b).unwrap(), 4.25);
        let mut bad = Vec::new();
        rmpv::encode::write_value(&mut bad, &Value::Map(vec![])).unwrap();
        assert!(openpi_engine_ms(&bad).is_err());
    }

    #[test]
    fn openpi_request_is_msgpack_numpy() {
        let img = Bytes::from(vec![7u8; 2 * 2 * 3]);
        let b = openpi_request(&[img.clone(), img], 2, &[1.0, 2.0]);
        let v = rmpv::decode::read_value(&mut &b[..]).unwrap();
        let map = v.as_map().unwrap();
        let (_, image) = map
            .iter()
            .find(|(k, _)| k.as_str() == Some("observation/image"))
            .unwrap();
        let field = |name: &str| {
            image
                .as_map()
                .unwrap()
                .iter()
                .find(|(k, _)| k.as_slice() == Some(name.as_bytes()))
                .map(|(_, v)| v.clone())
                .unwrap()
        };
        assert_eq!(field("dtype").as_str(), Some("|u1"));
        assert_eq!(field("data").as_slice().map(<[u8]>::len), Some(12));
        assert_eq!(
            field("shape"),
            Value::Array(vec![Value::from(2), Value::from(2), Value::from(3)])
        );
    }
}
