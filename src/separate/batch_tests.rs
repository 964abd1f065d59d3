//! Batched pushes (`push_batch`, `push_owned`) against single pushes, and a reused separator
//! (`finish_and_reset`, `recycle`) against fresh ones: bit-identical results and the same
//! errors.

use proptest::prelude::*;

use super::testgen::*;
use super::*;

const HF: FrameRole = FrameRole::HighFrequency { lit_fraction: 0.5 };

/// One frame of a run: the image, its role and its label.
type Frame = (Image, FrameRole, String);

/// How a run is fed to the separator.
#[derive(Debug, Clone, Copy)]
enum Feed {
    Single,
    Batch(usize),
    Owned(usize),
}

/// Dark (when given) first, then `frames` in order, fed as `feed` says; then finish.
fn feed(
    shape: (usize, usize, usize),
    s: &SeparationSettings,
    dark: Option<&Image>,
    frames: &[Frame],
    feed: Feed,
) -> Result<Separation, SeparateError> {
    let mut sep = Separator::new(shape.0, shape.1, shape.2, s.clone())?;
    if let Some(d) = dark {
        sep.set_dark(d)?;
    }
    match feed {
        Feed::Single => {
            for (f, r, l) in frames {
                sep.push(f, *r, l)?;
            }
        }
        Feed::Batch(k) => {
            for chunk in frames.chunks(k) {
                let batch: Vec<(&Image, FrameRole, &str)> =
                    chunk.iter().map(|(f, r, l)| (f, *r, l.as_str())).collect();
                sep.push_batch(&batch)?;
            }
        }
        Feed::Owned(k) => {
            sep.set_batch_frames(k)?;
            for (f, r, l) in frames {
                sep.push_owned(f.clone(), *r, l)?;
                // Memory stays bounded by the batch size, whatever the number of frames.
                assert!(sep.pending_frames() < k, "{} pending", sep.pending_frames());
            }
        }
    }
    sep.finish()
}

fn bits(img: &Image) -> Vec<u32> {
    img.data().iter().map(|v| v.to_bits()).collect()
}

/// Equal down to the bit pattern of every output sample (signed zeros included).
fn assert_identical(a: &Separation, b: &Separation, what: &str) {
    assert_eq!(bits(&a.direct), bits(&b.direct), "{what}: direct");
    assert_eq!(bits(&a.global), bits(&b.global), "{what}: global");
    assert_eq!(bits(&a.qa.l_plus), bits(&b.qa.l_plus), "{what}: L+");
    assert_eq!(bits(&a.qa.l_minus), bits(&b.qa.l_minus), "{what}: L-");
    assert_eq!(
        a.qa.closure.as_ref().map(bits),
        b.qa.closure.as_ref().map(bits),
        "{what}: closure"
    );
    assert_eq!(a.qa.saturation, b.qa.saturation, "{what}: saturation");
    assert_eq!(a.qa.background, b.qa.background, "{what}: background");
    assert_eq!(a.stats, b.stats, "{what}: stats");
    assert_eq!(
        a.black_level.to_bits(),
        b.black_level.to_bits(),
        "{what}: b"
    );
}

/// A scene with `dark_cols` background columns, its white/black (optional) and pattern frames.
fn case(
    width: usize,
    height: usize,
    channels: usize,
    dark_cols: usize,
    with_white: bool,
    n_frames: usize,
    seed: u64,
) -> (Vec<Frame>, Capture) {
    let mut rng = SynthRng::new(seed);
    let mut scene = Scene::random(
        width,
        height,
        channels,
        (100.0, 900.0),
        (100.0, 900.0),
        &mut rng,
    );
    for i in 0..scene.ld.len() {
        if (i / channels) % width < dark_cols {
            scene.ld[i] = 0.0;
            scene.lg[i] = 0.0;
        }
    }
    let cap = Capture {
        alpha: 0.5,
        b: 0.05,
        noise_rel: 0.02,
        dark_dn: 3.0,
    };
    let cov = checkerboards(width, height, 3.0, 4, 0.3);
    let mut frames = Vec::new();
    if with_white {
        frames.push((
            white(&scene, &cap, &mut rng),
            FrameRole::White,
            "white".into(),
        ));
        frames.push((
            black(&scene, &cap, &mut rng),
            FrameRole::Black,
            "black".into(),
        ));
    }
    for (k, f) in pattern_frames(&scene, &cov, &cap, &mut rng)
        .into_iter()
        .take(n_frames)
        .enumerate()
    {
        frames.push((f, HF, format!("hf_{k:02}.exr")));
    }
    (frames, cap)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Batched and buffered pushes give bit-identical separations to single pushes, with and
    /// without white/black frames (background spans), a dark frame and saturation masking.
    #[test]
    fn batched_pushes_are_bit_identical_to_single_pushes(
        seed in any::<u64>(),
        width in 8usize..40,
        height in 1usize..6,
        channels in prop_oneof![Just(1usize), Just(3usize)],
        dark_cols in 0usize..5,
        with_white in any::<bool>(),
        with_dark in any::<bool>(),
        n_frames in 1usize..16,
        k in 1usize..9,
        classify_est in any::<bool>(),
        saturate in any::<bool>(),
    ) {
        let (frames, cap) = case(width, height, channels, dark_cols, with_white, n_frames, seed);
        let shape = (width, height, channels);
        let s = SeparationSettings {
            estimator: if classify_est { EstimatorKind::Classify } else { EstimatorKind::MaxMin },
            black_level: if with_white { BlackLevel::FromWhiteBlack } else { BlackLevel::Given(0.05) },
            saturation_dn: saturate.then_some(1000.0),
            ..SeparationSettings::default()
        };
        let d = Image::filled(width, height, channels, cap.dark_dn as f32).unwrap();
        let dark = with_dark.then_some(&d);
        let single = feed(shape, &s, dark, &frames, Feed::Single);
        for how in [Feed::Batch(k), Feed::Owned(k), Feed::Batch(frames.len())] {
            let other = feed(shape, &s, dark, &frames, how);
            match (&single, &other) {
                (Ok(a), Ok(b)) => assert_identical(a, b, &format!("{how:?}")),
                (a, b) => prop_assert_eq!(a.as_ref().err(), b.as_ref().err(), "{:?}", how),
            }
        }
    }
}

/// Rows longer than a tile and more rows than one parallel task: the tiled, parallel batch
/// fold still matches single pushes bit for bit, including signed zeros.
#[test]
fn large_batches_match_single_pushes_across_tiles_and_tasks() {
    let (w, h, c) = (1400, 64, 3);
    let (mut frames, _) = case(w, h, c, 7, true, 5, 11);
    // +0 and −0 tie under max/min: the first one folded wins, so the order must be kept.
    for (k, (f, _, _)) in frames.iter_mut().skip(2).enumerate() {
        let z = if k % 2 == 0 { 0.0 } else { -0.0 };
        for x in 100..110 {
            f.set(x, 40, 1, z);
        }
    }
    let s = SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.05),
        background_threshold: 0.0,
        ..SeparationSettings::default()
    };
    let single = feed((w, h, c), &s, None, &frames, Feed::Single).unwrap();
    for how in [Feed::Batch(7), Feed::Batch(3), Feed::Owned(4)] {
        let other = feed((w, h, c), &s, None, &frames, how).unwrap();
        assert_identical(&single, &other, &format!("{how:?}"));
    }
    // The test can fail: a frame order that breaks the zero ties changes L+'s bits.
    let mut swapped = frames.clone();
    swapped.swap(2, 3);
    let other = feed((w, h, c), &s, None, &swapped, Feed::Batch(7)).unwrap();
    assert_ne!(bits(&single.qa.l_plus), bits(&other.qa.l_plus));
}

/// Runs `frames` through single pushes and through one `push_batch`, expecting the same error
/// at the same frame, the same count of folded frames, and (when the error is not a NaN) the
/// same separation from the frames folded before it.
fn same_error_as_single_pushes(s: &SeparationSettings, frames: &[Frame]) -> SeparateError {
    let (w, h, c) = frames[0].0.shape();
    let mut single = Separator::new(w, h, c, s.clone()).unwrap();
    let e_single = frames
        .iter()
        .find_map(|(f, r, l)| single.push(f, *r, l).err())
        .unwrap();
    let mut batched = Separator::new(w, h, c, s.clone()).unwrap();
    let batch: Vec<(&Image, FrameRole, &str)> =
        frames.iter().map(|(f, r, l)| (f, *r, l.as_str())).collect();
    let e_batch = batched.push_batch(&batch).unwrap_err();
    // Debug text, not `==`: a NaN value in the error is never equal to itself.
    assert_eq!(format!("{e_single:?}"), format!("{e_batch:?}"));
    assert_eq!(single.frames_pushed(), batched.frames_pushed());
    match (single.finish(), batched.finish()) {
        (Ok(a), Ok(b)) => assert_identical(&a, &b, "after error"),
        (a, b) => assert_eq!(format!("{:?}", a.err()), format!("{:?}", b.err())),
    }
    e_batch
}

#[test]
fn batch_errors_name_the_same_frame_as_single_pushes() {
    let s = SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.0),
        ..SeparationSettings::default()
    };
    let (frames, _) = case(30, 8, 3, 4, true, 6, 3);

    // Shape.
    let mut f = frames.clone();
    f[4].0 = Image::zeros(30, 7, 3).unwrap();
    let e = same_error_as_single_pushes(&s, &f);
    assert!(
        matches!(e, SeparateError::ShapeMismatch { ref label, .. } if label == "hf_02.exr"),
        "{e}"
    );

    // α out of range, and α differing from the run's (first set by an earlier frame).
    let mut f = frames.clone();
    f[5].1 = FrameRole::HighFrequency { lit_fraction: 1.0 };
    let e = same_error_as_single_pushes(&s, &f);
    assert!(
        matches!(e, SeparateError::InvalidLitFraction { ref label, .. } if label == "hf_03.exr"),
        "{e}"
    );
    let mut f = frames.clone();
    f[6].1 = FrameRole::HighFrequency { lit_fraction: 0.4 };
    let e = same_error_as_single_pushes(&s, &f);
    assert!(
        matches!(e, SeparateError::MixedLitFraction { ref label, ref first_label, .. }
            if label == "hf_04.exr" && first_label == "hf_00.exr"),
        "{e}"
    );

    // Role: a sinusoid frame in a max-min batch; a second white frame.
    let mut f = frames.clone();
    f[3].1 = FrameRole::Sinusoid {
        phase_rad: 0.0,
        phases: 3,
    };
    let e = same_error_as_single_pushes(&s, &f);
    assert!(
        matches!(e, SeparateError::RoleMismatch { ref label, .. } if label == "hf_01.exr"),
        "{e}"
    );
    let mut f = frames.clone();
    f[4].1 = FrameRole::White;
    let e = same_error_as_single_pushes(&s, &f);
    assert!(
        matches!(e, SeparateError::DuplicateFrame { ref label, .. } if label == "hf_02.exr"),
        "{e}"
    );

    // NaN/∞ in two frames: the first one (in order) is named, at its first bad sample, and the
    // separator is poisoned. A NaN in a background pixel (x < 4) is never read.
    let mut f = frames.clone();
    f[3].0.set(1, 2, 0, f32::NAN);
    f[5].0.set(20, 6, 2, f32::NEG_INFINITY);
    f[5].0.set(9, 7, 1, f32::NAN);
    f[4].0.set(25, 1, 1, f32::INFINITY);
    let e = same_error_as_single_pushes(&s, &f);
    assert_eq!(
        e,
        SeparateError::NonFiniteSample {
            label: "hf_02.exr".into(),
            value: f32::INFINITY,
            x: 25,
            y: 1,
            c: 1
        }
    );
    // Without the white frame there is no background: the first NaN is in hf_01.
    let e = same_error_as_single_pushes(&s, &f[2..]);
    assert!(
        matches!(e, SeparateError::NonFiniteSample { ref label, x: 1, y: 2, .. } if label == "hf_01.exr"),
        "{e}"
    );
}

#[test]
fn push_owned_checks_at_once_and_reports_non_finite_samples_when_folding() {
    let s = SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.0),
        ..SeparationSettings::default()
    };
    let (mut frames, _) = case(30, 8, 3, 0, false, 5, 8);
    frames[2].0.set(3, 3, 1, f32::NAN);
    let mut sep = Separator::new(30, 8, 3, s.clone()).unwrap();
    sep.set_batch_frames(4).unwrap();
    // Shape and α errors come from the call itself and leave the buffer as it was.
    let e = sep
        .push_owned(Image::zeros(8, 8, 3).unwrap(), HF, "small")
        .unwrap_err();
    assert!(matches!(e, SeparateError::ShapeMismatch { .. }), "{e}");
    sep.push_owned(frames[0].0.clone(), HF, "a").unwrap();
    let e = sep
        .push_owned(
            frames[1].0.clone(),
            FrameRole::HighFrequency { lit_fraction: 0.3 },
            "b",
        )
        .unwrap_err();
    assert!(
        matches!(e, SeparateError::MixedLitFraction { ref first_label, .. } if first_label == "a"),
        "{e}"
    );
    assert_eq!((sep.pending_frames(), sep.frames_pushed()), (1, 0));
    sep.push_owned(frames[1].0.clone(), HF, "b").unwrap();
    sep.push_owned(frames[2].0.clone(), HF, "c").unwrap();
    assert_eq!(sep.pending_frames(), 3);
    // The fourth frame fills the batch; folding it finds the NaN in "c".
    let e = sep.push_owned(frames[3].0.clone(), HF, "d").unwrap_err();
    assert!(
        matches!(e, SeparateError::NonFiniteSample { ref label, x: 3, y: 3, c: 1, .. } if label == "c"),
        "{e}"
    );
    assert_eq!(sep.frames_pushed(), 2);
    assert!(matches!(
        sep.finish().unwrap_err(),
        SeparateError::Poisoned { ref label } if label == "c"
    ));

    // A partial batch is folded by finish (and by a dark frame, which then comes too late).
    let mut sep = Separator::new(30, 8, 3, s.clone()).unwrap();
    sep.push_owned(frames[2].0.clone(), HF, "c").unwrap();
    let e = sep.finish().unwrap_err();
    assert!(matches!(e, SeparateError::NonFiniteSample { ref label, .. } if label == "c"));
    let mut sep = Separator::new(30, 8, 3, s.clone()).unwrap();
    sep.push_owned(frames[0].0.clone(), HF, "a").unwrap();
    let e = sep.set_dark(&Image::zeros(30, 8, 3).unwrap()).unwrap_err();
    assert!(
        matches!(e, SeparateError::DarkAfterFrames { frames: 1, .. }),
        "{e}"
    );

    // Role errors: a high-frequency frame for the sinusoid estimator.
    let sin = SeparationSettings {
        estimator: EstimatorKind::Sinusoid,
        ..s.clone()
    };
    let mut sep = Separator::new(30, 8, 3, sin).unwrap();
    let e = sep.push_owned(frames[0].0.clone(), HF, "a").unwrap_err();
    assert!(matches!(e, SeparateError::RoleMismatch { .. }), "{e}");

    let mut sep = Separator::new(30, 8, 3, s).unwrap();
    for bad in [0, MAX_BATCH_FRAMES + 1] {
        let e = sep.set_batch_frames(bad).unwrap_err();
        assert!(e.to_string().contains("batch_frames"), "{e}");
    }
}

/// One session on a long-lived separator: dark (when given), `frames` through `push_owned` in
/// batches of `k`, then `finish_and_reset`. An error before the finish resets it too, as the
/// daemon does when it abandons a session.
fn session(
    sep: &mut Separator,
    dark: Option<&Image>,
    frames: &[Frame],
    k: usize,
) -> Result<Separation, SeparateError> {
    let pushed = (|| {
        if let Some(d) = dark {
            sep.set_dark(d)?;
        }
        sep.set_batch_frames(k)?;
        for (f, r, l) in frames {
            sep.push_owned(f.clone(), *r, l)?;
        }
        Ok(())
    })();
    match pushed {
        Ok(()) => sep.finish_and_reset(),
        Err(e) => {
            sep.reset();
            Err(e)
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// Sessions of different kinds (with and without white/black, background, dark frame) one
    /// after another on one separator, each output handed back with `recycle`, give exactly
    /// what a fresh separator gives: stale samples in the reused buffers never leak out.
    #[test]
    fn reused_separator_matches_fresh_ones(
        seed in any::<u64>(),
        width in 8usize..40,
        height in 1usize..6,
        channels in prop_oneof![Just(1usize), Just(3usize)],
        runs in prop::collection::vec(
            (0usize..5, any::<bool>(), any::<bool>(), 1usize..12, 1usize..8),
            1..5,
        ),
        classify_est in any::<bool>(),
        saturate in any::<bool>(),
    ) {
        let shape = (width, height, channels);
        let s = SeparationSettings {
            estimator: if classify_est { EstimatorKind::Classify } else { EstimatorKind::MaxMin },
            black_level: BlackLevel::Given(0.05),
            saturation_dn: saturate.then_some(1000.0),
            ..SeparationSettings::default()
        };
        let mut reused = Separator::new(width, height, channels, s.clone()).unwrap();
        for (r, &(dark_cols, with_white, with_dark, n_frames, k)) in runs.iter().enumerate() {
            let (frames, cap) =
                case(width, height, channels, dark_cols, with_white, n_frames, seed ^ r as u64);
            let d = Image::filled(width, height, channels, cap.dark_dn as f32).unwrap();
            let dark = with_dark.then_some(&d);
            let fresh = feed(shape, &s, dark, &frames, Feed::Owned(k));
            let again = session(&mut reused, dark, &frames, k);
            match (&fresh, &again) {
                (Ok(a), Ok(b)) => assert_identical(a, b, &format!("run {r}")),
                (a, b) => prop_assert_eq!(a.as_ref().err(), b.as_ref().err(), "run {}", r),
            }
            if let Ok(out) = again {
                reused.recycle(out);
            }
            prop_assert!(reused.pooled_buffers() <= MAX_POOLED_BUFFERS);
            prop_assert_eq!(reused.frames_pushed(), 0);
        }
    }
}

/// A run with background after one without: the recycled maps held solved values on what is
/// now background, and must come out 0 there. The pool fills to its bound, errors reset the
/// separator, and buffers of another shape are not kept.
#[test]
fn reuse_zeroes_stale_samples_and_survives_errors() {
    let (w, h, c) = (1400, 64, 3);
    let s = SeparationSettings {
        estimator: EstimatorKind::MaxMin,
        black_level: BlackLevel::Given(0.05),
        // Checked, but above every sample: every pixel of the first run is solved.
        saturation_dn: Some(5000.0),
        ..SeparationSettings::default()
    };
    let (plain, _) = case(w, h, c, 0, false, 5, 1);
    let (masked, cap) = case(w, h, c, 9, true, 5, 2);
    let d = Image::filled(w, h, c, cap.dark_dn as f32).unwrap();
    let mut sep = Separator::new(w, h, c, s.clone()).unwrap();

    let first = session(&mut sep, None, &plain, 3).unwrap();
    assert!(first.direct.data().iter().all(|v| *v != 0.0));
    sep.recycle(first);
    // direct, global, L+, L− (no closure without a white frame).
    assert_eq!(sep.pooled_buffers(), 4);

    let second = session(&mut sep, Some(&d), &masked, 3).unwrap();
    let fresh = feed((w, h, c), &s, Some(&d), &masked, Feed::Owned(3)).unwrap();
    assert_identical(&fresh, &second, "background after a run without");
    assert!(second.qa.background.count() > 0);
    // dark, white and black went back on reset, the five maps now.
    sep.recycle(second);
    assert_eq!(sep.pooled_buffers(), MAX_POOLED_BUFFERS);

    // Errors: nothing to finish; a NaN poisons the run. Each leaves a usable separator.
    assert!(matches!(
        sep.finish_and_reset().unwrap_err(),
        SeparateError::NoHighFrequencyFrames { .. }
    ));
    let mut bad = plain.clone();
    bad[1].0.set(5, 5, 1, f32::NAN);
    assert!(session(&mut sep, None, &bad, 2).is_err());
    assert!(matches!(
        sep.finish_and_reset().unwrap_err(),
        SeparateError::NoHighFrequencyFrames { .. }
    ));
    let third = session(&mut sep, None, &plain, 2).unwrap();
    let fresh = feed((w, h, c), &s, None, &plain, Feed::Owned(2)).unwrap();
    assert_identical(&fresh, &third, "after errors");

    // A separation of another shape gives nothing to the pool.
    let mut small = Separator::new(8, 8, 3, s).unwrap();
    small.recycle(third);
    assert_eq!(small.pooled_buffers(), 0);
}

/// The sinusoid estimator's outputs are zero-filled buffers from the pool: a reused separator
/// matches a fresh one after a run without background.
#[test]
fn reused_sinusoid_separator_matches_fresh_ones() {
    let (w, h, c) = (40, 12, 3);
    let s = SeparationSettings {
        estimator: EstimatorKind::Sinusoid,
        black_level: BlackLevel::Given(0.05),
        ..SeparationSettings::default()
    };
    let phases: Vec<f64> = (0..3)
        .map(|k| k as f64 * std::f64::consts::TAU / 3.0)
        .collect();
    let run = |sep: &mut Separator, dark_cols: usize, with_white: bool, seed: u64| {
        let mut rng = SynthRng::new(seed);
        let mut scene = Scene::random(w, h, c, (100.0, 900.0), (100.0, 900.0), &mut rng);
        for i in 0..scene.ld.len() {
            if (i / c) % w < dark_cols {
                scene.ld[i] = 0.0;
                scene.lg[i] = 0.0;
            }
        }
        let cap = Capture {
            alpha: 0.5,
            b: 0.05,
            noise_rel: 0.01,
            dark_dn: 0.0,
        };
        if with_white {
            sep.push(&white(&scene, &cap, &mut rng), FrameRole::White, "white")?;
            sep.push(&black(&scene, &cap, &mut rng), FrameRole::Black, "black")?;
        }
        let frames = sinusoid_frames(&scene, &phases, 9.0, &cap, &mut rng);
        for (f, &phase_rad) in frames.iter().zip(&phases) {
            let role = FrameRole::Sinusoid {
                phase_rad,
                phases: 3,
            };
            sep.push(f, role, "sin")?;
        }
        sep.finish_and_reset()
    };
    let mut reused = Separator::new(w, h, c, s.clone()).unwrap();
    for (r, (dark_cols, with_white)) in [(0, false), (6, true), (3, true), (0, false)]
        .into_iter()
        .enumerate()
    {
        let mut fresh = Separator::new(w, h, c, s.clone()).unwrap();
        let a = run(&mut fresh, dark_cols, with_white, r as u64).unwrap();
        let b = run(&mut reused, dark_cols, with_white, r as u64).unwrap();
        assert_identical(&a, &b, &format!("run {r}"));
        reused.recycle(b);
    }
}
