//! The simulated rig end to end: capture → separation → export, re-separation, faults.

mod common;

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

/// The embedded default without its layered scene: the Gaussian face, one profile region,
/// the `fit` estimator; the base of the tests that add their own scene or regions.
fn gaussian_base() -> toml::Table {
    let mut t: toml::Table = toml::from_str(skinrig::session::config::DEFAULT_CONFIG_TOML).unwrap();
    t.remove("separation");
    if let Some(toml::Value::Table(sim)) = t.get_mut("sim") {
        sim.remove("scene");
    }
    if let Some(toml::Value::Table(p)) = t.get_mut("profile") {
        p.remove("regions");
        p.insert(
            "region_px".into(),
            toml::Value::try_from([168, 148, 345, 186]).unwrap(),
        );
    }
    t
}

fn config(extra: &str) -> SessionConfig {
    config_with(extra)
}

/// Merges `extra` tables into the default config text (later keys of the same table win only
/// if the table is not repeated; we only add tables the default lacks).
fn config_with(tables: &str) -> SessionConfig {
    let base = gaussian_base();
    let add: toml::Table = toml::from_str(tables).unwrap();
    let mut merged = base;
    common::merge_toml(&mut merged, add);
    let text = toml::to_string(&merged).unwrap();
    SessionConfig::from_toml_str(&text, "test").expect("test config parses")
}

/// `a` and `b` equal, numbers to 1e-7 relative: the refinement's inner solve for R1 (the
/// pattern split) stops at 1e-12 and the uncertainties are finite differences through it, so
/// a refit from the written CSV files agrees to ≈ 1e-9 there, not to the last digit.
fn assert_json_close(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    use serde_json::Value as V;
    match (a, b) {
        (V::Number(x), V::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-7 * x.abs().max(y.abs()),
                "{at}: {x} vs {y}"
            );
        }
        (V::Array(x), V::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_json_close(p, q, &format!("{at}[{i}]"));
            }
        }
        // Which convergence test fired first (cost, step, gradient) can differ between two
        // runs that agree to 1e-9; that both converged (or both did not) must not.
        (V::Object(x), V::Object(y)) if at.ends_with(".stop") => {
            let keys = |o: &serde_json::Map<String, V>| o.keys().cloned().collect::<Vec<_>>();
            assert_eq!(keys(x), keys(y), "{at}");
        }
        (V::Object(x), V::Object(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (k, p) in x {
                assert_json_close(p, &y[k], &format!("{at}.{k}"));
            }
        }
        // Messages quote numbers in full precision (the fit's problems): compare those to 1e-9
        // too, the rest of the words exactly.
        (V::String(x), V::String(y)) => {
            let words = |s: &str| -> Vec<String> {
                s.split(|c: char| c.is_whitespace() || "(),:;[]=".contains(c))
                    .filter(|w| !w.is_empty())
                    .map(str::to_string)
                    .collect()
            };
            let (wx, wy) = (words(x), words(y));
            assert_eq!(wx.len(), wy.len(), "{at}: {x} vs {y}");
            for (p, q) in wx.iter().zip(&wy) {
                match (p.parse::<f64>(), q.parse::<f64>()) {
                    (Ok(u), Ok(v)) => assert!(
                        (u - v).abs() <= 1e-9 * u.abs().max(v.abs()),
                        "{at}: {x} vs {y}"
                    ),
                    _ => assert_eq!(p, q, "{at}: {x} vs {y}"),
                }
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
    // line) and the white reference (white, black, dark, the profile's line; then the line's
    // longer exposure and its black)
    assert_eq!(r.frames, 42);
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
        "truth/layer1.exr",
        "truth/indirect.exr",
        "r_direct.exr",
        "r_indirect.exr",
        "profile.csv",
        "profile-forehead-R.csv",
        "profile-cheek-G.csv",
        "profile-chin-B.csv",
        "lsf-forehead-R.csv",
        "lsf-cheek-G.csv",
        "lsf-chin-B.csv",
        "fit-chin-B.svg",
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
    // Layered skin: the truth images are the layers' light as the pattern's split divides it
    // (like with like), so the RMSE is the separation's own error, not the 48 % by which the
    // top layer's whole light R1 differs from what a 1.6 mm checker calls direct.
    let sim = r.manifest.sim.as_ref().unwrap();
    assert!(sim.truth_files.iter().any(|f| f == "truth/layer1.exr"));
    let e = r.truth_error.expect("simulated rig reports error vs truth");
    assert!(e.direct_rel_rmse < 0.05, "direct {e:?}");
    assert!(e.global_rel_rmse < 0.05, "global {e:?}");
    // The max/min's upward noise bias on the direct part (measured +1.36 %; +0.08 % with the
    // camera's noise off, docs/simulator.md "Ground truth"): the transport skin's direct part
    // is smaller (0.096 against diffusion's 0.151), so the same noise weighs more on it.
    assert!(
        e.direct_rel_bias > 0.0 && e.direct_rel_bias < 0.02,
        "direct bias {e:?}"
    );
    assert!(e.global_rel_bias.abs() < 0.01, "global bias {e:?}");
    assert!(e.pixels > 50_000);
    // The split truth and the layers' light hold the same light.
    let sum = |a: &str, b: &str| -> f64 {
        let (a, b) = (
            read_image(&r.dir.join(a)).unwrap(),
            read_image(&r.dir.join(b)).unwrap(),
        );
        a.data()
            .iter()
            .zip(b.data())
            .map(|(x, y)| f64::from(x + y))
            .sum()
    };
    let (split, layers) = (
        sum("truth/direct.exr", "truth/global.exr"),
        sum("truth/layer1.exr", "truth/indirect.exr"),
    );
    assert!((split / layers - 1.0).abs() < 1e-4, "{split} vs {layers}");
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
    assert_eq!(m.regions[0].profiles.len(), 3);
    let rec = r.manifest.measurement.as_ref().unwrap();
    let prof = rec.regions[0].profile.as_ref().unwrap();
    assert_eq!(
        prof.mm_per_camera_px_source,
        "simulated geometry at the region's centre"
    );
    // Each region's pixel is measured at its centre: the keystone makes the forehead's (129 px
    // above the camera's centre) 0.19 % larger than the centre's 0.090909 mm, the cheek's (at
    // the centre) the same, the chin's (129 px below) 0.19 % smaller.
    for (reg, want) in rec.regions.iter().zip([0.0910824, 0.0909093, 0.0907373]) {
        let got = reg.profile.as_ref().unwrap().mm_per_camera_px;
        assert!((got / want - 1.0).abs() < 1e-5, "{}: {got}", reg.name);
    }
    assert!((prof.line_width_mm - 0.2).abs() < 1e-12);
    assert_eq!(prof.exposures_us.len(), 4);
    // The HDR bracket reaches well beyond what one exposure could.
    for c in &prof.channels {
        let dr = c.dynamic_range_decades.unwrap();
        assert!(dr > 2.0, "{}: {dr} decades", c.channel);
        assert!(c.exposures.iter().all(|e| e.samples_used > 0), "{c:?}");
    }
    // Calibrated reflectance: each region's mean direct reflectance is the truth's (the split
    // the pattern makes), which the simulator gives in DN per unit radiance, plus the max/min's
    // upward noise bias (measured +0.9 to +2.2 %, red's the largest).
    let truth: serde_json::Value = r.manifest.sim.as_ref().unwrap().truth.clone();
    let dn: Vec<f64> = serde_json::from_value(truth["dn_per_unit_radiance"].clone()).unwrap();
    let gt = read_image(&r.dir.join("truth/direct.exr")).unwrap();
    for (reg, got) in rec.regions.iter().zip(&m.regions) {
        let region = skinrig::fit::measure::PixelRect::from_array(reg.region_px);
        let gt_mean = skinrig::fit::measure::region_mean(&gt, &region, None).unwrap();
        for c in 0..3 {
            let rel = got.mean_direct[c] / (gt_mean[c] / dn[c]) - 1.0;
            assert!(
                rel > 0.0 && rel < 0.03,
                "{} channel {c}: {rel:+.4}",
                reg.name
            );
            assert!(got.mean_indirect[c] > 0.05, "{:?}", got.mean_indirect);
        }
    }
    let rd = read_image(&r.dir.join("r_direct.exr")).unwrap();
    assert_eq!(rd.shape(), gt.shape());
}

/// The default skin renders the Monte Carlo transport table, which the diffusion refinement
/// does not invert: every region and channel still gets a valid estimate, scored against its
/// band's layers, but not within a few percent. What holds is the top layer's scattering,
/// biased low by 27–31 % in every region and channel (docs/fit.md, "The session's fit step").
#[test]
fn default_session_fits_every_region_and_channel_against_its_bands_transport_truth() {
    let (_tmp, r) = default_session();
    let f = r
        .fit
        .as_ref()
        .expect("the default session runs the fit step");
    let names: Vec<&str> = f.regions.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(names, ["forehead", "cheek", "chin"]);
    // Each band is its own medium: every region is scored against its band's layers.
    let truth_bottom_sa: Vec<f64> = f
        .regions
        .iter()
        .map(|g| g.channels[0].truth.as_ref().unwrap().bottom_sigma_a_per_mm)
        .collect();
    assert_eq!(truth_bottom_sa, [0.025, 0.040, 0.032]);
    let table = skinrig::model::transport::skin_table().unwrap();
    let mut transport = 0;
    for g in &f.regions {
        assert_eq!(g.channels.len(), 3);
        for c in &g.channels {
            // The truth is the table's: R1 = R̂1(0) and Î(0) at the band's layers.
            let t = c.truth.as_ref().unwrap();
            assert_eq!(t.kernels, skinrig::sim::KernelSource::Transport);
            let k = table
                .kernel(
                    t.thickness_mm,
                    t.top_sigma_s_prime_per_mm,
                    t.top_sigma_a_per_mm,
                    t.bottom_sigma_s_prime_per_mm,
                    t.bottom_sigma_a_per_mm,
                )
                .unwrap();
            assert_eq!(t.direct_reflectance, k.direct_reflectance());
            assert_eq!(t.indirect_reflectance, k.indirect_reflectance());
            let fit = c.fit.as_ref().expect("a report");
            assert!(
                fit.layer1.is_some() && fit.layer2.is_some(),
                "{} {}: no valid estimate",
                g.name,
                c.channel
            );
            let e = c.relative_error.expect("errors against the truth");
            for v in [e.top_sigma_a, e.bottom_sigma_a, e.bottom_sigma_s_prime] {
                assert!(v.is_finite(), "{} {}: {e:?}", g.name, c.channel);
            }
            if fit.layers_from == "transport" {
                transport += 1;
                // The transport stage's σ's1: measured within +0.2 … +3.5 %.
                assert!(
                    e.top_sigma_s_prime.abs() < 0.05,
                    "{} {} σ's1: {:+.4}",
                    g.name,
                    c.channel,
                    e.top_sigma_s_prime
                );
            } else {
                // The diffusion refinement on transport-made skin: measured −28.5 to −30.9 %.
                assert!(
                    (-0.40..-0.20).contains(&e.top_sigma_s_prime),
                    "{} {} σ's1: {:+.4}",
                    g.name,
                    c.channel,
                    e.top_sigma_s_prime
                );
            }
            let plot = c.plot.as_ref().unwrap();
            assert!(r.dir.join(plot).is_file(), "{plot}");
        }
    }
    // Measured: the transport stage is valid in 5 of the 9 (red in every band, green on the
    // forehead and chin); the others stall and fall back to the refinement.
    assert!(transport >= 4, "transport stage valid in {transport} of 9");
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
    let estimator = serde_json::to_value(r.manifest.config.separation.estimator).unwrap();
    let out = tmp.path().join("resep");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_skinrig"));
    cmd.arg("separate")
        .arg("--estimator")
        .arg(estimator.as_str().unwrap())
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
    assert_eq!(r.frames, 42);
    assert!(r.dropped_frames > 0, "no drop seen: {r:?}");
    // A lost frame leaves a gap in the camera's counter; a stale buffer repeats it.
    assert!(r.lost_frames > 0, "no counter gap seen: {r:?}");
    assert!(r.duplicate_frames > 0, "no repeated buffer seen: {r:?}");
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
    assert_eq!(journal.len(), 42);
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

/// config/sim-phantom.toml (a two-layer slab filling the projector's frame, max/min
/// separation), noise-free with the sensor's mean output (no rounding: what averaging many
/// dithered frames gives) and with no fit step: the line profile is then the two-layer
/// model's, blurred by the rig's optics.
fn two_layer_session() -> &'static (tempfile::TempDir, SessionReport) {
    static S: OnceLock<(tempfile::TempDir, SessionReport)> = OnceLock::new();
    S.get_or_init(|| {
        let file = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/sim-phantom.toml"
        ))
        .unwrap();
        let uniform = "[sim.camera]\nnoise_free = true\nquantise = false\n[fit]\nenabled = false\n";
        let mut merged = gaussian_base();
        common::merge_toml(&mut merged, toml::from_str(&file).unwrap());
        common::merge_toml(&mut merged, toml::from_str(uniform).unwrap());
        let cfg = SessionConfig::from_toml_str(&toml::to_string(&merged).unwrap(), "test")
            .expect("two-layer test config parses");
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path().join("s");
        let report =
            run_session(&cfg, &dir, &ProgressBar::hidden()).expect("two-layer session runs");
        (tmp, report)
    })
}

fn read_profile(dir: &Path, file: &str) -> skinrig::fit::Profile {
    let text = std::fs::read_to_string(dir.join(file)).unwrap();
    skinrig::fit::Profile::parse_csv(&text, file).unwrap()
}

#[test]
fn two_layer_session_writes_the_white_targets_line_spread_function() {
    let (_tmp, r) = two_layer_session();
    assert_eq!(r.frames, 42);
    let region = &r.manifest.measurement.as_ref().unwrap().regions[0];
    let lsf = region
        .line_spread
        .as_ref()
        .expect("the manifest names the LSF");
    assert!(region.line_spread_missing.is_none() && r.manifest.line_spread_missing.is_none());
    assert!(r.dir.join(&lsf.frame).is_file());
    let role = &r
        .manifest
        .frames
        .iter()
        .find(|f| f.file == lsf.frame)
        .unwrap()
        .role;
    assert_eq!(
        *role,
        skinrig::session::manifest::RecordedRole::ReferenceLine
    );
    assert_eq!(lsf.exposure_us, r.manifest.config.calibration.exposure_us);
    // The HDR bracket: the reference's exposure, then the longer one with its own black.
    assert_eq!(lsf.exposures_us, [2500.0, 40_000.0]);
    assert_eq!(lsf.frames.len(), 3);
    assert_eq!(lsf.frames[0], lsf.frame);
    for (f, role) in lsf.frames.iter().zip([
        skinrig::session::manifest::RecordedRole::ReferenceLine,
        skinrig::session::manifest::RecordedRole::ReferenceLine,
        skinrig::session::manifest::RecordedRole::ReferenceLineBlack,
    ]) {
        let entry = r.manifest.frames.iter().find(|e| &e.file == f).unwrap();
        assert_eq!(entry.role, role, "{f}");
        assert!(r.dir.join(f).is_file(), "{f}");
    }
    let names: Vec<&str> = lsf.channels.iter().map(|c| c.file.as_str()).collect();
    assert_eq!(names, ["lsf-R.csv", "lsf-G.csv", "lsf-B.csv"]);
    for c in &lsf.channels {
        let p = read_profile(&r.dir, &c.file);
        assert_eq!(p.samples().len(), c.samples);
        assert!(p.has_stderr());
        // Not normalised: its area is the target's reflectance (0.99). Measured: 0.9890 in every
        // channel, the trapezoid's −0.1 % over 0.09 mm bins. Regression: from the 2500 µs frame
        // alone the tails below the 2 DN floor were cut, 0.979 in red (−1.1 %).
        assert!(
            (c.area / lsf.reflectance - 1.0).abs() < 0.005,
            "{}: area {}",
            c.channel,
            c.area
        );
        // The 0.2 mm line, the projector's and the camera's blur and footprint: σ ≈ 0.1 mm.
        assert!((0.06..0.16).contains(&c.rms_width_mm), "{c:?}");
        assert!(c.centroid_mm.abs() < 0.05, "{c:?}");
    }
}

/// The physics end to end: on the two-layer rig with the top layer's spread, the face's measured
/// line profile is the model's `TwoLayer::line_profile` (R1's line profile + the indirect one)
/// convolved with the white target's measured LSF (area-normalised).
///
/// Tolerance: 1 % from the peak out to 4 mm, where the profile is above 10⁻³ of its peak
/// (measured on the slab with the sensor's mean output: ≤ 0.08 % to 0.6 mm, ≤ 0.50 % beyond,
/// green at 3.6 mm the worst; on the face, rounded, it was 1.97 % and 2.16 %).
/// The measurement chain itself agrees with the simulator's sampled kernel to ≈ 2 % where its
/// stderr is small (fit::measure's `simulated_two_layer_profile_matches_the_model`); on top of
/// that come the simulator's discretisation, not the model: both kernels are point-sampled and
/// truncated, both profiles are 0.09 mm bins of pixels, and the convolution here is a trapezoid
/// over the LSF's bins (the refinement takes them as a comb of bin means:
/// `model::convolved`; against that the profile agrees to ≈ 0.1 % within 1 mm, see
/// docs/fit.md). The local-direct model (R1 as a spike at the line) misses by more than 10× that near
/// the peak (≥ 1463 %), which the test also checks, so it tells spread from no spread.
#[test]
fn two_layer_face_profile_is_the_model_convolved_with_the_white_target_lsf() {
    let (_tmp, r) = two_layer_session();
    let skin = r.manifest.config.sim.scene.two_layer.clone().unwrap();
    assert!(skin.direct_spread);
    let lsf_rec = r.manifest.measurement.as_ref().unwrap().regions[0]
        .line_spread
        .as_ref()
        .unwrap();
    let mut worst = Vec::new();
    for (c, ch) in skinrig::sim::SceneChannel::ALL.iter().enumerate() {
        let m = skin.model(*ch).unwrap();
        let name = &lsf_rec.channels[c].channel;
        let face = read_profile(&r.dir, &format!("profile-{name}.csv"));
        let lsf = read_profile(&r.dir, &lsf_rec.channels[c].file);
        let ls = lsf.samples();
        // Trapezoid weights over the LSF's samples, normalised to unit area.
        let mut wts = vec![0.0f64; ls.len()];
        for i in 0..ls.len().saturating_sub(1) {
            let h = 0.5 * (ls[i + 1].pos_mm - ls[i].pos_mm);
            wts[i] += h;
            wts[i + 1] += h;
        }
        let area: f64 = ls.iter().zip(&wts).map(|(s, w)| s.value * w).sum();
        let conv = |f: &dyn Fn(f64) -> f64, x: f64| -> f64 {
            ls.iter()
                .zip(&wts)
                .map(|(s, w)| f(x - s.pos_mm) * s.value * w)
                .sum::<f64>()
                / area
        };
        let r1 = m.direct_reflectance();
        let indirect = |x: f64| m.line_profile(x) - m.direct_line_profile(x);
        let (mut worst_near, mut worst_far, mut worst_local) = (0.0f64, 0.0f64, 0.0f64);
        let mut worst_at = 0.0f64;
        let peak = face.samples().iter().map(|s| s.value).fold(0.0, f64::max);
        for s in face.samples() {
            let x = s.pos_mm;
            // Both sampled kernels end where 10⁻⁵ of their light is left (the direct one at
            // 4.5 mm): the continuous model keeps that tail, which shows where the profile is
            // below 10⁻³ of its peak (blue beyond ≈ 3 mm).
            if x.abs() > 4.0 || s.value < 1e-3 * peak {
                continue;
            }
            let want = conv(&|u| m.line_profile(u), x);
            let err = (s.value / want - 1.0).abs();
            if x.abs() <= 0.6 {
                worst_near = worst_near.max(err);
                // R1 as a spike: R1·LSF(x) + indirect ∗ LSF.
                let lsf_at = |x: f64| -> f64 {
                    ls.windows(2)
                        .find(|p| p[0].pos_mm <= x && x <= p[1].pos_mm)
                        .map(|p| {
                            let t = (x - p[0].pos_mm) / (p[1].pos_mm - p[0].pos_mm);
                            p[0].value * (1.0 - t) + p[1].value * t
                        })
                        .unwrap_or(0.0)
                        / area
                };
                let local = r1 * lsf_at(x) + conv(&indirect, x);
                worst_local = worst_local.max((s.value / local - 1.0).abs());
            } else if err > worst_far {
                worst_far = err;
                worst_at = x;
            }
        }
        eprintln!(
            "{name}: |measured/(model ∗ LSF) − 1| ≤ {:.2} % to 0.6 mm, {:.2} % to 4 mm; the \
             local-direct model misses by {:.1} % near the peak (worst far at {worst_at:.2} mm)",
            100.0 * worst_near,
            100.0 * worst_far,
            100.0 * worst_local
        );
        worst.push((name.clone(), worst_near, worst_far, worst_local));
    }
    for (name, near, far, local) in worst {
        assert!(near < 0.01, "{name}: near the peak {near}");
        assert!(far < 0.01, "{name}: 0.6..4 mm {far}");
        assert!(local > 0.3, "{name}: local direct only {local} off");
    }
}

#[test]
fn a_session_without_white_reference_says_it_has_no_lsf() {
    let cfg = config_with(
        "[calibration]\nwhite_reference = false\n[profile]\nenabled = false\n[fit]\nenabled = false\n",
    );
    let tmp = tempfile::tempdir().unwrap();
    let r = run_session(&cfg, &tmp.path().join("s"), &ProgressBar::hidden()).unwrap();
    assert!(r.manifest.measurement.is_none());
    let why = r.manifest.line_spread_missing.as_deref().unwrap();
    assert!(why.contains("no white reference"), "{why}");
    assert!(!r.dir.join("lsf-R.csv").exists());
}

/// The session's fit step on the two-layer phantom (noise-free, the sensor's mean output) with
/// the top layer's spread: the refinement models the checkerboard's split as the session made
/// it (the 1.6 mm period, the set's 5 × 5 shifts, the optics' blur from the white target's
/// LSF) and convolves the profile model with that LSF. The separation gives R_direct ≈ 0.52·R1
/// there, so taking R1 = R_direct (the `total` constraint) is off by half. The issue's target:
/// every layer parameter within 1 % (measured: within 0.3 %, blue's σ's2 the worst; with the
/// camera's rounding on, undithered, blue's σ's2 is −8 % off: docs/fit.md, "The phantom's error
/// budget"). Regressions: the ideal split (continuous shifts, no blur) overstates the direct
/// part by 12 % and biased layer 1's σ's by −10 %; the LSF from one exposure (its tails below
/// the noise floor, 0.1 % of its light) and the face's outline put red's σa2 1.9 % and 1.5 %
/// off.
#[test]
fn two_layer_session_fit_models_the_pattern_split_and_the_lsf() {
    let (_tmp, r) = two_layer_session();
    let out = tempfile::tempdir().unwrap();
    let fit = skinrig::session::fit_step::refit_session(&r.dir, out.path(), |cfg| {
        cfg.enabled = true;
    })
    .expect("refit");
    assert_eq!(fit.regions[0].channels.len(), 3);
    assert_eq!(fit.split_caveat, None, "the phantom separates by max/min");
    for ch in &fit.regions[0].channels {
        let truth = ch.truth.as_ref().expect("two-layer truth");
        let report = ch
            .fit
            .as_ref()
            .unwrap_or_else(|| panic!("{}: {:?}", ch.channel, ch.error));
        let refined = report.refined.as_ref().expect("refined");
        let i = &refined.inputs;
        assert_eq!(i.constraint, "checker", "{}", ch.channel);
        assert_eq!(i.period_mm, Some(1.6));
        assert_eq!(i.shifts, Some(25), "the set's shifts are modelled");
        assert!(i.lsf, "{}: the white target's LSF is used", ch.channel);
        assert_eq!(i.exclude_mean_free_paths, 0.0);
        // The plot draws what was fitted: the model through the LSF, and the unblurred one.
        let plot = ch.plot.as_deref().expect("plot");
        let svg = std::fs::read_to_string(out.path().join(plot)).unwrap();
        assert!(
            svg.contains(">refined two-layer ∗ LSF<")
                && svg.contains(r#"data-curve="refined-no-blur" d="M"#),
            "{plot}"
        );
        // The measured R_direct is about half of R1 at this period ...
        assert!(
            report.r_direct < 0.6 * truth.direct_reflectance,
            "{report:?}"
        );
        // ... and the split gives R1 back.
        let r1 = i.model_r1.expect("model R1");
        assert!(
            (r1 / truth.direct_reflectance - 1.0).abs() < 0.02,
            "{}: model R1 {r1} vs {}",
            ch.channel,
            truth.direct_reflectance
        );
        // The split model alone, at the true layers, predicts what the separation measured;
        // the ideal split would not (12 % more direct light).
        let ts = ch.truth_split.expect("truth split");
        assert!(ts.sampled);
        // Regression (measured 0.02–0.17 %): the LSF as an interpolant of its bins, its end
        // samples zeroed and the simulator's pixel-averaged direct kernel put it 0.3–1.2 % off.
        assert!(
            (ts.r_direct / report.r_direct - 1.0).abs() < 0.005,
            "{}: split model {} vs measured {}",
            ch.channel,
            ts.r_direct,
            report.r_direct
        );
        assert!(ts.ideal_r_direct > 1.08 * ts.r_direct, "{ts:?}");
        let e = ch.relative_error.expect("relative error");
        for (name, v) in [
            ("layer 1 σa", e.top_sigma_a),
            ("layer 1 σ's", e.top_sigma_s_prime),
            ("layer 2 σa", e.bottom_sigma_a),
            ("layer 2 σ's", e.bottom_sigma_s_prime),
        ] {
            eprintln!("{}: {name} {:+.2} %", ch.channel, 100.0 * v);
            assert!(
                v.abs() < 0.01,
                "{}: {name} {:+.1} % ({e:?})",
                ch.channel,
                100.0 * v
            );
        }
    }
    // The ideal split (the refinement before the shifts and blur were modelled).
    let ideal =
        skinrig::session::fit_step::refit_session(&r.dir, &out.path().join("ideal"), |cfg| {
            cfg.enabled = true;
            cfg.split = "pattern-ideal".into();
        })
        .expect("refit with the ideal split");
    let red = &ideal.regions[0].channels[0];
    let rf = red.fit.as_ref().and_then(|f| f.refined.as_ref()).unwrap();
    assert_eq!(rf.inputs.shifts, None);
    let e = red.relative_error.expect("relative error");
    assert!(
        e.top_sigma_s_prime < -0.05,
        "the ideal split biases σ's1 low: {e:?}"
    );
    // `split = "total"` is the old constraint (R1 = R_direct).
    let total =
        skinrig::session::fit_step::refit_session(&r.dir, &out.path().join("total"), |cfg| {
            cfg.enabled = true;
            cfg.split = "total".into();
            cfg.lsf = false;
        })
        .expect("refit with total");
    for ch in &total.regions[0].channels {
        if let Some(rf) = ch.fit.as_ref().and_then(|f| f.refined.as_ref()) {
            assert_eq!(rf.inputs.constraint, "total");
            assert!(!rf.inputs.lsf);
            let plot = ch.plot.as_deref().expect("plot");
            let svg = std::fs::read_to_string(out.path().join("total").join(plot)).unwrap();
            assert!(!svg.contains("∗ LSF") && !svg.contains("no blur"), "{plot}");
        }
    }
}

/// config/sim-phantom.toml with the simulated camera's default noise (one frame per shift):
/// the max/min of 25 noisy frames reads R_direct high (measured +0.87 / +0.55 / +0.40 % in
/// R / G / B at seed 1), and the refinement's noise correction (`[fit] noise_correction`, the
/// expected max/min bias of the sampled split at the session's DN scale and noise model)
/// takes it back to the noise-free split (measured +0.06 / −0.01 / −0.00 %). A session folder
/// without the DN scale (recorded since this correction) refits without it.
#[test]
fn noisy_phantom_totals_are_corrected_for_the_max_min_noise_bias() {
    let file = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/sim-phantom.toml"
    ))
    .unwrap();
    let base = gaussian_base();
    let mut merged = base;
    common::merge_toml(&mut merged, toml::from_str(&file).unwrap());
    common::merge_toml(
        &mut merged,
        toml::from_str("[fit]\nenabled = false\n").unwrap(),
    );
    let cfg = SessionConfig::from_toml_str(&toml::to_string(&merged).unwrap(), "test").unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    run_session(&cfg, &dir, &ProgressBar::hidden()).expect("noisy phantom session runs");
    let out = tempfile::tempdir().unwrap();
    let fit = skinrig::session::fit_step::refit_session(&dir, out.path(), |c| c.enabled = true)
        .expect("refit");
    let mut raw_excess = Vec::new();
    for ch in &fit.regions[0].channels {
        let report = ch.fit.as_ref().expect("fit");
        let rf = report.refined.as_ref().expect("refined");
        let nc = rf
            .inputs
            .noise_correction
            .unwrap_or_else(|| panic!("{}: no noise correction", ch.channel));
        assert!(
            nc.settled && (2..=3).contains(&nc.solves),
            "{}: {nc:?}",
            ch.channel
        );
        assert_eq!(
            nc.noise.gain_dn_per_electron, 0.24,
            "the simulated camera's noise"
        );
        assert_eq!(nc.noise.quantisation_var_dn2, 1.0 / 12.0);
        let ts = ch.truth_split.expect("truth split");
        let raw = report.r_direct / ts.r_direct - 1.0;
        let corrected = nc.r_direct / ts.r_direct - 1.0;
        eprintln!(
            "{}: R_direct vs the noise-free split: measured {:+.3} %, corrected {:+.3} %; R_indirect corrected {:+.3} %",
            ch.channel,
            100.0 * raw,
            100.0 * corrected,
            100.0 * (nc.r_indirect / ts.r_indirect - 1.0)
        );
        assert!(
            corrected.abs() < 0.002,
            "{}: corrected R_direct {:+.3} % off the noise-free split",
            ch.channel,
            100.0 * corrected
        );
        assert!(
            (nc.r_indirect / ts.r_indirect - 1.0).abs() < 0.002,
            "{nc:?} vs {ts:?}"
        );
        raw_excess.push(raw);
    }
    // The bias is there to correct: red's, the dimmest channel's, is the largest.
    assert!(raw_excess[0] > 0.004, "{raw_excess:?}");
    // The maps undo the split and the bias per pixel with the region's fractions: their R1
    // over the region is the refined R1. Regression: they took R1 = R_direct, half of it at
    // this period, and every pixel was `km_invalid`.
    let maps = fit.maps.as_ref().expect("maps");
    let [x0, y0, x1, y1] = fit.regions[0].region_px;
    let exr = out.path().join(skinrig::io::MAPS_EXR);
    for ch in &fit.regions[0].channels {
        let k = maps.channels.iter().position(|c| *c == ch.channel).unwrap();
        let valid = maps.status_counts[k]
            .iter()
            .find(|(s, _)| s == "valid")
            .map_or(0, |(_, n)| *n);
        assert!(
            valid as f64 > 0.97 * (512.0 * 384.0),
            "{}: {valid} valid",
            ch.channel
        );
        let r1 = skinrig::io::read_map_plane(&exr, &format!("{}.r1", ch.channel)).unwrap();
        let status = skinrig::io::read_map_plane(&exr, &format!("{}.status", ch.channel)).unwrap();
        let (mut sum, mut n) = (0.0f64, 0usize);
        for y in y0..y1 {
            for x in x0..x1 {
                if status[y * 512 + x] == 0.0 {
                    sum += f64::from(r1[y * 512 + x]);
                    n += 1;
                }
            }
        }
        let truth = ch.truth.as_ref().unwrap().direct_reflectance;
        let mean = sum / n as f64;
        eprintln!(
            "{}: maps' R1 over the region {mean:.4} vs true R1 {truth:.4}",
            ch.channel
        );
        assert!(
            (mean / truth - 1.0).abs() < 0.005,
            "{}: {mean} vs {truth}",
            ch.channel
        );
    }
    // Off: the totals are taken as measured.
    let off = skinrig::session::fit_step::refit_session(&dir, &out.path().join("off"), |c| {
        c.enabled = true;
        c.noise_correction = false;
    })
    .expect("refit without the correction");
    for ch in &off.regions[0].channels {
        let rf = ch.fit.as_ref().and_then(|f| f.refined.as_ref()).unwrap();
        assert_eq!(rf.inputs.noise_correction, None, "{}", ch.channel);
    }
    // A folder from before the DN scale was recorded still refits, without the correction.
    let path = dir.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for r in m["measurement"]["regions"].as_array_mut().unwrap() {
        r.as_object_mut().unwrap().remove("dn_per_unit_reflectance");
    }
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let old = skinrig::session::fit_step::refit_session(&dir, &out.path().join("old"), |c| {
        c.enabled = true
    })
    .expect("refit of an older folder");
    let rf = old.regions[0].channels[0]
        .fit
        .as_ref()
        .and_then(|f| f.refined.as_ref())
        .unwrap();
    assert_eq!(rf.inputs.noise_correction, None);
}

/// Two profile regions on two lines of `profile-line` (x = 256 and 384 projector px) over the
/// noise-free phantom (the sensor's mean output): each region is captured on its own line,
/// with its own line spread function and its own camera pixel size (the keystone makes it
/// 0.27 % smaller on the left than on the right), and fitted on its own; the maps give each
/// pixel its nearest region's length scales. The phantom is uniform, so both regions must
/// recover the same skin. Measured (6 mm half-width): layer 1 within 0.34 %, layer 2 within
/// 1.03 % (blue σ's2 of the right region) in every channel and region (docs/fit.md).
/// Regression: with the camera centre's pixel size for both, layer 2 was 3–5 % off, with
/// opposite signs left and right.
#[test]
fn two_regions_on_two_lines_are_each_fitted_and_mapped() {
    let file = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/sim-phantom.toml"
    ))
    .unwrap();
    let regions = "[sim.camera]\nnoise_free = true\nquantise = false\n\
        [profile]\npattern_set = \"profile-line\"\nhalf_width_mm = 6.0\n\
        [[profile.regions]]\nname = \"left\"\nregion_px = [121, 173, 253, 211]\nline_index = 1\n\
        [[profile.regions]]\nname = \"right\"\nregion_px = [262, 173, 394, 211]\nline_index = 2\n";
    let mut merged = gaussian_base();
    if let Some(toml::Value::Table(p)) = merged.get_mut("profile") {
        p.remove("region_px");
    }
    common::merge_toml(&mut merged, toml::from_str(&file).unwrap());
    common::merge_toml(&mut merged, toml::from_str(regions).unwrap());
    let cfg = SessionConfig::from_toml_str(&toml::to_string(&merged).unwrap(), "test").unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let r = run_session(&cfg, &tmp.path().join("s"), &ProgressBar::hidden()).unwrap();
    // The default 42 frames, plus the second line over the 4-exposure bracket and on the target
    // at both of its exposures.
    assert_eq!(r.frames, 48);
    let m = r.manifest.measurement.as_ref().unwrap();
    assert_eq!(m.regions.len(), 2);
    for (reg, (name, line)) in m.regions.iter().zip([("left", 1), ("right", 2)]) {
        assert_eq!(reg.name, name);
        let prof = reg.profile.as_ref().unwrap();
        assert_eq!(prof.line_index, line);
        // Each region found its own line, inside its rectangle.
        let c = prof.line_fit.centre_px;
        assert!(
            c > reg.region_px[0] as f64 + 40.0 && c < reg.region_px[2] as f64 - 40.0,
            "{name}: line at {c} px"
        );
        let lsf = reg.line_spread.as_ref().expect("each region's LSF");
        for (ch, p) in lsf.channels.iter().zip(&prof.channels) {
            assert_eq!(ch.file, format!("lsf-{name}-{}.csv", ch.channel));
            assert_eq!(p.file, format!("profile-{name}-{}.csv", p.channel));
            assert!(r.dir.join(&ch.file).is_file() && r.dir.join(&p.file).is_file());
            assert!(ch.centroid_mm.abs() < 0.02, "{ch:?}");
        }
    }
    assert_eq!(
        std::fs::read_to_string(r.dir.join("profile.csv")).unwrap(),
        std::fs::read_to_string(r.dir.join("profile-left-R.csv")).unwrap()
    );
    assert!(!r.dir.join("profile-R.csv").exists());
    let f = r.fit.as_ref().unwrap();
    assert_eq!(f.regions.len(), 2);
    for reg in &f.regions {
        assert_eq!(reg.channels.len(), 3);
        for ch in &reg.channels {
            let e = ch
                .relative_error
                .unwrap_or_else(|| panic!("{} {}: {:?}", reg.name, ch.channel, ch.error));
            assert_eq!(
                ch.plot.as_deref(),
                Some(format!("fit-{}-{}.svg", reg.name, ch.channel).as_str())
            );
            for (what, v, tol) in [
                ("σa1", e.top_sigma_a, 0.01),
                ("σ's1", e.top_sigma_s_prime, 0.01),
                ("σa2", e.bottom_sigma_a, 0.015),
                ("σ's2", e.bottom_sigma_s_prime, 0.015),
            ] {
                eprintln!("{} {}: {what} {:+.2} %", reg.name, ch.channel, 100.0 * v);
                assert!(v.abs() < tol, "{} {}: {what} {v:+.3}", reg.name, ch.channel);
            }
        }
    }
    let maps = f.maps.as_ref().expect("maps");
    assert_eq!(maps.channels, ["R", "G", "B"]);
    assert!(maps.regions.iter().all(|r| r == &["left", "right"]));
    // Refitting the folder finds both regions again.
    let out = tempfile::tempdir().unwrap();
    let again = skinrig::session::fit_step::refit_session(&r.dir, out.path(), |_| {}).unwrap();
    let names: Vec<&str> = again.regions.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["left", "right"]);
    assert!(out.path().join("fit-right-B.svg").is_file());
}
