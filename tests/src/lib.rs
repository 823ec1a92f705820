//! Helpers shared by the integration tests: real servers started in this
//! process on loopback ports, generated checkpoints, and the Python
//! virtualenv with the independent peers (grpcio, eclipse-zenoh,
//! openpi-client, Playwright) that `scripts/setup-test-env.sh` installs.
//! The modules build what the tests send and read: observations, HTTP/1.1
//! by hand, msgpack frames, and chunk comparisons.

pub mod http1;
pub mod msgpack;
pub mod numeric;
pub mod observation;

use fibvla::config::ServerConfig;
use fibvla::model::config::HistoryConfig;
use fibvla::model::make::{make_checkpoint, MakeOptions, Preset};
use fibvla::serve::RunningServer;
use std::collections::HashMap;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A free TCP port on loopback (for transports that cannot report a port
/// bound to 0, like Zenoh endpoints).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// The shape of a generated checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct CkptSpec {
    pub history: String,
    pub cameras: Vec<String>,
    pub state_dim: usize,
    pub action_dim: usize,
    pub chunk: usize,
}

impl CkptSpec {
    pub fn tiny(history: &str) -> Self {
        Self {
            history: history.into(),
            cameras: vec!["image".into(), "wrist_image".into()],
            state_dim: 8,
            action_dim: 7,
            chunk: 50,
        }
    }
}

static CHECKPOINTS: OnceLock<Mutex<HashMap<CkptSpec, PathBuf>>> = OnceLock::new();
static SCRATCH: OnceLock<tempfile::TempDir> = OnceLock::new();

/// A scratch directory for this test process.
pub fn scratch() -> &'static Path {
    SCRATCH
        .get_or_init(|| tempfile::tempdir().expect("temp dir"))
        .path()
}

/// A tiny random checkpoint of this shape, generated once per process.
pub fn checkpoint(spec: &CkptSpec) -> PathBuf {
    let map = CHECKPOINTS.get_or_init(|| Mutex::new(HashMap::new()));
    let mut map = map.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(p) = map.get(spec) {
        return p.clone();
    }
    let dir = scratch().join(format!("ckpt-{}", map.len()));
    let mut opts = MakeOptions::new(Preset::Tiny, 5);
    opts.history = HistoryConfig::preset(&spec.history).expect("history preset");
    opts.cameras = spec.cameras.clone();
    opts.state_dim = spec.state_dim;
    opts.action_dim = spec.action_dim;
    opts.chunk = spec.chunk;
    make_checkpoint(&opts, &dir).expect("make checkpoint");
    map.insert(spec.clone(), dir.clone());
    dir
}

/// A config with every transport on a loopback port picked by the server
/// (multicast scouting off) for the given checkpoint.
pub fn test_config(ckpt: &Path) -> ServerConfig {
    let mut c = ServerConfig::default();
    c.model.checkpoint = ckpt.display().to_string();
    c.grpc.listen = "127.0.0.1:0".into();
    c.http.listen = "127.0.0.1:0".into();
    c.openpi.listen = "127.0.0.1:0".into();
    // Port 0: the server picks (and retries) its port and reports it.
    c.zenoh.listen = vec!["tcp/127.0.0.1:0".into()];
    c.zenoh.multicast_scouting = false;
    c.log.level = "warn".into();
    c
}

/// A server running in this process.
pub struct TestServer {
    pub server: Option<RunningServer>,
    pub grpc_url: String,
    pub http_url: String,
    pub openpi_url: String,
    pub zenoh_endpoint: String,
}

impl TestServer {
    pub async fn start(config: ServerConfig) -> Self {
        let server = RunningServer::start(config).await.expect("server starts");
        assert!(
            server.wait_ready(Duration::from_secs(60)).await,
            "server never became ready"
        );
        let url = |scheme: &str, a: Option<std::net::SocketAddr>| {
            a.map(|a| format!("{scheme}://{a}")).unwrap_or_default()
        };
        Self {
            grpc_url: url("http", server.grpc),
            http_url: url("http", server.http),
            openpi_url: url("ws", server.openpi),
            zenoh_endpoint: server.zenoh.first().cloned().unwrap_or_default(),
            server: Some(server),
        }
    }

    /// A server for a tiny checkpoint with the given history preset.
    pub async fn tiny(history: &str) -> Self {
        Self::start(test_config(&checkpoint(&CkptSpec::tiny(history)))).await
    }

    pub fn engine(&self) -> &fibvla::engine::Engine {
        &self.server.as_ref().expect("running").engine
    }

    pub async fn stop(mut self) {
        if let Some(s) = self.server.take() {
            s.shutdown().await;
        }
    }
}

/// The Python interpreter of `.venv-test` (created by
/// `scripts/setup-test-env.sh`, which the README's test command runs).
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("FIBVLA_TEST_PYTHON") {
        return PathBuf::from(p);
    }
    let p = repo_root().join(".venv-test/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run scripts/setup-test-env.sh (the README's test command, scripts/test, does it)",
        p.display()
    );
    p
}

/// Runs a Python script of the repository with `.venv-test`, returning
/// stdout; panics with stderr on failure.
pub fn run_python(script: &Path, args: &[&str], timeout: Duration) -> String {
    let mut child = Command::new(python())
        .arg(script)
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python starts");
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(_status) = child.try_wait().expect("wait") {
            break;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().expect("output");
            panic!(
                "{} timed out after {timeout:?}\nstdout:\n{}\nstderr:\n{}",
                script.display(),
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().expect("output");
    assert!(
        out.status.success(),
        "{} {args:?} failed ({})\nstdout:\n{}\nstderr:\n{}",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}
