//! The Zenoh fleet on loopback: two Zenoh routers in this process, meshed
//! (the replicas join one, the clients the other), and `fibvla serve`
//! replicas in fleet mode as child processes (client mode). Sessions are
//! opened by the shipped `Link`, which places each on the least loaded
//! replica; every chunk is compared bit for bit with the single
//! in-process server of the gRPC fleet test.
//!
//! With `FIBVLA_FLEET_REPORT=FILE` it also measures chunks/s with 1, 2
//! and 3 replicas and adds its figures to FILE under `"zenoh"`.

use super::{log_fields, open_request, reference, Replica, PACE, SESSIONS};
use fibvla::transport::zenoh::api as zenoh;
use fibvla_client::link::{Link, LinkError};
use fibvla_proto::v1 as pb;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::{checkpoint, free_port, CkptSpec};
use prost::Message;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};

const PREFIX: &str = "fibvla";
/// A chunk's wait on a loaded 2-core machine (every replica's sessions
/// unpaced at once).
const CHUNK_WAIT: Duration = Duration::from_secs(60);
/// Steps per episode: four chunks (the tiny model's L is 3), the first
/// four of the reference's (a chunk depends on the steps before it only).
const STEPS: u64 = 12;
/// Zenoh requests one episode makes: its open, each observation, its close.
const REQUESTS_PER_EPISODE: u64 = STEPS + 2;
/// Chunks in such an episode: at steps 0, 3, 6, 9.
const CHUNKS: usize = 4;

/// A Zenoh router in this process on a free loopback port, connected to
/// `peer` (another router) when given.
async fn router(peer: Option<&str>) -> (zenoh::Session, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut c = zenoh::Config::default();
    let connect = peer.map_or("[]".to_string(), |p| format!(r#"["{p}"]"#));
    for (k, v) in [
        ("mode", r#""router""#.to_string()),
        ("listen/endpoints", format!(r#"["{endpoint}"]"#)),
        ("connect/endpoints", connect),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
    ] {
        c.insert_json5(k, &v).expect("router config");
    }
    let s = zenoh::open(c).await.expect("a zenoh router opens");
    (s, endpoint)
}

/// Replica `name` in Zenoh fleet mode, a client of the router at `router`
/// (no gRPC; HTTP for readiness and metrics).
fn spawn(name: &str, ckpt: &Path, router: &str) -> Replica {
    spawn_with(name, ckpt, router, false)
}

/// As [`spawn`]; with `handoff`, a drain moves its sessions to the others.
fn spawn_with(name: &str, ckpt: &Path, router: &str, handoff: bool) -> Replica {
    let http = free_port();
    let toml = format!(
        "[model]\ncheckpoint = {ckpt:?}\n[engine]\nmax_batch = 1\nqueue_capacity = 4096\n\
         [grpc]\nlisten = \"\"\n[http]\nlisten = \"127.0.0.1:{http}\"\n[openpi]\nlisten = \"\"\n\
         [zenoh]\nmode = \"client\"\nlisten = []\nconnect = [{router:?}]\nfleet = true\n\
         handoff = {handoff}\n\
         [log]\nlevel = \"warn\"\n[fleet]\nreplica = {name:?}\ndrain_timeout_s = 30.0\n",
        ckpt = ckpt.display().to_string(),
    );
    Replica::spawn_config(name, &toml, 0, http)
}

/// The replicas whose fleet token the clients' router reports.
async fn announced(z: &zenoh::Session) -> BTreeSet<String> {
    tokens(z, &format!("{PREFIX}/@fleet/*")).await
}

/// The last chunk of each live token's key under `pattern`.
async fn tokens(z: &zenoh::Session, pattern: &str) -> BTreeSet<String> {
    let replies = z
        .liveliness()
        .get(pattern)
        .await
        .expect("a liveliness query");
    let mut out = BTreeSet::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            let key = s.key_expr().as_str();
            out.insert(key.rsplit('/').next().unwrap_or_default().to_string());
        }
    }
    out
}

/// Waits until the announced replicas are exactly `want`.
async fn wait_announced(z: &zenoh::Session, want: &[&str]) {
    let want: BTreeSet<String> = want.iter().map(|s| s.to_string()).collect();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let got = announced(z).await;
        if got == want {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "announced {got:?}, want {want:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

struct Opened {
    k: usize,
    link: Link,
    replica: String,
}

async fn open(endpoint: &str, k: usize) -> Opened {
    let (link, _) = Link::zenoh(endpoint, PREFIX, None, open_request(k))
        .await
        .unwrap_or_else(|e| panic!("session {k}: open through the fleet: {e}"));
    let replica = link
        .replica()
        .expect("a fleet session names its replica")
        .to_string();
    Opened { k, link, replica }
}

/// Opens sessions one after another (each open sees the previous one's
/// load, so they spread evenly).
async fn open_all(endpoint: &str, ks: impl IntoIterator<Item = usize>) -> Vec<Opened> {
    let mut out = Vec::new();
    let t = Instant::now();
    for k in ks {
        out.push(open(endpoint, k).await);
    }
    eprintln!(
        "zenoh fleet: {} opens in {:.2} s",
        out.len(),
        t.elapsed().as_secs_f64()
    );
    out
}

fn per_replica(sessions: &[Opened]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for o in sessions {
        *m.entry(o.replica.clone()).or_default() += 1;
    }
    m
}

/// One episode as the simulator's runner plays it: an observation per
/// step (paced), and at each due step the chunk for it.
struct Episode {
    chunks: Vec<Vec<f32>>,
    error: Option<LinkError>,
}

async fn run_steps(link: &mut Link, pace: Duration, steps: u64) -> Episode {
    let (mut chunks, mut due) = (Vec::new(), 0);
    for step in 0..steps {
        if let Err(e) = link.send(tiny_obs("", step)).await {
            return Episode {
                chunks,
                error: Some(e),
            };
        }
        if step >= due {
            match link.next_chunk(CHUNK_WAIT).await {
                Ok(c) => {
                    assert_eq!(c.start_step, step, "chunks come in step order");
                    due = c.next_step.max(step + 1);
                    chunks.push(c.actions);
                }
                Err(e) => {
                    return Episode {
                        chunks,
                        error: Some(e),
                    }
                }
            }
        }
        if !pace.is_zero() {
            tokio::time::sleep(pace).await;
        }
    }
    Episode {
        chunks,
        error: None,
    }
}

/// What one session's task came back with: the first episode, and after
/// a lost session the new one (when it was open again, on which replica,
/// and its episode).
struct Outcome {
    k: usize,
    replica: String,
    first: Episode,
    again: Option<(Instant, String, Episode)>,
    /// Moves the link followed, and the replica holding it at the end.
    moves: u64,
    last_replica: String,
}

impl Outcome {
    /// The first episode ended without an error (else the panic names the
    /// session, its replica and the error).
    fn assert_first_ok(&self) {
        assert!(
            self.first.error.is_none(),
            "session {} on {}: {:?}",
            self.k,
            self.replica,
            self.first.error
        );
    }
}

/// Runs every session's episode at once. A lost session is opened again
/// with `Link::reopen` (what `runner::run_episodes` does) and its episode
/// run from the start. Each link is closed at the end.
async fn run_all(sessions: Vec<Opened>, pace: Duration) -> Vec<Outcome> {
    run_all_steps(sessions, pace, STEPS).await
}

async fn run_all_steps(sessions: Vec<Opened>, pace: Duration, steps: u64) -> Vec<Outcome> {
    let tasks: Vec<_> = sessions
        .into_iter()
        .map(|mut o| {
            tokio::spawn(async move {
                let first = run_steps(&mut o.link, pace, steps).await;
                let mut again = None;
                if let Some(e) = &first.error {
                    if e.is_session_lost() {
                        let lost = LinkError::SessionLost {
                            session: o.link.session_id().to_string(),
                            reason: e.to_string(),
                        };
                        o.link.reopen(lost).await.expect("reopen on a live replica");
                        let at = Instant::now();
                        let replica = o.link.replica().unwrap_or_default().to_string();
                        let ep = run_steps(&mut o.link, pace, steps).await;
                        again = Some((at, replica, ep));
                    }
                }
                let moves = o.link.moves();
                let last_replica = o.link.replica().unwrap_or_default().to_string();
                o.link.close().await;
                Outcome {
                    k: o.k,
                    replica: o.replica,
                    first,
                    again,
                    moves,
                    last_replica,
                }
            })
        })
        .collect();
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.expect("an episode task"));
    }
    out
}

/// `fibvla_requests_total{transport="zenoh",code="ok"}` on a replica.
async fn zenoh_requests(r: &Replica) -> u64 {
    let (status, _, body) =
        fibvla_tests::http1::get(&format!("http://127.0.0.1:{}/metrics", r.http)).await;
    assert_eq!(status, 200);
    String::from_utf8_lossy(&body)
        .lines()
        .find(|l| l.starts_with("fibvla_requests_total{transport=\"zenoh\",code=\"ok\"}"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_zenoh_fleet_places_each_session_on_one_replica_and_survives_a_kill_and_a_drain() {
    let t0 = Instant::now();
    let phase =
        |what: &str| eprintln!("zenoh fleet: {what} at {:.1} s", t0.elapsed().as_secs_f64());
    let ckpt = checkpoint(&CkptSpec::tiny("fibvla"));
    // The reference's first chunks: those of a STEPS-step episode.
    let expected: Vec<Vec<Vec<f32>>> = reference(&ckpt)
        .await
        .iter()
        .map(|chunks| chunks[..CHUNKS].to_vec())
        .collect();
    phase("reference done");
    // Replicas on router A, clients on router B: every key crosses the
    // router-to-router link.
    let (_router_a, a) = router(None).await;
    let (probe, b) = router(Some(&a)).await;
    let report_path = std::env::var_os("FIBVLA_FLEET_REPORT");
    let mut report = serde_json::Map::new();
    let mut replicas: Vec<Replica> = Vec::new();
    let names = ["z1", "z2", "z3"];
    if report_path.is_some() {
        // Chunks/s with 1, 2 and 3 replicas: each added one takes its share.
        let mut rates = serde_json::Map::new();
        for (n, name) in names.iter().enumerate() {
            let r = spawn(name, &ckpt, &a);
            r.wait_ready().await;
            replicas.push(r);
            wait_announced(&probe, &names[..=n]).await;
            let started = Instant::now();
            let sessions = open_all(&b, 0..SESSIONS).await;
            let chunks: usize = run_all(sessions, Duration::ZERO)
                .await
                .iter()
                .map(|o| o.first.chunks.len())
                .sum();
            let rate = chunks as f64 / started.elapsed().as_secs_f64();
            rates.insert((n + 1).to_string(), rate.into());
        }
        report.insert("chunks_per_s".into(), rates.into());
    } else {
        replicas = names.iter().map(|n| spawn(n, &ckpt, &a)).collect();
        for r in &replicas {
            r.wait_ready().await;
        }
    }
    wait_announced(&probe, &names).await;
    phase("replicas announced");
    let before: Vec<u64> = futures::future::join_all(replicas.iter().map(zenoh_requests)).await;

    // 1. Placement: 24 sessions opened one after another spread evenly;
    //    every chunk equals the single server's; and each replica received
    //    its own sessions' requests only (with every replica subscribed to
    //    every session, each would count all of them).
    let sessions = open_all(&b, 0..SESSIONS).await;
    let spread = per_replica(&sessions);
    assert_eq!(spread.len(), 3, "every replica takes sessions: {spread:?}");
    let mean = SESSIONS as f64 / 3.0;
    for (r, n) in &spread {
        assert!(
            (*n as f64 - mean).abs() <= 0.25 * mean,
            "replica {r} holds {n} of {SESSIONS} sessions: {spread:?}"
        );
    }
    let mut bit_exact = true;
    for o in run_all(sessions, Duration::ZERO).await {
        o.assert_first_ok();
        bit_exact &= o.first.chunks == expected[o.k];
        assert_eq!(
            o.first.chunks, expected[o.k],
            "session {} on {}",
            o.k, o.replica
        );
    }
    for (i, r) in replicas.iter().enumerate() {
        let want = spread[&r.name] as u64 * REQUESTS_PER_EPISODE;
        // A close is counted just after it is answered.
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut got = zenoh_requests(r).await - before[i];
        while got != want && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(50)).await;
            got = zenoh_requests(r).await - before[i];
        }
        assert_eq!(
            got, want,
            "{}: Zenoh requests received (its own sessions' only)",
            r.name
        );
    }
    report.insert("per_replica".into(), serde_json::json!(spread));
    phase("placement done");

    // 2. A replica killed mid-episode: the others' sessions never see an
    //    error; the killed one's are told (their holder token goes) and
    //    reopen on a live replica, where a new episode is again exact.
    let sessions = open_all(&b, 0..SESSIONS).await;
    let victim = "z2";
    assert!(sessions.iter().any(|o| o.replica == victim));
    let run = tokio::spawn(run_all(sessions, PACE));
    tokio::time::sleep(PACE * (STEPS as u32) / 3).await;
    replicas[1].child.kill().expect("SIGKILL z2");
    let killed = Instant::now();
    let (mut others_errors, mut recover_s) = (0, 0.0_f64);
    for o in run.await.expect("the episodes") {
        if o.replica != victim {
            others_errors += usize::from(o.first.error.is_some());
            o.assert_first_ok();
            assert_eq!(o.first.chunks, expected[o.k]);
            continue;
        }
        let error = o
            .first
            .error
            .expect("a session on the killed replica is told");
        let text = error.to_string();
        assert!(error.is_session_lost(), "{text}");
        assert!(
            text.contains("sim-") && text.contains(victim),
            "names the session and the replica: {text}"
        );
        assert_eq!(
            o.first.chunks[..],
            expected[o.k][..o.first.chunks.len()],
            "{text}"
        );
        let (at, replica, ep) = o.again.expect("a new session after the loss");
        assert_ne!(replica, victim);
        assert!(ep.error.is_none(), "{:?}", ep.error);
        assert_eq!(ep.chunks, expected[o.k], "the new episode on {replica}");
        recover_s = recover_s.max(at.duration_since(killed).as_secs_f64());
    }
    assert!(recover_s < 2.0, "recovery took {recover_s:.2} s");
    wait_announced(&probe, &["z1", "z3"]).await;
    phase("kill done");

    // 3. Drain: SIGTERM to z1 mid-episode. It withdraws its token (new
    //    sessions go elsewhere), its sessions finish there with every
    //    chunk, and it exits once they are closed.
    let sessions = open_all(&b, 0..SESSIONS).await;
    let drained = "z1";
    let on_drained = sessions.iter().filter(|o| o.replica == drained).count();
    assert!(on_drained > 0, "{:?}", per_replica(&sessions));
    let run = tokio::spawn(run_all(sessions, PACE));
    tokio::time::sleep(PACE * (STEPS as u32) / 3).await;
    replicas[0].signal("-TERM");
    wait_announced(&probe, &["z3"]).await;
    let late = open_all(&b, 0..4).await;
    for o in &late {
        assert_ne!(o.replica, drained, "a new session on the draining replica");
    }
    let mut drain_lost_chunks = 0;
    for o in run.await.expect("the episodes") {
        o.assert_first_ok();
        drain_lost_chunks += expected[o.k].len().saturating_sub(o.first.chunks.len());
        assert_eq!(
            o.first.chunks, expected[o.k],
            "session {} on {}",
            o.k, o.replica
        );
    }
    for o in late {
        o.link.close().await;
    }
    let status = replicas[0].wait_exit(Duration::from_secs(30)).await;
    assert!(
        status.success(),
        "the drained replica exits cleanly: {status}"
    );

    // 4. Capacity added later: a new replica takes new sessions once it
    //    has announced itself.
    let added = spawn("z4", &ckpt, &a);
    added.wait_ready().await;
    wait_announced(&probe, &["z3", "z4"]).await;
    let sessions = open_all(&b, 0..4).await;
    let spread = per_replica(&sessions);
    assert!(spread.contains_key("z4"), "{spread:?}");
    for o in sessions {
        o.link.close().await;
    }
    // A plain Zenoh client on the documented layout, with no fleet logic:
    // each open is answered by exactly one replica (the one rendezvous
    // hashing picks), whose holder token names it, and the session's
    // queries are answered by that replica alone.
    let mut plain = BTreeSet::new();
    for k in 0..4 {
        let s = format!("plain-{k}");
        let opened = crate::zenoh::open(&probe, &s, open_request(k)).await;
        assert!(opened.is_ok(), "{s}: {opened:?}");
        let holders = tokens(&probe, &format!("{PREFIX}/{s}/holder/*")).await;
        assert_eq!(holders.len(), 1, "{s}: {holders:?}");
        plain.extend(holders);
        let obs = tiny_obs(&s, 0).encode_to_vec();
        let key = crate::zenoh::key(&s, "infer");
        let chunk = crate::zenoh::get(&probe, &key, Some(obs), None, "fibvla.v1.ActionChunk").await;
        let chunk: pb::ActionChunk = crate::zenoh::decode(chunk.expect("an infer reply"));
        assert_eq!(chunk.start_step, 0);
        assert!(crate::zenoh::close(&probe, &s).await.is_ok());
    }
    assert!(
        plain.is_subset(&["z3", "z4"].map(String::from).into()),
        "{plain:?}"
    );
    replicas.push(added);
    phase("added replica done");

    // 5. Handoff: z5, started with `[zenoh] handoff`, gets SIGTERM in the
    //    middle of its sessions' episodes. Each of them moves to a live
    //    replica and goes on there from the step it had reached: no lost
    //    session, no new episode, every chunk the single server's, and z5
    //    exits as soon as they are gone.
    let mover = spawn_with("z5", &ckpt, &a, true);
    mover.wait_ready().await;
    wait_announced(&probe, &["z3", "z4", "z5"]).await;
    let full: Vec<Vec<Vec<f32>>> = reference(&ckpt).await.to_vec();
    let long_steps = super::STEPS;
    // An independent client too: eclipse-zenoh follows its session's move
    // by the MOVED notice's two fields alone.
    let python = super::handoff_peer("zenoh_handoff_peer.py", &b, "z5").await;
    let sessions = open_all(&b, 0..SESSIONS / 2).await;
    let on_mover = sessions.iter().filter(|o| o.replica == "z5").count();
    assert!(on_mover > 0, "{:?}", per_replica(&sessions));
    let pace = 2 * PACE;
    let run = tokio::spawn(run_all_steps(sessions, pace, long_steps));
    tokio::time::sleep(pace * (long_steps as u32) / 3).await;
    mover.signal("-TERM");
    let signalled = Instant::now();
    let mut moved = 0u64;
    for o in run.await.expect("the episodes") {
        o.assert_first_ok();
        assert!(o.again.is_none(), "session {} was reopened", o.k);
        assert_eq!(
            o.first.chunks, full[o.k],
            "session {} (opened on {}, ended on {}, {} moves)",
            o.k, o.replica, o.last_replica, o.moves
        );
        if o.replica == "z5" {
            assert_eq!(o.moves, 1, "session {} followed one move", o.k);
            assert!(
                ["z3", "z4"].contains(&o.last_replica.as_str()),
                "{}",
                o.last_replica
            );
            moved += 1;
        } else {
            assert_eq!(o.moves, 0, "session {} on {} did not move", o.k, o.replica);
        }
    }
    let mut mover = mover;
    let status = mover.wait_exit(Duration::from_secs(30)).await;
    let exit_s = signalled.elapsed().as_secs_f64();
    assert!(
        status.success(),
        "the handing-off replica exits cleanly: {status}"
    );
    let out = python.await.expect("the Python peer");
    let peer: serde_json::Value =
        serde_json::from_str(out.lines().last().unwrap_or_default()).expect("the peer's JSON");
    let due: Vec<u64> = (0..long_steps).step_by(3).collect();
    assert_eq!(peer["chunk_steps"], serde_json::json!(due), "{peer}");
    assert_eq!(peer["moves"].as_array().map(Vec::len), Some(1), "{peer}");
    assert_ne!(peer["moves"][0]["replica"], "z5", "{peer}");
    moved += 1;
    let summary = log_fields(
        &mover.log_path(),
        "zenoh: handed the open sessions to other replicas",
    );
    assert_eq!(summary["moved"].as_u64(), Some(moved), "{summary}");
    assert_eq!(summary["stayed"].as_u64(), Some(0), "{summary}");
    let bytes = summary["bytes"].as_u64().unwrap_or(0) as f64 / moved.max(1) as f64;
    eprintln!(
        "zenoh fleet: {moved} sessions handed off, {bytes:.0} B each, at most {} ms each; \
         z5 exited {exit_s:.2} s after SIGTERM",
        summary["max_ms"]
    );
    report.insert(
        "handoff".into(),
        serde_json::json!({
            "sessions": moved,
            "bit_exact": true,
            "python_peer_followed": peer["moves"].clone(),
            "bytes_per_session": bytes,
            "max_ms_per_session": summary["max_ms"],
            "exit_s": exit_s,
        }),
    );
    phase("handoff done");

    if let Some(path) = report_path {
        report.insert("replicas".into(), 3.into());
        report.insert("sessions".into(), SESSIONS.into());
        report.insert("bit_exact".into(), bit_exact.into());
        report.insert("others_errors".into(), others_errors.into());
        report.insert("recover_s".into(), recover_s.into());
        report.insert("drain_lost_chunks".into(), drain_lost_chunks.into());
        report.insert(
            "routers".into(),
            "two, meshed: replicas on one, clients on the other".into(),
        );
        super::add_to_report(&path, "zenoh", serde_json::Value::Object(report));
    }
}
