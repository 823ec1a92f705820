//! HTTP/1.1 by hand, for what a client library would hide or refuse:
//! raw requests over any stream, status lines and headers read as sent,
//! chunked bodies decoded.

use std::io;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

/// `host:port` of a URL of any scheme (the URL itself when it has none).
pub fn host_port(url: &str) -> &str {
    url.split_once("://").map_or(url, |(_, rest)| rest)
}

/// A GET that asks the server to close after answering; `headers` are
/// whole lines, each ending in CRLF.
pub fn get_request(host: &str, path: &str, headers: &str) -> Vec<u8> {
    format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n{headers}Connection: close\r\n\r\n")
        .into_bytes()
}

/// Writes `request` and reads until the server closes (or the TLS stream
/// ends without close_notify, which some servers skip).
pub async fn exchange<S: AsyncRead + AsyncWrite + Unpin>(
    mut s: S,
    request: &[u8],
) -> io::Result<Vec<u8>> {
    s.write_all(request).await?;
    let mut buf = Vec::new();
    match s.read_to_end(&mut buf).await {
        Ok(_) => Ok(buf),
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof && !buf.is_empty() => Ok(buf),
        Err(e) => Err(e),
    }
}

/// Where the head ends (the blank line), if it has come.
pub fn head_end(raw: &[u8]) -> Option<usize> {
    raw.windows(4).position(|w| w == b"\r\n\r\n")
}

/// A response's status line and headers.
pub struct Head {
    pub status: u16,
    text: String,
}

impl Head {
    /// The head's bytes, without the blank line that ends it.
    pub fn parse(head: &[u8]) -> Result<Self, String> {
        let text = String::from_utf8_lossy(head).into_owned();
        let status = text
            .split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .ok_or_else(|| format!("no status code in {text:?}"))?;
        Ok(Self { status, text })
    }

    /// The first header called `name` (any case), trimmed.
    pub fn header(&self, name: &str) -> Option<&str> {
        self.text.lines().skip(1).find_map(|l| {
            l.split_once(':')
                .filter(|(k, _)| k.trim().eq_ignore_ascii_case(name))
                .map(|(_, v)| v.trim())
        })
    }
}

/// A whole response, as read until the server closed.
pub struct Response {
    pub head: Head,
    /// Decoded when it came chunked.
    pub body: Vec<u8>,
}

impl Response {
    pub fn parse(raw: &[u8]) -> Result<Self, String> {
        let end = head_end(raw).ok_or("no end of the head")?;
        let head = Head::parse(&raw[..end])?;
        let mut body = raw[end + 4..].to_vec();
        if head
            .header("transfer-encoding")
            .is_some_and(|v| v.eq_ignore_ascii_case("chunked"))
        {
            body = dechunk(&body)?;
        }
        Ok(Self { head, body })
    }

    pub fn status(&self) -> u16 {
        self.head.status
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// A chunked body's data, up to the last (empty) chunk.
fn dechunk(mut rest: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    loop {
        let nl = rest
            .windows(2)
            .position(|w| w == b"\r\n")
            .ok_or("a chunk without its size line")?;
        let line = String::from_utf8_lossy(&rest[..nl]);
        let size = usize::from_str_radix(line.trim(), 16)
            .map_err(|_| format!("chunk size {line:?} is not hex"))?;
        if size == 0 {
            return Ok(out);
        }
        let data = rest
            .get(nl + 2..nl + 2 + size)
            .ok_or("a chunk shorter than its size")?;
        out.extend_from_slice(data);
        rest = rest
            .get(nl + 2 + size + 2..)
            .ok_or("a chunk without its CRLF")?;
    }
}

/// A GET over loopback, plain HTTP: the status, content type and body.
pub async fn get(url: &str) -> (u16, String, Vec<u8>) {
    let rest = url.strip_prefix("http://").expect("http:// URL");
    let (host, path) = rest
        .split_once('/')
        .map_or((rest, "/".to_string()), |(h, p)| (h, format!("/{p}")));
    let s = tokio::net::TcpStream::connect(host).await.expect("connect");
    let raw = exchange(s, &get_request(host, &path, ""))
        .await
        .expect("HTTP exchange");
    let r = Response::parse(&raw).unwrap_or_else(|e| panic!("GET {url}: {e}"));
    let ctype = r
        .head
        .header("content-type")
        .unwrap_or_default()
        .to_string();
    (r.status(), ctype, r.body)
}
