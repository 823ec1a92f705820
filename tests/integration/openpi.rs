//! The openpi websocket transport over real loopback sockets:
//! - the unmodified `openpi_client.WebsocketClientPolicy` from Python
//!   (tests/python/openpi_peer.py) gets exactly the engine's actions for
//!   the same inputs, LIBERO layout and ALOHA layout (nested CHW images,
//!   default prompt), with openpi's metadata and timing keys;
//! - bad input gets openpi's error behaviour, one text frame then close
//!   1011 (tests/python/openpi_errors.py, plain `websockets`), and a bare
//!   RFC 6455 client here checks the frames byte for byte, plus close 1001
//!   on shutdown;
//! - `/healthz`, API keys, and concurrent connections as independent
//!   sessions.

use fibvla::engine::{Engine, ImageInput, Observation, OpenSession};
use fibvla::imaging::ImageFormat;
use fibvla::transport::openpi::ERROR_REASON;
use fibvla_tests::http1::{self, host_port};
use fibvla_tests::numeric::max_abs_diff;
use fibvla_tests::{checkpoint, repo_root, run_python, scratch, test_config, CkptSpec, TestServer};
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const SIDE: u32 = 224;
const CAMERAS: [&str; 2] = ["image", "wrist_image"];

/// Runs a `tests/python/openpi_*.py` script; returns its JSON line.
pub(crate) async fn python(script: &str, args: Vec<String>) -> Value {
    let script = repo_root().join("tests/python").join(script);
    let out = tokio::task::spawn_blocking(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        run_python(&script, &args, Duration::from_secs(180))
    })
    .await
    .expect("python task");
    let line = out.lines().last().expect("a JSON line on stdout");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

fn f32s(v: &Value) -> Vec<f32> {
    fn walk(v: &Value, out: &mut Vec<f32>) {
        match v {
            Value::Array(items) => items.iter().for_each(|x| walk(x, out)),
            // Python printed each float32 as the f64 of the same value.
            Value::Number(n) => out.push(n.as_f64().expect("a number") as f32),
            other => panic!("not a number: {other}"),
        }
    }
    let mut out = Vec::new();
    walk(v, &mut out);
    out
}

/// One episode the Python peer runs, and what the engine must see of it.
struct Episode<'a> {
    /// `openpi_peer.py --layout`.
    layout: &'a str,
    /// The model cameras the peer's images go to, in the peer's order.
    cameras: &'a [&'a str],
    /// The prompt sent with every observation ("" sends none).
    prompt: &'a str,
    /// The session instruction the server should use.
    instruction: &'a str,
    requests: usize,
    steps_per_request: u64,
}

impl Episode<'_> {
    /// Runs the episode through `WebsocketClientPolicy`; returns the
    /// peer's JSON and the directory with the observations it sent.
    async fn run(&self, server: &TestServer, name: &str) -> (Value, std::path::PathBuf) {
        let dump = scratch().join(name);
        let v = python(
            "openpi_peer.py",
            vec![
                "episode".into(),
                "--url".into(),
                server.openpi_url.clone(),
                "--layout".into(),
                self.layout.into(),
                "--steps".into(),
                self.requests.to_string(),
                "--prompt".into(),
                self.prompt.into(),
                "--dump".into(),
                dump.display().to_string(),
            ],
        )
        .await;
        (v, dump)
    }

    /// The engine's answer for the observations the peer sent (read back
    /// from its dump, images as HWC whatever the wire layout), in a fresh
    /// session with the settings of an openpi connection: no seed, the
    /// same step numbers.
    async fn reference(&self, engine: &Engine, dump: &Path) -> Vec<Vec<f32>> {
        let opened = engine
            .open_session(OpenSession {
                instruction: self.instruction.into(),
                cameras: self.cameras.iter().map(|c| c.to_string()).collect(),
                execute_steps: Some(self.steps_per_request as u32),
                client: "reference".into(),
                ..Default::default()
            })
            .await
            .expect("reference session");
        let mut out = Vec::new();
        for i in 0..self.requests {
            let chunk = engine
                .infer(Observation {
                    session_id: opened.session_id.clone(),
                    step: i as u64 * self.steps_per_request,
                    images: self.dumped_images(dump, i),
                    state: f32s(&read_json(&dump.join(format!("{i}_state.json")))),
                    prompt: Some(self.prompt).filter(|p| !p.is_empty()).map(Into::into),
                    rtc_delay: None,
                    resent: false,
                })
                .await
                .expect("reference inference");
            out.push(chunk.actions);
        }
        engine
            .close_session(&opened.session_id)
            .expect("close reference");
        out
    }

    fn dumped_images(&self, dump: &Path, request: usize) -> Vec<ImageInput> {
        self.cameras
            .iter()
            .enumerate()
            .map(|(c, cam)| ImageInput {
                camera: cam.to_string(),
                format: ImageFormat::RawRgb,
                width: SIDE,
                height: SIDE,
                data: std::fs::read(dump.join(format!("{request}_{c}.rgb")))
                    .expect("dumped image")
                    .into(),
            })
            .collect()
    }
}

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).expect("dumped file")).expect("JSON")
}

fn actions_of(v: &Value) -> Vec<Vec<f32>> {
    v["actions"]
        .as_array()
        .expect("actions")
        .iter()
        .map(f32s)
        .collect()
}

/// Asserts the peer's actions equal the engine's for the same inputs.
fn assert_same_actions(got: &[Vec<f32>], want: &[Vec<f32>]) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(g.len(), w.len(), "request {i}");
        let d = max_abs_diff(g, w);
        assert!(
            d <= 1e-6,
            "request {i}: actions differ from the engine's by {d}"
        );
    }
}

/// Waits until the engine holds no openpi session (connections close
/// theirs when the socket ends, a moment after the client returns).
pub(crate) async fn no_openpi_sessions_left(engine: &Engine) {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let left: Vec<String> = engine
            .list_sessions()
            .into_iter()
            .map(|s| s.session_id)
            .filter(|id| id.starts_with("openpi-"))
            .collect();
        if left.is_empty() {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "openpi sessions outlived their connections: {left:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_client_gets_the_engines_actions() {
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    // LIBERO's client executes replan_steps = 5 actions per request.
    config.openpi.steps_per_request = 5;
    let server = TestServer::start(config).await;
    let episode = Episode {
        layout: "libero",
        cameras: &CAMERAS,
        prompt: "put the bowl on the plate",
        instruction: "put the bowl on the plate",
        requests: 6,
        steps_per_request: 5,
    };
    let (v, dump) = episode.run(&server, "openpi-libero").await;
    let meta = &v["metadata"];
    assert_eq!(meta["steps_per_request"], 5, "{meta}");
    // The tiny fibvla offsets [1, 2, 3, 5, 8, 13, 21, 34] with a frame every
    // 5 steps resolve to the newest frame at or before t − k.
    assert_eq!(
        meta["history"]["resolved_offsets"],
        serde_json::json!([5, 5, 5, 5, 10, 15, 25, 35]),
        "{meta}"
    );
    assert_eq!(meta["history"]["exact"], 1);
    assert_eq!(meta["history"]["distinct_frames"], 5);
    let (_, _, metrics) = http1::get(&format!("{}/metrics", server.http_url)).await;
    let metrics = String::from_utf8_lossy(&metrics);
    for line in [
        "fibvla_openpi_steps_per_request 5",
        "fibvla_openpi_history_offsets{kind=\"exact\"} 1",
        "fibvla_openpi_history_offsets{kind=\"distinct_frames\"} 5",
    ] {
        assert!(metrics.lines().any(|l| l == line), "{line} not in /metrics");
    }
    assert_eq!(meta["action_horizon"], 50);
    assert_eq!(meta["action_dim"], 7);
    assert_eq!(meta["state_dim"], 8);
    assert_eq!(meta["cameras"], serde_json::json!(CAMERAS));
    assert_eq!(meta["openpi"]["preset"], "libero");
    assert_eq!(
        meta["openpi"]["cameras"],
        serde_json::json!({"observation/image": "image", "observation/wrist_image": "wrist_image"})
    );
    let got = actions_of(&v);
    assert_eq!(got.len(), episode.requests);
    assert!(got.iter().all(|a| a.len() == 50 * 7));
    // The requests differ (moving images, new noise per step).
    assert_ne!(got[0], got[1]);
    let timings = v["server_timing"].as_array().expect("server_timing");
    assert!(timings[0].get("prev_total_ms").is_none(), "{}", timings[0]);
    assert!(timings[1..]
        .iter()
        .all(|t| t["prev_total_ms"].as_f64().is_some_and(|ms| ms > 0.0)));
    let mut infer_ms: Vec<f64> = timings
        .iter()
        .filter_map(|t| t["infer_ms"].as_f64())
        .collect();
    infer_ms.sort_by(f64::total_cmp);
    eprintln!(
        "openpi round trip (python client): {}; server infer_ms median {:.2}",
        v["round_trip"],
        infer_ms[infer_ms.len() / 2]
    );
    no_openpi_sessions_left(server.engine()).await;
    // The same inputs at steps 0, 5, 10, … in an engine session give the
    // same actions: images, state, prompt and step numbering all arrived
    // intact (the noise is seeded by the step).
    let want = episode.reference(server.engine(), &dump).await;
    assert_same_actions(&got, &want);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_aloha_preset_nested_chw_images_and_default_prompt() {
    let cameras = ["cam_high", "cam_left_wrist"];
    let spec = CkptSpec {
        history: "fibvla".into(),
        cameras: cameras.iter().map(|c| c.to_string()).collect(),
        state_dim: 14,
        action_dim: 14,
        chunk: 50,
    };
    let mut config = test_config(&checkpoint(&spec));
    config.openpi.preset = "aloha".into();
    config.openpi.steps_per_request = 10;
    config.openpi.default_prompt = "fold the towel".into();
    let server = TestServer::start(config).await;
    // ALOHA sends {"images": {"cam_high": (3, 224, 224) uint8, ...},
    // "state": (14,)} and no prompt.
    let episode = Episode {
        layout: "aloha",
        cameras: &cameras,
        prompt: "",
        instruction: "fold the towel",
        requests: 3,
        steps_per_request: 10,
    };
    let (v, dump) = episode.run(&server, "openpi-aloha").await;
    let meta = &v["metadata"];
    assert_eq!(meta["openpi"]["preset"], "aloha");
    assert_eq!(meta["openpi"]["state"], "state");
    // cam_low and cam_right_wrist have no camera in this model.
    assert_eq!(
        meta["openpi"]["cameras"],
        serde_json::json!({"images/cam_high": "cam_high", "images/cam_left_wrist": "cam_left_wrist"})
    );
    let got = actions_of(&v);
    assert!(got.iter().all(|a| a.len() == 50 * 14));
    no_openpi_sessions_left(server.engine()).await;
    // Equal to the engine's answer for the HWC images: the CHW transpose,
    // the nested lookup and the default prompt all happened.
    let want = episode.reference(server.engine(), &dump).await;
    assert_same_actions(&got, &want);
    server.stop().await;
}

/// tests/python/openpi_errors.py's cases → what each error text must
/// contain (after `invalid_argument: `).
pub(crate) const ERROR_CASES: [(&str, &str); 14] = [
    (
        "malformed_msgpack",
        "the observation is not valid msgpack: byte 0: 0xc1",
    ),
    (
        "truncated_msgpack",
        "the observation is not valid msgpack: truncated",
    ),
    (
        "not_a_map",
        "the observation must be a msgpack map (a dict), got array",
    ),
    (
        "text_frame",
        "expected a binary msgpack frame, got a text frame",
    ),
    (
        "image_2d",
        "observation/image: image of shape [224, 224] and dtype \"|u1\"",
    ),
    (
        "image_int64",
        "observation/image: image of shape [224, 224, 3] and dtype \"<i8\"",
    ),
    (
        "image_not_array",
        "observation/image: expected an image ndarray",
    ),
    (
        "no_images",
        "observation: no camera image: expected [\"observation/image\"",
    ),
    (
        "missing_state",
        "observation/state: missing (the model takes 8 state values)",
    ),
    (
        "state_length",
        "observation/state: 5 values, the model takes 8",
    ),
    (
        "state_nan",
        "observation/state[2]: NaN is not a finite number",
    ),
    (
        "prompt_not_str",
        "prompt: expected a string, got msgpack int",
    ),
    (
        "camera_dropped",
        "observation/wrist_image: missing; this connection's first",
    ),
    (
        "camera_added",
        "observation/wrist_image: not in this connection's first observation",
    ),
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_bad_input_gets_a_text_frame_then_close_1011() {
    let server = TestServer::tiny("fibvla").await;
    let v = python(
        "openpi_errors.py",
        vec!["--url".into(), server.openpi_url.clone()],
    )
    .await;
    for (case, mentions) in ERROR_CASES {
        let r = &v[case];
        let text = r["text"].as_str().unwrap_or_else(|| panic!("{case}: {r}"));
        eprintln!("{case}: {text}");
        assert!(
            text.starts_with("invalid_argument: ") && text.contains(mentions),
            "{case}: {text:?} should mention {mentions:?}"
        );
        assert_eq!(r["close_code"], 1011, "{case}: {r}");
        assert_eq!(r["close_reason"], ERROR_REASON, "{case}");
    }
    assert_eq!(
        v["pipelined"]["shapes"],
        serde_json::json!([[50, 7], [50, 7]])
    );
    assert_eq!(
        v["after_errors"],
        serde_json::json!({"shape": [50, 7], "dtype": "float32"})
    );
    // Failed connections leave no session behind.
    no_openpi_sessions_left(server.engine()).await;
    // Every failure and every answer is counted once.
    let metrics = server.engine().metrics().render();
    assert_eq!(
        openpi_requests(&metrics, "invalid_argument"),
        ERROR_CASES.len() as u64
    );
    // pipelined 2, after_errors 1, one good first observation per camera case.
    assert_eq!(openpi_requests(&metrics, "ok"), 5);
    server.stop().await;
}

/// `fibvla_requests_total{transport="openpi",code=…}` from /metrics text.
fn openpi_requests(metrics: &str, code: &str) -> u64 {
    metrics
        .lines()
        .filter(|l| l.starts_with("fibvla_requests_total{"))
        .filter(|l| l.contains("transport=\"openpi\"") && l.contains(&format!("code=\"{code}\"")))
        .filter_map(|l| l.rsplit(" ").next()?.parse::<u64>().ok())
        .sum()
}

/// A bare RFC 6455 client on a TCP stream, enough to see the server's
/// answers byte for byte (status line, opcodes, FIN bits, close codes)
/// without a websocket library in this crate.
pub(crate) struct RawWs {
    stream: tokio::net::TcpStream,
    /// Bytes read but not consumed yet.
    buf: Vec<u8>,
}

pub(crate) const FIN: u8 = 0x80;
pub(crate) const OP_TEXT: u8 = 0x1;
pub(crate) const OP_BINARY: u8 = 0x2;
pub(crate) const OP_CLOSE: u8 = 0x8;
const IO_TIMEOUT: Duration = Duration::from_secs(10);

impl RawWs {
    /// Sends an upgrade request with `extra` header lines; returns the
    /// status code, the body (for refusals) and the connection.
    pub(crate) async fn connect(addr: &str, extra: &str) -> (u16, String, Self) {
        let stream = tokio::net::TcpStream::connect(addr).await.expect("connect");
        let mut ws = Self {
            stream,
            buf: Vec::new(),
        };
        let req = format!(
            "GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n"
        );
        ws.stream.write_all(req.as_bytes()).await.expect("write");
        let end = loop {
            if let Some(end) = http1::head_end(&ws.buf) {
                break end;
            }
            ws.read_more().await;
        };
        let head = http1::Head::parse(&ws.buf[..end]).expect("a status line");
        ws.buf.drain(..end + 4);
        let status = head.status;
        let body_len: usize = head
            .header("content-length")
            .and_then(|v| v.parse().ok())
            .unwrap_or(0);
        // After a 101 the bytes that follow are frames, not a body.
        let body = if status == 101 {
            String::new()
        } else {
            ws.fill(body_len).await;
            String::from_utf8_lossy(&ws.buf.drain(..body_len).collect::<Vec<_>>()).to_string()
        };
        (status, body, ws)
    }

    async fn read_more(&mut self) {
        let mut chunk = [0u8; 65536];
        let n = tokio::time::timeout(IO_TIMEOUT, self.stream.read(&mut chunk))
            .await
            .expect("the server answers in time")
            .expect("read");
        assert!(n > 0, "connection closed; unread: {:?}", self.buf);
        self.buf.extend_from_slice(&chunk[..n]);
    }

    async fn fill(&mut self, n: usize) {
        while self.buf.len() < n {
            self.read_more().await;
        }
    }

    async fn take(&mut self, n: usize) -> Vec<u8> {
        self.fill(n).await;
        self.buf.drain(..n).collect()
    }

    /// The next frame: (first header byte = FIN/RSV/opcode, payload).
    pub(crate) async fn frame(&mut self) -> (u8, Vec<u8>) {
        let h = self.take(2).await;
        assert_eq!(h[1] & 0x80, 0, "server frames must not be masked");
        let len = match h[1] & 0x7f {
            126 => u16::from_be_bytes(self.take(2).await.try_into().unwrap()) as usize,
            127 => u64::from_be_bytes(self.take(8).await.try_into().unwrap()) as usize,
            n => n as usize,
        };
        (h[0], self.take(len).await)
    }

    /// Sends one masked frame with FIN set.
    pub(crate) async fn send(&mut self, opcode: u8, payload: &[u8]) {
        let mask = [0x37u8, 0xfa, 0x21, 0x3d];
        let mut f = vec![FIN | opcode];
        match payload.len() {
            n if n < 126 => f.push(0x80 | n as u8),
            n if n <= 0xffff => {
                f.push(0x80 | 126);
                f.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                f.push(0x80 | 127);
                f.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        f.extend_from_slice(&mask);
        f.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
        self.stream.write_all(&f).await.expect("send frame");
    }

    /// The close frame's (code, reason); answers it, as RFC 6455 asks.
    pub(crate) async fn expect_close(&mut self) -> (u16, String) {
        let (h, payload) = self.frame().await;
        assert_eq!(h, FIN | OP_CLOSE, "expected a close frame, got {payload:?}");
        self.send(OP_CLOSE, &payload[..2]).await;
        let code = u16::from_be_bytes([payload[0], payload[1]]);
        (code, String::from_utf8_lossy(&payload[2..]).to_string())
    }

    /// The metadata frame the server sends first: one binary frame holding
    /// a msgpack map.
    pub(crate) async fn expect_metadata(&mut self) -> Vec<u8> {
        let (h, payload) = self.frame().await;
        assert_eq!(h, FIN | OP_BINARY, "metadata must be one binary frame");
        assert!(
            (payload[0] & 0xf0) == 0x80 || payload[0] == 0xde,
            "metadata is not a msgpack map: {:02x}",
            payload[0]
        );
        payload
    }
}

async fn upgrade_status(addr: &str, extra: &str) -> (u16, String) {
    let (status, body, _) = RawWs::connect(addr, extra).await;
    (status, body)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_raw_frames_error_then_1011_and_shutdown_1001() {
    let server = TestServer::tiny("fibvla").await;
    let addr = host_port(&server.openpi_url);
    // A text frame: one text frame naming the problem, then close 1011.
    let (status, _, mut ws) = RawWs::connect(addr, "").await;
    assert_eq!(status, 101);
    let meta = ws.expect_metadata().await;
    let text = String::from_utf8_lossy(&meta).to_string();
    assert!(
        text.contains("session_id") && text.contains("openpi-"),
        "{text}"
    );
    ws.send(OP_TEXT, b"{\"observation/state\": [0]}").await;
    let (h, payload) = ws.frame().await;
    assert_eq!(h, FIN | OP_TEXT);
    assert_eq!(
        String::from_utf8_lossy(&payload),
        "invalid_argument: expected a binary msgpack frame, got a text frame"
    );
    assert_eq!(ws.expect_close().await, (1011, ERROR_REASON.to_string()));
    // Shutdown with a connection open (and idle) closes it with 1001 and
    // does not wait for the client to go.
    let (_, _, mut idle) = RawWs::connect(addr, "").await;
    idle.expect_metadata().await;
    let stop = tokio::spawn(server.stop());
    assert_eq!(
        idle.expect_close().await,
        (1001, "server shutting down".to_string())
    );
    tokio::time::timeout(Duration::from_secs(20), stop)
        .await
        .expect("shutdown finishes")
        .expect("shutdown task");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_healthz_and_plain_http() {
    let server = TestServer::tiny("fibvla").await;
    let http = server.openpi_url.replace("ws://", "http://");
    let (status, ctype, body) = http1::get(&format!("{http}/healthz")).await;
    assert_eq!((status, body.as_slice()), (200, &b"OK\n"[..]));
    assert!(ctype.starts_with("text/plain"), "{ctype}");
    // A GET without the upgrade is refused, not served or hung.
    let (status, _, _) = http1::get(&format!("{http}/")).await;
    assert!((400..500).contains(&status), "plain GET / got {status}");
    // An upgrade on any path is accepted, as openpi's server does.
    let (status, _) = upgrade_status(host_port(&server.openpi_url), "").await;
    assert_eq!(status, 101);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_api_key_is_required_when_configured() {
    let key = "s3cret-openpi-key";
    let mut config = test_config(&checkpoint(&CkptSpec::tiny("fibvla")));
    config.auth.api_keys = vec![key.into()];
    let server = TestServer::start(config).await;
    let addr = host_port(&server.openpi_url);
    let (status, body) = upgrade_status(addr, "").await;
    assert_eq!(status, 401);
    assert!(body.contains("missing API key"), "{body:?}");
    let (status, body) = upgrade_status(addr, "Authorization: Api-Key wrong\r\n").await;
    assert_eq!((status, body.trim()), (401, "invalid API key"));
    // openpi-client's header form, and the other accepted forms.
    for header in [
        format!("Authorization: Api-Key {key}\r\n"),
        format!("Authorization: Bearer {key}\r\n"),
        format!("x-api-key: {key}\r\n"),
    ] {
        let (status, _) = upgrade_status(addr, &header).await;
        assert_eq!(status, 101, "{header:?}");
    }
    // Health stays open without a key.
    let http = server.openpi_url.replace("ws://", "http://");
    let (status, _, _) = http1::get(&format!("{http}/healthz")).await;
    assert_eq!(status, 200);
    // And from openpi-client itself (`WebsocketClientPolicy(api_key=…)`).
    let v = python(
        "openpi_peer.py",
        vec![
            "auth".into(),
            "--url".into(),
            server.openpi_url.clone(),
            "--api-key".into(),
            key.into(),
        ],
    )
    .await;
    assert_eq!(
        v,
        serde_json::json!({"no_key": 401, "wrong_key": 401, "with_key_actions_shape": [50, 7]})
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openpi_concurrent_connections_are_independent_sessions() {
    let server = TestServer::tiny("fibvla").await;
    let v = python(
        "openpi_peer.py",
        vec![
            "concurrent".into(),
            "--url".into(),
            server.openpi_url.clone(),
            "--steps".into(),
            "8".into(),
        ],
    )
    .await;
    let ids: Vec<&str> = v["session_ids"]
        .as_array()
        .expect("ids")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(ids.len(), 3);
    assert!(ids.iter().all(|id| id.starts_with("openpi-")), "{ids:?}");
    // steps_per_request = 0: the session's own execute_steps (3 here).
    assert_eq!(v["steps_per_request"], 3);
    let same = v["a_alone_vs_together"].as_f64().expect("diff");
    let other = v["a_vs_b"].as_f64().expect("diff");
    assert!(same < 1e-4, "A changed by {same} while B ran");
    assert!(other > 1e-3, "B's inputs gave A's actions ({other})");
    eprintln!("openpi concurrent round trip: {}", v["round_trip"]);
    no_openpi_sessions_left(server.engine()).await;
    server.stop().await;
}
