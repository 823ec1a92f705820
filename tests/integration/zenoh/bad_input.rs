//! Bad observations on `/obs`: each answered on `/error`, and the
//! session goes on as if they never came.

use super::{grpc_chunks, info, next, open, peer, protobuf, put, put_obs, seeded, subscribe, WAIT};
use fibvla::transport::zenoh::api::bytes::Encoding;
use fibvla_proto::v1 as pb;
use fibvla_tests::numeric::max_diff;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::TestServer;
use prost::Message;
use std::time::Duration;

/// One bad observation streamed on `/obs`: the code, what the message
/// names, and the step the `ErrorReply` carries.
pub(crate) struct Bad {
    pub(crate) name: &'static str,
    pub(crate) code: &'static str,
    pub(crate) mentions: &'static str,
    pub(crate) step: u64,
    pub(crate) payload: Vec<u8>,
    pub(crate) encoding: Encoding,
}

pub(crate) fn bad_inputs(s: &str, step: u64) -> Vec<Bad> {
    let mut nan = tiny_obs(s, step);
    nan.state[2] = f32::NAN;
    let mut missing = tiny_obs(s, step);
    missing.images.pop();
    let mut truncated = tiny_obs(s, step);
    if let Some(pb::image::Data::Jpeg(b)) = &truncated.images[0].data {
        let cut = b.slice(..b.len() / 2);
        truncated.images[0].data = Some(pb::image::Data::Jpeg(cut));
    }
    let bad = |name, code, mentions, step, m: pb::Observation| Bad {
        name,
        code,
        mentions,
        step,
        payload: m.encode_to_vec(),
        encoding: protobuf(),
    };
    vec![
        Bad {
            name: "not protobuf",
            code: "invalid_argument",
            mentions: "not a protobuf fibvla.v1.Observation",
            step: 0,
            payload: vec![0xff, 0xff, 0xff, 0x01],
            encoding: Encoding::ZENOH_BYTES,
        },
        Bad {
            name: "json encoding",
            code: "invalid_argument",
            mentions: "application/json",
            step: 0,
            payload: b"{\"step\": 1}".to_vec(),
            encoding: Encoding::APPLICATION_JSON,
        },
        bad("nan state", "invalid_argument", "state[2]", step, nan),
        bad(
            "missing camera",
            "invalid_argument",
            "missing",
            step,
            missing,
        ),
        bad(
            "truncated jpeg",
            "invalid_argument",
            "images[0]",
            step,
            truncated,
        ),
        bad(
            "other session",
            "invalid_argument",
            "session_id",
            step,
            tiny_obs("someone-else", step),
        ),
        bad(
            "repeated step",
            "failed_precondition",
            "repeats",
            step - 1,
            tiny_obs(s, step - 1),
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_payloads_get_an_error_reply_and_the_session_goes_on() {
    let server = TestServer::tiny("fibvla").await;
    let z = peer(&server.zenoh_endpoint).await;
    let s = "bad-1";
    let actions = subscribe(&z, s, "actions").await;
    let errors = subscribe(&z, s, "error").await;
    open(&z, s, seeded("robust")).await.unwrap();
    let mut chunks = Vec::new();
    for step in 0..10u64 {
        put_obs(&z, s, &tiny_obs(s, step), None).await;
        if step % 3 == 0 {
            let (c, _) = next::<pb::ActionChunk>(&actions, WAIT)
                .await
                .unwrap_or_else(|| panic!("no chunk for step {step}"));
            assert_eq!(c.start_step, step);
            chunks.push(c.actions);
        }
        if step == 0 {
            continue;
        }
        // Between good steps, every kind of bad one: each answered on
        // /error with its code, a message naming the problem, its step.
        let b = &bad_inputs(s, step + 1)[(step as usize - 1) % 7];
        put(&z, s, b.payload.clone(), b.encoding.clone(), None).await;
        let (e, enc) = next::<pb::ErrorReply>(&errors, WAIT)
            .await
            .unwrap_or_else(|| panic!("{}: no ErrorReply", b.name));
        assert_eq!(enc, "application/protobuf;fibvla.v1.ErrorReply");
        assert_eq!(e.code, b.code, "{}: {e:?}", b.name);
        assert!(
            e.message.contains(b.mentions),
            "{}: {e:?} does not mention {:?}",
            b.name,
            b.mentions
        );
        assert_eq!(
            (e.session_id.as_str(), e.step),
            (s, b.step),
            "{}: {e:?}",
            b.name
        );
    }
    assert_eq!(chunks.len(), 4);
    assert!(
        next::<pb::ActionChunk>(&actions, Duration::from_millis(300))
            .await
            .is_none()
    );
    // The bad observations left no trace: a clean run gives the same actions.
    let clean = grpc_chunks(&server.grpc_url, "robust", 10).await;
    let d = max_diff(&chunks, &clean);
    assert!(
        d < 1e-4,
        "chunks after bad inputs differ from a clean run by {d}"
    );

    // A key that names no valid session: the error goes to that key's /error.
    let odd = "a+b";
    let odd_errors = subscribe(&z, odd, "error").await;
    info(&z).await; // the subscription has reached the server
    put_obs(&z, odd, &tiny_obs(odd, 0), None).await;
    let (e, _) = next::<pb::ErrorReply>(&odd_errors, WAIT)
        .await
        .expect("an error for a+b");
    assert_eq!(e.code, "invalid_argument", "{e:?}");
    assert!(
        e.message.contains("fibvla/a+b/obs") && e.message.contains("session name"),
        "{e:?}"
    );
    assert!(!server.engine().has_session(odd));
    z.close().await.unwrap();
    server.stop().await;
}
