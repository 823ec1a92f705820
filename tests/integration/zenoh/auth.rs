//! API keys as attachments, on queries, observations and the shipped
//! client.

use super::{decode, get, key, next, peer, put_obs, seeded, subscribe, PREFIX, WAIT};
use fibvla_client::link::{Link, LinkError};
use fibvla_proto::v1 as pb;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::{checkpoint, test_config, CkptSpec, TestServer};
use prost::Message;
use std::time::Duration;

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
        Some(tiny_obs(s, 0).encode_to_vec()),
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
    put_obs(&z, s, &tiny_obs(s, 0), None).await;
    let (e, _) = next::<pb::ErrorReply>(&errors, WAIT)
        .await
        .expect("an unauthenticated error");
    assert_eq!(e.code, "unauthenticated", "{e:?}");
    put_obs(&z, s, &tiny_obs(s, 0), Some("Bearer wrong")).await;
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
    put_obs(&z, s, &tiny_obs(s, 0), Some("Bearer s3cret-key")).await;
    let (c, _) = next::<pb::ActionChunk>(&actions, WAIT)
        .await
        .expect("a chunk with the key");
    assert_eq!(c.start_step, 0);
    let chunk = get(
        &z,
        &key(s, "infer"),
        Some(tiny_obs(s, 1).encode_to_vec()),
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
    link.send(tiny_obs("", 0)).await.unwrap();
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
