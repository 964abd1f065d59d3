//! The HTTP routes (docs/daemon.md has every one with an example).

use std::convert::Infallible;
use std::path::Path;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Path as UrlPath, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::{Stream, StreamExt};

use super::sessions::{Refusal, Registry};

#[derive(Clone)]
struct App {
    registry: Arc<Registry>,
    socket: String,
}

pub fn router(registry: Arc<Registry>, socket: &Path, max_body_bytes: usize) -> Router {
    let app = App {
        registry,
        socket: socket.display().to_string(),
    };
    Router::new()
        .route("/status", get(status))
        .route("/sessions", get(list).post(create))
        .route("/sessions/{id}", get(show))
        .route("/sessions/{id}/abort", post(abort))
        .route("/sessions/{id}/resume", post(resume))
        .route("/sessions/{id}/continue", post(proceed))
        .route("/sessions/{id}/preview/{image}", get(preview))
        .route("/events", get(events))
        .fallback(|| async { error(StatusCode::NOT_FOUND, "no such endpoint (docs/daemon.md)") })
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .with_state(app)
}

fn error(code: StatusCode, message: impl Into<String>) -> Response {
    (code, Json(json!({ "error": message.into() }))).into_response()
}

fn refused(r: Refusal) -> Response {
    match r {
        Refusal::BadRequest(m) => error(StatusCode::BAD_REQUEST, m),
        Refusal::NotFound(m) => error(StatusCode::NOT_FOUND, m),
        Refusal::Conflict(m) => error(StatusCode::CONFLICT, m),
        Refusal::Internal(m) => error(StatusCode::INTERNAL_SERVER_ERROR, m),
    }
}

async fn status(State(app): State<App>) -> Response {
    let running = app.registry.running_id();
    let sessions = app.registry.list();
    let session = running
        .as_ref()
        .and_then(|id| sessions.iter().find(|s| &s.id == id).cloned());
    Json(json!({
        "state": if running.is_some() { "running" } else { "idle" },
        "version": env!("CARGO_PKG_VERSION"),
        "socket": app.socket,
        "root": app.registry.root(),
        "sessions": sessions.len(),
        "session": session,
        "devices": app.registry.devices(),
    }))
    .into_response()
}

async fn list(State(app): State<App>) -> Response {
    Json(app.registry.list()).into_response()
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateRequest {
    name: String,
    #[serde(default)]
    config: Option<String>,
}

async fn create(State(app): State<App>, body: Bytes) -> Response {
    let req: CreateRequest = match serde_json::from_slice(&body) {
        Ok(r) => r,
        Err(e) => {
            return error(
                StatusCode::BAD_REQUEST,
                format!("the body is not {{\"name\": ..., \"config\": ...}}: {e}"),
            )
        }
    };
    // Opening devices and the config check are blocking work: off the async threads.
    let registry = app.registry.clone();
    let started =
        tokio::task::spawn_blocking(move || registry.start(&req.name, req.config.as_deref())).await;
    match started {
        Ok(Ok(s)) => (
            StatusCode::CREATED,
            Json(json!({ "id": s.id, "dir": s.dir, "state": s.state })),
        )
            .into_response(),
        Ok(Err(r)) => refused(r),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn show(State(app): State<App>, UrlPath(id): UrlPath<String>) -> Response {
    match app.registry.get(&id) {
        Some(s) => Json(s).into_response(),
        None => error(StatusCode::NOT_FOUND, format!("no session `{id}`")),
    }
}

async fn abort(State(app): State<App>, UrlPath(id): UrlPath<String>) -> Response {
    match app.registry.abort(&id) {
        Ok(()) => (
            StatusCode::ACCEPTED,
            Json(json!({ "id": id, "abort": "requested" })),
        )
            .into_response(),
        Err(r) => refused(r),
    }
}

async fn resume(State(app): State<App>, UrlPath(id): UrlPath<String>) -> Response {
    let registry = app.registry.clone();
    match tokio::task::spawn_blocking(move || registry.resume(&id)).await {
        Ok(Ok(s)) => (
            StatusCode::ACCEPTED,
            Json(json!({ "id": s.id, "dir": s.dir, "state": s.state })),
        )
            .into_response(),
        Ok(Err(r)) => refused(r),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn proceed(State(app): State<App>, UrlPath(id): UrlPath<String>) -> Response {
    match app.registry.proceed(&id) {
        Ok(()) => Json(json!({ "id": id, "continued": true })).into_response(),
        Err(r) => refused(r),
    }
}

/// `direct.png` / `global.png`: the session's separation, at most 256 px wide, scaled to its
/// 99th percentile, 8-bit sRGB-ish (a look, not data). Before the separation is written, the
/// separation so far from the frames captured (header `x-skinrig-preview: live; frames=N`);
/// after, the written one (`x-skinrig-preview: separation`).
async fn preview(
    State(app): State<App>,
    UrlPath((id, image)): UrlPath<(String, String)>,
) -> Response {
    let Some(s) = app.registry.get(&id) else {
        return error(StatusCode::NOT_FOUND, format!("no session `{id}`"));
    };
    let (which, file) = match image.as_str() {
        "direct.png" => ("direct", crate::session::layout::DIRECT_FILE),
        "global.png" => ("global", crate::session::layout::GLOBAL_FILE),
        _ => {
            return error(
                StatusCode::NOT_FOUND,
                "previews are direct.png and global.png",
            )
        }
    };
    let path = s.dir.join(file);
    let registry = app.registry.clone();
    let session_id = id.clone();
    let made = tokio::task::spawn_blocking(move || {
        let (img, source) = if path.is_file() {
            let img = crate::io::read_image(&path).map_err(|e| e.to_string())?;
            (img, "separation".to_string())
        } else {
            match registry.live_preview(&session_id, which) {
                Some((img, frames)) => (img, format!("live; frames={frames}")),
                None => return Ok(None),
            }
        };
        super::preview::png(&img, 256).map(|png| Some((png, source)))
    })
    .await;
    match made {
        Ok(Ok(Some((png, source)))) => (
            [
                (header::CONTENT_TYPE, "image/png".to_string()),
                (header::HeaderName::from_static("x-skinrig-preview"), source),
            ],
            png,
        )
            .into_response(),
        Ok(Ok(None)) => error(
            StatusCode::NOT_FOUND,
            format!("session `{id}` has no separation yet"),
        ),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

/// Server-sent events: one `data:` line of JSON per event. A client that falls behind gets
/// a `lagged` event saying how many it missed; capture never waits for it.
async fn events(State(app): State<App>) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>>> {
    let stream = BroadcastStream::new(app.registry.subscribe()).map(|item| {
        let data = match item {
            Ok(ev) => serde_json::to_string(&ev).unwrap_or_default(),
            Err(BroadcastStreamRecvError::Lagged(n)) => {
                json!({ "kind": "lagged", "missed": n }).to_string()
            }
        };
        Ok(SseEvent::default().data(data))
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}
