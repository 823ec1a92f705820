//! The queryables: `info`, `open`, `infer`, `reset` and `close`, and
//! keys that name no single valid session.

use super::{close, get, infer, info, key, open, peer, reset, seeded, PREFIX};
use crate::grpc as g;
use fibvla_proto::v1 as pb;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::TestServer;
use prost::Message;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queryables_info_open_infer_reset_close() {
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    // info: what gRPC GetInfo says.
    let zi = info(&z).await;
    let gi = g::client(&server.grpc_url).await.info().await.unwrap();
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
    let c = infer(&z, "q-2", &tiny_obs("q-2", 0)).await.unwrap();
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
        let c = infer(&z, s, &tiny_obs(s, step)).await.unwrap();
        assert_eq!(c.start_step, step);
        assert_eq!((c.aligned, c.next_step), (aligned, next), "step {step}");
        assert_eq!(c.actions.len(), 350);
    }
    // The session's body may leave session_id empty: the key names it.
    let mut anon = tiny_obs("", 8);
    anon.session_id.clear();
    assert_eq!(infer(&z, s, &anon).await.unwrap().start_step, 8);

    // reset: the history is gone (step 0 again is accepted) and the same
    // seed gives the same chunk, equal to gRPC's for the same input.
    assert_eq!(reset(&z, s).await.unwrap(), Vec::<u8>::new());
    let a = infer(&z, s, &tiny_obs(s, 0)).await.unwrap();
    reset(&z, s).await.unwrap();
    let b = infer(&z, s, &tiny_obs(s, 0)).await.unwrap();
    assert_eq!(a.actions, b.actions);
    let mut g = g::client(&server.grpc_url).await;
    let gs = g.open_session(seeded("open the drawer")).await.unwrap();
    let gc = g.infer(tiny_obs(&gs.id, 0)).await.unwrap();
    assert_eq!(a.actions, gc.actions, "Zenoh /infer and gRPC Infer differ");

    // close: then everything about the session is not_found.
    assert_eq!(close(&z, s).await.unwrap(), Vec::<u8>::new());
    assert!(!server.engine().has_session(s));
    let e = infer(&z, s, &tiny_obs(s, 1)).await.unwrap_err();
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
    let e = infer(&z, "ghost", &tiny_obs("ghost", 0)).await.unwrap_err();
    assert_eq!(e.code, "not_found", "{e:?}");
    assert!(e.message.contains("no open session \"ghost\""), "{e:?}");
    assert_eq!(e.session_id, "ghost");
    assert!(!server.engine().has_session("ghost"));

    // Keys that do not name one valid session are refused, not fanned out.
    let e = get(
        &z,
        &format!("{PREFIX}/*/infer"),
        Some(tiny_obs("x", 0).encode_to_vec()),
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
    let e = infer(&z, "q-2", &tiny_obs("q-other", 1)).await.unwrap_err();
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(e.message.contains("session_id"), "{e:?}");
    z.close().await.unwrap();
    server.stop().await;
}
