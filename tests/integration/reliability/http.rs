//! HTTP's cases: raw requests for what no route serves.

use super::{Matrix, IO_TIMEOUT};
use fibvla_tests::{http1, TestServer};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// One HTTP/1.1 request, raw; the status and body (status 0 when no
/// whole response came).
async fn http(addr: &str, request: &[u8]) -> (u16, String) {
    let run = async {
        let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
        // The server may answer and close before taking a large body.
        let _ = s.write_all(request).await;
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf).await;
        http1::Response::parse(&buf).map_or((0, String::new()), |r| (r.status(), r.text()))
    };
    tokio::time::timeout(IO_TIMEOUT, run)
        .await
        .expect("an HTTP answer in time")
}

pub(super) async fn cases(server: &TestServer, healthy: &str, m: &mut Matrix) {
    const T: &str = "HTTP";
    let addr = http1::host_port(&server.http_url);
    let get = |path: &str| http1::get_request("x", path, "");
    let mut big = format!(
        "POST /api/info HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
        8 << 20
    )
    .into_bytes();
    big.extend(std::iter::repeat_n(b'x', 8 << 20));
    let hindsight_cam = format!("/api/sessions/{healthy}/hindsight.png?camera=thermal");
    let cases: Vec<(&str, Vec<u8>, u16, &str)> = vec![
        ("unknown session", get("/api/sessions/does-not-exist"), 404, "no open session"),
        (
            "hindsight of an unknown session",
            get("/api/sessions/does-not-exist/hindsight.png"),
            404,
            "no open session",
        ),
        ("hindsight of an unknown camera", get(&hindsight_cam), 400, "thermal"),
        ("invalid UTF-8 in a session id", get("/api/sessions/%FF%FE"), 400, "UTF-8"),
        ("bad query value", get("/api/dashboard?window=abc"), 400, "window"),
        ("unknown route", get("/api/nope"), 404, "no route for /api/nope"),
        (
            "POST to a GET route",
            b"POST /api/sessions HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Length: 0\r\n\r\n".to_vec(),
            405,
            "",
        ),
        (
            "DELETE a session",
            format!("DELETE /api/sessions/{healthy} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").into_bytes(),
            405,
            "",
        ),
        ("oversize body (8 MiB) to a route without one", big, 405, ""),
        ("malformed request line", b"NOT HTTP AT ALL\r\n\r\n".to_vec(), 400, ""),
    ];
    for (name, req, status, mentions) in cases {
        let (got, body) = http(addr, &req).await;
        let r = if got != status {
            Err(format!("status {got}, expected {status}: {body:?}"))
        } else if !body.contains(mentions) {
            Err(format!("{body:?} does not mention {mentions:?}"))
        } else {
            Ok(())
        };
        m.check(T, name, r);
    }
}
