//! `skinrig daemon` (the control API, docs/daemon.md) and `skinrig ctl`, its client.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};

#[derive(Debug, Args)]
pub struct DaemonArgs {
    /// The control socket. Default: $XDG_RUNTIME_DIR/skinrig/daemon.sock.
    #[arg(long)]
    pub socket: Option<PathBuf>,
    /// Session folders are created here, one per session name.
    #[arg(long, default_value = "sessions")]
    pub root: PathBuf,
    /// The config a session gets when its request names none. Default: the embedded
    /// simulated rig.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The largest request body accepted, bytes.
    #[arg(long, default_value_t = 1 << 20)]
    pub max_body_bytes: usize,
}

#[cfg(feature = "daemon")]
pub fn daemon(a: DaemonArgs) -> anyhow::Result<()> {
    let config = match &a.config {
        Some(p) => skinrig::session::SessionConfig::from_file(p)?,
        None => skinrig::session::SessionConfig::embedded_default()?,
    };
    let needs_window = skinrig::rig::needs_window_host(&config.rig);
    let settings = skinrig::daemon::DaemonSettings {
        socket: a.socket.clone().unwrap_or_else(default_socket),
        root: a.root.clone(),
        config,
        max_body_bytes: a.max_body_bytes,
    };
    // The window (if the config's rig has one) keeps the main thread for as long as the
    // daemon runs, so it stays up between sessions.
    super::window::with_host(needs_window, move || {
        skinrig::daemon::run(settings).context("the daemon stopped")
    })
}

#[cfg(not(feature = "daemon"))]
pub fn daemon(_a: DaemonArgs) -> anyhow::Result<()> {
    bail!("the daemon is not in this build (rebuild with cargo feature `daemon`)")
}

#[derive(Debug, Args)]
pub struct CtlArgs {
    /// The daemon's socket. Default: $XDG_RUNTIME_DIR/skinrig/daemon.sock.
    #[arg(long, global = true)]
    pub socket: Option<PathBuf>,
    #[command(subcommand)]
    pub command: CtlCommand,
}

#[derive(Debug, Subcommand)]
pub enum CtlCommand {
    /// The daemon's state and the running session.
    Status,
    /// Every session under the daemon's root.
    List,
    /// Start a session NAME (with --config FILE, else the daemon's config).
    Start {
        name: String,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Wait until it ends; exit 1 unless it completed.
        #[arg(long)]
        wait: bool,
    },
    /// One session's state.
    Show { id: String },
    /// Stop the running session before its next frame (it can be resumed).
    Abort { id: String },
    /// Continue an interrupted session.
    Resume {
        id: String,
        #[arg(long)]
        wait: bool,
    },
    /// Confirm the operator step a session waits on.
    Continue { id: String },
    /// Wait until a session is no longer running or waiting; exit 1 unless it completed.
    Wait { id: String },
    /// Print the event stream, one JSON line per event, until interrupted.
    Events,
    /// Save a session's preview PNG: the separation so far while it runs, the written one
    /// after.
    Preview {
        id: String,
        /// `direct` or `global`.
        #[arg(value_parser = ["direct", "global"])]
        image: String,
        /// Where to write the PNG.
        #[arg(long, short)]
        out: PathBuf,
    },
}

/// `$XDG_RUNTIME_DIR/skinrig/daemon.sock`, else `/tmp/skinrig-<uid>/daemon.sock`: where the
/// daemon listens and `ctl` connects unless `--socket` says otherwise.
fn default_socket() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|v| !v.is_empty()) {
        Some(d) => PathBuf::from(d).join("skinrig").join("daemon.sock"),
        None => {
            // SAFETY: getuid has no preconditions and cannot fail.
            let uid = unsafe { libc::getuid() };
            PathBuf::from(format!("/tmp/skinrig-{uid}")).join("daemon.sock")
        }
    }
}

/// One request; the status code and the body as text.
pub(super) fn request(
    socket: &std::path::Path,
    method: &str,
    path: &str,
    body: Option<&str>,
) -> anyhow::Result<(u16, String)> {
    let (code, _, body) = request_bytes(socket, method, path, body)?;
    Ok((code, String::from_utf8_lossy(&body).into_owned()))
}

/// One request; the status code, the header block and the body's bytes.
fn request_bytes(
    socket: &std::path::Path,
    method: &str,
    path: &str,
    body: Option<&str>,
) -> anyhow::Result<(u16, String, Vec<u8>)> {
    let mut s = UnixStream::connect(socket).with_context(|| {
        format!(
            "cannot reach the daemon at {} (is `skinrig daemon` running?)",
            socket.display()
        )
    })?;
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    let body = body.unwrap_or("");
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    let mut raw = Vec::new();
    s.take(64 << 20).read_to_end(&mut raw)?;
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .context("the daemon's answer has no header")?;
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let rest = &raw[split + 4..];
    let code: u16 = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .context("the daemon's answer has no status code")?;
    let chunked = head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked");
    let body = if chunked {
        dechunk(rest)
    } else {
        rest.to_vec()
    };
    Ok((code, head, body))
}

fn dechunk(mut s: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = s.windows(2).position(|w| w == b"\r\n") {
        let size = String::from_utf8_lossy(&s[..eol]);
        let Ok(n) = usize::from_str_radix(size.trim(), 16) else {
            break;
        };
        let rest = &s[eol + 2..];
        if n == 0 || rest.len() < n {
            break;
        }
        out.extend_from_slice(&rest[..n]);
        s = rest[n..].strip_prefix(b"\r\n").unwrap_or(&rest[n..]);
    }
    out
}

/// A header's value in a header block, by its lower-case name.
fn header_value(head: &str, name: &str) -> Option<String> {
    head.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        (k.trim().eq_ignore_ascii_case(name)).then(|| v.trim().to_string())
    })
}

/// Prints the answer; a 4xx/5xx is an error with the daemon's reason.
fn answer(code: u16, body: &str) -> anyhow::Result<serde_json::Value> {
    let v: serde_json::Value = serde_json::from_str(body).unwrap_or(serde_json::Value::Null);
    if code >= 400 {
        let why = v["error"].as_str().unwrap_or(body);
        bail!("the daemon refused ({code}): {why}");
    }
    Ok(v)
}

fn print(v: &serde_json::Value) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

fn wait(socket: &std::path::Path, id: &str) -> anyhow::Result<()> {
    loop {
        let (code, body) = request(socket, "GET", &format!("/sessions/{id}"), None)?;
        let v = answer(code, &body)?;
        match v["state"].as_str() {
            Some("running") | Some("waiting") => std::thread::sleep(Duration::from_millis(200)),
            Some("complete") => return print(&v),
            _ => {
                print(&v)?;
                bail!(
                    "session {id} ended {}: {}",
                    v["state"],
                    v["error"].as_str().unwrap_or("")
                );
            }
        }
    }
}

pub fn ctl(a: CtlArgs) -> anyhow::Result<()> {
    let socket = a.socket.clone().unwrap_or_else(default_socket);
    let simple = |method: &str, path: String| -> anyhow::Result<()> {
        let (code, body) = request(&socket, method, &path, None)?;
        print(&answer(code, &body)?)
    };
    match a.command {
        CtlCommand::Status => simple("GET", "/status".into()),
        CtlCommand::List => simple("GET", "/sessions".into()),
        CtlCommand::Show { id } => simple("GET", format!("/sessions/{id}")),
        CtlCommand::Abort { id } => simple("POST", format!("/sessions/{id}/abort")),
        CtlCommand::Continue { id } => simple("POST", format!("/sessions/{id}/continue")),
        CtlCommand::Wait { id } => wait(&socket, &id),
        CtlCommand::Start {
            name,
            config,
            wait: w,
        } => {
            let config = match &config {
                Some(p) => Some(skinrig::io::read_text_limited(
                    p,
                    "config",
                    skinrig::io::MAX_TEXT_BYTES,
                )?),
                None => None,
            };
            let body = serde_json::json!({ "name": name, "config": config }).to_string();
            let (code, text) = request(&socket, "POST", "/sessions", Some(&body))?;
            let v = answer(code, &text)?;
            print(&v)?;
            if w {
                wait(&socket, &name)?;
            }
            Ok(())
        }
        CtlCommand::Resume { id, wait: w } => {
            let (code, text) = request(&socket, "POST", &format!("/sessions/{id}/resume"), None)?;
            print(&answer(code, &text)?)?;
            if w {
                wait(&socket, &id)?;
            }
            Ok(())
        }
        CtlCommand::Preview { id, image, out } => {
            let path = format!("/sessions/{id}/preview/{image}.png");
            let (code, head, body) = request_bytes(&socket, "GET", &path, None)?;
            if code >= 400 {
                answer(code, &String::from_utf8_lossy(&body))?;
            }
            std::fs::write(&out, &body)
                .with_context(|| format!("cannot write {}", out.display()))?;
            print(&serde_json::json!({
                "file": out,
                "bytes": body.len(),
                "source": header_value(&head, "x-skinrig-preview"),
            }))
        }
        CtlCommand::Events => {
            let mut s = UnixStream::connect(&socket)
                .with_context(|| format!("cannot reach the daemon at {}", socket.display()))?;
            write!(
                s,
                "GET /events HTTP/1.1\r\nHost: localhost\r\nAccept: text/event-stream\r\n\r\n"
            )?;
            for line in BufReader::new(s).lines() {
                let line = line?;
                if let Some(data) = line.strip_prefix("data:") {
                    println!("{}", data.trim());
                }
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunked_bodies_are_joined() {
        assert_eq!(
            dechunk(b"5\r\nhello\r\n6\r\n world\r\n0\r\n\r\n"),
            b"hello world"
        );
        assert_eq!(dechunk(b"zz\r\n"), b"");
        // Bodies are bytes: a PNG's are not UTF-8.
        assert_eq!(dechunk(b"2\r\n\x89P\r\n0\r\n\r\n"), b"\x89P");
        assert_eq!(
            header_value(
                "HTTP/1.1 200 OK\r\nX-Skinrig-Preview: live; frames=3",
                "x-skinrig-preview"
            ),
            Some("live; frames=3".into())
        );
    }
}
