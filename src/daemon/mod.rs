//! `skinrig daemon`: one process that runs sessions for clients of a control API, HTTP/1.1 with
//! JSON bodies on a Unix socket (docs/daemon.md).
//!
//! Shape: the API runs on a tokio runtime; each session runs on a thread of its own through
//! the same [`crate::session::SessionRun`] the CLI uses, on a rig lent by `devices` (a real
//! rig stays open between sessions), with an observer that updates the session's record, feeds
//! the live preview and publishes events on a `tokio::sync::broadcast` channel. A client
//! that reads events slowly, or not at all, lags and misses events; it can never hold up a
//! capture. Sessions live as folders under `--root`; a daemon restarted after a crash finds
//! the folders it left and lists an unfinished one as `interrupted`, ready to resume.

mod api;
mod devices;
mod preview;
mod sessions;
mod socket;

use std::path::PathBuf;
use std::sync::Arc;

use thiserror::Error;
use tracing::info;

use crate::session::SessionConfig;

pub use devices::DevicesStatus;
pub use sessions::{validate_name, SessionState, SessionStatus};

/// Why the daemon cannot run.
#[derive(Debug, Error)]
pub enum DaemonError {
    /// The socket path or its folder is unsafe or taken (the user's setting).
    #[error("socket {path}: {reason}")]
    Socket { path: PathBuf, reason: String },
    #[error("{what} {path}: {source}")]
    Io {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the async runtime: {0}")]
    Runtime(std::io::Error),
}

/// How the daemon runs.
#[derive(Debug, Clone)]
pub struct DaemonSettings {
    /// The Unix socket to listen on.
    pub socket: PathBuf,
    /// Session folders are created under it, one per session name.
    pub root: PathBuf,
    /// The config a session gets when its request names none.
    pub config: SessionConfig,
    /// The largest request body accepted, bytes.
    pub max_body_bytes: usize,
}

/// Runs the daemon until it is stopped (SIGINT, SIGTERM). Blocks the calling thread.
pub fn run(settings: DaemonSettings) -> Result<(), DaemonError> {
    std::fs::create_dir_all(&settings.root).map_err(|source| DaemonError::Io {
        what: "cannot create the session root",
        path: settings.root.clone(),
        source,
    })?;
    let listener = socket::bind(&settings.socket)?;
    let registry = Arc::new(sessions::Registry::open(
        settings.root.clone(),
        settings.config.clone(),
    ));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(DaemonError::Runtime)?;
    let socket_path = settings.socket.clone();
    let result = runtime.block_on(async move {
        listener
            .set_nonblocking(true)
            .map_err(|source| DaemonError::Io {
                what: "cannot use the socket",
                path: socket_path.clone(),
                source,
            })?;
        let listener =
            tokio::net::UnixListener::from_std(listener).map_err(|source| DaemonError::Io {
                what: "cannot use the socket",
                path: socket_path.clone(),
                source,
            })?;
        let app = api::router(registry.clone(), &socket_path, settings.max_body_bytes);
        info!(
            "skinrig daemon listening on {} (sessions under {})",
            socket_path.display(),
            settings.root.display()
        );
        axum::serve(listener, app)
            .with_graceful_shutdown(shutdown_signal())
            .await
            .map_err(|source| DaemonError::Io {
                what: "serving",
                path: socket_path.clone(),
                source,
            })
    });
    // The socket goes with the daemon; a session still running keeps its folder resumable.
    let _ = std::fs::remove_file(&settings.socket);
    result
}

async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
    info!("skinrig daemon stopping");
}
