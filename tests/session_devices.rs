//! Sessions through the capture loop's frame matching, on the simulated devices with the
//! faults real drivers produce: late frames, counter gaps, repeated buffers, a free-running
//! camera, and a camera unplugged mid-session.

mod common;

use indicatif::ProgressBar;
use skinrig::rig::{FrameMatching, TriggerKind};
use skinrig::session::{run_session, SessionConfig, SessionError};

/// The default config without the measurement stage and the fit (what these tests check is
/// the capture of the separation set), with `tables` merged into it key by key.
fn config(tables: &str) -> SessionConfig {
    let text = skinrig::session::config::DEFAULT_CONFIG_TOML
        .replace("white_reference = true", "white_reference = false")
        .replace("[profile]\nenabled = true", "[profile]\nenabled = false");
    let mut base: toml::Table = toml::from_str(&text).expect("default config parses");
    common::merge_toml(
        &mut base,
        toml::from_str(tables).expect("test tables parse"),
    );
    let text = toml::to_string(&base).expect("config serialises");
    SessionConfig::from_toml_str(&text, "test").expect("test config parses")
}

#[test]
fn late_frames_are_drained_as_stale_when_they_arrive_during_the_retry() {
    // A late frame lands 0.8 s after its trigger: past the 0.5 s timeout, during the retry.
    let cfg =
        config("[fit]\nenabled = false\n[sim.faults]\nlate_probability = 0.15\nlate_ms = 800\n");
    let tmp = tempfile::tempdir().unwrap();
    let r = run_session(&cfg, &tmp.path().join("s"), &ProgressBar::hidden()).unwrap();
    assert!(r.dropped_frames > 0, "{r:?}");
    assert!(r.stale_frames > 0, "no late frame was drained: {r:?}");
    // Had a late frame been accepted for the next pattern, separation would be wrong.
    let e = r.truth_error.unwrap();
    assert!(e.direct_rel_rmse < 0.08, "{e:?}");
    let m = &r.manifest;
    for f in m.frames.iter().filter(|f| f.pattern_index.is_some()) {
        let (p, t) = (f.presented_ns.unwrap(), f.triggered_ns.unwrap());
        assert!(f.exposure_start_ns >= t && t >= p + 150_000_000, "{f:?}");
    }
    let mut seq: Vec<u64> = m.frames.iter().map(|f| f.sequence).collect();
    let n = seq.len();
    seq.dedup();
    assert_eq!(seq.len(), n, "a frame counter accepted twice");
}

#[test]
fn a_free_running_camera_is_matched_by_timestamp_after_the_settle() {
    let cfg = config("[fit]\nenabled = false\n[rig.trigger]\nkind = \"free-run\"\n");
    assert_eq!(cfg.rig.trigger.kind, TriggerKind::FreeRun);
    let tmp = tempfile::tempdir().unwrap();
    let r = run_session(&cfg, &tmp.path().join("s"), &ProgressBar::hidden()).unwrap();
    let m = &r.manifest;
    let trig = m.trigger.as_ref().unwrap();
    assert_eq!(trig.matching, FrameMatching::TimestampOnly);
    // Four driver buffers filled while the pattern settled are drained; the frames after them
    // were lost for lack of a buffer.
    assert!(r.stale_frames >= 4 * 20, "{r:?}");
    assert!(r.lost_frames > 0, "{r:?}");
    for f in m.frames.iter().filter(|f| f.pattern_index.is_some()) {
        assert_eq!(f.trigger_id, 0, "nothing was fired: {f:?}");
        assert!(
            f.exposure_start_ns >= f.presented_ns.unwrap() + 150_000_000,
            "exposed before the pattern settled: {f:?}"
        );
    }
    // As good as the same session triggered: every accepted frame saw its own pattern.
    let triggered = config("[fit]\nenabled = false\n");
    let t = run_session(&triggered, &tmp.path().join("t"), &ProgressBar::hidden()).unwrap();
    let (e, et) = (r.truth_error.unwrap(), t.truth_error.unwrap());
    assert!(
        (e.direct_rel_rmse - et.direct_rel_rmse).abs() < 0.002
            && (e.global_rel_rmse - et.global_rel_rmse).abs() < 0.002,
        "free-run {e:?} vs triggered {et:?}"
    );
    let text = std::fs::read_to_string(r.dir.join("manifest.json")).unwrap();
    assert!(text.contains("\"matching\": \"timestamp-only\""), "{text}");
}

#[test]
fn a_camera_unplugged_mid_session_fails_clearly_and_keeps_every_frame() {
    // The camera goes away after its 9th exposure, before that frame is read: 8 are kept.
    let cfg = config("[fit]\nenabled = false\n[sim.faults]\ndisconnect_after = 9\n");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let err = run_session(&cfg, &dir, &ProgressBar::hidden()).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, SessionError::Capture { captured: 8, .. }),
        "{msg}"
    );
    assert!(
        msg.contains("disconnected") && msg.contains("unplugged"),
        "{msg}"
    );
    assert_stopped_keeping(&dir, 8, &msg);
}

/// A session in `dir` that stopped (with `msg`) kept its first `frames` frames: journaled,
/// on disk, and the manifest marked incomplete.
fn assert_stopped_keeping(dir: &std::path::Path, frames: usize, msg: &str) {
    let journal = skinrig::session::manifest::Journal::read(dir).unwrap();
    assert_eq!(journal.len(), frames, "{msg}");
    for f in &journal {
        assert!(dir.join(&f.file).is_file(), "{f:?}");
    }
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    assert!(
        manifest.contains("\"status\": \"incomplete: "),
        "{manifest}"
    );
}

#[test]
fn a_trigger_box_that_cannot_be_opened_stops_the_session_before_any_capture() {
    let cfg = config("[rig.trigger]\nkind = \"serial\"\nport = \"/dev/null\"\n");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let err = run_session(&cfg, &dir, &ProgressBar::hidden()).unwrap_err();
    let msg = err.to_string();
    if cfg!(feature = "serial") {
        // The box is opened first: /dev/null never answers.
        assert!(msg.contains("/dev/null"), "{msg}");
    } else {
        assert!(msg.contains("cargo feature `serial`"), "{msg}");
    }
    assert!(!dir.join("journal.jsonl").exists());
}

/// A whole session with every exposure fired by the serial trigger box: the box simulator on a
/// pseudo-terminal speaks the protocol of docs/trigger.md, and its output is wired to the
/// simulated camera's trigger input.
#[cfg(feature = "serial")]
mod serial_box {
    use super::*;
    use skinrig::rig::camera::sim::{open_rig_in, SimWorld};
    use skinrig::rig::trigger::boxsim::{BoxSim, BoxSimConfig};
    use skinrig::session::run_session_on;

    fn wired(
        tables: &str,
        box_cfg: BoxSimConfig,
    ) -> (SessionConfig, SimWorld, BoxSim, tempfile::TempDir) {
        let mut cfg = config(tables);
        let world = SimWorld::new(&cfg.sim).unwrap();
        let input = world.trigger_input();
        let sim = BoxSim::start(BoxSimConfig {
            on_pulse: Some(Box::new(move |_| input.pulse())),
            ..box_cfg
        })
        .unwrap();
        cfg.rig.trigger.kind = TriggerKind::Serial;
        cfg.rig.trigger.port = Some(sim.path().to_string());
        (cfg, world, sim, tempfile::tempdir().unwrap())
    }

    #[test]
    fn every_frame_is_the_boxs_pulse_and_the_separation_is_the_triggered_ones() {
        let tables = "[fit]\nenabled = false\n";
        let (cfg, world, sim, tmp) = wired(tables, BoxSimConfig::default());
        let rig = open_rig_in(world, &cfg.rig.trigger).unwrap();
        let r = run_session_on(&cfg, rig, &tmp.path().join("s"), &ProgressBar::hidden()).unwrap();
        let m = &r.manifest;
        let trig = m.trigger.as_ref().unwrap();
        assert_eq!(trig.kind, TriggerKind::Serial);
        assert!(
            trig.identity
                .as_deref()
                .unwrap_or("")
                .contains("skinrig-trigger"),
            "{trig:?}"
        );
        // The dark frame needs no pulse; every pattern frame is one, counted by the box.
        let counts: Vec<u64> = m
            .frames
            .iter()
            .filter(|f| f.pattern_index.is_some())
            .map(|f| f.trigger_id)
            .collect();
        assert_eq!(counts, (1..=counts.len() as u64).collect::<Vec<_>>());
        assert_eq!(sim.pulses(), counts.len() as u64);
        let triggered = config(tables);
        let t = run_session(&triggered, &tmp.path().join("t"), &ProgressBar::hidden()).unwrap();
        assert_eq!(
            r.truth_error, t.truth_error,
            "the same frames, fired by the box"
        );
    }

    #[test]
    fn a_box_that_resets_mid_session_stops_it_and_keeps_every_frame() {
        let (cfg, world, _sim, tmp) = wired(
            "[fit]\nenabled = false\n",
            BoxSimConfig {
                reset_after: Some(6),
                ..BoxSimConfig::default()
            },
        );
        let dir = tmp.path().join("s");
        let rig = open_rig_in(world, &cfg.rig.trigger).unwrap();
        let err = run_session_on(&cfg, rig, &dir, &ProgressBar::hidden()).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("reset"), "{msg}");
        // The dark frame and the 6 pulses before the reset.
        super::assert_stopped_keeping(&dir, 7, &msg);
    }
}

#[test]
fn every_shipped_config_parses_and_validates() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let mut names = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let cfg = SessionConfig::from_file(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            names.push((path.file_name().unwrap().to_owned(), cfg));
        }
    }
    let kinds: Vec<_> = names
        .iter()
        .map(|(_, c)| (c.rig.camera.kind, c.rig.trigger.kind))
        .collect();
    use skinrig::rig::CameraBackend;
    assert!(
        kinds.contains(&(CameraBackend::V4l2, TriggerKind::Serial)),
        "{kinds:?}"
    );
    assert!(
        kinds.contains(&(CameraBackend::Aravis, TriggerKind::Software)),
        "{kinds:?}"
    );
    assert!(
        kinds.contains(&(CameraBackend::Nokhwa, TriggerKind::FreeRun)),
        "{kinds:?}"
    );
}

#[test]
fn a_bad_device_setting_is_a_config_error_naming_the_key() {
    for (tables, key) in [
        (
            "[rig.camera]\nkind = \"v4l2\"\nbuffers = 1000\n",
            "rig.camera",
        ),
        ("[rig.trigger]\nkind = \"serial\"\n", "rig.trigger"),
        ("[rig.trigger]\npulse_width_us = 0\n", "rig.trigger"),
    ] {
        // The default's `camera = "sim"` makes way for a [rig.camera] table.
        let base = skinrig::session::config::DEFAULT_CONFIG_TOML.replace("camera = \"sim\"\n", "");
        let text = format!("{base}\n{tables}");
        let e = SessionConfig::from_toml_str(&text, "bad.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml") && e.contains(key), "{tables}: {e}");
    }
}
