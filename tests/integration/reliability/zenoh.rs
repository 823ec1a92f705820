//! Zenoh's cases: bad observations on `/obs` answered on `/error` while
//! the session goes on, and bad queries.

use super::{with_non_utf8_prompt, Matrix, IO_TIMEOUT};
use crate::zenoh as z;
use crate::zenoh::bad_input::{bad_inputs, Bad};
use fibvla_proto::v1 as pb;
use fibvla_tests::observation::tiny_obs;
use fibvla_tests::TestServer;
use prost::Message;
use std::time::Duration;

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

pub(super) async fn cases(server: &TestServer, m: &mut Matrix) {
    const T: &str = "Zenoh";
    let zs = z::peer(&server.zenoh_endpoint).await;
    let s = "rel-victim";
    let actions = z::subscribe(&zs, s, "actions").await;
    let errors = z::subscribe(&zs, s, "error").await;
    z::open(&zs, s, z::seeded("victim"))
        .await
        .expect("open the zenoh victim");
    let good = |step| tiny_obs(s, step).encode_to_vec();
    z::put(&zs, s, good(0), z::protobuf(), None).await;
    z::next::<pb::ActionChunk>(&actions, IO_TIMEOUT)
        .await
        .expect("the first chunk");
    let mut step = 0u64;
    let extra = |step: u64| {
        let mut rgba = tiny_obs(s, step);
        let i = &mut rgba.images[0];
        (i.width, i.height) = (4, 4);
        i.data = Some(pb::image::Data::RawRgb(vec![7u8; 4 * 4 * 4].into()));
        let mut bad_prompt = tiny_obs(s, step);
        bad_prompt.prompt = None;
        let mut far = tiny_obs(s, step + 1_000_000);
        far.prompt = None;
        vec![
            Bad {
                name: "invalid UTF-8 prompt",
                code: "invalid_argument",
                mentions: "UTF-8",
                step: 0,
                payload: with_non_utf8_prompt(&bad_prompt),
                encoding: z::protobuf(),
            },
            Bad {
                name: "empty payload",
                code: "invalid_argument",
                mentions: "camera \"image\" is missing",
                step: 0,
                payload: Vec::new(),
                encoding: z::protobuf(),
            },
            Bad {
                name: "wrong channel count (raw RGBA bytes)",
                code: "invalid_argument",
                mentions: "raw_rgb",
                step,
                payload: rgba.encode_to_vec(),
                encoding: z::protobuf(),
            },
            Bad {
                name: "step far in the future",
                code: "invalid_argument",
                mentions: "largest gap",
                step: step + 1_000_000,
                payload: far.encode_to_vec(),
                encoding: z::protobuf(),
            },
        ]
    };
    let kinds = bad_inputs(s, 1).len() + extra(1).len();
    for i in 0..kinds {
        step += 1;
        let mut all = bad_inputs(s, step);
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
    let mut nan = tiny_obs(fresh, 0);
    nan.state[1] = f32::NAN;
    z::put_obs(&zs, fresh, &nan, None).await;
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
    z::put_obs(&zs, odd, &tiny_obs(odd, 0), None).await;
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
    let r = z::infer(&zs, "rel-unknown", &tiny_obs("rel-unknown", 0)).await;
    m.check(
        T,
        "/infer: unknown session",
        query(r, "not_found", "no open session"),
    );
    let mut nan = tiny_obs(s, step + 1);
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
    let r = z::reset(&zs, "rel-unknown")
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
    z::close(&zs, s).await.expect("close the zenoh victim");
    if server.engine().has_session(fresh) {
        server.engine().close_session(fresh).ok();
    }
    zs.close().await.expect("zenoh close");
}
