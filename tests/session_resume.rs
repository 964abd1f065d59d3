//! Sessions killed at any point resume to the bytes of an uninterrupted one.
//!
//! Each case runs the real binary with `SKINRIG_CRASH_AT` (it aborts there, as if killed:
//! no destructor, no flush), or kills it with SIGKILL while it captures, then runs
//! `skinrig session --resume` on the folder and compares every file with an uninterrupted
//! session of the same config: byte for byte, except `manifest.json` and `journal.jsonl`,
//! whose frames must agree in everything but the clock readings and the software trigger's
//! own count (which restarts with the process).

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

use common::{assert_clean_failure, folder_files, stderr, stdout, BIN};
use serde_json::Value;

/// The quick config (common::quick_session_config), or with `fit` the embedded default whole
/// (the measurement and fit phases are interrupted in `a_session_killed_while_fitting_resumes`).
fn config_text(fit: bool) -> String {
    if fit {
        skinrig::session::config::DEFAULT_CONFIG_TOML.to_string()
    } else {
        common::quick_session_config()
    }
}

struct Scratch {
    _tmp: tempfile::TempDir,
    root: PathBuf,
}

fn scratch() -> Scratch {
    let tmp = tempfile::tempdir().expect("tempdir");
    let root = tmp.path().to_path_buf();
    Scratch { _tmp: tmp, root }
}

fn write_config(dir: &Path, fit: bool) -> PathBuf {
    let p = dir.join(if fit { "fit.toml" } else { "quick.toml" });
    if !p.exists() {
        std::fs::write(&p, config_text(fit)).expect("config written");
    }
    p
}

fn session(config: &Path, out: &Path, crash_at: Option<&str>) -> Output {
    let mut cmd = Command::new(BIN);
    cmd.arg("session")
        .arg("--quiet")
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(out)
        .env_remove("RUST_LOG")
        .stdin(Stdio::null());
    if let Some(p) = crash_at {
        cmd.env("SKINRIG_CRASH_AT", p);
    }
    cmd.output().expect("the skinrig binary runs")
}

fn resume(dir: &Path, extra: &[&str]) -> Output {
    Command::new(BIN)
        .args(["session", "--quiet", "--resume"])
        .arg(dir)
        .args(extra)
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .output()
        .expect("the skinrig binary runs")
}

fn manifest(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("manifest.json")).expect("manifest.json");
    serde_json::from_str(&text).expect("manifest is JSON")
}

/// A frame entry without what the clock or the restarted software trigger decide.
fn frame_identity(f: &Value) -> Value {
    let mut f = f.clone();
    if let Some(o) = f.as_object_mut() {
        for k in [
            "presented_ns",
            "triggered_ns",
            "exposure_start_ns",
            "trigger_id",
        ] {
            o.remove(k);
        }
    }
    f
}

/// `got` holds what `want` (an uninterrupted session) holds.
fn assert_same_session(want: &Path, got: &Path, case: &str) {
    let (a, b) = (folder_files(want), folder_files(got));
    let names = |m: &BTreeMap<String, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b), "{case}: the folders hold other files");
    for (name, bytes) in &a {
        if name == "manifest.json" || name == "journal.jsonl" {
            continue;
        }
        assert!(
            b[name] == *bytes,
            "{case}: {name} differs from the uninterrupted session's"
        );
    }
    let (ma, mb) = (manifest(want), manifest(got));
    assert_eq!(mb["status"], "complete", "{case}");
    for key in [
        "config",
        "patterns",
        "camera",
        "camera_accepted",
        "separation",
        "sim",
    ] {
        assert_eq!(ma[key], mb[key], "{case}: manifest.{key} differs");
    }
    let frames = |m: &Value| -> Vec<Value> {
        m["frames"]
            .as_array()
            .expect("frames")
            .iter()
            .map(frame_identity)
            .collect()
    };
    assert_eq!(frames(&ma), frames(&mb), "{case}: manifest frames differ");
    assert!(
        !mb["resumed"].as_array().is_none_or(|r| r.is_empty()),
        "{case}: the manifest does not record the resumption"
    );
}

/// The uninterrupted session every case compares with, per config.
fn reference(fit: bool) -> &'static Path {
    static QUICK: OnceLock<Scratch> = OnceLock::new();
    static FIT: OnceLock<Scratch> = OnceLock::new();
    let cell = if fit { &FIT } else { &QUICK };
    let s = cell.get_or_init(|| {
        let s = scratch();
        let cfg = write_config(&s.root, fit);
        let out = session(&cfg, &s.root.join("ref"), None);
        assert!(out.status.success(), "reference session: {}", stderr(&out));
        s
    });
    Box::leak(s.root.join("ref").into_boxed_path())
}

/// Runs a session that aborts at `point`, checks it died there leaving an incomplete folder,
/// resumes it and compares with the reference. Returns the scratch folder and the session.
fn crash_and_resume(point: &str, fit: bool) -> (Scratch, PathBuf) {
    let want = reference(fit);
    let s = scratch();
    let cfg = write_config(&s.root, fit);
    let dir = s.root.join("s");
    let out = session(&cfg, &dir, Some(point));
    assert!(
        out.status.code().is_none(),
        "{point}: the session was to abort there, it exited {:?}: {}",
        out.status,
        stderr(&out)
    );
    assert!(
        stderr(&out).contains(&format!("SKINRIG_CRASH_AT={point}")),
        "{point}: {}",
        stderr(&out)
    );
    let m = manifest(&dir);
    assert_ne!(m["status"], "complete", "{point}");
    let out = resume(&dir, &[]);
    assert!(
        out.status.success(),
        "{point}: resume failed: {}\n{}",
        stderr(&out),
        stdout(&out)
    );
    assert!(stdout(&out).contains("resumed     at frame"), "{point}");
    assert_same_session(want, &dir, point);
    (s, dir)
}

/// The order of the first frame with `role` in the reference session.
fn order_of(role: &str) -> usize {
    let m = manifest(reference(false));
    m["frames"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["role"]["kind"] == role)
        .and_then(|f| f["order"].as_u64())
        .unwrap_or_else(|| panic!("no {role} frame in the reference session")) as usize
}

#[test]
fn a_session_killed_before_its_first_frame_resumes() {
    crash_and_resume("phase:capturing", false);
}

#[test]
fn a_session_killed_with_a_frame_in_flight_resumes_without_it() {
    // The frame's file is in place, its journal line not written: it is not trusted.
    let (_s, dir) = crash_and_resume("written:7", false);
    let m = manifest(&dir);
    let removed = &m["resumed"][0]["removed"];
    assert!(
        removed.as_array().is_some_and(|r| r
            .iter()
            .any(|f| f.as_str().is_some_and(|f| f.starts_with("frames/007-")))),
        "the frame in flight is not listed as removed: {removed}"
    );
    assert_eq!(m["resumed"][0]["frames_kept"], 7);
}

#[test]
fn a_session_killed_between_frames_resumes() {
    crash_and_resume("frame:12", false);
}

#[test]
fn a_session_killed_with_the_white_target_in_place_places_it_again() {
    // After the target was placed and its first frame taken: the resumed rig must have the
    // target in front again before it captures the black frame on it.
    let white = order_of("reference-white");
    crash_and_resume(&format!("frame:{white}"), false);
    // And with the white frame itself in flight.
    crash_and_resume(&format!("written:{white}"), false);
}

#[test]
fn a_session_killed_while_separating_or_exporting_resumes() {
    let (_s, dir) = crash_and_resume("phase:separating", false);
    assert!(dir.join("direct.exr").is_file());
    crash_and_resume("phase:exporting", false);
}

#[test]
fn a_session_killed_while_measuring_or_finishing_resumes() {
    crash_and_resume("phase:measuring", false);
    crash_and_resume("phase:finishing", false);
}

#[test]
fn a_session_killed_while_fitting_resumes() {
    crash_and_resume("phase:fitting", true);
}

#[test]
fn a_session_killed_by_sigkill_mid_capture_resumes() {
    let want = reference(false);
    let s = scratch();
    let cfg = write_config(&s.root, false);
    let dir = s.root.join("s");
    let mut child = Command::new(BIN)
        .args(["session", "--quiet", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&dir)
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the skinrig binary starts");
    // Killed once 9 frames are journaled: wherever it is in the 10th.
    let journal = dir.join("journal.jsonl");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(600);
    loop {
        let lines = std::fs::read_to_string(&journal)
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if lines >= 9 {
            break;
        }
        if let Ok(Some(status)) = child.try_wait() {
            panic!("the session ended ({status}) before it could be killed");
        }
        assert!(std::time::Instant::now() < deadline, "no 9 frames in 600 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().expect("SIGKILL");
    child.wait().expect("reaped");
    let out = resume(&dir, &[]);
    assert!(out.status.success(), "resume failed: {}", stderr(&out));
    assert_same_session(want, &dir, "SIGKILL");
}

#[test]
fn resuming_with_another_config_or_a_complete_session_is_refused() {
    let s = scratch();
    let cfg = write_config(&s.root, false);
    let dir = s.root.join("s");
    let out = session(&cfg, &dir, Some("frame:3"));
    assert!(out.status.code().is_none());
    // Another shuffle of the patterns: a mixed session if it were allowed.
    let other = s.root.join("other.toml");
    std::fs::write(
        &other,
        config_text(false).replace("[session]\n", "[session]\nshuffle_seed = 7\n"),
    )
    .unwrap();
    let out = resume(&dir, &["--config", other.to_str().unwrap()]);
    assert_clean_failure(&out, &["cannot resume", "config differs", "[session]"]);
    // The recorded config itself is accepted, and the session completes.
    let out = resume(&dir, &["--config", cfg.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = resume(&dir, &[]);
    assert_clean_failure(&out, &["cannot resume", "complete"]);
    // Not a session folder at all.
    let out = resume(&s.root.join("nothing-here"), &[]);
    assert_clean_failure(&out, &["cannot resume"]);
}

#[test]
fn a_corrupt_journal_or_a_missing_frame_is_an_error_and_temp_files_go() {
    let s = scratch();
    let cfg = write_config(&s.root, false);
    let dir = s.root.join("s");
    let out = session(&cfg, &dir, Some("frame:5"));
    assert!(out.status.code().is_none());
    let journal = dir.join("journal.jsonl");
    let good = std::fs::read_to_string(&journal).unwrap();

    // A middle line that is not a frame entry: corruption, not a crash.
    let mut lines: Vec<&str> = good.lines().collect();
    lines[2] = "{\"not\": \"a frame\"}";
    std::fs::write(&journal, lines.join("\n") + "\n").unwrap();
    let out = resume(&dir, &[]);
    assert_clean_failure(&out, &["journal", "line 3"]);

    // A journaled frame deleted after the crash.
    std::fs::write(&journal, &good).unwrap();
    let first: Value = serde_json::from_str(good.lines().nth(1).unwrap()).unwrap();
    let file = dir.join(first["file"].as_str().unwrap());
    let kept = std::fs::read(&file).unwrap();
    std::fs::remove_file(&file).unwrap();
    let out = resume(&dir, &[]);
    assert_clean_failure(&out, &["missing"]);
    std::fs::write(&file, kept).unwrap();

    // A torn last line, an atomic writer's temporary file and a stray frame: the session
    // resumes without them.
    let torn = format!("{good}{{\"order\": 6, \"fi");
    std::fs::write(&journal, torn).unwrap();
    std::fs::write(dir.join("frames/.006-white.png.tmp-1-1"), b"").unwrap();
    let out = resume(&dir, &[]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!dir.join("frames/.006-white.png.tmp-1-1").exists());
    let m = manifest(&dir);
    let removed = m["resumed"][0]["removed"].to_string();
    assert!(removed.contains(".006-white.png.tmp-1-1"), "{removed}");
    assert_same_session(reference(false), &dir, "torn journal");
}

#[test]
fn an_interrupted_folder_can_be_reseparated() {
    let s = scratch();
    let cfg = write_config(&s.root, false);
    let dir = s.root.join("s");
    let out = session(&cfg, &dir, Some("phase:separating"));
    assert!(out.status.code().is_none());
    let out2 = s.root.join("again");
    let out = common::run(&[
        "separate",
        "--session",
        dir.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    // The same direct image as the uninterrupted session's.
    assert_eq!(
        std::fs::read(out2.join("direct.exr")).unwrap(),
        std::fs::read(reference(false).join("direct.exr")).unwrap()
    );
}
