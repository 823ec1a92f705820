//! openpi's cases: hand-made msgpack frames on fresh connections, a plain
//! GET, and the Python client's error cases.

use super::{Matrix, IO_TIMEOUT};
use crate::openpi as op;
use fibvla_tests::http1;
use fibvla_tests::msgpack::{ndarray, openpi_obs};
use fibvla_tests::TestServer;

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

pub(super) async fn cases(server: &TestServer, m: &mut Matrix) {
    const T: &str = "openpi";
    // The Python cases (a plain `websockets` client with openpi_client's
    // msgpack_numpy) run meanwhile.
    let url = server.openpi_url.clone();
    let python =
        tokio::spawn(
            async move { op::python("openpi_errors.py", vec!["--url".into(), url]).await },
        );
    let addr = http1::host_port(&server.openpi_url);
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
        m.check(T, name, openpi_refusal(addr, &frame, mentions).await);
    }
    // A plain GET without the upgrade.
    let http = server.openpi_url.replace("ws://", "http://");
    let (status, _, _) = http1::get(&format!("{http}/")).await;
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
