//! HTTP (axum): health and readiness, Prometheus metrics, session
//! inspection, the hindsight image, and the live dashboard — all assets
//! embedded in the binary (it must work on an offline robot network).

pub mod dashboard;

use crate::engine::{Engine, EngineError, ErrorCode, Transport};
use crate::transport::auth::ApiKeys;
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use std::time::Instant;

const INDEX_HTML: &str = include_str!("assets/index.html");
const DASHBOARD_JS: &str = include_str!("assets/dashboard.js");
const DASHBOARD_CSS: &str = include_str!("assets/dashboard.css");

/// What every HTTP handler shares: the engine and the API keys.
#[derive(Clone)]
pub struct AppState {
    engine: Engine,
    keys: ApiKeys,
}

/// An error as JSON: `{"error": message, "code": class}` with its status.
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> Self {
        let status = match e.code() {
            ErrorCode::InvalidArgument => StatusCode::BAD_REQUEST,
            ErrorCode::NotFound => StatusCode::NOT_FOUND,
            ErrorCode::FailedPrecondition => StatusCode::CONFLICT,
            ErrorCode::ResourceExhausted => StatusCode::TOO_MANY_REQUESTS,
            ErrorCode::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        };
        Self {
            status,
            code: e.code().as_str(),
            message: e.to_string(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (
            self.status,
            Json(json!({"error": self.message, "code": self.code})),
        )
            .into_response()
    }
}

fn not_found(what: String) -> ApiError {
    ApiError {
        status: StatusCode::NOT_FOUND,
        code: "not_found",
        message: what,
    }
}

/// The router, without a socket (handler tests call it with `oneshot`).
pub fn router(engine: Engine, keys: ApiKeys) -> Router {
    let state = AppState { engine, keys };
    let protected = Router::new()
        .route("/metrics", get(metrics))
        .route("/api/info", get(info))
        .route("/api/dashboard", get(dashboard_data))
        .route("/api/sessions", get(sessions))
        .route("/api/sessions/{id}", get(session))
        .route("/api/sessions/{id}/hindsight.png", get(hindsight))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            require_key,
        ));
    Router::new()
        .route(
            "/",
            get(|| async {
                (
                    [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
                    INDEX_HTML,
                )
            }),
        )
        .route(
            "/dashboard.js",
            get(|| async {
                (
                    [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
                    DASHBOARD_JS,
                )
            }),
        )
        .route(
            "/dashboard.css",
            get(|| async {
                (
                    [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
                    DASHBOARD_CSS,
                )
            }),
        )
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .merge(protected)
        .fallback(|uri: axum::http::Uri| async move {
            not_found(format!("no route for {}", uri.path()))
        })
        .layer(axum::middleware::from_fn_with_state(state.clone(), trace))
        .with_state(state)
}

/// A span per request; counts requests and their outcome.
async fn trace(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let path = req.uri().path().to_string();
    let span = tracing::info_span!("http", method = %req.method(), path = %path);
    let resp = {
        let _e = span.enter();
        tracing::debug!("request");
        drop(_e);
        next.run(req).await
    };
    let status = resp.status();
    if path.starts_with("/api/") {
        let code = (!status.is_success()).then_some(match status.as_u16() {
            400 => ErrorCode::InvalidArgument,
            404 => ErrorCode::NotFound,
            409 => ErrorCode::FailedPrecondition,
            429 => ErrorCode::ResourceExhausted,
            503 => ErrorCode::Unavailable,
            _ => ErrorCode::Internal,
        });
        if status != StatusCode::UNAUTHORIZED {
            s.engine
                .metrics()
                .record_request(Transport::http, code, Some(started.elapsed()));
        }
    }
    tracing::debug!(parent: &span, status = status.as_u16(), ms = started.elapsed().as_secs_f64() * 1e3, "response");
    resp
}

async fn require_key(
    State(s): State<AppState>,
    headers: HeaderMap,
    req: Request,
    next: Next,
) -> Response {
    if !s.keys.enabled() {
        return next.run(req).await;
    }
    let presented = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(ApiKeys::from_authorization)
        .or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()))
        .map(str::to_string)
        .or_else(|| {
            // The dashboard page passes ?key= along (a browser cannot set
            // headers on <img> requests).
            req.uri()
                .query()
                .and_then(|q| q.split('&').find_map(|kv| kv.strip_prefix("key=")))
                .map(str::to_string)
        });
    match s.keys.check(presented.as_deref()) {
        Ok(_) => next.run(req).await,
        Err(e) => {
            s.engine.metrics().record_unauthenticated(Transport::http);
            (
                StatusCode::UNAUTHORIZED,
                [(header::WWW_AUTHENTICATE, "Bearer")],
                Json(json!({"error": e.to_string(), "code": "unauthenticated"})),
            )
                .into_response()
        }
    }
}

#[derive(Deserialize)]
struct ReadyQuery {
    /// The status a draining replica answers instead of 503: a balancer
    /// with HAProxy's `http-check disable-on-404` then keeps sending the
    /// replica its own sessions' calls but no new sessions.
    draining: Option<u16>,
}

async fn readyz(State(s): State<AppState>, Query(q): Query<ReadyQuery>) -> Response {
    if s.engine.is_ready() {
        return (StatusCode::OK, "ready\n").into_response();
    }
    let (status, error) = if s.engine.is_draining() {
        let status = match q.draining.map(StatusCode::from_u16) {
            None => StatusCode::SERVICE_UNAVAILABLE,
            Some(Ok(code)) if code.is_client_error() || code.is_server_error() => code,
            Some(_) => {
                return (
                    StatusCode::BAD_REQUEST,
                    Json(json!({"error": "draining: give an HTTP status from 400 to 599", "code": "invalid_argument"})),
                )
                    .into_response()
            }
        };
        (
            status,
            "the replica is draining: no new sessions, open ones are still served",
        )
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            "the model is loading or warming up",
        )
    };
    (status, Json(json!({"error": error, "code": "unavailable"}))).into_response()
}

async fn metrics(State(s): State<AppState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        s.engine.metrics().render(),
    )
        .into_response()
}

async fn info(State(s): State<AppState>) -> Json<serde_json::Value> {
    Json(json!(s.engine.info()))
}

#[derive(Deserialize)]
struct WindowQuery {
    window: Option<f64>,
}

async fn dashboard_data(
    State(s): State<AppState>,
    Query(q): Query<WindowQuery>,
) -> Json<serde_json::Value> {
    let mut v = dashboard::aggregate(s.engine.metrics(), q.window.unwrap_or(300.0));
    v["ready"] = json!(s.engine.is_ready());
    v["version"] = json!(env!("CARGO_PKG_VERSION"));
    v["model"] = json!(s.engine.info());
    v["sessions"] = json!(s.engine.list_sessions());
    Json(v)
}

async fn sessions(State(s): State<AppState>) -> Json<serde_json::Value> {
    Json(json!({"sessions": s.engine.list_sessions()}))
}

async fn session(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    Ok(Json(json!(s.engine.session_summary(&id).await?)))
}

#[derive(Deserialize)]
struct CameraQuery {
    camera: Option<String>,
}

async fn hindsight(
    State(s): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<CameraQuery>,
) -> Result<Response, ApiError> {
    let camera = match q.camera {
        Some(c) => c,
        None => s
            .engine
            .info()
            .cameras
            .first()
            .cloned()
            .ok_or_else(|| not_found("the model has no camera".into()))?,
    };
    let png = s.engine.hindsight_png(&id, &camera).await?;
    Ok((
        [
            (header::CONTENT_TYPE, "image/png"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        png,
    )
        .into_response())
}

/// Why the HTTP server could not start or stopped serving.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// Accepting or serving a connection failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The TLS configuration could not be built, or a handshake failed.
    #[error(transparent)]
    Tls(#[from] crate::tls::TlsError),
}

/// Serves HTTP until `shutdown`, then finishes in-flight requests.
pub async fn serve(
    engine: Engine,
    keys: ApiKeys,
    tls_pem: Option<(Vec<u8>, Vec<u8>)>,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), HttpError> {
    let app = router(engine, keys);
    match tls_pem {
        None => Ok(axum::serve(listener, app)
            .with_graceful_shutdown(shutdown)
            .await?),
        Some((cert, key)) => {
            Ok(crate::tls::serve_https(app, listener, &cert, &key, shutdown).await?)
        }
    }
}

#[cfg(test)]
mod tests;
