//! End-to-end tests of the `skinrig` binary: bad input must give a clear error (non-zero exit,
//! a message that names the file, key or value at fault) and never a panic; the happy paths of
//! `separate` and `patterns render` must write what the docs promise.
//!
//! Every test runs the real executable in a temporary folder, so these check what a user sees,
//! including the argument parsing and the error formatting in `main`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use skinrig::image::Image;
use skinrig::io::{self, ExrCompression};

const BIN: &str = env!("CARGO_BIN_EXE_skinrig");

/// Exit status of a Rust program that panicked in `main`'s thread.
const PANIC_EXIT_CODE: i32 = 101;

fn run(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        // RUST_LOG from the developer's shell must not change what stderr holds.
        .env_remove("RUST_LOG")
        .output()
        .expect("the skinrig binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Asserts a clean failure: non-zero exit that is not a panic, no panic message, and every
/// `needle` somewhere in stderr (so the message names what is wrong and where).
fn assert_clean_failure(out: &Output, needles: &[&str]) {
    let err = stderr(out);
    assert!(
        !out.status.success(),
        "expected failure, got success; stdout:\n{}\nstderr:\n{err}",
        stdout(out)
    );
    assert_ne!(
        out.status.code(),
        Some(PANIC_EXIT_CODE),
        "exit code 101 (panic); stderr:\n{err}"
    );
    assert!(
        !err.contains("panicked"),
        "the binary panicked; stderr:\n{err}"
    );
    for n in needles {
        assert!(
            err.contains(n),
            "stderr does not mention {n:?}; stderr:\n{err}"
        );
    }
}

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
    assert_clean_failure(&out, &["not supported", "v4l2"]);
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
    assert_clean_failure(&out, &["absent.toml", "cannot read config"]);
}

/// Regression: errors that quote their cause in their message and also chain it as `source`
/// printed the OS error twice; `main` now skips a cause an outer message already quotes.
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
        stderr(&out).matches("os error 2").count(),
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
        stderr(&out).matches("os error 2").count(),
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
/// looking at its centre, 8 stripe shifts.
const TINY_SESSION: &str = r#"
[session]
pattern_set = "stripes-vertical"
[export]
previews = false
[sim.projector]
width = 64
height = 64
[sim.camera]
width = 32
height = 32
[sim.geometry]
camera_from_projector = [[1.0, 0.0, -16.0], [0.0, 1.0, -16.0], [0.0, 0.0, 1.0]]
"#;

#[test]
fn session_refuses_a_folder_that_holds_a_session() {
    let t = tempfile::tempdir().unwrap();
    let cfg = t.path().join("tiny.toml");
    std::fs::write(&cfg, TINY_SESSION).unwrap();
    let dir = t.path().join("s");
    let args = ["session", "--quiet", "--config", s(&cfg), "--out", s(&dir)];

    let first = run(&args);
    assert_success(&first);
    let manifest = dir.join("manifest.json");
    let before = std::fs::read(&manifest).expect("the first session wrote its manifest");

    let second = run(&args);
    assert_clean_failure(&second, &["already holds a session", s(&dir)]);
    assert_eq!(
        std::fs::read(&manifest).unwrap(),
        before,
        "the refused session must leave the old one untouched"
    );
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
