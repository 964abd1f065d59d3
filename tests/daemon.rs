//! The daemon as a client sees it: a `skinrig daemon` process started by each test on a
//! socket in a private temporary folder, driven over HTTP on that socket (raw requests, as
//! curl sends them) and with `skinrig ctl`.

#![cfg(feature = "daemon")]

mod common;

use std::io::{Read, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::BIN;
use serde_json::Value;

struct Daemon {
    child: Option<Child>,
    socket: PathBuf,
    root: PathBuf,
    config: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Daemon {
    fn start_with(extra: &[&str]) -> Self {
        let tmp = tempfile::tempdir().expect("tempdir");
        let run = tmp.path().join("run");
        std::fs::create_dir(&run).unwrap();
        std::fs::set_permissions(&run, std::fs::Permissions::from_mode(0o700)).unwrap();
        let config = tmp.path().join("quick.toml");
        std::fs::write(&config, common::quick_session_config()).unwrap();
        let mut d = Self {
            child: None,
            socket: run.join("d.sock"),
            root: tmp.path().join("sessions"),
            config,
            _tmp: tmp,
        };
        d.spawn(extra);
        d
    }

    fn start() -> Self {
        Self::start_with(&[])
    }

    fn spawn(&mut self, extra: &[&str]) {
        let child = Command::new(BIN)
            .arg("daemon")
            .arg("--socket")
            .arg(&self.socket)
            .arg("--root")
            .arg(&self.root)
            .arg("--config")
            .arg(&self.config)
            .args(extra)
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the daemon starts");
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(60);
        while UnixStream::connect(&self.socket).is_err() {
            if let Some(Ok(Some(status))) = self.child.as_mut().map(|c| c.try_wait()) {
                let mut err = String::new();
                if let Some(mut e) = self.child.take().and_then(|mut c| c.stderr.take()) {
                    let _ = e.read_to_string(&mut err);
                }
                panic!("the daemon exited ({status}) before listening: {err}");
            }
            assert!(
                Instant::now() < deadline,
                "the daemon did not listen in 60 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGKILL: no shutdown, no cleanup, the socket file left behind.
    fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().expect("SIGKILL");
            c.wait().expect("reaped");
        }
    }

    fn call(&self, method: &str, path: &str, body: Option<&str>) -> (u16, Value) {
        let (code, text) = http(&self.socket, method, path, body);
        let v = serde_json::from_str(&text).unwrap_or(Value::String(text));
        (code, v)
    }

    fn session(&self, id: &str) -> Value {
        let (code, v) = self.call("GET", &format!("/sessions/{id}"), None);
        assert_eq!(code, 200, "{v}");
        v
    }

    /// Waits until session `id` is no longer running or waiting.
    fn wait_end(&self, id: &str) -> Value {
        let deadline = Instant::now() + Duration::from_secs(600);
        loop {
            let v = self.session(id);
            if !matches!(v["state"].as_str(), Some("running") | Some("waiting")) {
                return v;
            }
            assert!(Instant::now() < deadline, "session {id} still {v}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn wait_frames(&self, id: &str, n: u64) {
        let deadline = Instant::now() + Duration::from_secs(600);
        while self.session(id)["frames_captured"].as_u64().unwrap_or(0) < n {
            assert!(Instant::now() < deadline, "no {n} frames");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn ctl(&self, args: &[&str]) -> std::process::Output {
        Command::new(BIN)
            .arg("ctl")
            .arg("--socket")
            .arg(&self.socket)
            .args(args)
            .env_remove("RUST_LOG")
            .output()
            .expect("ctl runs")
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// A GET's status code, header block and raw body (a preview's PNG, `Connection: close`, not
/// chunked).
fn http_bytes(socket: &Path, path: &str) -> (u16, String, Vec<u8>) {
    let mut s = UnixStream::connect(socket).expect("the daemon answers");
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a header");
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let code = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (code, head.to_ascii_lowercase(), raw[split + 4..].to_vec())
}

/// One HTTP/1.1 request on the socket; the status code and the (unchunked) body.
fn http(socket: &Path, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
    let mut s = UnixStream::connect(socket).expect("the daemon answers");
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let body = body.unwrap_or("");
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, rest) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let code = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (code, rest.to_string())
}

/// A session folder's files but its manifest and journal (their clock readings differ).
fn session_outputs(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut f = common::folder_files(dir);
    f.remove("manifest.json");
    f.remove("journal.jsonl");
    f
}

#[test]
fn a_whole_session_through_the_api() {
    let d = Daemon::start();
    let (code, st) = d.call("GET", "/status", None);
    assert_eq!((code, st["state"].as_str()), (200, Some("idle")), "{st}");
    let mode = std::fs::metadata(&d.socket).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "socket mode {mode:o}");

    let (code, v) = d.call("POST", "/sessions", Some(r#"{"name": "face-1"}"#));
    assert_eq!(code, 201, "{v}");
    assert_eq!(v["id"], "face-1");
    // One session at a time: a second is refused, not queued.
    let (code, v2) = d.call("POST", "/sessions", Some(r#"{"name": "face-2"}"#));
    assert_eq!(code, 409, "{v2}");
    // Status while it runs, from two clients at once.
    let socket = d.socket.clone();
    let other = std::thread::spawn(move || http(&socket, "GET", "/status", None));
    let (code, st) = d.call("GET", "/status", None);
    assert_eq!(code, 200);
    assert_eq!(other.join().unwrap().0, 200);
    assert!(
        matches!(st["state"].as_str(), Some("running") | Some("idle")),
        "{st}"
    );

    let end = d.wait_end("face-1");
    assert_eq!(end["state"], "complete", "{end}");
    assert!(end["frames_captured"].as_u64().unwrap() > 20, "{end}");
    let dir = d.root.join("face-1");
    assert!(dir.join("direct.exr").is_file() && dir.join("global.exr").is_file());
    // Measured 6.8 %: without the profile's LSF the truth's split lacks the optics' blur.
    assert!(
        end["truth_error"]["direct_rel_rmse"].as_f64().unwrap() < 0.1,
        "{end}"
    );

    // Previews of the result.
    let (code, png) = http(
        &d.socket,
        "GET",
        "/sessions/face-1/preview/direct.png",
        None,
    );
    assert_eq!(code, 200);
    assert!(
        png.as_bytes().starts_with(b"\x89PNG") || png.contains("PNG"),
        "not a PNG"
    );
    let (code, _) = d.call("GET", "/sessions/face-1/preview/other.png", None);
    assert_eq!(code, 404);
    let (code, list) = d.call("GET", "/sessions", None);
    assert_eq!(code, 200);
    assert_eq!(list.as_array().map(|l| l.len()), Some(1), "{list}");
    // The same name again: refused, the folder untouched.
    let (code, v) = d.call("POST", "/sessions", Some(r#"{"name": "face-1"}"#));
    assert_eq!(code, 409, "{v}");
}

#[test]
fn bad_requests_get_4xx_with_the_reason_and_the_daemon_stays_up() {
    let d = Daemon::start_with(&["--max-body-bytes", "4096"]);
    let cases: [(&str, &str, Option<&str>, u16, &str); 9] = [
        ("POST", "/sessions", Some("{not json"), 400, "not {"),
        (
            "POST",
            "/sessions",
            Some(r#"{"nme": "x"}"#),
            400,
            "unknown field",
        ),
        (
            "POST",
            "/sessions",
            Some(r#"{"name": "../etc"}"#),
            400,
            "may not start",
        ),
        (
            "POST",
            "/sessions",
            Some(r#"{"name": "a/b"}"#),
            400,
            "letters, digits",
        ),
        (
            "POST",
            "/sessions",
            Some(r#"{"name": "a\u0000b"}"#),
            400,
            "letters, digits",
        ),
        (
            "POST",
            "/sessions",
            Some(r#"{"name": "x", "config": "[session]\nbogus = 1"}"#),
            400,
            "bogus",
        ),
        ("GET", "/sessions/nope", None, 404, "no session"),
        ("POST", "/sessions/nope/abort", None, 404, "no session"),
        ("GET", "/no/such/endpoint", None, 404, "no such endpoint"),
    ];
    for (method, path, body, want, needle) in cases {
        let (code, v) = d.call(method, path, body);
        assert_eq!(code, want, "{method} {path} {body:?}: {v}");
        assert!(v.to_string().contains(needle), "{method} {path}: {v}");
    }
    let long = format!(r#"{{"name": "{}"}}"#, "n".repeat(200));
    let (code, v) = d.call("POST", "/sessions", Some(&long));
    assert_eq!(code, 400, "{v}");
    // A body over the limit.
    let big = format!(r#"{{"name": "x", "config": "{}"}}"#, "#".repeat(10_000));
    let (code, _) = d.call("POST", "/sessions", Some(&big));
    assert_eq!(code, 413);
    // Nothing was created under the root, nothing outside it.
    assert!(!d.root.join("x").exists());
    assert!(std::fs::read_dir(&d.root).map_or(true, |mut r| r.next().is_none()));
    let (code, _) = d.call("GET", "/status", None);
    assert_eq!(code, 200, "the daemon died");
}

#[test]
fn a_second_daemon_on_the_socket_is_refused() {
    let d = Daemon::start();
    let out = Command::new(BIN)
        .arg("daemon")
        .arg("--socket")
        .arg(&d.socket)
        .arg("--root")
        .arg(&d.root)
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    common::assert_clean_failure(&out, &["another skinrig daemon"]);
    let (code, _) = d.call("GET", "/status", None);
    assert_eq!(code, 200);
}

#[test]
fn a_client_that_never_reads_events_does_not_stall_capture() {
    let d = Daemon::start();
    // Subscribes, then never reads a byte.
    let mut stuck = UnixStream::connect(&d.socket).unwrap();
    write!(
        stuck,
        "GET /events HTTP/1.1\r\nHost: localhost\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    // A reader that does read sees the session's events.
    let mut reader = UnixStream::connect(&d.socket).unwrap();
    write!(reader, "GET /events HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let (code, v) = d.call("POST", "/sessions", Some(r#"{"name": "s"}"#));
    assert_eq!(code, 201, "{v}");
    let end = d.wait_end("s");
    assert_eq!(end["state"], "complete", "{end}");
    reader
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut seen = String::new();
    let mut buf = [0u8; 65536];
    while !seen.contains("\"complete\"") {
        match reader.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => seen.push_str(&String::from_utf8_lossy(&buf[..n])),
        }
    }
    assert!(
        seen.contains("\"kind\":\"frame\""),
        "no frame events: {seen:.400}"
    );
    assert!(seen.contains("\"kind\":\"phase\""), "no phase events");
    assert!(seen.contains("\"complete\""), "no completion event");
    drop(stuck);
}

#[test]
fn abort_then_resume_through_the_api() {
    let d = Daemon::start();
    let (code, _) = d.call("POST", "/sessions", Some(r#"{"name": "s"}"#));
    assert_eq!(code, 201);
    d.wait_frames("s", 3);
    let (code, v) = d.call("POST", "/sessions/s/abort", None);
    assert_eq!(code, 202, "{v}");
    let end = d.wait_end("s");
    assert_eq!(end["state"], "interrupted", "{end}");
    assert!(
        end["error"].as_str().unwrap_or("").contains("aborted"),
        "{end}"
    );
    // Only an interrupted session resumes; `continue` needs a waiting one.
    let (code, _) = d.call("POST", "/sessions/s/continue", None);
    assert_eq!(code, 409);
    let out = d.ctl(&["resume", "s", "--wait"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(d.session("s")["state"], "complete");
}

#[test]
fn a_daemon_killed_mid_session_restarts_and_resumes_to_the_same_bytes() {
    let mut d = Daemon::start();
    // The same config by the CLI, uninterrupted.
    let reference = d._tmp.path().join("reference");
    let out = Command::new(BIN)
        .args(["session", "--quiet", "--config"])
        .arg(&d.config)
        .arg("--out")
        .arg(&reference)
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let out = d.ctl(&["start", "s"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    d.wait_frames("s", 6);
    d.kill9();
    assert!(d.socket.exists(), "SIGKILL leaves the socket file");
    // A new daemon takes the stale socket over and finds the session interrupted.
    d.spawn(&[]);
    let v = d.session("s");
    assert_eq!(v["state"], "interrupted", "{v}");
    let (code, v) = d.call("POST", "/sessions/s/resume", None);
    assert_eq!(code, 202, "{v}");
    let end = d.wait_end("s");
    assert_eq!(end["state"], "complete", "{end}");
    let (a, b) = (
        session_outputs(&reference),
        session_outputs(&d.root.join("s")),
    );
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "other files"
    );
    for (name, bytes) in &a {
        assert!(
            b[name] == *bytes,
            "{name} differs from the uninterrupted session's"
        );
    }
}

#[test]
fn an_operator_step_waits_for_continue_with_the_separation_so_far_in_the_preview() {
    let d = Daemon::start();
    let asked = common::quick_session_config()
        .replace("[calibration]\n", "[calibration]\nask_operator = true\n");
    assert!(asked.contains("ask_operator = true"));
    let body = serde_json::json!({ "name": "asked", "config": asked }).to_string();
    let (code, v) = d.call("POST", "/sessions", Some(&body));
    assert_eq!(code, 201, "{v}");

    // The session stops at the white target and says what a person must do.
    let deadline = Instant::now() + Duration::from_secs(600);
    let waiting = loop {
        let v = d.session("asked");
        if v["state"] == "waiting" {
            break v;
        }
        assert_eq!(v["state"], "running", "{v}");
        assert!(Instant::now() < deadline, "never waiting: {v}");
        std::thread::sleep(Duration::from_millis(20));
    };
    let message = waiting["message"].as_str().unwrap_or_default();
    assert!(message.contains("white reference target"), "{waiting}");
    let (_, st) = d.call("GET", "/status", None);
    assert_eq!(st["session"]["state"], "waiting", "{st}");

    // Every subject frame is in, nothing is separated yet: the preview is the live one.
    assert!(!d.root.join("asked").join("direct.exr").exists());
    let (code, head, png) = http_bytes(&d.socket, "/sessions/asked/preview/direct.png");
    assert_eq!(code, 200, "{head}");
    assert!(head.contains("x-skinrig-preview: live; frames="), "{head}");
    assert!(png.starts_with(b"\x89PNG"));
    let live = image::load_from_memory(&png).unwrap().to_luma8();
    assert!(
        live.pixels().any(|p| p.0[0] > 0),
        "a live preview with light in it"
    );

    // Confirming the wrong session is refused; the right one goes on (twice: target in, out).
    let (code, v) = d.call("POST", "/sessions/other/continue", None);
    assert_eq!(code, 404, "{v}");
    let mut confirmed = 0;
    let end = loop {
        let v = d.session("asked");
        match v["state"].as_str() {
            Some("waiting") => {
                let (code, c) = d.call("POST", "/sessions/asked/continue", None);
                assert_eq!(code, 200, "{c}");
                confirmed += 1;
            }
            Some("running") => {}
            _ => break v,
        }
        assert!(Instant::now() < deadline, "never ended: {v}");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(end["state"], "complete", "{end}");
    assert!(
        confirmed >= 2,
        "the target placed and taken away: {confirmed}"
    );
    let (code, head, _) = http_bytes(&d.socket, "/sessions/asked/preview/global.png");
    assert_eq!(code, 200, "{head}");
    assert!(head.contains("x-skinrig-preview: separation"), "{head}");

    // Asking changes who confirms, not what is captured: the same bytes as a session whose
    // simulated rig swaps the target by itself.
    let (code, v) = d.call("POST", "/sessions", Some(r#"{"name": "plain"}"#));
    assert_eq!(code, 201, "{v}");
    assert_eq!(d.wait_end("plain")["state"], "complete");
    assert_eq!(
        session_outputs(&d.root.join("asked")),
        session_outputs(&d.root.join("plain"))
    );
    // The simulated rig is the session's own: opened for each, never held.
    let (_, st) = d.call("GET", "/status", None);
    assert_eq!(st["devices"]["held"], false, "{st}");
    assert_eq!(st["devices"]["opened"], 2, "{st}");
}
