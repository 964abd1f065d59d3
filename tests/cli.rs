//! End-to-end tests of the `skinrig` binary: bad input must give a clear error (non-zero exit,
//! a message that names the file, key or value at fault) and never a panic; the happy paths of
//! `separate` and `patterns render` must write what the docs promise.
//!
//! Every test runs the real executable in a temporary folder, so these check what a user sees,
//! including the argument parsing and the error formatting in `main`.

use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::*;
use skinrig::image::Image;
use skinrig::io::{self, ExrCompression};

fn assert_success(out: &Output) {
    assert!(
        out.status.success(),
        "expected success, got {:?}; stdout:\n{}\nstderr:\n{}",
        out.status,
        stdout(out),
        stderr(out)
    );
}

fn s(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

fn gray(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> Image {
    let data = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| f(x, y))
        .collect();
    Image::from_vec(w, h, 1, data).expect("non-empty test image")
}

fn write_png(dir: &Path, name: &str, im: &Image) -> PathBuf {
    let p = dir.join(name);
    io::write_png16(&p, im, 1.0).expect("write test PNG");
    p
}

fn write_exr(dir: &Path, name: &str, im: &Image) -> PathBuf {
    let p = dir.join(name);
    io::write_exr(&p, im, ExrCompression::None).expect("write test EXR");
    p
}

/// Keeps the first half of a file's bytes: a download or a copy that stopped half-way.
fn truncate_half(p: &Path) {
    let bytes = std::fs::read(p).expect("read back test file");
    assert!(bytes.len() > 16, "test file too small to truncate");
    std::fs::write(p, &bytes[..bytes.len() / 2]).expect("truncate test file");
}

// ----------------------------------------------------------------------------------------------
// skinrig separate: bad input

#[test]
fn separate_without_frames_says_so() {
    let t = tempfile::tempdir().unwrap();
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--out",
        s(&t.path().join("o")),
    ]);
    assert_clean_failure(&out, &["no frames"]);
}

#[test]
fn separate_pattern_set_with_the_wrong_frame_count_says_how_many() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let b = write_png(t.path(), "b.png", &gray(8, 8, |x, _| 200.0 + x as f32));
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--pattern-set",
        "nayar-checker",
        "--out",
        s(&t.path().join("o")),
        s(&a),
        s(&b),
    ]);
    assert_clean_failure(
        &out,
        &["nayar-checker", "25 high-frequency patterns", "2 frames"],
    );
    assert!(!t.path().join("o").exists(), "no output folder on failure");
}

#[test]
fn separate_unknown_pattern_set_names_it() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--pattern-set",
        "no-such-set",
        "--out",
        s(&t.path().join("o")),
        s(&a),
    ]);
    assert_clean_failure(&out, &["no-such-set"]);
}

#[test]
fn separate_frames_of_different_sizes_names_the_frame_and_both_shapes() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let b = write_png(t.path(), "small.png", &gray(8, 4, |x, _| 200.0 + x as f32));
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--out",
        s(&t.path().join("o")),
        s(&a),
        s(&b),
    ]);
    assert_clean_failure(&out, &["small.png", "8x4", "8x8"]);
}

#[test]
fn separate_truncated_exr_names_the_file() {
    let t = tempfile::tempdir().unwrap();
    let p = write_exr(
        t.path(),
        "cut.exr",
        &gray(8, 8, |x, y| (x * y) as f32 + 0.5),
    );
    io::read_image(&p).expect("the untruncated EXR is valid");
    truncate_half(&p);
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--out",
        s(&t.path().join("o")),
        s(&p),
    ]);
    assert_clean_failure(&out, &["cut.exr", "EXR"]);
}

#[test]
fn separate_truncated_png_names_the_file() {
    let t = tempfile::tempdir().unwrap();
    // Varied samples so the compressed data is long enough for half of it to be missing data,
    // not just a missing end chunk.
    let p = write_png(
        t.path(),
        "cut.png",
        &gray(16, 16, |x, y| ((x * 7919 + y * 104_729) % 65_536) as f32),
    );
    io::read_image(&p).expect("the untruncated PNG is valid");
    truncate_half(&p);
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--out",
        s(&t.path().join("o")),
        s(&p),
    ]);
    assert_clean_failure(&out, &["cut.png", "PNG"]);
}

#[test]
fn separate_garbage_bytes_names_the_file_and_format() {
    let t = tempfile::tempdir().unwrap();
    for name in ["junk.png", "junk.exr", "junk.tif"] {
        let p = t.path().join(name);
        std::fs::write(&p, b"this is not an image at all, just some text bytes\n").unwrap();
        let out = run(&[
            "separate",
            "--black-level",
            "0.02",
            "--out",
            s(&t.path().join("o")),
            s(&p),
        ]);
        assert_clean_failure(&out, &[name, "not a valid"]);
    }
}

#[test]
fn separate_missing_frame_names_the_file() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let missing = t.path().join("nowhere.png");
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--out",
        s(&t.path().join("o")),
        s(&a),
        s(&missing),
    ]);
    assert_clean_failure(&out, &["nowhere.png", "not found"]);
}

#[test]
fn separate_unknown_estimator_lists_the_valid_ones() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let out = run(&[
        "separate",
        "--black-level",
        "0.02",
        "--estimator",
        "median-of-means",
        "--out",
        s(&t.path().join("o")),
        s(&a),
    ]);
    assert_clean_failure(
        &out,
        &["median-of-means", "max-min", "classify", "sinusoid"],
    );
}

#[test]
fn separate_white_without_black_is_a_usage_error() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let out = run(&[
        "separate",
        "--white",
        s(&a),
        "--out",
        s(&t.path().join("o")),
        s(&a),
    ]);
    assert_clean_failure(&out, &["--black"]);
    assert_eq!(out.status.code(), Some(2), "clap's usage-error exit code");
}

#[test]
fn separate_without_any_black_level_source_says_how_to_give_one() {
    let t = tempfile::tempdir().unwrap();
    let a = write_png(t.path(), "a.png", &gray(8, 8, |x, _| 100.0 + x as f32));
    let out = run(&["separate", "--out", s(&t.path().join("o")), s(&a)]);
    assert_clean_failure(&out, &["--black-level", "--white", "--black"]);
}

// ----------------------------------------------------------------------------------------------
// skinrig separate: happy path on exact synthetic frames

const W: usize = 8;
const H: usize = 8;
const B: f64 = 0.02;

fn true_ld(x: usize, y: usize) -> f64 {
    200.0 + 10.0 * x as f64 + 3.0 * y as f64
}

fn true_lg(x: usize, y: usize) -> f64 {
    300.0 + 2.0 * x as f64 + 5.0 * y as f64
}

/// White, black and four shifted 2-px checkerboards (α = ½, each pixel lit in exactly two of
/// the four), noise-free, from Nayar's model with black level `B`.
fn write_exact_frames(dir: &Path) -> (PathBuf, PathBuf, Vec<PathBuf>) {
    let white = write_exr(
        dir,
        "white.exr",
        &gray(W, H, |x, y| (true_ld(x, y) + true_lg(x, y)) as f32),
    );
    let black = write_exr(
        dir,
        "black.exr",
        &gray(W, H, |x, y| (B * (true_ld(x, y) + true_lg(x, y))) as f32),
    );
    let frames = (0..4)
        .map(|k| {
            let im = gray(W, H, |x, y| {
                let (ld, lg) = (true_ld(x, y), true_lg(x, y));
                let lit = ((x + k) / 2 + y / 2) % 2 == 0;
                let v = if lit {
                    ld + (0.5 + 0.5 * B) * lg
                } else {
                    B * ld + (0.5 + 0.5 * B) * lg
                };
                v as f32
            });
            write_exr(dir, &format!("shift{k}.exr"), &im)
        })
        .collect();
    (white, black, frames)
}

fn assert_close(got: &Image, want: impl Fn(usize, usize) -> f64, what: &str) {
    assert_eq!(got.shape(), (W, H, 1), "{what} shape");
    for y in 0..H {
        for x in 0..W {
            let g = got.get(x, y, 0).unwrap() as f64;
            let w = want(x, y);
            assert!(
                (g - w).abs() <= 1e-3 * w.abs(),
                "{what} at ({x}, {y}): got {g}, want {w}"
            );
        }
    }
}

#[test]
fn separate_recovers_known_direct_and_global() {
    let t = tempfile::tempdir().unwrap();
    let (white, black, frames) = write_exact_frames(t.path());
    for estimator in ["classify", "max-min"] {
        let o = t.path().join(format!("out-{estimator}"));
        let mut args = vec![
            "separate",
            "--estimator",
            estimator,
            "--white",
            s(&white),
            "--black",
            s(&black),
            "--out",
            s(&o),
        ];
        args.extend(frames.iter().map(|p| s(p)));
        let out = run(&args);
        assert_success(&out);
        assert!(!stderr(&out).contains("panicked"));
        for f in ["direct.exr", "global.exr", "separation.json"] {
            assert!(o.join(f).is_file(), "{estimator}: {f} missing in {o:?}");
        }
        let direct = io::read_image(&o.join("direct.exr")).unwrap();
        assert_close(&direct, true_ld, &format!("{estimator} direct"));
        let global = io::read_image(&o.join("global.exr")).unwrap();
        assert_close(&global, true_lg, &format!("{estimator} global"));

        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(o.join("separation.json")).unwrap())
                .expect("separation.json is JSON");
        assert_eq!(json["estimator"], estimator);
        let b = json["black_level"]
            .as_f64()
            .expect("black_level is a number");
        assert!(
            (b - B).abs() < 1e-6,
            "{estimator}: estimated b = {b}, want {B}"
        );
    }
}

#[test]
fn separate_with_given_black_level_matches_the_model() {
    // The same frames without white/black: b comes from the flag, and nothing is masked.
    let t = tempfile::tempdir().unwrap();
    let (_, _, frames) = write_exact_frames(t.path());
    let o = t.path().join("out");
    let mut args = vec!["separate", "--black-level", "0.02", "--out", s(&o)];
    args.extend(frames.iter().map(|p| s(p)));
    let out = run(&args);
    assert_success(&out);
    let direct = io::read_image(&o.join("direct.exr")).unwrap();
    assert_close(&direct, true_ld, "direct");
}

// ----------------------------------------------------------------------------------------------
// skinrig session --config: bad configs

/// Runs `session --config` on `toml` and returns the output and the `--out` folder it named.
fn session_with(t: &Path, toml: &str) -> (Output, PathBuf) {
    let cfg = t.join("bad.toml");
    std::fs::write(&cfg, toml).unwrap();
    let dir = t.join("session");
    let out = run(&["session", "--quiet", "--config", s(&cfg), "--out", s(&dir)]);
    (out, dir)
}

#[test]
fn session_config_syntax_error_names_file_and_line() {
    let t = tempfile::tempdir().unwrap();
    let (out, dir) = session_with(t.path(), "[session]\npattern_set = \"flat\"\n[camera\n");
    assert_clean_failure(&out, &["bad.toml", "line 3"]);
    assert!(
        !dir.exists(),
        "a rejected config must not create the session folder"
    );
}

#[test]
fn session_config_unknown_key_names_it() {
    let t = tempfile::tempdir().unwrap();
    let (out, dir) = session_with(t.path(), "[camera]\nexposure_us = 5000\nexposre_ms = 5\n");
    assert_clean_failure(&out, &["bad.toml", "exposre_ms", "exposure_us"]);
    assert!(!dir.exists());
}

#[test]
fn session_config_bad_values_name_key_and_value() {
    let t = tempfile::tempdir().unwrap();
    let cases: [(&str, &[&str]); 3] = [
        ("[camera]\nexposure_us = -5\n", &["exposure_us", "-5"]),
        ("[capture]\nsettle_ms = -1\n", &["settle_ms", "-1"]),
        ("[sim.camera]\nbit_depth = 40\n", &["bit_depth", "40"]),
    ];
    for (toml, needles) in cases {
        let (out, dir) = session_with(t.path(), toml);
        let mut all = vec!["bad.toml"];
        all.extend_from_slice(needles);
        assert_clean_failure(&out, &all);
        assert!(!dir.exists(), "{toml}");
    }
}

#[test]
fn session_unknown_pattern_set_lists_shipped_sets() {
    let t = tempfile::tempdir().unwrap();
    let (out, dir) = session_with(t.path(), "[session]\npattern_set = \"nayar-chequer\"\n");
    assert_clean_failure(
        &out,
        &["nayar-chequer", "nayar-checker", "stripes-vertical"],
    );
    assert!(!dir.exists());
}

#[test]
fn session_unbuilt_backend_names_the_feature() {
    let t = tempfile::tempdir().unwrap();
    let (out, dir) = session_with(t.path(), "[rig]\ncamera = \"v4l2\"\n");
    if cfg!(feature = "v4l2") {
        // Built: the simulated projector cannot light what a real camera sees.
        assert_clean_failure(&out, &["rig.camera = \"v4l2\"", "simulated projector"]);
    } else {
        assert_clean_failure(&out, &["not supported", "cargo feature `v4l2`"]);
    }
    assert!(!dir.exists());
}

#[test]
fn session_missing_config_names_the_file() {
    let t = tempfile::tempdir().unwrap();
    let cfg = t.path().join("absent.toml");
    let out = run(&[
        "session",
        "--quiet",
        "--config",
        s(&cfg),
        "--out",
        s(&t.path().join("s")),
    ]);
    assert_clean_failure(&out, &["absent.toml", "file not found"]);
}

/// Regression: errors that quote their cause in their message and also chain it as `source`
/// printed the cause twice; `main` skips a cause an outer message already quotes.
#[test]
fn missing_file_errors_state_the_cause_once() {
    let t = tempfile::tempdir().unwrap();
    let cfg = t.path().join("absent.toml");
    let out = run(&[
        "session",
        "--quiet",
        "--config",
        s(&cfg),
        "--out",
        s(&t.path().join("s")),
    ]);
    assert_clean_failure(&out, &["absent.toml"]);
    assert_eq!(
        stderr(&out).matches("not found").count(),
        1,
        "{}",
        stderr(&out)
    );

    let set = t.path().join("absent-set.toml");
    let out = run(&[
        "patterns",
        "render",
        s(&set),
        "--out",
        s(&t.path().join("D")),
    ]);
    assert_clean_failure(&out, &["absent-set.toml"]);
    assert_eq!(
        stderr(&out).matches("not found").count(),
        1,
        "{}",
        stderr(&out)
    );
}

/// Regression: the simulator names keys relative to `[sim]`, so a `[sim.camera]` mistake read
/// as `camera.bit_depth` (the rig's own `[camera]` table); the session config now prefixes
/// `sim.`.
#[test]
fn session_sim_setting_error_names_the_full_key() {
    let t = tempfile::tempdir().unwrap();
    let (out, _) = session_with(t.path(), "[sim.camera]\nbit_depth = 40\n");
    assert_clean_failure(&out, &["sim.camera.bit_depth", "40"]);
}

/// A session small enough to run in a few seconds in debug: 64×64 projector, 32×32 camera
/// looking at its centre, 8 stripe shifts (no line profile: the default line and region are
/// for the default 640×480 projector and 512×384 camera).
const TINY_SESSION: &str = r#"
[session]
pattern_set = "stripes-vertical"
[export]
previews = false
[profile]
enabled = false
[sim.projector]
width = 64
height = 64
[sim.camera]
width = 32
height = 32
[sim.geometry]
camera_from_projector = [[1.0, 0.0, -16.0], [0.0, 1.0, -16.0], [0.0, 0.0, 1.0]]
"#;

/// Writes [`TINY_SESSION`] into `t` and runs `session --out dir` with it.
fn tiny_session(t: &Path, dir: &Path) -> Output {
    let cfg = t.join("tiny.toml");
    std::fs::write(&cfg, TINY_SESSION).unwrap();
    run(&["session", "--quiet", "--config", s(&cfg), "--out", s(dir)])
}

#[test]
fn session_refuses_a_folder_that_holds_a_session() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("s");

    let first = tiny_session(t.path(), &dir);
    assert_success(&first);
    let manifest = dir.join("manifest.json");
    let before = std::fs::read(&manifest).expect("the first session wrote its manifest");

    let second = tiny_session(t.path(), &dir);
    assert_clean_failure(&second, &["already holds a session", s(&dir)]);
    assert_eq!(
        std::fs::read(&manifest).unwrap(),
        before,
        "the refused session must leave the old one untouched"
    );
}

/// Regression: `session --out D` into an existing folder that held no session wrote its files
/// over the ones there. A folder holding any file is refused, naming it; an empty one is taken.
#[test]
fn session_refuses_a_folder_that_holds_other_files() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("d");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(dir.join("direct.exr"), b"someone else's result").unwrap();

    let out = tiny_session(t.path(), &dir);
    assert_clean_failure(&out, &["already holds files", s(&dir), "direct.exr"]);
    assert_eq!(
        folder_files(&dir).into_iter().collect::<Vec<_>>(),
        [("direct.exr".to_string(), b"someone else's result".to_vec())],
        "the refused session must write nothing there"
    );

    let empty = t.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let out = tiny_session(t.path(), &empty);
    assert_success(&out);
    assert!(empty.join("manifest.json").is_file());
}

/// Regression: `separate --session S --out S` replaced direct/global but left the manifest's
/// estimator, r_direct.exr and fit.json from the old separation. Re-separating into the
/// session folder is refused (what derives from its separation would be stale), leaving it
/// byte for byte as it was; a new folder takes the re-separation.
#[test]
fn separate_refuses_to_reseparate_a_session_in_its_own_folder() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("s");
    assert_success(&tiny_session(t.path(), &dir));
    let before = folder_files(&dir);

    for out_dir in [dir.clone(), dir.join(".")] {
        let out = run(&[
            "separate",
            "--session",
            s(&dir),
            "--estimator",
            "classify",
            "--out",
            s(&out_dir),
        ]);
        assert_clean_failure(
            &out,
            &["is the session folder", "r_direct.exr", "new folder"],
        );
    }
    assert!(
        folder_files(&dir) == before,
        "the refused re-separation changed {}",
        dir.display()
    );

    let again = t.path().join("again");
    let args = ["separate", "--session", s(&dir), "--out", s(&again)];
    assert_success(&run(&args));
    assert!(again.join("direct.exr").is_file());
    // A second re-separation into the same folder would mix with (replace) the first.
    let second = run(&args);
    assert_clean_failure(&second, &["already holds files", s(&again), "direct.exr"]);
}

// ----------------------------------------------------------------------------------------------
// skinrig patterns

#[test]
fn patterns_render_unknown_set_lists_shipped_names() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("D");
    let out = run(&["patterns", "render", "nosuchset", "--out", s(&d)]);
    assert_clean_failure(&out, &["nosuchset", "nayar-checker", "flat"]);
    assert!(!d.exists());
}

#[test]
fn patterns_render_zero_width_is_an_error() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("D");
    let out = run(&[
        "patterns",
        "render",
        "nayar-checker",
        "--out",
        s(&d),
        "--width",
        "0",
    ]);
    assert_clean_failure(&out, &["--width", "0x1080"]);
    assert!(!d.exists());
}

/// Regression: `patterns render` into a folder that held another set's PNGs added its own
/// beside them, mixing two sets. A folder holding files is refused and left as it was.
#[test]
fn patterns_render_refuses_a_folder_holding_another_render() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("D");
    let render = |set: &str| {
        run(&[
            "patterns",
            "render",
            set,
            "--out",
            s(&d),
            "--width",
            "16",
            "--height",
            "8",
        ])
    };
    assert_success(&render("flat"));
    let before = folder_files(&d);
    assert_eq!(before.len(), 2, "{:?}", before.keys());
    for set in ["stripes-vertical", "flat"] {
        let out = render(set);
        assert_clean_failure(&out, &["already holds files", s(&d), "000-"]);
    }
    assert!(
        folder_files(&d) == before,
        "the refused render changed {}",
        d.display()
    );
}

#[test]
fn patterns_list_names_the_shipped_sets() {
    let out = run(&["patterns", "list"]);
    assert_success(&out);
    let text = stdout(&out);
    for name in ["nayar-checker", "stripes-vertical", "sinusoid-3", "flat"] {
        assert!(
            text.lines().any(|l| l.starts_with(name)),
            "no line for {name}:\n{text}"
        );
    }
}

#[test]
fn patterns_render_flat_writes_white_and_black_at_the_asked_size() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("D");
    let out = run(&[
        "patterns",
        "render",
        "flat",
        "--out",
        s(&d),
        "--width",
        "32",
        "--height",
        "16",
    ]);
    assert_success(&out);
    let mut pngs: Vec<PathBuf> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    pngs.sort();
    assert_eq!(pngs.len(), 2, "{pngs:?}");
    let mut levels = Vec::new();
    for p in &pngs {
        let im = io::read_image(p).unwrap();
        assert_eq!(im.shape(), (32, 16, 1), "{p:?}");
        let first = im.data()[0];
        assert!(im.data().iter().all(|&v| v == first), "{p:?} is not flat");
        levels.push(first);
    }
    levels.sort_by(f32::total_cmp);
    assert_eq!(levels, [0.0, 255.0], "one black and one white pattern");
}

// ----------------------------------------------------------------------------------------------
// skinrig model / bench models

const SKIN1_RED: [&str; 6] = [
    "--sigma-a-per-mm",
    "0.032",
    "--sigma-s-prime-per-mm",
    "0.74",
    "--eta",
    "1.3",
];

fn model(sub: &str, extra: &[&str]) -> Output {
    let mut args = vec!["model", sub];
    args.extend_from_slice(extra);
    run(&args)
}

fn json_of(out: &Output) -> serde_json::Value {
    assert_success(out);
    serde_json::from_str(&stdout(out)).expect("stdout is JSON")
}

/// Rows of a CSV on stdout, after checking its header.
fn csv_rows(out: &Output, header: &str) -> Vec<Vec<f64>> {
    assert_success(out);
    let text = stdout(out);
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(header), "CSV header; stdout:\n{text}");
    lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().expect("CSV number"))
                .collect()
        })
        .collect()
}

#[test]
fn model_total_dipole_reproduces_published_skin1_red() {
    let mut a = vec!["--model", "dipole"];
    a.extend_from_slice(&SKIN1_RED);
    let v = json_of(&model("total", &a));
    let r = v["R"].as_f64().unwrap();
    // Jensen et al. 2001: Rd(Skin1, red) = 0.44 at η = 1.3, classical boundary.
    assert_eq!(format!("{r:.2}"), "0.44", "R = {r}");
    assert!(v["T"].is_null(), "semi-infinite: no T");
}

#[test]
fn model_profile_dipole_csv_matches_the_closed_form_at_r0() {
    let mut a = vec!["--model", "dipole", "--r-mm", "0:2:0.5"];
    a.extend_from_slice(&SKIN1_RED);
    let rows = csv_rows(&model("profile", &a), "r_mm,R_per_mm2");
    assert_eq!(rows.len(), 5);
    assert_eq!(rows[4][0], 2.0);
    // R(0) = α'/(4π)[z_r(1+σtr z_r)e^{-σtr z_r}/z_r³ + z_v(1+σtr z_v)e^{-σtr z_v}/z_v³].
    let (sa, sp, eta): (f64, f64, f64) = (0.032, 0.74, 1.3);
    let st = sa + sp;
    let alpha = sp / st;
    let tr = (3.0 * sa * st).sqrt();
    let fdr = -1.440 / (eta * eta) + 0.710 / eta + 0.668 + 0.0636 * eta;
    let big_a = (1.0 + fdr) / (1.0 - fdr);
    let zr = 1.0 / st;
    let zv = zr + 4.0 * big_a / (3.0 * st);
    let term = |z: f64| (1.0 + tr * z) * (-tr * z).exp() / (z * z);
    let want = alpha / (4.0 * std::f64::consts::PI) * (term(zr) + term(zv));
    assert!(
        (rows[0][1] - want).abs() < 1e-12 * want,
        "R(0) = {} vs {want}",
        rows[0][1]
    );
    assert!(rows.windows(2).all(|w| w[1][1] < w[0][1]), "decreasing");
}

#[test]
fn model_profile_multipole_line_has_t_column_and_two_layer_works() {
    let slab = [
        "--sigma-a-per-mm",
        "0.3",
        "--sigma-s-prime-per-mm",
        "4",
        "--eta",
        "1.4",
        "--thickness-mm",
        "0.5",
    ];
    let mut a = vec![
        "--model",
        "multipole",
        "--r-mm",
        "0:1:0.5",
        "--geometry",
        "line",
    ];
    a.extend_from_slice(&slab);
    let rows = csv_rows(&model("profile", &a), "x_mm,L_per_mm,T_per_mm");
    assert_eq!(rows.len(), 3);
    assert!(rows.iter().all(|r| r[1] > 0.0 && r[2] > 0.0));

    let mut a = vec!["--model", "multipole", "--r-mm", "0:1:0.5"];
    a.extend_from_slice(&slab);
    csv_rows(&model("profile", &a), "r_mm,R_per_mm2,T_per_mm2");

    let mut a = vec![
        "--model",
        "two-layer",
        "--r-mm",
        "0.5:1:0.5",
        "--layer2-sigma-a-per-mm",
        "0.02",
        "--layer2-sigma-s-prime-per-mm",
        "1.5",
    ];
    a.extend_from_slice(&slab);
    let rows = csv_rows(&model("profile", &a), "r_mm,R_per_mm2");
    assert_eq!(rows.len(), 2);
    assert!(rows[0][1] > rows[1][1] && rows[1][1] > 0.0);

    a[1] = "two-layer-exact";
    let rows = csv_rows(&model("profile", &a), "r_mm,R_per_mm2");
    assert_eq!(rows.len(), 2);
    assert!(rows[0][1] > rows[1][1] && rows[1][1] > 0.0);
    a.extend_from_slice(&["--geometry", "line"]);
    let rows = csv_rows(&model("profile", &a), "x_mm,L_per_mm");
    assert!(rows[0][1] > rows[1][1] && rows[1][1] > 0.0);
}

#[test]
fn model_two_layer_exact_of_identical_layers_is_the_dipole() {
    let mut a = vec!["--model", "dipole", "--boundary", "partial-current"];
    a.extend_from_slice(&SKIN1_RED);
    let dip = json_of(&model("total", &a))["R"].as_f64().unwrap();
    let mut a = vec![
        "--model",
        "two-layer-exact",
        "--boundary",
        "partial-current",
        "--thickness-mm",
        "0.5",
        "--layer2-sigma-a-per-mm",
        "0.032",
        "--layer2-sigma-s-prime-per-mm",
        "0.74",
    ];
    a.extend_from_slice(&SKIN1_RED);
    let v = json_of(&model("total", &a));
    assert_eq!(v["model"], "two-layer-exact");
    // l = 0.5 mm < 1/σ't = 1.3 mm: the source sits in layer 2 (still the dipole exactly).
    assert_eq!(v["source_in_top"], false);
    let r = v["R"].as_f64().unwrap();
    assert!((r - dip).abs() < 1e-12 * dip, "{r} vs {dip}");
}

#[test]
fn model_mc_profile_and_total_agree_with_the_dipole_roughly() {
    let mut a = vec![
        "--model",
        "mc",
        "--r-mm",
        "1:3:1",
        "--photons",
        "4000",
        "--seed",
        "3",
    ];
    a.extend_from_slice(&SKIN1_RED);
    let rows = csv_rows(&model("profile", &a), "r_mm,R_per_mm2,stderr");
    assert_eq!(rows.len(), 3);
    assert!(rows.iter().all(|r| r[1] > 0.0 && r[2] > 0.0 && r[2] < r[1]));

    let mut a = vec!["--model", "mc", "--photons", "4000"];
    a.extend_from_slice(&SKIN1_RED);
    let v = json_of(&model("total", &a));
    let (r, se) = (v["R"].as_f64().unwrap(), v["R_stderr"].as_f64().unwrap());
    assert!(se > 0.0 && se < 0.02, "stderr {se}");
    // Transport vs diffusion for Skin1 red at g = 0.9: within a few percent (docs/models.md).
    assert!((r - 0.436).abs() < 0.03, "MC R = {r}");
    assert!(v["T"].is_null());
}

#[test]
fn model_invert_round_trips_the_dipole_total() {
    let mut a = vec!["--model", "dipole"];
    a.extend_from_slice(&SKIN1_RED);
    let r = json_of(&model("total", &a))["R"].as_f64().unwrap();
    let rs = r.to_string();
    let v = json_of(&model(
        "invert",
        &[
            "--model",
            "dipole",
            "--total-r",
            &rs,
            "--eta",
            "1.3",
            "--sigma-t-prime-per-mm",
            "0.772",
        ],
    ));
    let alpha = v["albedo"].as_f64().unwrap();
    assert!((alpha - 0.74 / 0.772).abs() < 1e-10, "albedo {alpha}");
    assert!((v["sigma_a_per_mm"].as_f64().unwrap() - 0.032).abs() < 1e-10);

    let v = json_of(&model(
        "invert",
        &[
            "--model",
            "multipole",
            "--total-r",
            "0.3",
            "--eta",
            "1.4",
            "--sigma-t-prime-per-mm",
            "4.3",
            "--thickness-mm",
            "0.5",
        ],
    ));
    let t = v["T"].as_f64().unwrap();
    assert!(t > 0.0 && t < 0.7, "T = {t}");
}

#[test]
fn model_stress_prints_table_and_json() {
    let out = model("stress", &["--points-per-axis", "2"]);
    assert_success(&out);
    let text = stdout(&out);
    assert!(text.contains("slab_pairs_vs_more_pairs") && text.contains("violations 0"));
    let v = json_of(&model("stress", &["--points-per-axis", "2", "--json"]));
    let e = v["slab_pairs_vs_more_pairs"]["error"].as_f64().unwrap();
    assert!(e <= 1.0, "certified bound violated: {e}");
    assert_eq!(v["violations"].as_u64(), Some(0));
}

#[test]
fn bench_models_prints_rows_and_mc_throughput() {
    let out = run(&["bench", "models", "--samples", "20", "--photons", "1000"]);
    assert_success(&out);
    let text = stdout(&out);
    for needle in [
        "dipole R(r)",
        "two-layer R12(r)",
        "two-layer exact R(r)",
        "inverse table build",
        "photons/s per thread",
    ] {
        assert!(text.contains(needle), "missing {needle:?}:\n{text}");
    }
}

#[test]
fn model_compare_runs_with_few_photons() {
    let out = model("compare", &["--photons", "1000", "--markdown"]);
    assert_success(&out);
    let text = stdout(&out);
    assert!(text.contains("| Skin1 | R | dipole classical |"), "{text}");
    assert!(text.contains("two-layer partial-current"));
    assert!(text.contains("| epi/Skin1 | B | two-layer-exact partial-current |"));
    assert!(text.contains("5–10 mm"));
}

#[test]
fn model_compare_sweeps_the_two_layer_case() {
    let out = model(
        "compare",
        &[
            "--photons",
            "1000",
            "--two-layer-only",
            "--thickness-mm",
            "1",
            "--top-sigma-s-prime-per-mm",
            "8",
            "--bottom-sigma-s-prime-per-mm",
            "3",
        ],
    );
    assert_success(&out);
    let text = stdout(&out);
    assert!(
        text.contains("a 1 mm epidermis-like top layer (σa = 0.3, σ's = 8 /mm"),
        "{text}"
    );
    assert!(text.contains("8.30 transport mean free paths"), "{text}");
    assert!(text.contains("with σ's = 3 /mm in every channel"), "{text}");
    assert!(
        text.contains("MC: 3 runs"),
        "only the two-layer cases: {text}"
    );
    assert!(!text.contains("Skin2"), "{text}");
    let out = model("compare", &["--thickness-mm=0"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("--thickness-mm = 0 must be finite and > 0"));
}

#[test]
fn model_bad_flags_give_clear_errors() {
    let base = |m: &str| {
        let mut a = vec!["--model".to_string(), m.to_string()];
        a.extend(SKIN1_RED.iter().map(|s| s.to_string()));
        a
    };
    let with = |mut a: Vec<String>, extra: &[&str]| {
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let go = |sub: &str, a: Vec<String>| {
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        model(sub, &refs)
    };
    // Negative coefficient: the parameter and value are named.
    let out = model(
        "total",
        &[
            "--model",
            "dipole",
            "--sigma-a-per-mm",
            "-1",
            "--sigma-s-prime-per-mm",
            "1",
            "--eta",
            "1.3",
        ],
    );
    assert_clean_failure(&out, &["sigma_a_per_mm", "-1", "at least 0"]);
    // η out of range.
    let out = model(
        "total",
        &[
            "--model",
            "dipole",
            "--sigma-a-per-mm",
            "0.1",
            "--sigma-s-prime-per-mm",
            "1",
            "--eta",
            "3",
        ],
    );
    assert_clean_failure(&out, &["eta", "3", "at most 2.5"]);
    // Layer 2 negative.
    let out = go(
        "total",
        with(
            base("two-layer"),
            &[
                "--thickness-mm",
                "0.5",
                "--layer2-sigma-a-per-mm",
                "0.1",
                "--layer2-sigma-s-prime-per-mm",
                "-2",
            ],
        ),
    );
    assert_clean_failure(&out, &["layer 2", "sigma_s_prime_per_mm", "-2"]);
    // START:STOP:STEP malformed, inverted, zero step.
    for (range, needle) in [
        ("0:1", "START:STOP:STEP"),
        ("2:1:0.5", "inverted"),
        ("0:1:0", "STEP"),
        ("0:x:1", "STOP"),
    ] {
        let out = go("profile", with(base("dipole"), &["--r-mm", range]));
        assert_clean_failure(&out, &["--r-mm", needle]);
    }
    // Multipole without thickness; two-layer without layer 2; dipole with thickness.
    let out = go("total", base("multipole"));
    assert_clean_failure(&out, &["multipole", "--thickness-mm"]);
    let out = go("total", with(base("two-layer"), &["--thickness-mm", "0.5"]));
    assert_clean_failure(&out, &["two-layer", "--layer2-sigma-a-per-mm"]);
    let out = go(
        "total",
        with(
            base("two-layer-exact"),
            &[
                "--layer2-sigma-a-per-mm",
                "0.1",
                "--layer2-sigma-s-prime-per-mm",
                "1",
            ],
        ),
    );
    assert_clean_failure(&out, &["two-layer-exact", "--thickness-mm"]);
    let out = go("total", with(base("dipole"), &["--thickness-mm", "0.5"]));
    assert_clean_failure(&out, &["--thickness-mm", "dipole"]);
    let out = go(
        "total",
        with(base("multipole"), &["--thickness-mm", "-0.5"]),
    );
    assert_clean_failure(&out, &["--thickness-mm", "-0.5"]);
    // Half a layer 2; MC-only flags on a diffusion model.
    let out = go(
        "total",
        with(
            base("two-layer"),
            &["--thickness-mm", "0.5", "--layer2-sigma-a-per-mm", "0.1"],
        ),
    );
    assert_clean_failure(&out, &["--layer2-sigma-s-prime-per-mm"]);
    let out = go("total", with(base("dipole"), &["--photons", "100"]));
    assert_clean_failure(&out, &["--photons", "mc"]);
    // Unknown model lists the valid ones.
    let out = go("total", base("diploe"));
    assert_clean_failure(&out, &["diploe", "dipole", "multipole", "two-layer", "mc"]);
    // MC: a bad g, and a non-absorbing half-space.
    let out = go("total", with(base("mc"), &["--g", "1"]));
    assert_clean_failure(&out, &["g", "(-1, 1)"]);
    let out = model(
        "total",
        &[
            "--model",
            "mc",
            "--sigma-a-per-mm",
            "0",
            "--sigma-s-prime-per-mm",
            "1",
            "--eta",
            "1.3",
        ],
    );
    assert_clean_failure(&out, &["sigma_a_per_mm"]);
    // Unattainable total; multipole inversion without σ't.
    let out = model(
        "invert",
        &["--model", "dipole", "--total-r", "1.5", "--eta", "1.3"],
    );
    assert_clean_failure(&out, &["total_reflectance", "1.5", "not attainable"]);
    let out = model(
        "invert",
        &[
            "--model",
            "multipole",
            "--total-r",
            "0.3",
            "--eta",
            "1.3",
            "--thickness-mm",
            "0.5",
        ],
    );
    assert_clean_failure(&out, &["--sigma-t-prime-per-mm"]);
}

// ----------------------------------------------------------------------------------------------
// Input that decides how much this process spends

/// Regression: `--width 100000 --height 100000` reached 20 GB before it was stopped.
#[test]
fn patterns_render_refuses_a_raster_larger_than_any_projector() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("D");
    let out = run(&[
        "patterns",
        "render",
        "flat",
        "--out",
        s(&d),
        "--width",
        "100000",
        "--height",
        "100000",
    ]);
    assert_clean_failure(&out, &["at most 16384 px", "100000x100000"]);
    assert!(!d.exists());
}

/// Regression: config and profile files were read whole, `/dev/zero` without end.
#[test]
fn endless_config_and_profile_files_are_refused_with_their_limit() {
    let out = run(&["config", "/dev/zero"]);
    assert_clean_failure(&out, &["/dev/zero", "longer than 16 MiB"]);
    let out = run(&[
        "fit",
        "--profile",
        "/dev/zero",
        "--direct",
        "0.3",
        "--indirect",
        "0.4",
        "--eta",
        "1.4",
    ]);
    assert_clean_failure(&out, &["/dev/zero", "longer than 256 MiB"]);
}

/// The pixel budget is the user's to set, and names itself when it refuses a frame.
#[test]
fn the_image_pixel_budget_refuses_a_frame_and_says_how_to_raise_it() {
    let t = tempfile::tempdir().unwrap();
    let frames: Vec<String> = (0..4)
        .map(|i| {
            let p = t.path().join(format!("f{i}.exr"));
            let im = skinrig::image::Image::from_vec(64, 64, 1, vec![i as f32; 64 * 64]).unwrap();
            skinrig::io::write_exr(&p, &im, skinrig::io::ExrCompression::None).unwrap();
            p.display().to_string()
        })
        .collect();
    let out_dir = t.path().join("out");
    let mut args = vec![
        "--max-image-pixels",
        "1000",
        "separate",
        "--black-level",
        "0",
        "--out",
        s(&out_dir),
    ];
    args.extend(frames.iter().map(String::as_str));
    let out = run(&args);
    assert_clean_failure(&out, &["f0.exr", "64x64", "--max-image-pixels"]);
}

// ----------------------------------------------------------------------------------------------
// Frames that cannot be separated together

fn write_frames(dir: &Path, n: usize, value: impl Fn(usize, usize) -> f32) -> Vec<PathBuf> {
    (0..n)
        .map(|k| {
            let p = dir.join(format!("f{k}.exr"));
            let data = (0..64).map(|i| value(k, i)).collect();
            let im = skinrig::image::Image::from_vec(8, 8, 1, data).unwrap();
            skinrig::io::write_exr(&p, &im, skinrig::io::ExrCompression::None).unwrap();
            p
        })
        .collect()
}

fn separate_frames(out: &Path, frames: &[PathBuf], extra: &[&str]) -> std::process::Output {
    let mut args = vec!["separate", "--black-level", "0", "--out", s(out)];
    args.extend_from_slice(extra);
    args.extend(frames.iter().map(|p| s(p)));
    run(&args)
}

/// `separate --out D` into a folder holding an earlier separation is refused: the new one
/// would replace it file by file (or, with previews off, mix with it).
#[test]
fn separate_refuses_an_output_folder_that_holds_files() {
    let t = tempfile::tempdir().unwrap();
    let frames = write_frames(t.path(), 4, |k, i| if (i + k) % 2 == 0 { 0.3 } else { 0.1 });
    let o = t.path().join("o");
    assert_success(&separate_frames(&o, &frames, &[]));
    let before = folder_files(&o);
    let out = separate_frames(&o, &frames, &["--estimator", "classify"]);
    assert_clean_failure(&out, &["--out", "already holds files", s(&o), "direct.exr"]);
    assert!(
        folder_files(&o) == before,
        "the refused separation changed {}",
        o.display()
    );
}

/// Regression: a 16-bit PNG (camera counts) among float EXR frames separated to direct =
/// 30610, global = −1200 with exit 0.
#[test]
fn separate_refuses_frames_of_different_kinds_naming_both() {
    let t = tempfile::tempdir().unwrap();
    let mut frames = write_frames(t.path(), 4, |k, i| if (i + k) % 2 == 0 { 0.3 } else { 0.1 });
    let png = t.path().join("counts.png");
    let im = skinrig::io::read_image(&frames[1]).unwrap();
    skinrig::io::write_png16(&png, &im, 65535.0).unwrap();
    frames[1] = png;
    let out = separate_frames(&t.path().join("o"), &frames, &[]);
    assert_clean_failure(
        &out,
        &["counts.png", "16-bit integer counts", "f0.exr", "float"],
    );
    assert!(!t.path().join("o").exists());
}

/// 8-bit frames need their transfer function stated.
#[test]
fn separate_asks_how_8_bit_frames_encode_light() {
    let t = tempfile::tempdir().unwrap();
    let frames: Vec<PathBuf> = (0..2)
        .map(|k| {
            let p = t.path().join(format!("g{k}.png"));
            let px: Vec<u8> = (0..64)
                .map(|i| if (i + k) % 2 == 0 { 200 } else { 40 })
                .collect();
            skinrig::io::write_png8_gray(&p, 8, 8, &px).unwrap();
            p
        })
        .collect();
    let out = separate_frames(&t.path().join("o"), &frames, &[]);
    assert_clean_failure(&out, &["g0.png", "8-bit", "--transfer8"]);
    let out = separate_frames(&t.path().join("o"), &frames, &["--transfer8", "linear"]);
    assert_success(&out);
}

/// Regression: one frame, or copies of one frame, "separated" with exit 0.
#[test]
fn separate_refuses_one_frame_and_copies_of_one_frame() {
    let t = tempfile::tempdir().unwrap();
    let frames = write_frames(t.path(), 3, |_, i| 1.0 + i as f32);
    let out = separate_frames(&t.path().join("o"), &frames[..1], &[]);
    assert_clean_failure(&out, &["1 high-frequency frame", "at least 2"]);
    let copies = vec![frames[0].clone(), frames[0].clone(), frames[0].clone()];
    let out = separate_frames(&t.path().join("o"), &copies, &[]);
    assert_clean_failure(&out, &["equal at every foreground pixel"]);
}

/// Regression: with the odd frame first, the shape error blamed a good file; it now names
/// the frame the shape came from too.
#[test]
fn a_shape_mismatch_names_the_first_frame_as_well() {
    let t = tempfile::tempdir().unwrap();
    let mut frames = write_frames(t.path(), 3, |k, i| if (i + k) % 2 == 0 { 0.3 } else { 0.1 });
    let odd = t.path().join("odd.exr");
    let im = skinrig::image::Image::from_vec(4, 4, 3, vec![0.2; 48]).unwrap();
    skinrig::io::write_exr(&odd, &im, skinrig::io::ExrCompression::None).unwrap();
    frames.insert(0, odd);
    let out = separate_frames(&t.path().join("o"), &frames, &[]);
    assert_clean_failure(&out, &["f0.exr", "the first, ", "odd.exr", "4x4x3"]);
}

/// Regression: `--black-level -0.1` was refused as "unexpected argument '-0'".
#[test]
fn a_negative_black_level_reaches_the_settings_check() {
    let t = tempfile::tempdir().unwrap();
    let frames = write_frames(t.path(), 2, |k, i| if (i + k) % 2 == 0 { 0.3 } else { 0.1 });
    let mut args = vec!["separate", "--black-level", "-0.1", "--out", "o"];
    args.extend(frames.iter().map(|p| s(p)));
    let out = run(&args);
    assert_clean_failure(&out, &["black", "-0.1"]);
    assert!(
        !stderr(&out).contains("unexpected argument"),
        "{}",
        stderr(&out)
    );
}

/// Regression: `patterns show` printed "coverage: FAILS" and exited 0.
#[test]
fn patterns_show_exits_1_when_the_coverage_check_fails() {
    let out = run(&[
        "patterns",
        "show",
        "nayar-checker",
        "--blur-half-width-px",
        "40",
    ]);
    assert_clean_failure(&out, &["fails the coverage check"]);
    assert!(stdout(&out).contains("coverage: FAILS"), "{}", stdout(&out));
    assert_success(&run(&["patterns", "show", "nayar-checker"]));
}

/// Regression: `skinrig config FILE` printed configs that `session` then refused: a line
/// index the pattern set does not have, a region outside the simulated camera's frame.
#[test]
fn config_file_refuses_what_a_session_would_refuse() {
    let t = tempfile::tempdir().unwrap();
    let base = skinrig::session::config::DEFAULT_CONFIG_TOML;
    for (from, to, needles) in [
        (
            "line_index = 0",
            "line_index = 99",
            ["profile.line_index", "99"],
        ),
        (
            "region_px = [175, 50, 352, 76]",
            "region_px = [175, 50, 9000, 76]",
            ["profile.regions[0].region_px", "outside the frame"],
        ),
    ] {
        assert!(base.contains(from));
        let p = t.path().join("c.toml");
        std::fs::write(&p, base.replacen(from, to, 1)).unwrap();
        let out = run(&["config", s(&p)]);
        assert_clean_failure(&out, &needles);
    }
    let p = t.path().join("ok.toml");
    std::fs::write(&p, base).unwrap();
    assert_success(&run(&["config", s(&p)]));
}

/// A top layer thinner than its transport mean free path is outside diffusion theory: the
/// totals say so in `outside_validity` (null otherwise) and a profile warns on stderr.
#[test]
fn model_results_say_when_the_top_is_thinner_than_its_mean_free_path() {
    let stack = |d: &'static str, m: &'static str| -> Vec<&'static str> {
        vec![
            "--model",
            m,
            "--sigma-a-per-mm",
            "0.3",
            "--sigma-s-prime-per-mm",
            "4",
            "--eta",
            "1.4",
            "--thickness-mm",
            d,
        ]
        .into_iter()
        .chain(if m == "multipole" {
            vec![]
        } else {
            vec![
                "--layer2-sigma-a-per-mm",
                "0.03",
                "--layer2-sigma-s-prime-per-mm",
                "1.5",
            ]
        })
        .collect()
    };
    for m in ["multipole", "two-layer", "two-layer-exact"] {
        let thin = json_of(&model("total", &stack("0.02", m)));
        assert_eq!(thin["thin_regime"], true, "{m}: {thin}");
        let why = thin["outside_validity"].as_str().unwrap_or("");
        assert!(
            why.contains("thinner than its transport mean free path") && why.contains("0.2326"),
            "{m}: {why}"
        );
        let thick = json_of(&model("total", &stack("0.5", m)));
        assert!(thick["outside_validity"].is_null(), "{m}: {thick}");
        let mut a = stack("0.02", m);
        a.extend(["--geometry", "line", "--r-mm", "0:1:0.5"]);
        let out = model("profile", &a);
        assert_success(&out);
        assert!(
            stderr(&out).contains("thinner than its transport mean free path"),
            "{m}: {}",
            stderr(&out)
        );
    }
}

/// Regression: on sharp checkerboard frames (every camera pixel fully lit or dark, as the
/// loopback rig captures them) `fit` gave direct 0.322–0.366 for a true 0.30 and flagged
/// nothing. Now it recognises binary frames and is exact there, as max-min and classify are.
#[test]
fn separate_fit_is_exact_on_sharp_checkerboards() {
    use skinrig::pattern::{PatternRole, PatternSet};
    let t = tempfile::tempdir().unwrap();
    let set = PatternSet::shipped("nayar-checker").unwrap();
    let (w, h, ld, lg) = (64usize, 48usize, 0.30f32, 0.39f32);
    let mut hf = Vec::new();
    let (mut white, mut black) = (None, None);
    for p in &set.patterns {
        let drive = p.render_u8(w as u32, h as u32, &set.gamma);
        let frame = |v: &dyn Fn(u8) -> f32| gray(w, h, |x, y| v(drive[y * w + x]));
        match p.role() {
            PatternRole::White => {
                white = Some(write_exr(t.path(), "white.exr", &frame(&|_| ld + lg)))
            }
            PatternRole::Black => black = Some(write_exr(t.path(), "black.exr", &frame(&|_| 0.0))),
            _ => {
                let im = frame(&|d| if d > 127 { ld + 0.5 * lg } else { 0.5 * lg });
                hf.push(write_exr(t.path(), &format!("{}.exr", p.name), &im));
            }
        }
    }
    let (white, black) = (white.unwrap(), black.unwrap());
    for estimator in ["fit", "max-min", "classify"] {
        let o = t.path().join(estimator);
        let mut args = vec![
            "separate",
            "--pattern-set",
            "nayar-checker",
            "--white",
            s(&white),
            "--black",
            s(&black),
            "--estimator",
            estimator,
            "--out",
            s(&o),
        ];
        args.extend(hf.iter().map(|p| s(p)));
        let out = run(&args);
        assert_success(&out);
        for (file, truth) in [("direct.exr", ld), ("global.exr", lg)] {
            let im = io::read_image(&o.join(file)).unwrap();
            let worst = im
                .data()
                .iter()
                .map(|v| (v - truth).abs() / truth)
                .fold(0.0f32, f32::max);
            assert!(
                worst < 1e-4,
                "{estimator} {file}: worst relative error {worst}"
            );
        }
        let json = std::fs::read_to_string(o.join("separation.json")).unwrap();
        if estimator == "fit" {
            assert!(json.contains("\"coverage_scale\": \"binary\""), "{json}");
        }
    }
}

/// Regression: an error found in a config after parsing (an estimator the set cannot serve, a
/// line index the set lacks) said "config session config:"; it names the file once.
#[test]
fn a_config_error_names_the_file_once() {
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("est.toml");
    std::fs::write(&p, "[separation]\nestimator = \"sinusoid\"\n").unwrap();
    let out_dir = t.path().join("out");
    for out in [
        run(&["config", s(&p)]),
        run(&[
            "session",
            "--config",
            s(&p),
            "--out",
            s(&out_dir),
            "--quiet",
        ]),
    ] {
        assert_clean_failure(
            &out,
            &[
                &format!("config {}: separation.estimator:", s(&p)),
                "sinusoid",
            ],
        );
        let err = stderr(&out);
        assert_eq!(err.matches("config").count(), 1, "{err}");
    }
}

/// Regression: a huge or tiny value came back in an error written out in full (a 301-digit
/// number for 1e300); every message writes it in exponent notation.
#[test]
fn huge_and_tiny_values_are_written_short_in_errors() {
    let t = tempfile::tempdir().unwrap();
    let cfg = |name: &str, text: &str| {
        let p = t.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let blur = cfg("blur.toml", "[session]\nblur_half_width_px = -1e300\n");
    let exposure = cfg("exp.toml", "[camera]\nexposure_us = -9e300\n");
    let settle = cfg("settle.toml", "[capture]\nsettle_ms = -1e300\n");
    let unsorted = t.path().join("unsorted.csv");
    std::fs::write(&unsorted, "x_mm,L\n0,1\n1,1\n2,1\n3,1\n9e300,1\n9e300,1\n").unwrap();
    let good = t.path().join("good.csv");
    std::fs::write(&good, "x_mm,L\n0,6\n1,5\n2,4\n3,3\n4,2\n5,1\n").unwrap();
    let (unsorted, good) = (s(&unsorted), s(&good));
    let fit = |profile: &'static str, direct: &'static str, eta: &'static str| {
        let p = if profile == "unsorted" {
            unsorted
        } else {
            good
        };
        vec![
            "fit",
            "--profile",
            p,
            "--direct",
            direct,
            "--indirect",
            "0.4",
            "--eta",
            eta,
        ]
    };
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["config", s(&blur)], "got -1e300"),
        (vec!["config", s(&exposure)], "got -9e300"),
        (
            vec!["config", s(&settle)],
            "settle.toml: capture.settle_ms must be ≥ 0 ms, got -1e300",
        ),
        (
            fit("unsorted", "0.3", "1.4"),
            "x_mm = 9e300 does not increase (previous 9e300)",
        ),
        (fit("good", "0.3", "1e300"), "`eta` = 1e300"),
        (fit("good", "1e300", "1.4"), "= 1e300"),
        (
            vec![
                "model",
                "total",
                "--model",
                "dipole",
                "--sigma-a-per-mm",
                "0.01",
                "--sigma-s-prime-per-mm",
                "1",
                "--eta",
                "1e300",
            ],
            "`eta` = 1e300",
        ),
        (
            vec![
                "model",
                "total",
                "--model",
                "dipole",
                "--sigma-a-per-mm=-1e-300",
                "--sigma-s-prime-per-mm",
                "1",
                "--eta",
                "1.4",
            ],
            "= -1e-300",
        ),
    ];
    for (args, needle) in cases {
        let out = run(&args);
        assert_clean_failure(&out, &[needle]);
        let err = stderr(&out);
        let longest_number = err
            .split(|c: char| !c.is_ascii_digit())
            .map(str::len)
            .max()
            .unwrap_or(0);
        assert!(longest_number < 20, "{args:?}: a long number in\n{err}");
    }
}
