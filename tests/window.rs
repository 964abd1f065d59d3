//! The real projector window, end to end, on private X servers: Xvfb with Mesa's software
//! Vulkan (lavapipe) and again forcing OpenGL (llvmpipe through EGL), and Xorg's dummy driver
//! for two monitors. Every check grabs what the X server shows and compares it with the
//! pattern on every pixel.
//!
//! A test that cannot start its X server prints `skipped: <reason>` and passes, unless
//! `SKINRIG_REQUIRE_DISPLAY=1` (the test command sets it), where it fails.

use std::path::Path;
use std::process::{Command, Output};

use skinrig::pattern::PatternSet;
use skinrig::rig::xserver::{start_or_skip, XServer};

const BIN: &str = env!("CARGO_BIN_EXE_skinrig");
const LAVAPIPE_ICD: &str = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json";

/// The binary as a client of `x`, on the software GPU, with a private runtime dir.
fn skinrig(x: &XServer, runtime: &Path, args: &[&str]) -> Output {
    skinrig_env(x, runtime, args, &[])
}

fn skinrig_env(x: &XServer, runtime: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd: Command = x.client_command(BIN);
    cmd.envs(env.iter().copied());
    cmd.args(args)
        .env_remove("RUST_LOG")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("WAYLAND_SOCKET")
        .env_remove("WGPU_BACKEND")
        .env("XDG_RUNTIME_DIR", runtime);
    if Path::new(LAVAPIPE_ICD).exists() {
        cmd.env("VK_ICD_FILENAMES", LAVAPIPE_ICD);
    }
    cmd.output().expect("the skinrig binary runs")
}

fn text(out: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn runtime_dir() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(d.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
    }
    d
}

fn xvfb() -> Option<XServer> {
    start_or_skip(XServer::xvfb(640, 480)).expect("Xvfb must start: SKINRIG_REQUIRE_DISPLAY=1")
}

fn verify_every_shipped_set(backend: &str) {
    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    for name in PatternSet::shipped_names() {
        let out = skinrig(
            &x,
            rt.path(),
            &[
                "project",
                name,
                "--verify",
                "--backend",
                backend,
                "--pace-hz",
                "240",
            ],
        );
        let t = text(&out);
        assert!(out.status.success(), "{name} on {backend}: {t}");
        let n = PatternSet::shipped(name).unwrap().patterns.len();
        assert!(
            t.contains(&format!("{n} of {n} patterns exact")),
            "{name} on {backend}: {t}"
        );
        assert!(!t.contains("FAIL"), "{name} on {backend}: {t}");
    }
}

#[test]
fn every_shipped_pattern_is_exact_through_vulkan() {
    verify_every_shipped_set("vulkan");
}

#[test]
fn every_shipped_pattern_is_exact_through_gl() {
    verify_every_shipped_set("gl");
}

#[test]
fn a_window_system_scale_factor_changes_nothing() {
    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    let scaled = [("WINIT_X11_SCALE_FACTOR", "2")];
    let out = skinrig_env(&x, rt.path(), &["monitors"], &scaled);
    let t = text(&out);
    assert!(out.status.success() && t.contains("scale 2"), "{t}");
    let out = skinrig_env(
        &x,
        rt.path(),
        &["project", "nayar-checker", "--verify", "--pace-hz", "240"],
        &scaled,
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("27 of 27 patterns exact"), "{t}");
}

#[test]
fn monitors_lists_the_xvfb_screen_and_a_missing_monitor_is_named() {
    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    let out = skinrig(&x, rt.path(), &["monitors"]);
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("640x480 at 0,0"), "{t}");
    assert!(t.contains("no refresh rate"), "{t}");
    let out = skinrig(
        &x,
        rt.path(),
        &["project", "flat", "--verify", "--monitor", "3"],
    );
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(t.contains("no monitor 3"), "{t}");
    assert!(t.contains("0 'screen' 640x480"), "{t}");
    assert!(!t.contains("panicked"), "{t}");
}

#[test]
fn without_a_display_the_window_commands_fail_clearly() {
    let out = Command::new(BIN)
        .args(["monitors"])
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(t.contains("DISPLAY=<unset>"), "{t}");
    assert!(!t.contains("panicked"), "{t}");
}

/// Every frame of the loopback session in `out_dir` equals its pattern on every pixel, and was
/// captured after its pattern was presented and the settle time.
fn assert_frames_equal_the_patterns(out_dir: &Path) {
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("manifest.json")).unwrap())
            .unwrap();
    let set = PatternSet::resolve(manifest["pattern_set"].as_str().unwrap()).unwrap();
    let (w, h) = (
        manifest["projector"]["width"].as_u64().unwrap() as u32,
        manifest["projector"]["height"].as_u64().unwrap() as u32,
    );
    assert_eq!((w, h), (640, 480));
    let frames = manifest["frames"].as_array().unwrap();
    assert_eq!(frames.len(), set.patterns.len(), "one frame per pattern");
    for f in frames {
        let k = f["pattern_index"].as_u64().unwrap() as usize;
        let want = set.patterns[k].render_u8(w, h, &set.gamma);
        let img = skinrig::io::read_image(&out_dir.join(f["file"].as_str().unwrap())).unwrap();
        assert_eq!((img.width(), img.height(), img.channels()), (640, 480, 1));
        let differ = img
            .data()
            .iter()
            .zip(&want)
            .filter(|(g, w)| **g != f32::from(**w))
            .count();
        assert_eq!(
            differ, 0,
            "frame of pattern {k} ('{}')",
            set.patterns[k].name
        );
        let presented = f["presented_ns"].as_u64().unwrap();
        let exposed = f["exposure_start_ns"].as_u64().unwrap();
        assert!(exposed >= presented + 30_000_000, "{f}");
    }
}

#[test]
fn loopback_session_frames_equal_the_patterns() {
    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("s");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/window-loopback.toml");
    let out = skinrig(
        &x,
        rt.path(),
        &[
            "session",
            "--quiet",
            "--config",
            config,
            "--out",
            out_dir.to_str().unwrap(),
        ],
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert_frames_equal_the_patterns(&out_dir);
    assert!(out_dir.join("direct.exr").exists());
}

#[test]
fn two_monitors_the_window_fills_the_chosen_one_and_the_other_stays_black() {
    let Some(x) = start_or_skip(XServer::dummy_xorg(&[(640, 480), (800, 600)]))
        .expect("Xorg with the dummy driver must start: SKINRIG_REQUIRE_DISPLAY=1")
    else {
        return;
    };
    let rt = runtime_dir();
    let out = skinrig(&x, rt.path(), &["monitors", "--json"]);
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    let list: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let list = list.as_array().unwrap();
    assert_eq!(list.len(), 2, "{t}");
    let geometry: Vec<(i64, i64, u64, u64)> = list
        .iter()
        .map(|m| {
            (
                m["x"].as_i64().unwrap(),
                m["y"].as_i64().unwrap(),
                m["width"].as_u64().unwrap(),
                m["height"].as_u64().unwrap(),
            )
        })
        .collect();
    assert!(geometry.contains(&(0, 0, 640, 480)), "{geometry:?}");
    assert!(geometry.contains(&(640, 0, 800, 600)), "{geometry:?}");
    for index in ["0", "1"] {
        let out = skinrig(
            &x,
            rt.path(),
            &[
                "project",
                "stripes-vertical",
                "--verify",
                "--expect-black-outside",
                "--monitor",
                index,
                "--pace-hz",
                "240",
            ],
        );
        let t = text(&out);
        assert!(out.status.success(), "monitor {index}: {t}");
        assert!(t.contains("; 0 lit px outside the monitor"), "{t}");
    }
}

#[test]
fn a_smaller_pattern_is_placed_exactly_with_black_around_or_refused() {
    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    for (backend, args) in [
        (
            "vulkan",
            &["--size", "500x300", "--placement", "centre"][..],
        ),
        (
            "gl",
            &[
                "--size",
                "100x60",
                "--placement",
                "offset",
                "--offset",
                "540,420",
            ][..],
        ),
    ] {
        let mut all = vec!["project", "nayar-checker", "--verify", "--backend", backend];
        all.extend_from_slice(args);
        let out = skinrig(&x, rt.path(), &all);
        let t = text(&out);
        assert!(out.status.success(), "{args:?}: {t}");
        assert!(t.contains("27 of 27 patterns exact"), "{args:?}: {t}");
    }
    // Never scaled: a size mismatch without a placement, or a placement off the monitor, fails.
    let out = skinrig(
        &x,
        rt.path(),
        &["project", "flat", "--verify", "--size", "100x100"],
    );
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(
        t.contains("pattern is 100x100 but the monitor is 640x480"),
        "{t}"
    );
    let out = skinrig(
        &x,
        rt.path(),
        &[
            "project",
            "flat",
            "--verify",
            "--size",
            "100x100",
            "--placement",
            "offset",
            "--offset",
            "541,0",
        ],
    );
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(t.contains("runs off the 640x480 monitor"), "{t}");
    assert!(!t.contains("panicked"), "{t}");
}

#[test]
fn latency_calibration_runs_through_the_real_window() {
    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("latency.json");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/window-loopback.toml");
    let out = skinrig(
        &x,
        rt.path(),
        &[
            "calibrate",
            "latency",
            "--quiet",
            "--config",
            config,
            "--trials",
            "3",
            "--max-lag-ms",
            "100",
            "--json",
            json.to_str().unwrap(),
        ],
    );
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["white_level_dn"].as_f64(), Some(255.0), "{report}");
    assert_eq!(report["black_level_dn"].as_f64(), Some(0.0), "{report}");
    let trials = report["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 3);
    // The X server holds the new pattern when `show` returns: a grab sees it at once, within
    // the half exposure and the grab's own time, so the loopback's settle_ms = 30 covers it.
    for tr in trials {
        let d = tr["delay_ms"].as_f64().unwrap();
        assert!((0.0..30.0).contains(&d), "{tr}");
    }
}

/// The daemon keeps a real rig open between sessions: the second session with the same `[rig]`
/// takes the window and the screen camera as the first left them, and its frames are still
/// the patterns, pixel for pixel.
#[cfg(feature = "daemon")]
#[test]
fn the_daemon_holds_the_window_between_two_sessions() {
    use std::process::Stdio;
    use std::time::{Duration, Instant};

    let Some(x) = xvfb() else { return };
    let rt = runtime_dir();
    let dir = tempfile::tempdir().unwrap();
    let socket = rt.path().join("d.sock");
    let root = dir.path().join("sessions");
    let log = dir.path().join("daemon.log");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/window-loopback.toml");
    let mut cmd = x.client_command(BIN);
    cmd.args(["daemon", "--socket"])
        .arg(&socket)
        .arg("--root")
        .arg(&root)
        .args(["--config", config])
        .env_remove("RUST_LOG")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("WGPU_BACKEND")
        .env("XDG_RUNTIME_DIR", rt.path())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap());
    if Path::new(LAVAPIPE_ICD).exists() {
        cmd.env("VK_ICD_FILENAMES", LAVAPIPE_ICD);
    }
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut daemon = Kill(cmd.spawn().expect("the daemon starts"));
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::os::unix::net::UnixStream::connect(&socket).is_err() {
        if let Ok(Some(status)) = daemon.0.try_wait() {
            panic!(
                "the daemon exited ({status}): {}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        assert!(
            Instant::now() < deadline,
            "the daemon did not listen in 60 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let ctl = |args: &[&str]| {
        let out = Command::new(BIN)
            .arg("ctl")
            .arg("--socket")
            .arg(&socket)
            .args(args)
            .env_remove("RUST_LOG")
            .output()
            .expect("ctl runs");
        let t = format!(
            "{}\ndaemon log:\n{}",
            text(&out),
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        assert!(out.status.success(), "ctl {args:?}: {t}");
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    ctl(&["start", "first", "--wait"]);
    let status: serde_json::Value = serde_json::from_str(&ctl(&["status"])).unwrap();
    assert_eq!(status["devices"]["held"], true, "{status}");
    assert_eq!(status["devices"]["sessions_on_held"], 1, "{status}");
    ctl(&["start", "second", "--wait"]);
    let status: serde_json::Value = serde_json::from_str(&ctl(&["status"])).unwrap();
    let devices = &status["devices"];
    assert_eq!(devices["held"], true, "{status}");
    assert_eq!(devices["sessions_on_held"], 2, "{status}");
    assert_eq!(
        devices["opened"], 1,
        "one rig opened for both sessions: {status}"
    );
    assert!(devices["projector"].is_string(), "{status}");
    assert_frames_equal_the_patterns(&root.join("first"));
    assert_frames_equal_the_patterns(&root.join("second"));
}
