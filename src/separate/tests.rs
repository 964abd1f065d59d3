//! Separator tests on synthetic frames (see `testgen`).

use proptest::prelude::*;

use super::testgen::*;
use super::*;

fn settings(estimator: EstimatorKind, black_level: BlackLevel) -> SeparationSettings {
    SeparationSettings {
        estimator,
        black_level,
        ..Default::default()
    }
}

/// Pushes dark (if any offset), white, black, then the pattern frames, and finishes.
fn run(
    scene: &Scene,
    frames: &[Image],
    role: FrameRole,
    cap: &Capture,
    s: SeparationSettings,
    rng: &mut SynthRng,
) -> Result<Separation, SeparateError> {
    let mut sep = Separator::new(scene.width, scene.height, scene.channels, s)?;
    if cap.dark_dn != 0.0 {
        sep.set_dark(&dark(scene, cap))?;
    }
    sep.push(&white(scene, cap, rng), FrameRole::White, "white.exr")?;
    sep.push(&black(scene, cap, rng), FrameRole::Black, "black.exr")?;
    for (k, f) in frames.iter().enumerate() {
        sep.push(f, role, &format!("hf_{k:02}.exr"))?;
    }
    sep.finish()
}

fn assert_close(got: &Image, want: &[f64], tol_rel: f64, what: &str) {
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1.0);
    for (i, (&g, &w)) in got.data().iter().zip(want).enumerate() {
        assert!(
            (f64::from(g) - w).abs() <= tol_rel * scale,
            "{what}[{i}]: got {g}, want {w}"
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

    /// Noise-free frames separate exactly for any b, α and scene, with either black-level
    /// source and both binary estimators; closure holds and direct + global = white.
    #[test]
    fn noise_free_separation_is_exact(
        seed in any::<u64>(),
        b in 0.0f64..0.3,
        lit_px in 6usize..=16,
        width in 20usize..40,
        height in 2usize..6,
        channels in prop_oneof![Just(1usize), Just(3usize)],
        classify_est in any::<bool>(),
        from_frames in any::<bool>(),
        dark_dn in prop_oneof![Just(0.0f64), 5.0f64..50.0],
    ) {
        let mut rng = SynthRng::new(seed);
        let alpha = lit_px as f64 / 20.0;
        let mut scene = Scene::random(width, height, channels, (50.0, 2000.0), (50.0, 2000.0), &mut rng);
        if alpha < 0.5 {
            // Max/min only see L+ as the maximum when Ld > (1 − 2α) Lg.
            for (ld, lg) in scene.ld.iter().zip(scene.lg.iter_mut()) {
                *lg = lg.min(0.9 * ld / (1.0 - 2.0 * alpha));
            }
        }
        let cap = Capture { alpha, b, noise_rel: 0.0, dark_dn };
        let frames = pattern_frames(&scene, &stripes(width, height, 20, lit_px), &cap, &mut rng);
        let est = if classify_est { EstimatorKind::Classify } else { EstimatorKind::MaxMin };
        let bl = if from_frames { BlackLevel::FromWhiteBlack } else { BlackLevel::Given(b) };
        // Dim pixels of the random scene must not be taken for background here.
        let s = SeparationSettings { background_threshold: 0.0, ..settings(est, bl) };
        let sep = run(&scene, &frames, FrameRole::HighFrequency { lit_fraction: alpha }, &cap, s, &mut rng)
            .unwrap();
        prop_assert!((sep.black_level - b).abs() < 1e-5, "b {} vs {}", sep.black_level, b);
        assert_close(&sep.direct, &scene.ld, 2e-5, "direct");
        assert_close(&sep.global, &scene.lg, 2e-5, "global");
        let white: Vec<f64> = scene.ld.iter().zip(&scene.lg).map(|(a, b)| a + b).collect();
        let sum: Vec<f32> = sep.direct.data().iter().zip(sep.global.data()).map(|(a, b)| a + b).collect();
        assert_close(&Image::from_vec(width, height, channels, sum).unwrap(), &white, 2e-5, "d+g");
        let closure = sep.qa.closure.as_ref().unwrap();
        prop_assert!(closure.data().iter().all(|e| e.abs() < 1e-5));
        prop_assert!(sep.stats.closure_p95_abs.unwrap() < 1e-5);
        prop_assert_eq!(sep.stats.pattern_frames, 20);
        prop_assert_eq!(sep.stats.foreground_pixels, width * height);
    }
}

fn noisy_checker_case(seed: u64, blur_px: f64) -> (Scene, Vec<Image>, Capture, SynthRng) {
    let mut rng = SynthRng::new(seed);
    let scene = Scene::random(48, 48, 3, (200.0, 1000.0), (200.0, 1000.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.02,
        noise_rel: 0.01,
        dark_dn: 0.0,
    };
    let cov = checkerboards(48, 48, 10.0, 5, blur_px);
    let frames = pattern_frames(&scene, &cov, &cap, &mut rng);
    (scene, frames, cap, rng)
}

fn rmse_pair(sep: &Separation, scene: &Scene) -> (f64, f64) {
    (
        rel_rmse(&sep.direct, &scene.ld, |_| true),
        rel_rmse(&sep.global, &scene.lg, |_| true),
    )
}

/// N = 25 shifted 5×5 checkerboards, 1% noise, b = 0.02: `classify` at least halves max/min's
/// error and stays within 1% relative RMSE, with and without a noise model.
#[test]
fn classify_halves_max_min_error_on_noisy_frames() {
    let (scene, frames, cap, mut rng) = noisy_checker_case(7, 0.0);
    let role = FrameRole::HighFrequency { lit_fraction: 0.5 };
    let given = BlackLevel::Given(cap.b);
    let mm = run(
        &scene,
        &frames,
        role,
        &cap,
        settings(EstimatorKind::MaxMin, given),
        &mut rng,
    )
    .unwrap();
    let cl = run(
        &scene,
        &frames,
        role,
        &cap,
        settings(EstimatorKind::Classify, given),
        &mut rng,
    )
    .unwrap();
    let (mm_d, mm_g) = rmse_pair(&mm, &scene);
    let (cl_d, cl_g) = rmse_pair(&cl, &scene);
    assert!(
        cl_d <= 0.5 * mm_d && cl_g <= 0.5 * mm_g,
        "classify {cl_d} {cl_g} vs max-min {mm_d} {mm_g}"
    );
    assert!(cl_d <= 0.01 && cl_g <= 0.01, "classify {cl_d} {cl_g}");
    // Plain max/min really is biased here (direct up, global down), or the test proves nothing.
    assert!(mm_d > 0.02, "max-min direct error {mm_d}");
    let used = cl.stats.classify_used_fraction.unwrap();
    assert!(used > 0.9, "used {used}");
    tracing::info!(mm_d, mm_g, cl_d, cl_g, "relative RMSE, no blur");
    // An approximate noise model (σ² = 0.1·DN; the frames have σ = 1% of the level).
    let mut s = settings(EstimatorKind::Classify, given);
    s.noise = Some(NoiseModel {
        gain_dn_per_electron: 0.1,
        read_noise_dn: 0.0,
    });
    let nm = run(&scene, &frames, role, &cap, s, &mut rng).unwrap();
    let (nm_d, nm_g) = rmse_pair(&nm, &scene);
    assert!(
        nm_d <= 0.5 * mm_d && nm_g <= 0.5 * mm_g,
        "noise model {nm_d} {nm_g}"
    );
    assert!(nm_d <= 0.01 && nm_g <= 0.01, "noise model {nm_d} {nm_g}");
}

/// With blur (partially lit samples), noise-free: classify rejects the partials and stays exact.
#[test]
fn classify_is_exact_on_blurred_noise_free_frames() {
    let mut rng = SynthRng::new(11);
    let scene = Scene::random(40, 40, 1, (200.0, 1000.0), (200.0, 1000.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.05,
        noise_rel: 0.0,
        dark_dn: 0.0,
    };
    let frames = pattern_frames(&scene, &checkerboards(40, 40, 10.0, 5, 1.0), &cap, &mut rng);
    let role = FrameRole::HighFrequency { lit_fraction: 0.5 };
    let cl = run(
        &scene,
        &frames,
        role,
        &cap,
        settings(EstimatorKind::Classify, BlackLevel::Given(0.05)),
        &mut rng,
    )
    .unwrap();
    assert_close(&cl.direct, &scene.ld, 1e-5, "direct");
    assert_close(&cl.global, &scene.lg, 1e-5, "global");
    assert!(cl.stats.classify_used_fraction.unwrap() < 0.95);
}

/// Blur plus 1% noise: classify still beats max/min by 2× and stays within 1%.
#[test]
fn classify_beats_max_min_on_blurred_noisy_frames() {
    let (scene, frames, cap, mut rng) = noisy_checker_case(13, 1.0);
    let role = FrameRole::HighFrequency { lit_fraction: 0.5 };
    let given = BlackLevel::Given(cap.b);
    let mm = run(
        &scene,
        &frames,
        role,
        &cap,
        settings(EstimatorKind::MaxMin, given),
        &mut rng,
    )
    .unwrap();
    let cl = run(
        &scene,
        &frames,
        role,
        &cap,
        settings(EstimatorKind::Classify, given),
        &mut rng,
    )
    .unwrap();
    let (mm_d, mm_g) = rmse_pair(&mm, &scene);
    let (cl_d, cl_g) = rmse_pair(&cl, &scene);
    assert!(
        cl_d <= 0.5 * mm_d && cl_g <= 0.5 * mm_g,
        "classify {cl_d} {cl_g} vs max-min {mm_d} {mm_g}"
    );
    assert!(cl_d <= 0.01 && cl_g <= 0.01, "classify {cl_d} {cl_g}");
    tracing::info!(mm_d, mm_g, cl_d, cl_g, "relative RMSE, blur 1 px");
}

fn sinusoid_case(phases: usize, b: f64, dark_dn: f64, seed: u64) {
    let mut rng = SynthRng::new(seed);
    let scene = Scene::random(24, 6, 3, (50.0, 1500.0), (50.0, 1500.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b,
        noise_rel: 0.0,
        dark_dn,
    };
    // Phases pushed out of order, offset from 0, to show order does not matter.
    let thetas: Vec<f64> = (0..phases)
        .map(|k| 0.4 + TAU * ((k * 5) % phases) as f64 / phases as f64)
        .collect();
    let frames = sinusoid_frames(&scene, &thetas, 7.0, &cap, &mut rng);
    let mut sep = Separator::new(
        24,
        6,
        3,
        settings(EstimatorKind::Sinusoid, BlackLevel::FromWhiteBlack),
    )
    .unwrap();
    if dark_dn != 0.0 {
        sep.set_dark(&dark(&scene, &cap)).unwrap();
    }
    for (k, (f, &t)) in frames.iter().zip(&thetas).enumerate() {
        sep.push(
            f,
            FrameRole::Sinusoid {
                phase_rad: t,
                phases,
            },
            &format!("sin{k}"),
        )
        .unwrap();
        if k == 0 {
            // White and black may come at any point.
            sep.push(&white(&scene, &cap, &mut rng), FrameRole::White, "white")
                .unwrap();
            sep.push(&black(&scene, &cap, &mut rng), FrameRole::Black, "black")
                .unwrap();
        }
    }
    let out = sep.finish().unwrap();
    assert!(
        (out.black_level - b).abs() < 1e-5,
        "b {} vs {b}",
        out.black_level
    );
    assert!(matches!(
        out.black_level_source,
        BlackLevelSource::FromWhiteBlack { .. }
    ));
    assert_close(&out.direct, &scene.ld, 2e-5, "direct");
    assert_close(&out.global, &scene.lg, 2e-5, "global");
    assert!(out.stats.closure_p95_abs.unwrap() < 1e-5);
}

#[test]
fn sinusoid_is_exact_on_three_and_eight_phases() {
    sinusoid_case(3, 0.0, 0.0, 1);
    sinusoid_case(3, 0.08, 20.0, 2);
    sinusoid_case(8, 0.03, 0.0, 3);
    sinusoid_case(8, 0.15, 12.5, 4);
}

#[test]
fn sinusoid_rejects_bad_phase_sets() {
    let s = || settings(EstimatorKind::Sinusoid, BlackLevel::Given(0.0));
    let f = Image::filled(4, 2, 1, 10.0).unwrap();
    let mut sep = Separator::new(4, 2, 1, s()).unwrap();
    let e = sep
        .push(
            &f,
            FrameRole::Sinusoid {
                phase_rad: 0.0,
                phases: 2,
            },
            "p0",
        )
        .unwrap_err();
    assert!(matches!(e, SeparateError::BadPhases { .. }), "{e}");
    // Not equally spaced.
    let mut sep = Separator::new(4, 2, 1, s()).unwrap();
    for (k, t) in [0.0, 2.0, 4.0].iter().enumerate() {
        sep.push(
            &f,
            FrameRole::Sinusoid {
                phase_rad: *t,
                phases: 3,
            },
            &format!("p{k}"),
        )
        .unwrap();
    }
    let e = sep.finish().unwrap_err();
    assert!(e.to_string().contains("equally spaced"), "{e}");
    // Repeated phase (mod 2π), and too few phases.
    let mut sep = Separator::new(4, 2, 1, s()).unwrap();
    sep.push(
        &f,
        FrameRole::Sinusoid {
            phase_rad: 0.5,
            phases: 3,
        },
        "a",
    )
    .unwrap();
    let e = sep
        .push(
            &f,
            FrameRole::Sinusoid {
                phase_rad: 0.5 + TAU,
                phases: 3,
            },
            "b",
        )
        .unwrap_err();
    assert!(e.to_string().contains("`b` repeats"), "{e}");
    let e = sep.finish().unwrap_err();
    assert!(e.to_string().contains("1 of 3"), "{e}");
}

/// A scene whose left `dark_cols` columns are black (background).
fn scene_with_background(dark_cols: usize, rng: &mut SynthRng) -> Scene {
    let mut scene = Scene::random(30, 8, 3, (200.0, 800.0), (200.0, 800.0), rng);
    for i in 0..scene.ld.len() {
        if (i / 3) % 30 < dark_cols {
            scene.ld[i] = 0.0;
            scene.lg[i] = 0.0;
        }
    }
    scene
}

#[test]
fn background_pixels_are_skipped_after_white_and_zero_in_outputs() {
    let mut rng = SynthRng::new(5);
    let scene = scene_with_background(6, &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.1,
        noise_rel: 0.0,
        dark_dn: 0.0,
    };
    let mut frames = pattern_frames(&scene, &stripes(30, 8, 10, 5), &cap, &mut rng);
    // NaN in a background pixel: never read, so no error.
    frames[3].set(2, 4, 1, f32::NAN);
    let mut sep = Separator::new(
        30,
        8,
        3,
        settings(EstimatorKind::MaxMin, BlackLevel::FromWhiteBlack),
    )
    .unwrap();
    sep.push(&white(&scene, &cap, &mut rng), FrameRole::White, "white")
        .unwrap();
    sep.push(&black(&scene, &cap, &mut rng), FrameRole::Black, "black")
        .unwrap();
    assert_eq!(sep.active_pixels(), 24 * 8);
    for (k, f) in frames.iter().enumerate() {
        sep.push(
            f,
            FrameRole::HighFrequency { lit_fraction: 0.5 },
            &format!("f{k}"),
        )
        .unwrap();
    }
    let out = sep.finish().unwrap();
    assert_eq!(out.stats.background_pixels, 6 * 8);
    assert_eq!(out.stats.foreground_pixels, 24 * 8);
    assert!(out.stats.background_masked);
    for y in 0..8 {
        for x in 0..30 {
            let bg = x < 6;
            assert_eq!(out.qa.background.data()[y * 30 + x], bg);
            for c in 0..3 {
                let d = out.direct.get(x, y, c).unwrap();
                if bg {
                    assert_eq!(d, 0.0);
                    assert_eq!(out.global.get(x, y, c).unwrap(), 0.0);
                    assert_eq!(out.qa.closure.as_ref().unwrap().get(x, y, c).unwrap(), 0.0);
                } else {
                    let want = scene.ld[(y * 30 + x) * 3 + c];
                    assert!(
                        (f64::from(d) - want).abs() < 1e-3 * want,
                        "({x},{y},{c}) {d} vs {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn non_finite_foreground_sample_names_the_frame_and_poisons() {
    let mut rng = SynthRng::new(9);
    let scene = scene_with_background(4, &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.0,
        noise_rel: 0.0,
        dark_dn: 0.0,
    };
    let mut frames = pattern_frames(&scene, &stripes(30, 8, 10, 5), &cap, &mut rng);
    frames[1].set(12, 3, 2, f32::INFINITY);
    let mut sep = Separator::new(
        30,
        8,
        3,
        settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0)),
    )
    .unwrap();
    sep.push(&white(&scene, &cap, &mut rng), FrameRole::White, "white")
        .unwrap();
    let role = FrameRole::HighFrequency { lit_fraction: 0.5 };
    sep.push(&frames[0], role, "f0.exr").unwrap();
    let e = sep.push(&frames[1], role, "f1.exr").unwrap_err();
    assert_eq!(
        e,
        SeparateError::NonFiniteSample {
            label: "f1.exr".into(),
            value: f32::INFINITY,
            x: 12,
            y: 3,
            c: 2
        }
    );
    let e = sep.push(&frames[2], role, "f2.exr").unwrap_err();
    assert!(
        matches!(e, SeparateError::Poisoned { ref label } if label == "f1.exr"),
        "{e}"
    );
    // A NaN in the white frame is caught too (no mask exists yet).
    let mut w = white(&scene, &cap, &mut rng);
    w.set(0, 0, 0, f32::NAN);
    let mut sep = Separator::new(30, 8, 3, SeparationSettings::default()).unwrap();
    let e = sep.push(&w, FrameRole::White, "w.exr").unwrap_err();
    assert!(
        e.to_string().contains("w.exr") && e.to_string().contains("(0, 0)"),
        "{e}"
    );
}

#[test]
fn saturation_is_masked_from_any_frame_before_dark_subtraction() {
    let mut rng = SynthRng::new(21);
    let scene = Scene::random(16, 4, 3, (200.0, 800.0), (200.0, 800.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.0,
        noise_rel: 0.0,
        dark_dn: 100.0,
    };
    let mut frames = pattern_frames(&scene, &stripes(16, 4, 8, 4), &cap, &mut rng);
    frames[2].set(5, 1, 0, 4000.0); // high-frequency frame, red channel
    let mut w = white(&scene, &cap, &mut rng);
    w.set(9, 3, 2, 4000.0); // white frame, blue channel
                            // 3990 DN raw is saturated even though it is 3890 after dark subtraction.
    frames[0].set(1, 0, 1, 3990.0);
    for est in [EstimatorKind::MaxMin, EstimatorKind::Classify] {
        let mut s = settings(est, BlackLevel::Given(0.0));
        s.saturation_dn = Some(3990.0);
        let mut sep = Separator::new(16, 4, 3, s).unwrap();
        sep.set_dark(&dark(&scene, &cap)).unwrap();
        sep.push(&w, FrameRole::White, "white").unwrap();
        for (k, f) in frames.iter().enumerate() {
            sep.push(
                f,
                FrameRole::HighFrequency { lit_fraction: 0.5 },
                &format!("f{k}"),
            )
            .unwrap();
        }
        let out = sep.finish().unwrap();
        let sat: Vec<usize> = (0..64).filter(|&p| out.qa.saturation.data()[p]).collect();
        assert_eq!(sat, vec![1, 16 + 5, 3 * 16 + 9], "{est}");
        assert_eq!(out.stats.saturated_pixels, 3);
        assert_eq!(out.direct.get(5, 1, 1), Some(0.0));
        let want = scene.ld[(16 + 6) * 3];
        assert!((f64::from(out.direct.get(6, 1, 0).unwrap()) - want).abs() < 1e-3 * want);
    }
}

#[test]
fn closure_map_exposes_a_wrong_black_level() {
    let mut rng = SynthRng::new(3);
    let scene = Scene::random(20, 4, 1, (200.0, 800.0), (200.0, 800.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.1,
        noise_rel: 0.0,
        dark_dn: 0.0,
    };
    let frames = pattern_frames(&scene, &stripes(20, 4, 10, 5), &cap, &mut rng);
    let role = FrameRole::HighFrequency { lit_fraction: 0.5 };
    let out = run(
        &scene,
        &frames,
        role,
        &cap,
        settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0)),
        &mut rng,
    )
    .unwrap();
    // (L+ + L−)/W = 1.1 while the assumed (1 + b) is 1: closure ≈ +0.1 everywhere.
    let med = out.stats.closure_median_abs.unwrap();
    assert!((med - 0.1).abs() < 1e-4, "median {med}");
    assert_eq!(out.stats.closure_samples, 80);
}

#[test]
fn without_white_nothing_is_masked_and_stats_say_so() {
    let mut rng = SynthRng::new(4);
    let scene = Scene::random(12, 3, 1, (200.0, 800.0), (200.0, 800.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.0,
        noise_rel: 0.0,
        dark_dn: 0.0,
    };
    let frames = pattern_frames(&scene, &stripes(12, 3, 6, 3), &cap, &mut rng);
    let mut sep = Separator::new(
        12,
        3,
        1,
        settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0)),
    )
    .unwrap();
    for (k, f) in frames.iter().enumerate() {
        sep.push(
            f,
            FrameRole::HighFrequency { lit_fraction: 0.5 },
            &format!("f{k}"),
        )
        .unwrap();
    }
    let out = sep.finish().unwrap();
    assert!(!out.stats.background_masked);
    assert!(out.qa.closure.is_none());
    assert_eq!(out.stats.closure_median_abs, None);
    assert!(out
        .stats
        .notes
        .iter()
        .any(|n| n.contains("background not masked")));
    assert_eq!(out.qa.background.count(), 0);
    let json = serde_json::to_string(&out.stats).unwrap();
    let back: SeparationStats = serde_json::from_str(&json).unwrap();
    assert_eq!(back, out.stats);
}

#[test]
fn bad_inputs_give_clear_errors() {
    let s = || settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0));
    let hf = FrameRole::HighFrequency { lit_fraction: 0.5 };
    let f = Image::filled(4, 3, 3, 1.0).unwrap();

    let mut sep = Separator::new(4, 3, 3, s()).unwrap();
    let e = sep
        .push(&Image::filled(4, 3, 1, 1.0).unwrap(), hf, "mono.png")
        .unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("mono.png") && msg.contains("4x3x1") && msg.contains("4x3x3"),
        "{msg}"
    );

    let sep = Separator::new(4, 3, 3, s()).unwrap();
    assert_eq!(
        sep.finish().unwrap_err(),
        SeparateError::NoHighFrequencyFrames {
            estimator: EstimatorKind::MaxMin
        }
    );

    let mut sep = Separator::new(4, 3, 3, s()).unwrap();
    sep.push(&f, hf, "a").unwrap();
    let e = sep
        .push(&f, FrameRole::HighFrequency { lit_fraction: 0.25 }, "b")
        .unwrap_err();
    assert!(
        matches!(&e, SeparateError::MixedLitFraction { label, first_label, .. } if label == "b" && first_label == "a"),
        "{e}"
    );
    let e = sep
        .push(
            &f,
            FrameRole::Sinusoid {
                phase_rad: 0.0,
                phases: 3,
            },
            "s",
        )
        .unwrap_err();
    assert!(matches!(e, SeparateError::RoleMismatch { .. }), "{e}");
    let e = sep.set_dark(&f).unwrap_err();
    assert!(
        matches!(e, SeparateError::DarkAfterFrames { frames: 1, .. }),
        "{e}"
    );
    let e = sep
        .push(&f, FrameRole::HighFrequency { lit_fraction: 1.0 }, "c")
        .unwrap_err();
    assert!(matches!(e, SeparateError::InvalidLitFraction { .. }), "{e}");
    // The failed pushes left the separator usable: it only lacks frames.
    assert!(
        matches!(
            sep.finish().unwrap_err(),
            SeparateError::TooFewFrames {
                got: 1,
                need: 2,
                ..
            }
        ),
        "one frame cannot be separated"
    );

    let mut sep = Separator::new(
        4,
        3,
        3,
        settings(EstimatorKind::MaxMin, BlackLevel::FromWhiteBlack),
    )
    .unwrap();
    sep.push(&f, FrameRole::White, "w").unwrap();
    sep.push(&f, hf, "a").unwrap();
    assert_eq!(
        sep.finish().unwrap_err(),
        SeparateError::MissingWhiteBlack { missing: "black" }
    );

    let mut sep = Separator::new(4, 3, 3, s()).unwrap();
    sep.push(&f, FrameRole::White, "w1").unwrap();
    let e = sep.push(&f, FrameRole::White, "w2").unwrap_err();
    assert!(
        e.to_string().contains("w2") && e.to_string().contains("w1"),
        "{e}"
    );

    assert!(matches!(
        Separator::new(0, 3, 3, s()),
        Err(SeparateError::EmptyShape { .. })
    ));
    let bad = SeparationSettings {
        background_threshold: 2.0,
        ..Default::default()
    };
    assert!(matches!(
        Separator::new(4, 3, 3, bad),
        Err(SeparateError::InvalidSetting { .. })
    ));
    let e = "median".parse::<EstimatorKind>().unwrap_err().to_string();
    assert!(e.contains("max-min, classify, sinusoid"), "{e}");
}

#[test]
fn black_level_estimate_rejects_swapped_frames() {
    let mut rng = SynthRng::new(8);
    let scene = Scene::random(10, 3, 1, (200.0, 800.0), (200.0, 800.0), &mut rng);
    let cap = Capture {
        alpha: 0.5,
        b: 0.05,
        noise_rel: 0.0,
        dark_dn: 0.0,
    };
    let frames = pattern_frames(&scene, &stripes(10, 3, 10, 5), &cap, &mut rng);
    let mut sep = Separator::new(
        10,
        3,
        1,
        settings(EstimatorKind::MaxMin, BlackLevel::FromWhiteBlack),
    )
    .unwrap();
    // White and black swapped: b would be 20.
    sep.push(
        &black(&scene, &cap, &mut rng),
        FrameRole::White,
        "black-as-white",
    )
    .unwrap();
    sep.push(
        &white(&scene, &cap, &mut rng),
        FrameRole::Black,
        "white-as-black",
    )
    .unwrap();
    for (k, f) in frames.iter().enumerate() {
        sep.push(
            f,
            FrameRole::HighFrequency { lit_fraction: 0.5 },
            &format!("f{k}"),
        )
        .unwrap();
    }
    let e = sep.finish().unwrap_err();
    assert!(
        matches!(e, SeparateError::BlackLevelOutOfRange { .. }),
        "{e}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// The max-min solve dispatched at run time (AVX2 where available) gives the same bits as
    /// the build for the baseline target, with and without a dark frame, and fails at the same
    /// sample on a non-finite result.
    #[test]
    fn max_min_solve_is_bit_identical_across_builds(
        len in 1usize..300,
        alpha in 0.2f64..0.8,
        b in 0.0f64..0.3,
        seed in any::<u64>(),
        with_dark in any::<bool>(),
        bad in prop::option::of(any::<prop::sample::Index>()),
    ) {
        let mut s = seed | 1;
        let mut next = || {
            s ^= s << 13; s ^= s >> 7; s ^= s << 17;
            (s >> 40) as f32 / 7.0 - 100.0
        };
        let mut lp: Vec<f32> = (0..len).map(|_| next()).collect();
        let lm: Vec<f32> = (0..len).map(|_| next()).collect();
        let dark: Vec<f32> = (0..len).map(|_| next() * 0.01).collect();
        if let Some(at) = bad {
            lp[at.index(len)] = f32::MAX;
        }
        let dk = with_dark.then_some(dark.as_slice());
        let solver = TwoByTwo::new(alpha, b);
        let (mut p1, mut m1, mut d1, mut g1) = (lp.clone(), lm.clone(), vec![0.0; len], vec![0.0; len]);
        let (mut p2, mut m2, mut d2, mut g2) = (lp, lm, vec![0.0; len], vec![0.0; len]);
        let r1 = solve_max_min_run(&solver, &mut p1, &mut m1, &mut d1, &mut g1, dk);
        let r2 = solve_max_min_run_portable(&solver, &mut p2, &mut m2, &mut d2, &mut g2, dk);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        prop_assert_eq!(r1.map_err(|(j, w, _)| (j, w)), r2.map_err(|(j, w, _)| (j, w)));
        if r1.is_ok() {
            prop_assert_eq!(bits(&d1), bits(&d2));
            prop_assert_eq!(bits(&g1), bits(&g2));
            prop_assert_eq!(bits(&p1), bits(&p2));
            prop_assert_eq!(bits(&m1), bits(&m2));
        }
    }
}

/// Regression: three copies of one frame "separated" with exit 0 (direct = 0 everywhere, the
/// global = the frame); a pattern that never reached the camera is an error now.
#[test]
fn copies_of_one_frame_are_refused_as_unmodulated() {
    let f = Image::from_vec(4, 3, 1, (0..12).map(|i| 10.0 + i as f32).collect()).unwrap();
    let mut sep = Separator::new(
        4,
        3,
        1,
        settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0)),
    )
    .unwrap();
    for k in 0..3 {
        sep.push(
            &f,
            FrameRole::HighFrequency { lit_fraction: 0.5 },
            &format!("f{k}"),
        )
        .unwrap();
    }
    let e = sep.finish().unwrap_err();
    assert_eq!(e, SeparateError::NoModulation { frames: 3 }, "{e}");
}

/// Regression: a 3e38 sample put `inf` into qa.exr; a sample beyond ±1e12 is refused, with
/// its pixel, and negative samples are noted in the stats.
#[test]
fn absurd_samples_are_refused_and_negative_ones_noted() {
    let lit = |v: f32| Image::from_vec(2, 2, 1, vec![v; 4]).unwrap();
    let mut bad = lit(5.0);
    bad.data_mut()[3] = 3e38;
    let mut sep = Separator::new(
        2,
        2,
        1,
        settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0)),
    )
    .unwrap();
    let hf = FrameRole::HighFrequency { lit_fraction: 0.5 };
    sep.push(&lit(1.0), hf, "a").unwrap();
    let e = match sep.push(&bad, hf, "b") {
        Err(e) => e,
        Ok(()) => sep.finish().unwrap_err(),
    };
    assert!(
        matches!(
            e,
            SeparateError::AbsurdSample { x: 1, y: 1, .. } | SeparateError::NonFiniteSample { .. }
        ),
        "{e}"
    );

    let mut sep = Separator::new(
        2,
        2,
        1,
        settings(EstimatorKind::MaxMin, BlackLevel::Given(0.0)),
    )
    .unwrap();
    sep.push(&lit(-2.0), hf, "a").unwrap();
    sep.push(&lit(4.0), hf, "b").unwrap();
    let out = sep.finish().unwrap();
    assert!(
        out.stats.notes.iter().any(|n| n.contains("below 0")),
        "{:?}",
        out.stats.notes
    );
}

/// The rows' checks of the final max/min state run in parallel; the absurd sample reported is
/// the first in raster order whichever rows finish first, and the counts add up.
#[test]
fn the_state_check_reports_the_first_absurd_sample_in_raster_order() {
    let row = |y: usize, absurd: Option<(usize, f32)>, negative: usize| StateStats {
        modulated: y == 2,
        negative,
        lowest: -(negative as f32),
        absurd: absurd.map(|(k, v)| (y, k, v)),
    };
    let rows = [
        row(0, None, 1),
        row(1, Some((7, 2e12)), 0),
        row(2, Some((3, 5e12)), 2),
        row(3, Some((0, 9e12)), 0),
    ];
    for order in [[0, 1, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]] {
        let s = order
            .iter()
            .map(|&i| rows[i])
            .fold(StateStats::default(), StateStats::merge);
        assert_eq!(s.absurd, Some((1, 7, 2e12)), "{order:?}");
        assert!(s.modulated);
        assert_eq!(s.negative, 3);
        assert_eq!(s.lowest, -2.0);
    }
}
