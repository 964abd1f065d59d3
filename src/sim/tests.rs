//! Tests of the assembled simulated rig.

use super::settings::{default_homography, SceneShape};
use super::transport::Transport;
use super::*;
use proptest::prelude::*;

/// A small rig (fast in debug builds): 160x120 projector at 0.4 mm/px, 128x96 camera.
pub(crate) fn small_config() -> SimConfig {
    let mut c = SimConfig::default();
    c.projector.width = 160;
    c.projector.height = 120;
    c.scene.pitch_mm_per_px = 0.4;
    c.camera.width = 128;
    c.camera.height = 96;
    c.geometry.camera_from_projector =
        default_homography((80.0, 60.0), (64.37, 47.79), 1.1, 3.0, [8e-5, -6e-5]);
    c
}

fn noise_free(mut c: SimConfig) -> SimConfig {
    c.camera.noise_free = true;
    c
}

fn white(rig: &SimRig) -> Vec<u8> {
    let (w, h) = rig.projector_size();
    vec![255u8; (w * h) as usize]
}

fn black(rig: &SimRig) -> Vec<u8> {
    let (w, h) = rig.projector_size();
    vec![0u8; (w * h) as usize]
}

fn checkerboard(rig: &SimRig, square_px: u32, invert: bool) -> Vec<u8> {
    let (w, h) = rig.projector_size();
    (0..h)
        .flat_map(|y| {
            (0..w).map(move |x| (x / square_px + y / square_px).is_multiple_of(2) != invert)
        })
        .map(|on| if on { 255 } else { 0 })
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn gt_sum(gt: &GroundTruth) -> Vec<f32> {
    gt.direct
        .data()
        .iter()
        .zip(gt.global.data())
        .map(|(d, g)| d + g)
        .collect()
}

#[test]
fn default_rig_levels_noise_and_mask() {
    let rig = SimRig::new(&SimConfig::default()).unwrap();
    assert_eq!(rig.projector_size(), (640, 480));
    assert_eq!(rig.camera_shape(), (512, 384, 3));
    let gt = rig.ground_truth();
    let fs = gt.params.full_scale_dn;
    assert_eq!(fs, 4095.0);
    let cam = &rig.config().camera;
    let white = gt_sum(gt);
    // Skin white level per channel (mean over the face) between 40 % and 70 % of full scale.
    let bg = gt.background.data();
    for c in 0..3 {
        let vals: Vec<f32> = (0..bg.len())
            .filter(|&p| !bg[p])
            .map(|p| white[p * 3 + c])
            .collect();
        let mean = vals.iter().sum::<f32>() / vals.len() as f32;
        let frac = (mean as f64 + cam.black_offset_dn) / fs;
        assert!(
            (0.4..=0.7).contains(&frac),
            "channel {c}: white at {frac} of full scale"
        );
        // Photon noise near 1 % at that level.
        let rel = (cam.gain_dn_per_e * mean as f64).sqrt() / mean as f64;
        assert!(
            (0.007..0.014).contains(&rel),
            "channel {c}: relative noise {rel}"
        );
    }
    let max = white.iter().cloned().fold(0.0f32, f32::max) as f64 + cam.black_offset_dn;
    assert!(max < fs, "white saturates: {max}");
    // Background: the corners, but not the centre, and about a third of the frame.
    let m = &gt.background;
    let (w, h) = (m.width(), m.height());
    for (x, y) in [(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1)] {
        assert!(m.data()[y * w + x], "corner ({x},{y}) not background");
    }
    assert!(!m.data()[(h / 2) * w + w / 2]);
    let frac = m.count() as f64 / (w * h) as f64;
    assert!((0.2..0.6).contains(&frac), "background fraction {frac}");
    // Background is dark: away from the soft outline (95 % of it) its radiance under white light
    // (DN divided by DN per unit radiance) stays below 0.01 direct and 0.02 in all.
    for c in 0..3 {
        let k = gt.params.dn_per_unit_radiance[c] as f32;
        let dark = (0..w * h)
            .filter(|&p| {
                bg[p] && gt.direct.data()[p * 3 + c] / k < 0.01 && white[p * 3 + c] / k < 0.02
            })
            .count();
        let frac = dark as f64 / m.count() as f64;
        assert!(
            frac > 0.95,
            "channel {c}: only {frac} of the background is dark"
        );
    }
    // The camera scale is neither 1:1 nor far from it.
    let s = gt.params.camera_px_per_projector_px;
    assert!((1.0..1.3).contains(&s), "camera px per projector px {s}");
}

#[test]
fn same_seed_same_frames_whatever_came_before() {
    let cfg = small_config();
    let a = SimRig::new(&cfg).unwrap();
    let b = SimRig::new(&cfg).unwrap();
    let pat = checkerboard(&a, 4, false);
    let f5_alone = b.capture(&pat, 10_000.0, 5).unwrap();
    for k in 0..5 {
        a.capture(&white(&a), 10_000.0, k).unwrap();
    }
    let f5_after = a.capture(&pat, 10_000.0, 5).unwrap();
    assert_eq!(f5_alone, f5_after);
    let f6 = a.capture(&pat, 10_000.0, 6).unwrap();
    assert_ne!(f5_alone, f6, "different capture index, same noise");
    let c = SimRig::new(&SimConfig { seed: 2, ..cfg }).unwrap();
    let f5_other_seed = c.capture(&pat, 10_000.0, 5).unwrap();
    assert_ne!(f5_alone, f5_other_seed);
    // All values are integers within the ADC range.
    assert!(f5_alone
        .data()
        .iter()
        .all(|&v| v.fract() == 0.0 && (0.0..=4095.0).contains(&v)));
}

#[test]
fn white_is_direct_plus_global_and_black_is_b_times_it() {
    let rig = SimRig::new(&noise_free(small_config())).unwrap();
    let gt = rig.ground_truth();
    let sum = gt_sum(gt);
    let scale = sum.iter().cloned().fold(0.0f32, f32::max);
    let w = rig.render_radiance(&white(&rig)).unwrap();
    assert!(max_abs_diff(w.data(), &sum) < 1e-4 * scale);
    let b = rig.config().projector.black_level as f32;
    let k = rig.render_radiance(&black(&rig)).unwrap();
    let want: Vec<f32> = sum.iter().map(|v| v * b).collect();
    assert!(max_abs_diff(k.data(), &want) < 1e-4 * scale);
    // The captured (quantised) white frame is the truth plus the offset, to half a DN.
    let cap = rig.capture(&white(&rig), 10_000.0, 0).unwrap();
    let off = rig.config().camera.black_offset_dn as f32;
    let with_off: Vec<f32> = sum.iter().map(|v| v + off).collect();
    assert!(max_abs_diff(cap.data(), &with_off) <= 0.5 + 1e-3);
    // Twice the exposure, twice the signal.
    let cap2 = rig.capture(&white(&rig), 20_000.0, 0).unwrap();
    let want2: Vec<f32> = sum.iter().map(|v| (2.0 * v + off).min(4095.0)).collect();
    assert!(max_abs_diff(cap2.data(), &want2) <= 0.5 + 1e-3);
    // Direct and global are both substantial on skin.
    let centre = ((rig.camera_shape().1 / 2) * rig.camera_shape().0 + rig.camera_shape().0 / 2) * 3;
    let (d, g) = (gt.direct.data()[centre], gt.global.data()[centre]);
    assert!(g > d && d > 0.1 * g, "red direct {d}, global {g}");
}

#[test]
fn complementary_patterns_superpose_when_linear() {
    let mut cfg = noise_free(small_config());
    cfg.projector.gamma = 1.0;
    let rig = SimRig::new(&cfg).unwrap();
    let (w, h) = rig.projector_size();
    // A non-binary pattern: a diagonal ramp with a checker modulation.
    let p: Vec<u8> = (0..h)
        .flat_map(|y| {
            (0..w).map(move |x| ((x * 3 + y * 5 + ((x / 3 + y / 3) % 2) * 90) % 256) as u8)
        })
        .collect();
    let q: Vec<u8> = p.iter().map(|v| 255 - v).collect();
    let lhs: Vec<f32> = {
        let a = rig.render_radiance(&p).unwrap();
        let b = rig.render_radiance(&q).unwrap();
        a.data().iter().zip(b.data()).map(|(x, y)| x + y).collect()
    };
    let rhs: Vec<f32> = {
        let a = rig.render_radiance(&white(&rig)).unwrap();
        let b = rig.render_radiance(&black(&rig)).unwrap();
        a.data().iter().zip(b.data()).map(|(x, y)| x + y).collect()
    };
    let scale = rhs.iter().cloned().fold(0.0f32, f32::max);
    assert!(max_abs_diff(&lhs, &rhs) < 1e-4 * scale);
    // With the default gamma the same identity fails by a lot: the test can see gamma.
    let rig_g = SimRig::new(&noise_free(small_config())).unwrap();
    let a = rig_g.render_radiance(&p).unwrap();
    let b = rig_g.render_radiance(&q).unwrap();
    let lhs_g: Vec<f32> = a.data().iter().zip(b.data()).map(|(x, y)| x + y).collect();
    assert!(max_abs_diff(&lhs_g, &rhs) > 0.05 * scale);
}

#[test]
fn checkerboard_pair_separates_into_the_truth() {
    // A fine checkerboard and its complement: max/min per pixel give L+ and L−; the Nayar
    // formulas then recover the truth up to the kernel's leakage at this frequency and blur.
    let rig = SimRig::new(&noise_free(small_config())).unwrap();
    let b = rig.config().projector.black_level as f32;
    let p = rig.render_radiance(&checkerboard(&rig, 1, false)).unwrap();
    let q = rig.render_radiance(&checkerboard(&rig, 1, true)).unwrap();
    let gt = rig.ground_truth();
    let (cw, ch, _) = rig.camera_shape();
    // Pixels are blurred across squares at 1 px: direct stays mostly mixed; what we can check
    // is that the global part is half-lit in both, i.e. the sum is (1 + b)·white.
    let white = gt_sum(gt);
    let sum: Vec<f32> = p.data().iter().zip(q.data()).map(|(x, y)| x + y).collect();
    let want: Vec<f32> = white.iter().map(|v| v * (1.0 + b)).collect();
    let scale = white.iter().cloned().fold(0.0f32, f32::max);
    assert!(max_abs_diff(&sum, &want) < 1e-4 * scale);
    // Each frame's global light is about half of the full global (the kernel is much wider than
    // a square): at the centre, min(L+, L−) ≈ (1+b)/2·Lg + mixed direct ≥ Lg/2.
    let i = ((ch / 2) * cw + cw / 2) * 3;
    let lmin = p.data()[i].min(q.data()[i]);
    assert!(lmin >= 0.5 * gt.global.data()[i] * (1.0 + b) * 0.99);
}

#[test]
fn gamma_applies_to_grey_levels() {
    let rig = SimRig::new(&noise_free(small_config())).unwrap();
    let (w, h) = rig.projector_size();
    let grey = rig.render_radiance(&vec![128u8; (w * h) as usize]).unwrap();
    let white = gt_sum(rig.ground_truth());
    let b = 0.02f64;
    let e = b + (1.0 - b) * (128.0f64 / 255.0).powf(2.2);
    let want: Vec<f32> = white.iter().map(|v| v * e as f32).collect();
    let scale = white.iter().cloned().fold(0.0f32, f32::max);
    assert!(max_abs_diff(grey.data(), &want) < 1e-4 * scale);
}

#[test]
fn saturation_and_quantisation() {
    let rig = SimRig::new(&small_config()).unwrap();
    let f = rig.capture(&white(&rig), 1e6, 3).unwrap();
    let gt = rig.ground_truth();
    // Face pixels at 100× the exposure all clip at full scale; the far background may not.
    for (p, &bg) in gt.background.data().iter().enumerate() {
        if !bg {
            for c in 0..3 {
                assert_eq!(f.data()[p * 3 + c], 4095.0);
            }
        }
    }
    let mut cfg = noise_free(small_config());
    cfg.camera.bit_depth = 8;
    cfg.camera.black_offset_dn = 4.0;
    cfg.camera.gain_dn_per_e = 0.24 / 16.0;
    let rig8 = SimRig::new(&cfg).unwrap();
    let f8 = rig8.capture(&white(&rig8), 10_000.0, 0).unwrap();
    assert!(f8
        .data()
        .iter()
        .all(|&v| v.fract() == 0.0 && (0.0..=255.0).contains(&v)));
    let sum = gt_sum(rig8.ground_truth());
    let want: Vec<f32> = sum.iter().map(|v| (v + 4.0).round().min(255.0)).collect();
    assert!(max_abs_diff(f8.data(), &want) <= 1.0);
}

#[test]
fn dark_frame_is_offset_plus_read_noise() {
    let rig = SimRig::new(&small_config()).unwrap();
    let d = rig.capture_dark(10_000.0, 0).unwrap();
    let n = d.data().len() as f64;
    let m = d.data().iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = d
        .data()
        .iter()
        .map(|&v| (v as f64 - m).powi(2))
        .sum::<f64>()
        / (n - 1.0);
    let c = &rig.config().camera;
    let want = (c.gain_dn_per_e * c.read_noise_e).powi(2) + 1.0 / 12.0;
    assert!((m - c.black_offset_dn).abs() < 0.05, "dark mean {m}");
    assert!(
        (var / want - 1.0).abs() < 0.1,
        "dark var {var}, want {want}"
    );
    assert_ne!(d, rig.capture_dark(10_000.0, 1).unwrap());
}

#[test]
fn relative_noise_helper_hits_its_target() {
    let base = SimRig::new(&small_config()).unwrap();
    let level = 0.03;
    let wl = base.white_level_dn();
    let mut cfg = small_config();
    cfg.camera = cfg.camera.with_relative_noise(level, wl).unwrap();
    let rig = SimRig::new(&cfg).unwrap();
    // DN levels unchanged.
    assert!(max_abs_diff(&gt_sum(rig.ground_truth()), &gt_sum(base.ground_truth())) < 1e-2);
    // Two white frames: var(a − b)/2 is the per-frame variance.
    let a = rig.capture(&white(&rig), 10_000.0, 10).unwrap();
    let b = rig.capture(&white(&rig), 10_000.0, 11).unwrap();
    let gt = rig.ground_truth();
    let truth = gt_sum(gt);
    let mut num = 0.0f64;
    let mut den = 0.0f64;
    for (p, &bg) in gt.background.data().iter().enumerate() {
        if bg {
            continue;
        }
        for c in 0..3 {
            let i = p * 3 + c;
            let s = truth[i] as f64;
            if s < 0.7 * wl {
                continue;
            }
            let d = (a.data()[i] - b.data()[i]) as f64;
            // Normalise per pixel to the level `wl` (photon variance scales with the signal).
            num += d * d / 2.0 * (wl / s);
            den += 1.0;
        }
    }
    assert!(den > 1000.0);
    let rel = (num / den).sqrt() / wl;
    assert!(
        (rel / level - 1.0).abs() < 0.1,
        "relative noise {rel}, want {level}"
    );
    // Unreachable targets are refused.
    assert!(cfg.camera.with_relative_noise(1e-4, 1.0).is_err());
    assert!(cfg.camera.with_relative_noise(-0.1, wl).is_err());
}

#[test]
fn mono_camera_is_the_weighted_rgb_camera() {
    let rgb = SimRig::new(&noise_free(small_config())).unwrap();
    let mut cfg = noise_free(small_config());
    cfg.camera.channels = 1;
    let mono = SimRig::new(&cfg).unwrap();
    assert_eq!(mono.camera_shape(), (128, 96, 1));
    let w = cfg.camera.mono_weights_rgb;
    let r = cfg.camera.response_rgb;
    let g_rgb = &rgb.ground_truth().direct;
    let g_mono = &mono.ground_truth().direct;
    let mut worst = 0.0f32;
    for p in 0..128 * 96 {
        let want: f64 = (0..3)
            .map(|c| w[c] * g_rgb.data()[p * 3 + c] as f64 / r[c])
            .sum();
        worst = worst.max((g_mono.data()[p] - want as f32).abs());
    }
    assert!(worst < 1e-2, "mono vs weighted rgb: {worst}");
}

#[test]
fn faults_follow_their_probabilities_deterministically() {
    let mut cfg = small_config();
    cfg.faults.drop_probability = 0.1;
    cfg.faults.stale_probability = 0.2;
    let rig = SimRig::new(&cfg).unwrap();
    let n = 20_000u64;
    let faults: Vec<Fault> = (0..n).map(|k| rig.fault_for(k)).collect();
    let drop = faults.iter().filter(|f| **f == Fault::Drop).count() as f64 / n as f64;
    let stale = faults.iter().filter(|f| **f == Fault::Stale).count() as f64 / n as f64;
    assert!((drop - 0.1).abs() < 0.012, "drop rate {drop}");
    assert!((stale - 0.2).abs() < 0.015, "stale rate {stale}");
    assert_ne!(faults[0], Fault::Stale);
    let again: Vec<Fault> = (0..n).map(|k| rig.fault_for(k)).collect();
    assert_eq!(faults, again);
    let none_rig = SimRig::new(&small_config()).unwrap();
    assert!((0..1000).all(|k| none_rig.fault_for(k) == Fault::None));
}

#[test]
fn kernel_mtf_matches_the_rendered_transport() {
    // A cosine of period 4 mm through the red kernel on a 256² grid at 0.2 mm/px: the modulation
    // that survives is K̂(0.25 /mm). An explicit kernel (with sub-mm terms), so the check does
    // not drift with the scene defaults.
    let t = |weight, sigma_mm| GaussianTerm { weight, sigma_mm };
    let kernel = TransportKernel {
        red: vec![t(0.5, 1.0), t(0.35, 2.2), t(0.15, 4.0)],
        green: vec![t(0.6, 0.7), t(0.3, 1.5), t(0.1, 3.0)],
        blue: vec![t(0.7, 0.5), t(0.25, 1.0), t(0.05, 2.0)],
    };
    let pitch = 0.2;
    let terms: Vec<(f64, f64)> = kernel
        .red
        .iter()
        .map(|t| (t.weight, t.sigma_mm / pitch))
        .collect();
    let n = 256;
    let tr = Transport::new(n, n, &[terms]).unwrap();
    let period_px = 20.0;
    let input: Vec<f32> = (0..n * n)
        .map(|i| 1.0 + (std::f64::consts::TAU * (i % n) as f64 / period_px).cos() as f32)
        .collect();
    let mut out = vec![0.0f32; n * n];
    tr.convolve(0, &input, &mut out);
    let row = 128 * n;
    let (x_peak, x_trough) = (120, 130);
    let amp = (out[row + x_peak] - out[row + x_trough]) as f64 / 2.0;
    let want = kernel.mtf(SceneChannel::Red, 1.0 / (period_px * pitch));
    assert!((amp - want).abs() < 2e-3, "measured {amp}, K̂ = {want}");
    assert!(want > 0.1 && want < 0.2);
    // Red scatters further than blue, so blue leaks less... more: its K̂ at the same f is larger.
    assert!(kernel.mtf(SceneChannel::Blue, 0.25) > kernel.mtf(SceneChannel::Red, 0.25));
    assert!((kernel.mtf(SceneChannel::Green, 0.0) - 1.0).abs() < 1e-12);
}

#[test]
fn bad_settings_give_clear_errors() {
    let mut c = small_config();
    c.camera.bit_depth = 20;
    let e = SimRig::new(&c).unwrap_err().to_string();
    assert!(e.contains("camera.bit_depth") && e.contains("20"), "{e}");

    let mut c = small_config();
    c.scene.kernel.red[0].weight = 0.4;
    let e = c.validate().unwrap_err().to_string();
    assert!(
        e.contains("scene.kernel.red") && e.contains("sum to 1"),
        "{e}"
    );

    let mut c = small_config();
    c.scene.background.direct_rgb = [0.2, 0.0, 0.0];
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("scene.background"));

    let mut c = small_config();
    c.projector.black_level = f64::NAN;
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("projector.black_level"));

    let mut c = small_config();
    c.geometry.camera_from_projector = [[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]];
    assert!(c.validate().unwrap_err().to_string().contains("singular"));

    let mut c = small_config();
    c.geometry.camera_from_projector = [[1.0, 0.0, 5000.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    assert!(c.validate().unwrap_err().to_string().contains("outside"));

    let mut c = small_config();
    c.faults.drop_probability = 0.7;
    c.faults.stale_probability = 0.7;
    assert!(c.validate().unwrap_err().to_string().contains("faults"));

    let mut c = small_config();
    c.scene.pitch_mm_per_px = 0.001;
    let e = SimRig::new(&c).unwrap_err().to_string();
    assert!(e.contains("scene.kernel") && e.contains("FFT"), "{e}");

    let rig = SimRig::new(&small_config()).unwrap();
    let e = rig.capture(&[0u8; 10], 1000.0, 7).unwrap_err().to_string();
    assert!(
        e.contains("capture 7") && e.contains("19200") && e.contains("10 bytes"),
        "{e}"
    );
    let e = rig.capture(&white(&rig), -1.0, 8).unwrap_err().to_string();
    assert!(e.contains("exposure_us") && e.contains("capture 8"), "{e}");
    assert!(rig.capture_dark(f64::INFINITY, 0).is_err());
}

#[test]
fn config_serde_round_trip_and_unknown_keys() {
    let c = small_config();
    let json = serde_json::to_string(&c).unwrap();
    let back: SimConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(c, back);
    let t: SimConfig = toml::from_str("seed = 9\n[camera]\nchannels = 1\n").unwrap();
    assert_eq!(t.seed, 9);
    assert_eq!(t.camera.channels, 1);
    assert_eq!(t.camera.width, 512);
    assert!(toml::from_str::<SimConfig>("[camera]\nexposure_ms = 3\n").is_err());
    let rig = SimRig::new(&c).unwrap();
    let truth = serde_json::to_value(&rig.ground_truth().params).unwrap();
    assert!(truth["camera_px_per_projector_px"].as_f64().unwrap() > 1.0);
    assert_eq!(rig.ground_truth().params.period_mm(16.0), 16.0 * 0.4);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn homography_inverse_round_trips(
        scale in 0.5f64..2.0, rot in -30.0f64..30.0,
        px in -1e-4f64..1e-4, py in -1e-4f64..1e-4,
        x in 0.0f64..640.0, y in 0.0f64..480.0,
    ) {
        let h = optics::Homography::new(
            default_homography((320.0, 240.0), (256.0, 192.0), scale, rot, [px, py]));
        let inv = h.inverse().unwrap();
        if let Some((u, v)) = h.apply(x, y) {
            let (x2, y2) = inv.apply(u, v).unwrap();
            prop_assert!((x2 - x).abs() < 1e-7 && (y2 - y).abs() < 1e-7);
        }
    }

    #[test]
    fn uniform_drive_scales_the_white_frame(v in 0u8..=255) {
        static RIG: std::sync::OnceLock<SimRig> = std::sync::OnceLock::new();
        let rig = RIG.get_or_init(|| SimRig::new(&noise_free(small_config())).unwrap());
        let (w, h) = rig.projector_size();
        let img = rig.render_radiance(&vec![v; (w * h) as usize]).unwrap();
        let white = gt_sum(rig.ground_truth());
        let b = 0.02f64;
        let e = (b + (1.0 - b) * (v as f64 / 255.0).powf(2.2)) as f32;
        let scale = white.iter().cloned().fold(0.0f32, f32::max);
        let want: Vec<f32> = white.iter().map(|x| x * e).collect();
        prop_assert!(max_abs_diff(img.data(), &want) < 1e-4 * scale);
    }
}

/// Two-layer mode with and without the top layer's spread (`direct_spread`): the same global
/// light, the same direct light where the skin is uniform, and a line whose direct light spreads
/// out while keeping its total.
#[test]
fn two_layer_direct_spread_widens_the_line_and_keeps_the_totals() {
    let mut on = noise_free(small_config());
    on.scene.two_layer = Some(TwoLayerSkin::default());
    let mut off = on.clone();
    if let Some(t) = off.scene.two_layer.as_mut() {
        t.direct_spread = false;
    }
    let (ron, roff) = (SimRig::new(&on).unwrap(), SimRig::new(&off).unwrap());
    let (gon, goff) = (ron.ground_truth(), roff.ground_truth());
    assert_eq!(gon.global.data(), goff.global.data());
    let truth = gon.params.two_layer.as_ref().unwrap();
    assert!(truth
        .iter()
        .all(|t| t.direct_spread && t.direct_kernel_radius_mm.is_some()));
    assert!(goff.params.two_layer.as_ref().unwrap()[0]
        .direct_kernel_radius_mm
        .is_none());
    // White is still direct + global.
    let sum = gt_sum(gon);
    let scale = sum.iter().cloned().fold(0.0f32, f32::max);
    let w = ron.render_radiance(&white(&ron)).unwrap();
    assert!(max_abs_diff(w.data(), &sum) < 1e-4 * scale);
    // Plain skin at the camera centre varies on a 15–40 mm scale: s·(Kd ∗ s) = ρd there.
    let (cw, chh, cc) = ron.camera_shape();
    let centre = ((chh / 2) * cw + cw / 2) * cc;
    for c in 0..3 {
        let (a, b) = (
            gon.direct.data()[centre + c],
            goff.direct.data()[centre + c],
        );
        assert!((a / b - 1.0).abs() < 1e-3, "channel {c}: {a} vs {b}");
    }
    // A one-pixel vertical line at the frame's centre column.
    let (pw, ph) = ron.projector_size();
    let line: Vec<u8> = (0..(pw * ph) as usize)
        .map(|i| {
            if i % pw as usize == pw as usize / 2 {
                255
            } else {
                0
            }
        })
        .collect();
    let (lon, loff) = (
        ron.render_radiance(&line).unwrap(),
        roff.render_radiance(&line).unwrap(),
    );
    let row = |im: &Image, c: usize| -> Vec<f32> {
        (0..cw)
            .map(|x| im.data()[((chh / 2) * cw + x) * cc + c])
            .collect()
    };
    for c in 0..3 {
        let (a, b) = (row(&lon, c), row(&loff, c));
        let peak = (0..cw).max_by(|&i, &j| b[i].total_cmp(&b[j])).unwrap();
        // The spike loses height to its flanks 1–2 projector px (0.4–0.8 mm) away; the row's
        // total (the light across the line) stays within the edge effects of the 2D kernel.
        assert!(
            a[peak] < 0.95 * b[peak],
            "channel {c}: peak {} vs {}",
            a[peak],
            b[peak]
        );
        assert!(
            a[peak + 2] > b[peak + 2] && a[peak - 2] > b[peak - 2],
            "channel {c}"
        );
        let (sa, sb): (f32, f32) = (a.iter().sum(), b.iter().sum());
        assert!(
            (sa / sb - 1.0).abs() < 0.01,
            "channel {c}: row sum {sa} vs {sb}"
        );
    }
}

#[test]
fn the_camera_pixel_size_follows_the_keystone() {
    let rig = SimRig::new(&noise_free(small_config())).unwrap();
    let gt = rig.ground_truth();
    let p = &gt.params;
    let (w, h) = (
        p.config.camera.width as f64 / 2.0,
        p.config.camera.height as f64 / 2.0,
    );
    let at = |x: f64| p.mm_per_camera_px_at(x, h, (1.0, 0.0)).unwrap();
    // At the centre the area-based scale and the directional one agree (the map is nearly
    // conformal there); across the image the keystone changes it by a few 0.1 %.
    assert!((at(w) / p.pitch_mm_per_camera_px - 1.0).abs() < 2e-4);
    let (left, right) = (at(0.5 * w), at(1.5 * w));
    assert!(left < at(w) && at(w) < right, "{left} {right}");
    assert!((right / left - 1.0) > 1e-3, "{left} {right}");
    // A step of two pixels spans twice the subject.
    let two = p.mm_per_camera_px_at(w, h, (2.0, 0.0)).unwrap();
    assert!((two / at(w) - 2.0).abs() < 1e-6);
}

/// The bands scene with plain skin's medium in every band is the slab of that medium: the
/// per-region kernels collapse into the one kernel (no weights, no second convolution) and
/// every pixel renders bit for bit alike. A band of its own medium adds its kernels only.
#[test]
fn bands_of_one_medium_render_like_the_slab_and_shared_kernels_are_one() {
    let mut slab = noise_free(small_config());
    slab.scene.shape = SceneShape::Slab;
    slab.scene.variation_amplitude = 0.0;
    slab.scene.two_layer = Some(TwoLayerSkin::default());
    let skin = TwoLayerSkin::default();
    let own = TwoLayerMedia {
        red: skin.red,
        green: skin.green,
        blue: skin.blue,
    };
    let mut bands = slab.clone();
    bands.scene.shape = SceneShape::Bands;
    bands.scene.two_layer = Some(TwoLayerSkin {
        forehead: Some(own),
        cheeks: Some(own),
        ..skin.clone()
    });
    let (a, b) = (SimRig::new(&slab).unwrap(), SimRig::new(&bands).unwrap());
    assert_eq!(
        b.ground_truth()
            .params
            .two_layer_media
            .as_ref()
            .unwrap()
            .len(),
        3
    );
    for c in 0..3 {
        for g in [&b.indirect_groups[c], &b.direct_groups[c]] {
            assert_eq!(g.len(), 1, "channel {c}");
            assert!(g[0].weights.is_none());
        }
        // The top layers are alike in every channel: one direct kernel serves all three.
        assert_eq!(b.direct_groups[c][0].kernel, b.direct_groups[0][0].kernel);
    }
    let (ta, tb) = (a.ground_truth(), b.ground_truth());
    assert_eq!(ta.direct.data(), tb.direct.data());
    assert_eq!(ta.global.data(), tb.global.data());
    let checker = checkerboard(&a, 4, false);
    for drive in [white(&a), checker] {
        assert_eq!(
            a.render_radiance(&drive).unwrap().data(),
            b.render_radiance(&drive).unwrap().data()
        );
    }
    // The forehead's own dermis: a second kernel per channel, weighted; the cheeks still
    // share plain skin's.
    let mut third = bands.clone();
    if let Some(t) = third.scene.two_layer.as_mut() {
        if let Some(f) = t.forehead.as_mut() {
            f.red.bottom_sigma_a_per_mm *= 0.8;
            f.green.bottom_sigma_a_per_mm *= 0.8;
            f.blue.bottom_sigma_a_per_mm *= 0.8;
        }
    }
    let r = SimRig::new(&third).unwrap();
    for c in 0..3 {
        assert_eq!(r.indirect_groups[c].len(), 2, "channel {c}");
        assert!(r.indirect_groups[c].iter().all(|g| g.weights.is_some()));
        assert_eq!(
            r.direct_groups[c].len(),
            1,
            "the top layers are alike: channel {c}"
        );
    }
}
