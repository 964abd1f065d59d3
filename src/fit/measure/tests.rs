use super::*;
use crate::sim::rng::{Rng, Stream};

const FS: f64 = 4095.0;
const OFFSET: f64 = 64.0;

fn img(w: usize, h: usize, c: usize, f: impl Fn(usize, usize, usize) -> f64) -> Image {
    let mut d = Vec::with_capacity(w * h * c);
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                d.push(f(x, y, ch) as f32);
            }
        }
    }
    Image::from_vec(w, h, c, d).unwrap()
}

#[test]
fn calibration_is_exact_on_synthetic_frames() {
    let (w, h) = (7, 5);
    let dark = img(w, h, 3, |x, _, c| 60.0 + x as f64 + c as f64);
    let white = img(w, h, 3, |x, y, c| {
        60.0 + x as f64 + c as f64 + 1000.0 + 10.0 * y as f64
    });
    let reference = WhiteReference::new(
        &white,
        None,
        &dark,
        0.99,
        2500.0,
        &ReferenceLimits::default(),
    )
    .unwrap();
    // A subject of known reflectance ρ(x, y, c), captured at 4× the reference exposure.
    let rho = |x: usize, y: usize, c: usize| 0.05 + 0.01 * (x + 2 * y + 3 * c) as f64;
    let signal = img(w, h, 3, |x, y, c| {
        let resp = 1000.0 + 10.0 * y as f64;
        60.0 + x as f64 + c as f64 + rho(x, y, c) / 0.99 * resp * 4.0
    });
    let r = reference
        .reflectance_image(&signal, Some(&dark), 10_000.0)
        .unwrap();
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let got = f64::from(r.get(x, y, c).unwrap());
                assert!((got - rho(x, y, c)).abs() < 1e-6, "({x},{y},{c}) {got}");
            }
        }
    }
    // Already dark-free images (separated direct/global) pass no dark.
    let direct = img(w, h, 3, |_, y, _| 0.2 / 0.99 * (1000.0 + 10.0 * y as f64));
    let r = reference.reflectance_image(&direct, None, 2500.0).unwrap();
    assert!(r.data().iter().all(|&v| (f64::from(v) - 0.2).abs() < 1e-6));
    let m = reference.mean_response_dn();
    assert!((m[0] - 1020.0).abs() < 1e-9, "{m:?}");
}

#[test]
fn bad_references_and_inputs_give_clear_errors() {
    let (w, h) = (6, 4);
    let dark = img(w, h, 1, |_, _, _| 64.0);
    let white = img(w, h, 1, |x, _, _| if x == 3 { 64.0 } else { 2000.0 });
    let e = WhiteReference::new(&white, None, &dark, 0.99, 1.0, &ReferenceLimits::default())
        .unwrap_err();
    assert!(
        matches!(
            e,
            FitError::BadReference {
                count: 4,
                x: 3,
                y: 0,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("reference is dark"), "{e}");
    let zero = img(w, h, 1, |_, _, _| 64.0);
    let e = WhiteReference::new(&zero, None, &dark, 0.99, 1.0, &ReferenceLimits::default())
        .unwrap_err();
    assert!(matches!(e, FitError::BadReference { count: 24, .. }), "{e}");
    let sat = img(w, h, 1, |_, _, _| FS);
    let limits = ReferenceLimits {
        full_scale_dn: Some(FS),
        ..ReferenceLimits::default()
    };
    let e = WhiteReference::new(&sat, None, &dark, 0.99, 1.0, &limits).unwrap_err();
    assert!(e.to_string().contains("saturated"), "{e}");
    let e = WhiteReference::new(&white, None, &dark, 1.5, 1.0, &limits).unwrap_err();
    assert!(e.to_string().contains("reflectance"), "{e}");
    let small = img(3, 4, 1, |_, _, _| 64.0);
    let e = WhiteReference::new(&white, None, &small, 0.99, 1.0, &limits).unwrap_err();
    assert!(matches!(e, FitError::ImageShape { .. }), "{e}");
    assert!(e.to_string().contains("dark frame"), "{e}");

    let good = img(w, h, 1, |_, _, _| 2000.0);
    let reference = WhiteReference::new(&good, None, &dark, 0.99, 1.0, &limits).unwrap();
    let e = reference.reflectance_image(&small, None, 1.0).unwrap_err();
    assert!(matches!(e, FitError::ImageShape { .. }), "{e}");

    let settings = LineProfileSettings {
        region: PixelRect::from_array([0, 0, 6, 4]),
        axis: LineAxis::Vertical,
        mm_per_camera_px: 0.1,
        line_width_mm: 0.2,
        half_width_mm: 0.2,
        bin_mm: 0.1,
        noise_floor_dn: 1.0,
        full_scale_dn: FS,
    };
    let fr = [BracketFrame {
        exposure_us: 1.0,
        line: &good,
        black: &dark,
    }];
    let e = measure_line_profile(&fr, None, &settings).unwrap_err();
    assert!(matches!(e, FitError::NoWhiteReference { .. }), "{e}");
    let outside = LineProfileSettings {
        region: PixelRect::from_array([2, 0, 9, 4]),
        ..settings
    };
    let e = measure_line_profile(&fr, Some(&reference), &outside).unwrap_err();
    assert!(
        matches!(e, FitError::RegionOutsideFrame { x1: 9, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("outside"), "{e}");
    let empty = LineProfileSettings {
        region: PixelRect::from_array([3, 0, 3, 4]),
        ..settings
    };
    let e = measure_line_profile(&fr, Some(&reference), &empty).unwrap_err();
    assert!(e.to_string().contains("empty"), "{e}");
    let mismatched = [BracketFrame {
        exposure_us: 1.0,
        line: &small,
        black: &dark,
    }];
    let e = measure_line_profile(&mismatched, Some(&reference), &settings).unwrap_err();
    assert!(e.to_string().contains("line frame 0"), "{e}");
    let e = measure_line_profile(&[], Some(&reference), &settings).unwrap_err();
    assert!(e.to_string().contains("empty"), "{e}");
}

/// A synthetic bracket: a vertical line tilted by 0.03 px/row across a `W`×`H` mono camera at
/// 0.1 mm/px, true profile `truth`, Poisson photon noise (0.25 DN/e), 3 e read noise, 12-bit
/// quantisation and saturation, a projector black level of 20 DN per reference exposure.
struct Synth {
    w: usize,
    h: usize,
    reference: WhiteReference,
}

const W: usize = 240;
const H: usize = 60;
const T_REF: f64 = 1000.0;
const CONTRAST: f64 = 1960.0;
const LINE_MM: f64 = 0.2;
const RHO: f64 = 0.99;

fn truth(x_mm: f64) -> f64 {
    0.4 * (-x_mm.abs() / 0.7).exp() + 0.02 * (-x_mm.abs() / 2.5).exp()
}

fn centre_px(y: f64) -> f64 {
    120.3 + 0.03 * (y - 30.0)
}

impl Synth {
    fn new() -> Self {
        let dark = img(W, H, 1, |_, _, _| OFFSET);
        let white = img(W, H, 1, |_, _, _| OFFSET + 2000.0);
        let black = img(W, H, 1, |_, _, _| OFFSET + 2000.0 - CONTRAST);
        let reference = WhiteReference::new(
            &white,
            Some(&black),
            &dark,
            RHO,
            T_REF,
            &ReferenceLimits::default(),
        )
        .unwrap();
        Self {
            w: W,
            h: H,
            reference,
        }
    }

    fn frame(&self, exposure_us: f64, with_line: bool, index: u64) -> Image {
        let gain = 0.25;
        let scale = exposure_us / T_REF;
        let k_dn = CONTRAST * scale * LINE_MM / RHO;
        let mut d = Vec::with_capacity(self.w * self.h);
        for y in 0..self.h {
            let mut rng = Rng::for_stream(99, Stream::Sensor, index, y as u64);
            let c = centre_px(y as f64 + 0.5);
            for x in 0..self.w {
                let x_mm = (x as f64 + 0.5 - c) * 0.1 / (1.0f64 + 0.03 * 0.03).sqrt();
                let s = 20.0 * scale + if with_line { truth(x_mm) * k_dn } else { 0.0 };
                let e = rng.poisson(s / gain);
                let v = OFFSET + gain * e + gain * 3.0 * rng.normal();
                d.push(v.round().clamp(0.0, FS) as f32);
            }
        }
        Image::from_vec(self.w, self.h, 1, d).unwrap()
    }

    fn settings(&self) -> LineProfileSettings {
        LineProfileSettings {
            region: PixelRect::from_array([10, 0, W - 10, H]),
            axis: LineAxis::Vertical,
            mm_per_camera_px: 0.1,
            line_width_mm: LINE_MM,
            half_width_mm: 10.0,
            bin_mm: 0.1,
            noise_floor_dn: 2.0,
            full_scale_dn: FS,
        }
    }
}

#[test]
fn hdr_bracket_is_unbiased_and_extends_the_dynamic_range() {
    let s = Synth::new();
    let exposures = [1000.0, 4000.0, 16_000.0, 64_000.0];
    let frames: Vec<(f64, Image, Image)> = exposures
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            (
                t,
                s.frame(t, true, 2 * k as u64),
                s.frame(t, false, 2 * k as u64 + 1),
            )
        })
        .collect();
    let bracket: Vec<BracketFrame> = frames
        .iter()
        .map(|(t, l, b)| BracketFrame {
            exposure_us: *t,
            line: l,
            black: b,
        })
        .collect();
    let merged = measure_line_profile(&bracket, Some(&s.reference), &s.settings()).unwrap();
    let m = &merged[0];
    // The line centre is found to a small fraction of a pixel.
    assert!(
        (m.line.centre_px - centre_px(30.0)).abs() < 0.05,
        "{:?}",
        m.line
    );
    assert!((m.line.slope - 0.03).abs() < 0.005, "{:?}", m.line);
    // Every exposure contributes; the longest is saturated at the peak.
    assert!(
        m.exposures.iter().all(|e| e.samples_used > 0),
        "{:?}",
        m.exposures
    );
    assert!(m.exposures[3].samples_saturated > 0);
    let (mut zsum, mut n, mut big, mut dsum, mut tsum) = (0.0, 0usize, 0usize, 0.0, 0.0);
    for p in m.profile.samples() {
        if p.pos_mm.abs() < 0.3 {
            continue;
        }
        let t = truth(p.pos_mm);
        let z = (p.value - t) / p.stderr.unwrap();
        zsum += z;
        n += 1;
        if z.abs() > 3.5 {
            big += 1;
        }
        if p.pos_mm.abs() < 3.0 {
            dsum += p.value - t;
            tsum += t;
        }
    }
    let mean_z = zsum / n as f64;
    assert!(n > 150, "{n} samples");
    assert!(mean_z.abs() < 0.25, "mean normalised residual {mean_z}");
    assert!(big * 50 < n, "{big} of {n} beyond 3.5 sigma");
    assert!((dsum / tsum).abs() < 0.003, "relative bias {}", dsum / tsum);
    // The whole ±10 mm is above the floor at the longest exposure.
    assert!(m.profile.samples().first().unwrap().pos_mm < -9.8);
    assert!(m.profile.samples().last().unwrap().pos_mm > 9.8);

    // One exposure alone: the tail sinks into the noise floor and is cut.
    let single = measure_line_profile(&bracket[..1], Some(&s.reference), &s.settings()).unwrap();
    let dr1 = single[0].dynamic_range_decades.unwrap();
    let dr4 = m.dynamic_range_decades.unwrap();
    assert!(single[0].dropped_below_floor > 0);
    assert!(
        dr4 > dr1 + 0.9,
        "bracket {dr4:.2} decades vs single {dr1:.2}"
    );
    eprintln!("dynamic range: single exposure {dr1:.2} decades, 4-exposure bracket {dr4:.2}");

    // Only the saturating exposure: the peak is saturated everywhere.
    let e = measure_line_profile(&bracket[3..], Some(&s.reference), &s.settings()).unwrap_err();
    assert!(matches!(e, FitError::SaturatedBracket { .. }), "{e}");
    assert!(e.to_string().contains("shorter exposure"), "{e}");
}

#[test]
fn no_line_in_the_region_is_reported() {
    let s = Synth::new();
    let black = s.frame(1000.0, false, 1);
    let e = measure_line_profile(
        &[BracketFrame {
            exposure_us: 1000.0,
            line: &black,
            black: &black,
        }],
        Some(&s.reference),
        &s.settings(),
    )
    .unwrap_err();
    assert!(matches!(e, FitError::LineNotFound { .. }), "{e}");
}

/// The simulated rig in two-layer mode, a uniform face: the measured line profile against the
/// model's indirect line profile (and the direct spike's area against R1).
#[test]
fn simulated_two_layer_profile_matches_the_model() {
    use crate::sim::{SceneChannel, SimConfig, SimRig, Subject, TwoLayerSkin};
    let mut cfg = SimConfig::default();
    // The local-direct simulator (R1 as a spike at the line) this test's truth is built for.
    cfg.scene.two_layer = Some(TwoLayerSkin {
        direct_spread: false,
        ..TwoLayerSkin::default()
    });
    cfg.scene.variation_amplitude = 0.0;
    let skin = cfg.scene.skin;
    for r in [
        &mut cfg.scene.forehead,
        &mut cfg.scene.cheeks,
        &mut cfg.scene.lips,
        &mut cfg.scene.eyebrows,
        &mut cfg.scene.mole,
    ] {
        *r = skin;
    }
    let rig = SimRig::new(&cfg).unwrap();
    let (pw, ph) = rig.projector_size();
    let (pw, ph) = (pw as usize, ph as usize);
    let line: Vec<u8> = (0..pw * ph)
        .map(|i| {
            if (319..321).contains(&(i % pw)) {
                255
            } else {
                0
            }
        })
        .collect();
    let black = vec![0u8; pw * ph];
    let white = vec![255u8; pw * ph];
    let exposures = [10_000.0, 40_000.0, 160_000.0, 640_000.0];
    let frames: Vec<(f64, Image, Image)> = exposures
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            (
                t,
                rig.capture(&line, t, 10 + 2 * k as u64).unwrap(),
                rig.capture(&black, t, 11 + 2 * k as u64).unwrap(),
            )
        })
        .collect();
    let target = Subject::WhiteTarget { reflectance: 0.99 };
    let t_ref = 2500.0;
    let gt = rig.ground_truth();
    let fs = gt.params.full_scale_dn;
    let reference = WhiteReference::new(
        &rig.capture_of(target, &white, t_ref, 1).unwrap(),
        Some(&rig.capture_of(target, &black, t_ref, 2).unwrap()),
        &rig.capture_dark(t_ref, 3).unwrap(),
        0.99,
        t_ref,
        &ReferenceLimits {
            min_response_dn: 1.0,
            full_scale_dn: Some(fs),
        },
    )
    .unwrap();
    let bracket: Vec<BracketFrame> = frames
        .iter()
        .map(|(t, l, b)| BracketFrame {
            exposure_us: *t,
            line: l,
            black: b,
        })
        .collect();
    let settings = LineProfileSettings {
        region: PixelRect::from_array([161, 150, 351, 234]),
        axis: LineAxis::Vertical,
        mm_per_camera_px: gt.params.pitch_mm_per_camera_px,
        line_width_mm: 2.0 * cfg.scene.pitch_mm_per_px,
        half_width_mm: 8.0,
        bin_mm: 0.1,
        noise_floor_dn: 2.0,
        full_scale_dn: fs,
    };
    let profiles = measure_line_profile(&bracket, Some(&reference), &settings).unwrap();
    let truths = gt.params.two_layer.clone().unwrap();
    let pitch = cfg.scene.pitch_mm_per_px;
    for (c, ch) in SceneChannel::ALL.iter().enumerate() {
        let m = rig.two_layer_model(*ch).unwrap();
        let t = &truths[c];
        // The simulator's own transport across the line: its sampled kernel's line profile,
        // averaged over the two lit projector pixels (x ± pitch/2), times t² = Î(0).
        let (kl, r) = rig.two_layer_line_kernel(*ch).unwrap();
        let at = |x: f64| -> f64 {
            let u = x / pitch + r as f64;
            let i = u.floor();
            if i < 0.0 || i as usize + 1 >= kl.len() {
                return 0.0;
            }
            let f = u - i;
            kl[i as usize] * (1.0 - f) + kl[i as usize + 1] * f
        };
        let sim_truth =
            |x: f64| t.indirect_reflectance * 0.5 * (at(x - 0.5 * pitch) + at(x + 0.5 * pitch));
        // The continuous model (differs from the sampled kernel by its truncation).
        let model = |x: f64| m.line_profile(x) - m.direct_line_profile(x);
        let p = &profiles[c];
        let s = p.profile.samples();
        // Indirect part, 0.5 ≤ |x| ≤ 4 mm: residuals in units of the stated stderr, and the
        // relative error where the stderr is below 1 %.
        let (mut zmax, mut zsum, mut n) = (0.0f64, 0.0, 0usize);
        let (mut worst_hi, mut worst_model_hi) = (0.0f64, 0.0f64);
        let mut spike = 0.0;
        for (i, q) in s.iter().enumerate() {
            let x = q.pos_mm;
            let e = q.stderr.unwrap();
            if (0.5..=4.0).contains(&x.abs()) {
                let want = sim_truth(x);
                let z = (q.value - want) / e;
                zmax = zmax.max(z.abs());
                zsum += z;
                n += 1;
                if e < 0.01 * want {
                    worst_hi = worst_hi.max((q.value / want - 1.0).abs());
                    worst_model_hi = worst_model_hi.max((q.value / model(x) - 1.0).abs());
                }
            }
            if x.abs() < 0.6 && i > 0 {
                spike += (q.value - sim_truth(x)) * (x - s[i - 1].pos_mm);
            }
        }
        let r1 = t.direct_reflectance;
        eprintln!(
            "{}: 0.5..4 mm: max |z| {zmax:.2}, mean z {:+.3} over {n}; where stderr < 1 %: max \
             |rel err| {:.2} % vs the sampled kernel, {:.2} % vs the continuous model; direct \
             area {spike:.4} vs R1 {r1:.4}; {:.2} decades over {:.2}..{:.2} mm; kernel radius \
             {:.1} mm holding {:.5} of Î(0)",
            ch.name(),
            zsum / n as f64,
            100.0 * worst_hi,
            100.0 * worst_model_hi,
            p.dynamic_range_decades.unwrap_or(0.0),
            s[0].pos_mm,
            s[s.len() - 1].pos_mm,
            t.kernel_radius_mm,
            t.kernel_energy_in_radius,
        );
        assert!(n > 40, "{}: {n} samples", ch.name());
        assert!(zmax < 4.5, "{}: max |z| {zmax}", ch.name());
        assert!(
            (zsum / n as f64).abs() < 0.5,
            "{}: mean z {}",
            ch.name(),
            zsum / n as f64
        );
        assert!(worst_hi < 0.02, "{}: {worst_hi}", ch.name());
        assert!(
            (spike / r1 - 1.0).abs() < 0.02,
            "{}: {spike} vs {r1}",
            ch.name()
        );
        // The line was found where the projector put it (x = 320 → camera ≈ 256.36 at row 192).
        assert!((p.line.centre_px - 256.359).abs() < 0.05, "{:?}", p.line);
    }
}

/// Regression: without noise, pixels of equal value round alike, so a bin's rounding does not
/// average out over its pixels. Flooring the variance at the quantisation over the pixel count
/// made a noise-free profile's far tail, a few DN over a flat 1500 DN black frame, claim √n
/// times its accuracy (|z| up to ≈ 9 on the simulated phantom). The stated stderr must cover
/// the two roundings (at most 1 DN, 2.45 σ of √(2/12) DN).
#[test]
fn noise_free_rounding_stays_in_the_stated_error() {
    let s = Synth::new();
    let t = 4000.0;
    let k_dn = CONTRAST * (t / T_REF) * LINE_MM / RHO;
    // An untilted line: every row alike, the case where no pixel dithers another.
    let frame = |with_line: bool| {
        img(W, H, 1, |x, _, _| {
            let x_mm = (x as f64 + 0.5 - 120.3) * 0.1;
            let v = OFFSET + 1500.3 + if with_line { truth(x_mm) * k_dn } else { 0.0 };
            v.round().clamp(0.0, FS)
        })
    };
    let (line, black) = (frame(true), frame(false));
    let bracket = [BracketFrame {
        exposure_us: t,
        line: &line,
        black: &black,
    }];
    let m = measure_line_profile(&bracket, Some(&s.reference), &s.settings()).unwrap();
    let p = &m[0].profile;
    let (mut worst_z, mut worst_dn, mut n) = (0.0f64, 0.0f64, 0usize);
    for q in p.samples().iter().filter(|q| q.pos_mm.abs() > 1.0) {
        let err = q.value - truth(q.pos_mm);
        worst_z = worst_z.max((err / q.stderr.unwrap()).abs());
        worst_dn = worst_dn.max((err * k_dn).abs());
        n += 1;
    }
    assert!(n > 50, "{n} tail samples");
    // The rounding is really there (so the check below can fail) ...
    assert!(worst_dn > 0.3, "largest tail error {worst_dn} DN");
    // ... and the stated error covers it.
    assert!(worst_z < 2.6, "tail |z| up to {worst_z}");
}
