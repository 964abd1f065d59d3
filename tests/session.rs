//! The simulated rig end to end: capture → separation → export, re-separation, faults.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use indicatif::ProgressBar;
use skinrig::io::read_image;
use skinrig::session::{reseparate, run_session, SessionConfig, SessionError, SessionReport};

/// One default session shared by the tests that only read it (it takes seconds).
fn default_session() -> &'static (tempfile::TempDir, SessionReport) {
    static S: OnceLock<(tempfile::TempDir, SessionReport)> = OnceLock::new();
    S.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("tempdir");
        let cfg = SessionConfig::embedded_default().expect("embedded config parses");
        let dir = tmp.path().join("s");
        let report = run_session(&cfg, &dir, &ProgressBar::hidden()).expect("default session runs");
        (tmp, report)
    })
}

fn config(extra: &str) -> SessionConfig {
    let text = format!("{}\n{extra}", skinrig::session::config::DEFAULT_CONFIG_TOML);
    SessionConfig::from_toml_str(&text, "test").expect("test config parses")
}

/// Merges `extra` tables into the default config text (later keys of the same table win only
/// if the table is not repeated; we only add tables the default lacks).
fn config_with(tables: &str) -> SessionConfig {
    let base: toml::Table = toml::from_str(skinrig::session::config::DEFAULT_CONFIG_TOML).unwrap();
    let add: toml::Table = toml::from_str(tables).unwrap();
    let mut merged = base;
    merge(&mut merged, add);
    let text = toml::to_string(&merged).unwrap();
    SessionConfig::from_toml_str(&text, "test").expect("test config parses")
}

fn merge(into: &mut toml::Table, from: toml::Table) {
    for (k, v) in from {
        match (into.get_mut(&k), v) {
            (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
            (_, v) => {
                into.insert(k, v);
            }
        }
    }
}

/// `a` and `b` equal, numbers to 1e-9 relative.
fn assert_json_close(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    use serde_json::Value as V;
    match (a, b) {
        (V::Number(x), V::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(y.abs()),
                "{at}: {x} vs {y}"
            );
        }
        (V::Array(x), V::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_json_close(p, q, &format!("{at}[{i}]"));
            }
        }
        (V::Object(x), V::Object(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (k, p) in x {
                assert_json_close(p, &y[k], &format!("{at}.{k}"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

fn max_abs_diff(a: &Path, b: &Path) -> f32 {
    let (x, y) = (read_image(a).unwrap(), read_image(b).unwrap());
    assert_eq!(x.shape(), y.shape(), "{} vs {}", a.display(), b.display());
    x.data()
        .iter()
        .zip(y.data())
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f32::max)
}

#[test]
fn default_session_writes_every_file_and_matches_ground_truth() {
    let (_tmp, r) = default_session();
    // dark + white + black + 25 checkerboards, then the profile bracket (4 exposures × black +
    // line) and the white reference (white, black, dark)
    assert_eq!(r.frames, 39);
    for f in [
        "direct.exr",
        "global.exr",
        "qa.exr",
        "separation.json",
        "manifest.json",
        "journal.jsonl",
        "previews/direct.png",
        "previews/global.png",
        "truth/direct.exr",
        "truth/global.exr",
        "truth/background.exr",
        "r_direct.exr",
        "r_indirect.exr",
        "profile.csv",
        "profile-R.csv",
        "profile-G.csv",
        "profile-B.csv",
    ] {
        assert!(r.dir.join(f).is_file(), "missing {f}");
    }
    for fe in &r.manifest.frames {
        assert!(r.dir.join(&fe.file).is_file(), "missing frame {}", fe.file);
    }
    assert_eq!(r.manifest.status, "complete");
    // Every frame is in the journal, in capture order.
    let journal = skinrig::session::manifest::Journal::read(&r.dir).unwrap();
    assert_eq!(journal, r.manifest.frames);
    // Periods in px and mm are recorded for the shifted patterns.
    let hf = r
        .manifest
        .patterns
        .iter()
        .find(|p| p.name.starts_with("checker"))
        .unwrap();
    assert_eq!((hf.period_x_px, hf.period_y_px), (Some(16.0), Some(16.0)));
    let mm = hf.period_x_mm.unwrap();
    assert!((mm - 1.6).abs() < 1e-9, "{mm}");
    // The default kernel is >= 1 mm wide: the 1.6 mm period leaks < 0.1% of it into direct.
    let leak = r
        .manifest
        .sim
        .as_ref()
        .unwrap()
        .kernel_mtf_at_pattern_rgb
        .unwrap();
    assert!(leak.iter().all(|&k| (0.0..1e-3).contains(&k)), "{leak:?}");
    // Accuracy within what `skinrig bench separation` reports for this estimator (docs/bench.md).
    let e = r.truth_error.expect("simulated rig reports error vs truth");
    assert!(e.direct_rel_rmse < 0.05, "direct {e:?}");
    assert!(e.global_rel_rmse < 0.025, "global {e:?}");
    assert!(e.direct_rel_bias.abs() < 0.02, "direct bias {e:?}");
    assert!(e.pixels > 50_000);
}

#[test]
fn default_session_measures_a_calibrated_line_profile() {
    let (_tmp, r) = default_session();
    // profile.csv is what `skinrig fit --profile` reads: it parses, spans the configured
    // ±8 mm (less what sank into the noise floor) and carries a stderr per sample.
    let text = std::fs::read_to_string(r.dir.join("profile.csv")).unwrap();
    let p = skinrig::fit::Profile::parse_csv(&text, "profile.csv").unwrap();
    assert_eq!(p.geometry(), skinrig::fit::Geometry::Line);
    assert!(p.has_stderr());
    let s = p.samples();
    assert!(s.len() > 100, "{} samples", s.len());
    assert!(s[0].pos_mm < -4.0 && s[s.len() - 1].pos_mm > 4.0);
    // Peak at the line, falling off to both sides.
    let peak = s.iter().max_by(|a, b| a.value.total_cmp(&b.value)).unwrap();
    assert!(peak.pos_mm.abs() < 0.2, "peak at {} mm", peak.pos_mm);
    let m = r
        .measurement
        .as_ref()
        .expect("the session returns its measurement");
    assert_eq!(m.profiles.len(), 3);
    let rec = r.manifest.measurement.as_ref().unwrap();
    let prof = rec.profile.as_ref().unwrap();
    assert_eq!(prof.mm_per_camera_px_source, "simulated geometry");
    assert!((prof.line_width_mm - 0.2).abs() < 1e-12);
    assert_eq!(prof.exposures_us.len(), 4);
    // The HDR bracket reaches well beyond what one exposure could.
    for c in &prof.channels {
        let dr = c.dynamic_range_decades.unwrap();
        assert!(dr > 2.0, "{}: {dr} decades", c.channel);
        assert!(c.exposures.iter().all(|e| e.samples_used > 0), "{c:?}");
    }
    // Calibrated reflectance: the region's mean direct reflectance is the truth's, which the
    // simulator gives in DN per unit radiance.
    let truth: serde_json::Value = r.manifest.sim.as_ref().unwrap().truth.clone();
    let dn: Vec<f64> = serde_json::from_value(truth["dn_per_unit_radiance"].clone()).unwrap();
    let gt = read_image(&r.dir.join("truth/direct.exr")).unwrap();
    let region = skinrig::fit::measure::PixelRect::from_array(rec.region_px);
    let gt_mean = skinrig::fit::measure::region_mean(&gt, &region, None).unwrap();
    for c in 0..3 {
        let want = gt_mean[c] / dn[c];
        let got = m.region_mean_direct[c];
        assert!(
            (got / want - 1.0).abs() < 0.03,
            "channel {c}: {got} vs {want}"
        );
        assert!(
            m.region_mean_indirect[c] > 0.05,
            "{:?}",
            m.region_mean_indirect
        );
    }
    let rd = read_image(&r.dir.join("r_direct.exr")).unwrap();
    assert_eq!(rd.shape(), gt.shape());
}

#[test]
fn default_session_fits_every_channel_and_flags_what_no_two_layer_model_explains() {
    let (_tmp, r) = default_session();
    let f = r
        .fit
        .as_ref()
        .expect("the default session runs the fit step");
    assert_eq!(f.channels.len(), 3);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.dir.join("fit.json")).unwrap()).unwrap();
    let chans = json["channels"].as_array().unwrap();
    assert_eq!(chans.len(), 3);
    for (c, name) in chans.iter().zip(["R", "G", "B"]) {
        assert_eq!(c["channel"], name);
        // The default scene's kernel is a sum of Gaussians with R_indirect well above what a
        // 0.5 mm top layer with R1 = R_direct can pass (R_ind(1 − R1) > T1²): the fit must say
        // so, with its stages' diagnostics, and never report NaN layers.
        let fit = &c["fit"];
        assert!(fit.is_object(), "{c}");
        assert_eq!(fit["layers_from"], "none", "{name}: {fit}");
        assert!(fit["layer1"].is_null() && fit["layer2"].is_null());
        assert!(!fit["seed"]["problems"].as_array().unwrap().is_empty());
        assert!(
            fit["seed"]["stages"]
                .as_array()
                .is_some_and(|s| !s.is_empty()),
            "{fit}"
        );
        let plot = c["plot"].as_str().unwrap();
        let svg = std::fs::read_to_string(r.dir.join(plot)).unwrap();
        assert!(
            svg.starts_with("<svg") || svg.starts_with("<?xml"),
            "{plot}"
        );
    }
}

#[test]
fn refitting_the_folder_reproduces_the_session_fit() {
    let (_tmp, r) = default_session();
    let out = tempfile::tempdir().unwrap();
    skinrig::session::fit_step::refit_session(&r.dir, out.path(), |_| {}).unwrap();
    let read = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("fit.json")).unwrap()).unwrap()
    };
    // The totals come back through manifest.json, so numbers may differ in the last digit.
    assert_json_close(&read(&r.dir), &read(out.path()), "fit.json");
    let e = skinrig::session::fit_step::refit_session(out.path(), out.path(), |_| {}).unwrap_err();
    assert!(e.to_string().contains("manifest.json"), "{e}");
}

#[test]
fn reseparating_the_folder_reproduces_the_session_output() {
    let (_tmp, r) = default_session();
    let (sep, manifest) = reseparate(&r.dir, |_| {}).unwrap();
    assert_eq!(manifest.frames.len(), r.frames);
    let direct = read_image(&r.dir.join("direct.exr")).unwrap();
    let global = read_image(&r.dir.join("global.exr")).unwrap();
    assert_eq!(sep.direct, direct);
    assert_eq!(sep.global, global);
}

#[test]
fn separate_command_on_the_session_frames_reproduces_the_session_output() {
    let (tmp, r) = default_session();
    let frame = |role: &str| -> PathBuf {
        let f = r
            .manifest
            .frames
            .iter()
            .find(|f| f.pattern == role)
            .unwrap_or_else(|| panic!("no {role} frame"));
        r.dir.join(&f.file)
    };
    let noise = r
        .manifest
        .config
        .separation
        .noise
        .expect("sim noise model recorded");
    let out = tmp.path().join("resep");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_skinrig"));
    cmd.arg("separate")
        .arg("--dark")
        .arg(frame("dark"))
        .arg("--white")
        .arg(frame("white"))
        .arg("--black")
        .arg(frame("black"))
        .arg("--gain-dn-per-electron")
        .arg(noise.gain_dn_per_electron.to_string())
        .arg("--read-noise-dn")
        .arg(noise.read_noise_dn.to_string())
        .arg("--pattern-set")
        .arg("nayar-checker")
        .arg("--out")
        .arg(&out);
    for f in r
        .manifest
        .frames
        .iter()
        .filter(|f| f.pattern.starts_with("checker"))
    {
        cmd.arg(r.dir.join(&f.file));
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        max_abs_diff(&out.join("direct.exr"), &r.dir.join("direct.exr")),
        0.0
    );
    assert_eq!(
        max_abs_diff(&out.join("global.exr"), &r.dir.join("global.exr")),
        0.0
    );
}

#[test]
fn dropped_and_stale_frames_are_noticed_and_retried() {
    let cfg = config_with(
        "[sim.faults]\ndrop_probability = 0.1\nstale_probability = 0.1\n[capture]\nmax_retries = 6\n[separation]\nestimator = \"max-min\"\n",
    );
    let tmp = tempfile::tempdir().unwrap();
    let r = run_session(&cfg, &tmp.path().join("s"), &ProgressBar::hidden()).unwrap();
    assert_eq!(r.frames, 39);
    assert!(r.dropped_frames > 0, "no drop seen: {r:?}");
    assert!(r.stale_frames > 0, "no stale frame seen: {r:?}");
    assert!(r.retries > 0);
    // Every accepted frame was exposed for its own pattern: separation is as good as without
    // faults (a stale frame accepted would show the previous pattern).
    let e = r.truth_error.unwrap();
    assert!(e.direct_rel_rmse < 0.08, "{e:?}");
    // Distinct trigger ids: no frame was accepted twice.
    let mut ids: Vec<u64> = r
        .manifest
        .frames
        .iter()
        .map(|f| f.trigger_id)
        .filter(|&t| t > 0)
        .collect();
    let n = ids.len();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), n);
}

#[test]
fn a_camera_that_never_delivers_fails_clearly_and_keeps_what_was_captured() {
    let cfg = config_with("[sim.faults]\ndrop_probability = 1.0\n[capture]\nmax_retries = 2\n");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let err = run_session(&cfg, &dir, &ProgressBar::hidden()).unwrap_err();
    let msg = format!("{err}");
    assert!(matches!(err, SessionError::Capture { .. }), "{msg}");
    assert!(msg.contains("white") && msg.contains("3 attempts"), "{msg}");
    // The dark frame (taken without a trigger) is on disk, in the journal and the manifest.
    let journal = skinrig::session::manifest::Journal::read(&dir).unwrap();
    assert_eq!(journal.len(), 1);
    assert!(dir.join(&journal[0].file).is_file());
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    assert!(
        manifest.contains("\"status\": \"incomplete: "),
        "{manifest}"
    );
}

#[test]
fn settle_shorter_than_projector_lag_is_caught_and_the_frames_are_kept() {
    // The projector's input lag is 100 ms; triggering 5 ms after present captures the previous
    // pattern. Timestamps can't see that; the frames can: the "black" frame shows white.
    let cfg = config_with("[capture]\nsettle_ms = 5\n");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    let err = run_session(&cfg, &dir, &ProgressBar::hidden()).unwrap_err();
    let msg = format!("{err}");
    assert!(matches!(err, SessionError::Separate(_)), "{msg}");
    assert!(msg.contains("settle latency"), "{msg}");
    let journal = skinrig::session::manifest::Journal::read(&dir).unwrap();
    assert_eq!(journal.len(), 39);
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    assert!(
        manifest.contains("incomplete: separation failed"),
        "{manifest}"
    );
}

#[test]
fn closure_check_is_small_on_a_good_session() {
    let (_tmp, r) = default_session();
    let stats = &r.manifest.separation.as_ref().unwrap().stats;
    let p95 = stats["closure_p95_abs"].as_f64().unwrap();
    assert!(p95 < 0.05, "closure p95 {p95}");
}

#[test]
fn a_folder_holding_a_session_is_never_overwritten() {
    let (_tmp, r) = default_session();
    let before = std::fs::read(r.dir.join("manifest.json")).unwrap();
    let cfg = config("");
    let err = run_session(&cfg, &r.dir, &ProgressBar::hidden()).unwrap_err();
    assert!(matches!(err, SessionError::FolderInUse(_)), "{err}");
    assert_eq!(std::fs::read(r.dir.join("manifest.json")).unwrap(), before);
}
