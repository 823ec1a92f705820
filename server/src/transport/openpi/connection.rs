//! One websocket connection: metadata first, then strict request/response.
//! The socket keeps being read while an inference runs, so pings are
//! answered (tungstenite queues the pong and flushes it on the next read).
//! Any failure ends the connection as openpi's server does: one text frame
//! with the message, then close code 1011.

use super::error::RequestError;
use super::reply;
use super::session::{ConnSession, Settings};
use crate::engine::Transport;
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// The close reason openpi's server sends after an error frame.
pub const ERROR_REASON: &str = "Internal server error. Traceback included in previous frame.";
/// Frames a client may send ahead of its reply (openpi clients send none).
const MAX_PENDING: usize = 4;
/// How long to wait for the client's close reply.
const CLOSE_WAIT: Duration = Duration::from_secs(2);

enum Outcome {
    Reply(Vec<u8>),
    Failed(RequestError),
    /// The client went away mid-request.
    Gone,
}

/// What the connection loop does next.
enum Incoming {
    Message(Message),
    Shutdown,
    Gone,
    Broken(axum::Error),
}

pub async fn run(
    mut ws: WebSocket,
    settings: Arc<Settings>,
    session_id: String,
    client: String,
    mut stop: watch::Receiver<bool>,
) {
    let mut conn = ConnSession::new(session_id, client);
    let meta = reply::metadata(
        &conn.id,
        settings.engine.info(),
        &settings.map,
        &settings.history,
    );
    if ws.send(Message::Binary(meta.into())).await.is_ok() {
        serve_requests(&mut ws, &mut conn, &settings, &mut stop).await;
    }
    conn.close(&settings.engine);
}

async fn serve_requests(
    ws: &mut WebSocket,
    conn: &mut ConnSession,
    settings: &Settings,
    stop: &mut watch::Receiver<bool>,
) {
    let metrics = settings.engine.metrics().clone();
    let mut pending: VecDeque<Message> = VecDeque::new();
    loop {
        let msg = match next_incoming(ws, &mut pending, stop).await {
            Incoming::Message(m) => m,
            Incoming::Shutdown => return close(ws, 1001, "server shutting down").await,
            Incoming::Gone => return,
            Incoming::Broken(e) => {
                // E.g. a frame over the size limit: say why, if the socket
                // still takes it.
                return fail(ws, &RequestError::Frame(format!("websocket: {e}"))).await;
            }
        };
        let received = Instant::now();
        let outcome = match msg {
            Message::Binary(frame) => answer(ws, conn, settings, frame, &mut pending).await,
            Message::Text(_) => Outcome::Failed(RequestError::Frame(
                "expected a binary msgpack frame, got a text frame".into(),
            )),
            Message::Ping(_) | Message::Pong(_) => continue,
            Message::Close(_) => return,
        };
        match outcome {
            Outcome::Reply(bytes) => {
                let sent = ws.send(Message::Binary(bytes.into())).await;
                let rtt = received.elapsed();
                metrics.record_request(Transport::openpi, None, Some(rtt));
                conn.answered(rtt);
                if sent.is_err() {
                    return;
                }
            }
            Outcome::Failed(e) => {
                tracing::info!(session = %conn.id, error = %e.wire_message(), "openpi request failed");
                fail(ws, &e).await;
                metrics.record_request(Transport::openpi, Some(e.code()), Some(received.elapsed()));
                return;
            }
            Outcome::Gone => return,
        }
    }
}

/// A frame queued during the last request, else the socket's next one,
/// unless the server is shutting down.
async fn next_incoming(
    ws: &mut WebSocket,
    pending: &mut VecDeque<Message>,
    stop: &mut watch::Receiver<bool>,
) -> Incoming {
    if let Some(m) = pending.pop_front() {
        return Incoming::Message(m);
    }
    tokio::select! {
        biased;
        _ = stopped(stop) => Incoming::Shutdown,
        m = ws.recv() => match m {
            Some(Ok(m)) => Incoming::Message(m),
            Some(Err(e)) => Incoming::Broken(e),
            None => Incoming::Gone,
        },
    }
}

/// Resolves once shutdown is signalled. Its own function so that the
/// watch guard (not `Send`) is dropped before the caller awaits anything.
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Runs one observation while still reading the socket: pings are
/// answered, a close or a vanished client ends the request early (the
/// engine drops work whose ticket is dropped), and frames a client sends
/// ahead are queued.
async fn answer(
    ws: &mut WebSocket,
    conn: &mut ConnSession,
    settings: &Settings,
    frame: bytes::Bytes,
    pending: &mut VecDeque<Message>,
) -> Outcome {
    let work = conn.handle(settings, frame);
    tokio::pin!(work);
    loop {
        tokio::select! {
            r = &mut work => return match r {
                Ok(b) => Outcome::Reply(b),
                Err(e) => Outcome::Failed(e),
            },
            m = ws.recv() => match m {
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => return Outcome::Gone,
                Some(Ok(other)) if pending.len() < MAX_PENDING => pending.push_back(other),
                Some(Ok(_)) => return Outcome::Failed(RequestError::Busy(format!(
                    "more than {MAX_PENDING} observations sent before a reply; openpi is one request, one reply"
                ))),
            },
        }
    }
}

/// openpi's error behaviour: the message as a text frame, then close 1011.
async fn fail(ws: &mut WebSocket, e: &RequestError) {
    if ws
        .send(Message::Text(e.wire_message().into()))
        .await
        .is_ok()
    {
        close(ws, 1011, ERROR_REASON).await;
    }
}

/// Sends a close frame and waits (briefly) for the client's reply.
async fn close(ws: &mut WebSocket, code: u16, reason: &'static str) {
    let frame = CloseFrame {
        code,
        reason: reason.into(),
    };
    if ws.send(Message::Close(Some(frame))).await.is_err() {
        return;
    }
    let _ = tokio::time::timeout(CLOSE_WAIT, async {
        while let Some(Ok(_)) = ws.recv().await {}
    })
    .await;
}
