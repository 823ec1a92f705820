//! A fleet on loopback: `fibvla serve` replicas as child processes (this
//! test binary run again, so that one can be killed for real) behind
//! Debian's HAProxy running the shipped `docker/haproxy.cfg`, gRPC
//! sessions placed round-robin and kept on their replica by the
//! `x-fibvla-session` header. Every chunk is compared bit for bit with a
//! single in-process server given the same sessions.
//!
//! `FIBVLA_FLEET_REPORT=FILE` (what `scripts/fleet.sh` sets) also measures
//! chunks/s with 1, 2 and 3 replicas and writes the figures to FILE.

use fibvla::config::ServerConfig;
use fibvla_client::link::Link;
use fibvla_client::{ConnectOptions, PolicyClient};
use fibvla_proto::v1 as pb;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::{
    checkpoint, free_port, repo_root, run_python, scratch, test_config, CkptSpec, TestServer,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

mod zenoh;

/// Sessions per phase, as the fleet goal states them.
const SESSIONS: usize = 24;
/// Steps per episode: several chunks each (the tiny model's L is 3).
const STEPS: u64 = 24;
/// A paced step, so that a kill or a drain falls mid-episode.
const PACE: Duration = Duration::from_millis(15);
/// The child processes read their config from this variable.
const REPLICA_CONFIG: &str = "FIBVLA_FLEET_REPLICA_CONFIG";

/// The child side: a replica serving until SIGTERM (then draining, as
/// `fibvla serve` does) or SIGKILL, when the fleet test starts this binary
/// with `REPLICA_CONFIG` set. Without it (a plain test run) it returns at
/// once, which is why it is a plain test and not an ignored one.
#[test]
fn replica_process() {
    let Some(path) = std::env::var_os(REPLICA_CONFIG) else {
        return;
    };
    let config = ServerConfig::load(Some(&PathBuf::from(path))).expect("the replica's config");
    // A test killed outright leaves no replica behind.
    let parent = std::os::unix::process::parent_id();
    std::thread::spawn(move || loop {
        std::thread::sleep(Duration::from_millis(200));
        if std::os::unix::process::parent_id() != parent {
            std::process::exit(1);
        }
    });
    // The drains' handoff summaries (gRPC's, Zenoh's), read back by the
    // handoff phases.
    let _ = tracing_subscriber::fmt()
        .json()
        .with_env_filter("warn,fibvla::serve=info,fibvla::transport::zenoh::handoff=info")
        .with_writer(std::io::stderr)
        .try_init();
    let rt = tokio::runtime::Runtime::new().expect("a runtime");
    rt.block_on(async move {
        let server = fibvla::serve::RunningServer::start(config)
            .await
            .expect("the replica starts");
        server
            .run_until(sigterm(), sigterm())
            .await
            .expect("the replica runs and stops cleanly");
    });
}

async fn sigterm() {
    let mut s = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("a SIGTERM handler");
    s.recv().await;
}

/// The tiny model's server config for a replica or the reference: gRPC and
/// HTTP only, one request per model call (so that the batch a request
/// shares cannot change a bit of its chunk). The replicas also queue
/// without bound in practice: the sessions answer every chunk (replay
/// semantics, for exact comparison), and a slow machine must only make
/// them late, never refused.
fn config(ckpt: &Path) -> ServerConfig {
    let mut c = test_config(ckpt);
    c.openpi.listen = String::new();
    c.zenoh.enabled = false;
    c.engine.max_batch = 1;
    c
}

struct Replica {
    name: String,
    grpc: u16,
    http: u16,
    child: Child,
}

impl Replica {
    /// Starts replica `name` on these ports (a fresh pair when None), with
    /// the settings of [`config`].
    fn spawn(name: &str, ckpt: &Path, ports: Option<(u16, u16)>) -> Self {
        Self::spawn_with(name, ckpt, ports, "")
    }

    /// As [`Replica::spawn`], with more `[fleet]` settings.
    fn spawn_with(name: &str, ckpt: &Path, ports: Option<(u16, u16)>, fleet: &str) -> Self {
        let (grpc, http) = ports.unwrap_or_else(|| (free_port(), free_port()));
        let toml = format!(
            "[model]\ncheckpoint = {ckpt:?}\n[engine]\nmax_batch = 1\nqueue_capacity = 4096\n\
             [grpc]\nlisten = \"127.0.0.1:{grpc}\"\n[http]\nlisten = \"127.0.0.1:{http}\"\n\
             [openpi]\nlisten = \"\"\n[zenoh]\nenabled = false\n[log]\nlevel = \"warn\"\n\
             [fleet]\nreplica = {name:?}\ndrain_timeout_s = 30.0\n{fleet}\n",
            ckpt = ckpt.display().to_string(),
        );
        Self::spawn_config(name, &toml, grpc, http)
    }

    /// Starts replica `name` on this config text (its gRPC and HTTP ports
    /// as the text names them).
    fn spawn_config(name: &str, toml: &str, grpc: u16, http: u16) -> Self {
        let dir = scratch().join("fleet");
        std::fs::create_dir_all(&dir).expect("fleet scratch dir");
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, toml).expect("write config");
        let log = std::fs::File::create(dir.join(format!("{name}.log"))).expect("log file");
        let child = Command::new(std::env::current_exe().expect("the test binary"))
            .args(["--exact", "fleet::replica_process", "--nocapture"])
            .env(REPLICA_CONFIG, &path)
            .stdout(log.try_clone().expect("log handle"))
            .stderr(log)
            .spawn()
            .expect("the replica process starts");
        Self {
            name: name.into(),
            grpc,
            http,
            child,
        }
    }

    fn log_path(&self) -> PathBuf {
        scratch().join("fleet").join(format!("{}.log", self.name))
    }

    async fn wait_ready(&self) {
        let deadline = Instant::now() + Duration::from_secs(120);
        while http_status(self.http, "/readyz").await != Some(200) {
            assert!(
                Instant::now() < deadline,
                "replica {} never ready",
                self.name
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill {sig} {}", self.name);
    }

    async fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "replica {} did not exit",
                self.name
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A GET's status, or None while nothing listens.
async fn http_status(port: u16, path: &str) -> Option<u16> {
    let host = format!("127.0.0.1:{port}");
    let s = tokio::net::TcpStream::connect(&host).await.ok()?;
    let raw = fibvla_tests::http1::exchange(s, &fibvla_tests::http1::get_request(&host, path, ""))
        .await
        .ok()?;
    fibvla_tests::http1::Response::parse(&raw)
        .ok()
        .map(|r| r.status())
}

/// HAProxy with the shipped config, its three server slots pointed at
/// these (grpc, http) ports.
struct Balancer {
    url: String,
    admin: PathBuf,
    log: PathBuf,
    child: Child,
}

impl Balancer {
    fn spawn(slots: [(u16, u16); 3]) -> Self {
        let haproxy = ["/usr/sbin/haproxy", "/usr/local/sbin/haproxy"]
            .into_iter()
            .find(|p| Path::new(p).exists())
            .expect("haproxy is missing: run scripts/setup-test-env.sh (scripts/test does)");
        let port = free_port();
        let dir = scratch().join("fleet");
        std::fs::create_dir_all(&dir).expect("fleet scratch dir");
        let admin = dir.join("haproxy.sock");
        let log_path = dir.join("haproxy.log");
        let log = std::fs::File::create(&log_path).expect("log file");
        let mut cmd = Command::new(haproxy);
        cmd.arg("-db")
            .arg("-f")
            .arg(repo_root().join("docker/haproxy.cfg"))
            .env("FIBVLA_LB_LISTEN", format!("127.0.0.1:{port}"))
            .env("FIBVLA_LB_ADMIN", &admin)
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log handle"))
            .stderr(log);
        for (i, (grpc, http)) in slots.iter().enumerate() {
            cmd.env(format!("FIBVLA_R{}", i + 1), format!("127.0.0.1:{grpc}"))
                .env(format!("FIBVLA_R{}_HTTP_PORT", i + 1), http.to_string());
        }
        let child = cmd.spawn().expect("haproxy starts");
        Self {
            url: format!("http://127.0.0.1:{port}"),
            admin,
            log: log_path,
            child,
        }
    }

    /// One runtime API command's answer.
    async fn admin(&self, command: &str) -> String {
        let mut s = tokio::net::UnixStream::connect(&self.admin)
            .await
            .expect("the HAProxy admin socket");
        s.write_all(format!("{command}\n").as_bytes())
            .await
            .expect("admin command");
        let mut out = String::new();
        s.read_to_string(&mut out).await.expect("admin answer");
        out
    }

    /// Each server slot's state as `show stat` names it (UP, DOWN, MAINT, NOLB, ...).
    async fn states(&self) -> BTreeMap<String, String> {
        let stat = self.admin("show stat").await;
        stat.lines()
            .filter_map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (f.len() > 17 && f[0] == "replicas" && f[1].starts_with('r'))
                    .then(|| (f[1].to_string(), f[17].to_string()))
            })
            .collect()
    }

    /// Waits until slot `server` is in a state starting with `state`.
    async fn wait_state(&mut self, server: &str, state: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        let mut states = BTreeMap::new();
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                panic!("haproxy exited ({status}); see {}", self.log.display());
            }
            if std::fs::metadata(&self.admin).is_ok() {
                states = self.states().await;
                if states.get(server).is_some_and(|s| s.starts_with(state)) {
                    return;
                }
            }
            assert!(
                Instant::now() < deadline,
                "HAProxy never saw {server} {state}: {states:?}; see {}",
                self.log.display()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

impl Drop for Balancer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn open_request(k: usize) -> pb::OpenSessionRequest {
    pb::OpenSessionRequest {
        instruction: "find the ball".into(),
        seed: Some(k as u64),
        every_chunk: Some(true),
        ..Default::default()
    }
}

/// An opened session and the replica that holds it.
struct Opened {
    k: usize,
    client: PolicyClient,
    session: fibvla_client::Session,
}

async fn open(url: &str, k: usize) -> Result<Opened, fibvla_client::ClientError> {
    let mut client = PolicyClient::connect(url, ConnectOptions::default()).await?;
    let session = client.open_session(open_request(k)).await?;
    Ok(Opened { k, client, session })
}

/// What one streamed episode got: its chunks' actions, in order, or the
/// error that ended it after those.
struct Episode {
    chunks: Vec<Vec<f32>>,
    error: Option<String>,
    first_chunk: Option<Instant>,
}

/// Streams `steps` observations (paced by `pace`) and collects the chunks.
async fn run_episode(o: &mut Opened, steps: u64, pace: Duration) -> Episode {
    let id = o.session.id.clone();
    let (tx, mut rx) = match o.client.stream_session(&id).await {
        Ok(pair) => pair,
        Err(e) => {
            return Episode {
                chunks: Vec::new(),
                error: Some(e.to_string()),
                first_chunk: None,
            }
        }
    };
    let sender = tokio::spawn(async move {
        for step in 0..steps {
            if tx.send(tiny_obs(&id, step)).await.is_err() {
                break;
            }
            if !pace.is_zero() {
                tokio::time::sleep(pace).await;
            }
        }
    });
    let mut chunks = Vec::new();
    let mut first_chunk = None;
    let error = loop {
        match rx.next().await {
            Ok(Some(c)) => {
                first_chunk.get_or_insert_with(Instant::now);
                chunks.push(c.actions);
            }
            Ok(None) => break None,
            Err(e) => break Some(e.to_string()),
        }
    };
    sender.abort();
    if error.is_none() {
        // A replica drains only once its sessions are closed.
        let _ = o.client.close(&o.session.id).await;
    }
    Episode {
        chunks,
        error,
        first_chunk,
    }
}

/// Every session's chunks from one in-process server: what the fleet must
/// reproduce bit for bit. Computed once for both fleet tests.
async fn reference(ckpt: &Path) -> Arc<Vec<Vec<Vec<f32>>>> {
    static ONCE: tokio::sync::OnceCell<Arc<Vec<Vec<Vec<f32>>>>> =
        tokio::sync::OnceCell::const_new();
    ONCE.get_or_init(|| async { Arc::new(compute_reference(ckpt).await) })
        .await
        .clone()
}

async fn compute_reference(ckpt: &Path) -> Vec<Vec<Vec<f32>>> {
    let server = TestServer::start(config(ckpt)).await;
    let mut out = Vec::new();
    for k in 0..SESSIONS {
        let mut o = open(&server.grpc_url, k).await.expect("reference session");
        let ep = run_episode(&mut o, STEPS, Duration::ZERO).await;
        assert!(ep.error.is_none(), "reference: {:?}", ep.error);
        out.push(ep.chunks);
    }
    server.stop().await;
    out
}

/// Opens sessions `ks` one after another through the balancer (so that
/// round-robin places them evenly), returning them with their replicas.
async fn open_all(url: &str, ks: impl IntoIterator<Item = usize>) -> Vec<Opened> {
    let mut out = Vec::new();
    for k in ks {
        out.push(open(url, k).await.expect("open through the balancer"));
    }
    out
}

fn replica_of(o: &Opened) -> String {
    o.session
        .replica
        .clone()
        .expect("the reply names its replica")
}

fn assert_no_error(o: &Opened, ep: &Episode) {
    assert!(
        ep.error.is_none(),
        "session {} on {}: {:?}",
        o.k,
        replica_of(o),
        ep.error
    );
}

fn per_replica(sessions: &[Opened]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for o in sessions {
        *m.entry(replica_of(o)).or_default() += 1;
    }
    m
}

/// A session opened again after an error: when the open was answered, and
/// its episode.
type Reopened = (Opened, Instant, Episode);

/// Runs every session's episode concurrently. With `reopen_at` (a
/// balancer URL), a session whose episode ends in an error opens a new one
/// through it and runs that episode too, as a robot's client would.
async fn run_all(
    sessions: Vec<Opened>,
    pace: Duration,
    reopen_at: Option<&str>,
) -> Vec<(Opened, Episode, Option<Reopened>)> {
    let tasks: Vec<_> = sessions
        .into_iter()
        .map(|mut o| {
            let reopen_at = reopen_at.map(str::to_string);
            tokio::spawn(async move {
                let ep = run_episode(&mut o, STEPS, pace).await;
                let again = match (&ep.error, reopen_at) {
                    (Some(_), Some(url)) => {
                        let mut again = open(&url, o.k).await.expect("reopen on a live replica");
                        let opened = Instant::now();
                        let ep2 = run_episode(&mut again, STEPS, pace).await;
                        Some((again, opened, ep2))
                    }
                    _ => None,
                };
                (o, ep, again)
            })
        })
        .collect();
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.expect("an episode task"));
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_fleet_behind_haproxy_is_bit_exact_spreads_sessions_and_survives_a_kill_and_a_drain() {
    let ckpt = checkpoint(&CkptSpec::tiny("fibvla"));
    let expected = reference(&ckpt).await;
    let mut replicas: Vec<Replica> = ["r1", "r2", "r3"]
        .iter()
        .map(|n| Replica::spawn(n, &ckpt, None))
        .collect();
    for r in &replicas {
        r.wait_ready().await;
    }
    let slots = [0, 1, 2].map(|i| (replicas[i].grpc, replicas[i].http));
    let mut lb = Balancer::spawn(slots);
    for s in ["r1", "r2", "r3"] {
        lb.wait_state(s, "UP").await;
    }
    let mut report = serde_json::Map::new();

    // 1. Placement and affinity: 24 sessions spread evenly, each session's
    //    chunks equal the single server's.
    let sessions = open_all(&lb.url, 0..SESSIONS).await;
    let spread = per_replica(&sessions);
    assert_eq!(spread.len(), 3, "every replica takes sessions: {spread:?}");
    for (r, n) in &spread {
        let mean = SESSIONS as f64 / 3.0;
        assert!(
            (*n as f64 - mean).abs() <= 0.25 * mean,
            "replica {r} holds {n} of {SESSIONS} sessions: {spread:?}"
        );
    }
    let mut bit_exact = true;
    for (o, ep, _) in run_all(sessions, Duration::ZERO, None).await {
        assert!(ep.error.is_none(), "session {}: {:?}", o.k, ep.error);
        bit_exact &= ep.chunks == expected[o.k];
        assert_eq!(
            ep.chunks, expected[o.k],
            "session {} through the fleet",
            o.k
        );
    }
    report.insert("per_replica".into(), serde_json::json!(spread));

    // An independent client through the same balancer: grpcio marks its
    // calls with the header from the OpenSession reply (an Infer that
    // reached another replica would answer NOT_FOUND, not the NaN error).
    let addr = lb.url.trim_start_matches("http://").to_string();
    let out = tokio::task::spawn_blocking(move || {
        let script = repo_root().join("tests/python/grpc_peer.py");
        run_python(
            &script,
            &["--server", &addr, "--steps", "12"],
            Duration::from_secs(120),
        )
    })
    .await
    .expect("the Python peer");
    let v: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).expect("the peer's JSON");
    assert_eq!(v["chunk_steps"], serde_json::json!([0, 3, 6, 9]), "{v}");
    assert_eq!(v["bad_code"], "INVALID_ARGUMENT", "{v}");
    assert_eq!(v["session_header"], true, "{v}");
    assert!(
        ["r1", "r2", "r3"].contains(&v["replica_header"].as_str().unwrap_or_default()),
        "{v}"
    );

    // 2. A replica killed mid-episode: the others' sessions never see an
    //    error; the killed one's clients open a new session (a new episode)
    //    through the balancer, which places it on a live replica.
    let sessions = open_all(&lb.url, 0..SESSIONS).await;
    let victim = "r2";
    let on_victim = sessions.iter().filter(|o| replica_of(o) == victim).count();
    assert!(on_victim > 0);
    let url = lb.url.clone();
    let run = tokio::spawn(async move { run_all(sessions, PACE, Some(&url)).await });
    tokio::time::sleep(PACE * (STEPS as u32) / 3).await;
    replicas[1].child.kill().expect("SIGKILL r2");
    let killed = Instant::now();
    let mut others_errors = 0;
    let mut recover_s: f64 = 0.0;
    let mut first_chunk_s: f64 = 0.0;
    for (o, ep, again) in run.await.expect("the episodes") {
        if replica_of(&o) != victim {
            others_errors += usize::from(ep.error.is_some());
            assert_no_error(&o, &ep);
            assert_eq!(ep.chunks, expected[o.k]);
            continue;
        }
        let error = ep.error.expect("a session on the killed replica is told");
        // The chunks it got before the kill are still the right ones.
        assert_eq!(ep.chunks[..], expected[o.k][..ep.chunks.len()], "{error}");
        let (again, opened, ep2) = again.expect("a new session after the error");
        assert_ne!(replica_of(&again), victim);
        assert!(ep2.error.is_none(), "{:?}", ep2.error);
        assert_eq!(
            ep2.chunks,
            expected[o.k],
            "the new episode on {}",
            replica_of(&again)
        );
        let first = ep2.first_chunk.expect("a chunk in the new episode");
        recover_s = recover_s.max(opened.duration_since(killed).as_secs_f64());
        first_chunk_s = first_chunk_s.max(first.duration_since(killed).as_secs_f64());
    }
    // Generous: a functional bound on a loaded 2-core box; the figure
    // itself is measured by scripts/fleet.sh.
    assert!(recover_s < 10.0, "recovery took {recover_s:.2} s");
    lb.wait_state(victim, "DOWN").await;

    // 3. Drain: SIGTERM to r1 mid-episode. Its sessions finish there with
    //    every chunk, new sessions go to the others, and it exits once its
    //    sessions are closed.
    let sessions = open_all(&lb.url, 0..SESSIONS).await;
    let drained = "r1";
    let on_drained = sessions.iter().filter(|o| replica_of(o) == drained).count();
    assert!(on_drained > 0, "{:?}", per_replica(&sessions));
    let run = tokio::spawn(run_all(sessions, PACE, None));
    tokio::time::sleep(PACE * (STEPS as u32) / 3).await;
    replicas[0].signal("-TERM");
    lb.wait_state(drained, "NOLB").await;
    let late = open_all(&lb.url, 0..4).await;
    for o in &late {
        assert_ne!(
            replica_of(o),
            drained,
            "a new session on the draining replica"
        );
    }
    let mut drain_lost_chunks = 0;
    for (o, ep, _) in run.await.expect("the episodes") {
        assert_no_error(&o, &ep);
        drain_lost_chunks += expected[o.k].len().saturating_sub(ep.chunks.len());
        assert_eq!(
            ep.chunks,
            expected[o.k],
            "session {} on {}",
            o.k,
            replica_of(&o)
        );
    }
    for mut o in late {
        o.client.close(&o.session.id).await.expect("close");
    }
    let status = replicas[0].wait_exit(Duration::from_secs(30)).await;
    assert!(
        status.success(),
        "the drained replica exits cleanly: {status}"
    );

    // 4. Capacity added later: a new replica in the dead one's slot takes
    //    new sessions once HAProxy sees it ready.
    let added = Replica::spawn("r2b", &ckpt, Some(slots[1]));
    added.wait_ready().await;
    lb.wait_state(victim, "UP").await;
    let sessions = open_all(&lb.url, 0..4).await;
    let spread = per_replica(&sessions);
    assert!(spread.contains_key("r2b"), "{spread:?}");
    for mut o in sessions {
        o.client.close(&o.session.id).await.expect("close");
    }
    replicas.push(added);

    // 5. Handoff: a replica in r1's slot that hands its sessions through the
    //    balancer when drained. SIGTERM mid-episode: its sessions go on
    //    on the others, every chunk exact, no new session opened, and it
    //    exits as soon as they have moved.
    let handing = Replica::spawn_with(
        "r1h",
        &ckpt,
        Some(slots[0]),
        &format!("handoff_to = {:?}", lb.url),
    );
    handing.wait_ready().await;
    lb.wait_state("r1", "UP").await;
    let links = open_links(&lb.url, 0..SESSIONS).await;
    // An independent client too: grpcio follows its session's move by the
    // MOVED status's trailers alone.
    let addr = lb.url.trim_start_matches("http://").to_string();
    let python = handoff_peer("grpc_handoff_peer.py", &addr, "r1h").await;
    let on_handing: Vec<usize> = links
        .iter()
        .filter(|(_, l)| l.replica() == Some("r1h"))
        .map(|(k, _)| *k)
        .collect();
    assert!(!on_handing.is_empty(), "no session on r1h");
    let run = tokio::spawn(run_links(links, PACE));
    tokio::time::sleep(PACE * (STEPS as u32) / 3).await;
    let signalled = Instant::now();
    handing.signal("-TERM");
    let mut handing = handing;
    let status = handing.wait_exit(Duration::from_secs(30)).await;
    let exit_s = signalled.elapsed().as_secs_f64();
    assert!(
        status.success(),
        "the handing replica exits cleanly: {status}"
    );
    let mut moved_exact = true;
    for (k, link, ep) in run.await.expect("the episodes") {
        assert!(ep.error.is_none(), "session {k}: {:?}", ep.error);
        let moved = on_handing.contains(&k);
        assert_eq!(link.moves(), u64::from(moved), "session {k}'s moves");
        if moved {
            assert_ne!(link.replica(), Some("r1h"), "session {k} still names r1h");
        }
        moved_exact &= ep.chunks == expected[k];
        assert_eq!(ep.chunks, expected[k], "session {k} (moved: {moved})");
        link.close().await;
    }
    let out = python.await.expect("the Python peer");
    let peer: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).expect("the peer's JSON");
    let due: Vec<u64> = (0..STEPS).step_by(3).collect();
    assert_eq!(peer["chunk_steps"], serde_json::json!(due), "{peer}");
    assert_eq!(peer["moves"].as_array().map(Vec::len), Some(1), "{peer}");
    assert_ne!(peer["moves"][0]["replica"], "r1h", "{peer}");
    let summary = handoff_summary(&handing.log_path());
    assert_eq!(
        summary["moved"].as_u64(),
        Some(on_handing.len() as u64 + 1),
        "{summary}"
    );
    assert_eq!(summary["stayed"].as_u64(), Some(0), "{summary}");
    let bytes = summary["bytes"].as_u64().unwrap_or(0);
    report.insert(
        "handoff".into(),
        serde_json::json!({
            "built": "a drained replica hands each session through the balancer to another replica; the client follows it (MOVED status) and it continues bit-exact",
            "sessions": on_handing.len() + 1,
            "python_peer_followed": peer["moves"].clone(),
            "bit_exact": moved_exact,
            "bytes_per_session": bytes as f64 / (on_handing.len() + 1) as f64,
            "max_ms_per_session": summary["max_ms"],
            "max_hold_ms": summary["max_hold_ms"],
            "max_import_ms": summary["max_import_ms"],
            "sigterm_to_exit_s": exit_s,
        }),
    );
    replicas.push(handing);

    if let Some(path) = std::env::var_os("FIBVLA_FLEET_REPORT") {
        let back = Replica::spawn("r1b", &ckpt, Some(slots[0]));
        back.wait_ready().await;
        lb.wait_state("r1", "UP").await;
        replicas.push(back);
        report.insert("replicas".into(), 3.into());
        report.insert("sessions".into(), SESSIONS.into());
        report.insert("bit_exact".into(), bit_exact.into());
        report.insert("others_errors".into(), others_errors.into());
        // From the kill to the new session opened on a live replica, and
        // to its first chunk (which waits behind the model's queue).
        report.insert("recover_s".into(), recover_s.into());
        report.insert("first_chunk_s".into(), first_chunk_s.into());
        report.insert("drain_lost_chunks".into(), drain_lost_chunks.into());
        report.insert("chunks_per_s".into(), throughput(&mut lb).await);
        for (key, value) in report {
            add_to_report(&path, &key, value);
        }
    }
}

/// Opens sessions `ks` one after another through the balancer as
/// [`Link`]s, the client that follows a moved session.
async fn open_links(url: &str, ks: impl IntoIterator<Item = usize>) -> Vec<(usize, Link)> {
    let mut out = Vec::new();
    for k in ks {
        let (link, _) = Link::grpc(url, None, open_request(k))
            .await
            .expect("open through the balancer");
        out.push((k, link));
    }
    out
}

/// Every link's episode, concurrently: an observation per step (paced),
/// a chunk awaited at every due step.
async fn run_links(links: Vec<(usize, Link)>, pace: Duration) -> Vec<(usize, Link, Episode)> {
    let tasks: Vec<_> = links
        .into_iter()
        .map(|(k, mut link)| {
            tokio::spawn(async move {
                let mut chunks = Vec::new();
                let mut error = None;
                let mut next_due = 0;
                for step in 0..STEPS {
                    if let Err(e) = link.send(tiny_obs("", step)).await {
                        error = Some(e.to_string());
                        break;
                    }
                    if step == next_due {
                        match link.next_chunk(Duration::from_secs(60)).await {
                            Ok(c) => {
                                next_due = c.next_step;
                                chunks.push(c.actions);
                            }
                            Err(e) => {
                                error = Some(e.to_string());
                                break;
                            }
                        }
                    }
                    tokio::time::sleep(pace).await;
                }
                let ep = Episode {
                    chunks,
                    error,
                    first_chunk: None,
                };
                (k, link, ep)
            })
        })
        .collect();
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.expect("an episode task"));
    }
    out
}

/// Starts a Python handoff peer (`tests/python/SCRIPT`) against `server`,
/// its session opened on `replica`, paced at 0.15 s a step; returns once
/// the peer says its session is open, with the task that yields its output.
async fn handoff_peer(
    script: &str,
    server: &str,
    replica: &str,
) -> tokio::task::JoinHandle<String> {
    let ready = scratch().join("fleet").join(format!("{script}-open"));
    let _ = std::fs::remove_file(&ready);
    let script = repo_root().join("tests/python").join(script);
    let args: Vec<String> = [
        "--server",
        server,
        "--replica",
        replica,
        "--pace",
        "0.15",
        "--ready-file",
        &ready.display().to_string(),
    ]
    .map(String::from)
    .to_vec();
    let python = tokio::task::spawn_blocking(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        run_python(&script, &args, Duration::from_secs(180))
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    while !ready.exists() {
        assert!(
            Instant::now() < deadline,
            "the Python peer never opened its session"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    python
}

/// The draining replica's handoff summary, from its JSON log.
fn handoff_summary(log: &Path) -> serde_json::Value {
    log_fields(log, "handed the open sessions to other replicas")
}

/// The fields of the JSON log line of `log` whose message is `message`.
fn log_fields(log: &Path, message: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(log).expect("the replica's log");
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| v["fields"].clone())
        .find(|f| f["message"] == message)
        .unwrap_or_else(|| panic!("no {message:?} in {}", log.display()))
}

/// Sets `key` in the JSON object in `path` (both fleet tests write there).
fn add_to_report(path: &std::ffi::OsStr, key: &str, value: serde_json::Value) {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _held = LOCK.lock().unwrap_or_else(|p| p.into_inner());
    let mut report: serde_json::Map<String, serde_json::Value> = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    report.insert(key.into(), value);
    std::fs::write(path, serde_json::Value::Object(report).to_string())
        .expect("write the fleet report");
}

/// Chunks/s of 24 unpaced sessions with 1, 2 and 3 replicas in service
/// (the others put in maintenance through the runtime API). On 2 cores
/// this shows the overhead of spreading, not a speed-up.
async fn throughput(lb: &mut Balancer) -> serde_json::Value {
    let slots = ["r1", "r2", "r3"];
    let mut out = serde_json::Map::new();
    for n in 1..=3 {
        for (i, s) in slots.iter().enumerate() {
            let state = if i < n { "ready" } else { "maint" };
            lb.admin(&format!("set server replicas/{s} state {state}"))
                .await;
        }
        let started = Instant::now();
        let sessions = open_all(&lb.url, 0..SESSIONS).await;
        let chunks: usize = run_all(sessions, Duration::ZERO, None)
            .await
            .iter()
            .map(|(_, ep, _)| ep.chunks.len())
            .sum();
        out.insert(
            n.to_string(),
            (chunks as f64 / started.elapsed().as_secs_f64()).into(),
        );
    }
    serde_json::Value::Object(out)
}
