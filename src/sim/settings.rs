//! Settings of the simulated rig: scene, projector, camera, geometry and injected faults.
//!
//! Every struct is serde (de)serialisable with unknown keys rejected, has a `Default` that gives
//! a realistic rig (see docs/simulator.md for how the defaults were chosen), and a `validate()`
//! that names the offending key and value.

use serde::{Deserialize, Serialize};

use super::SimError;

fn bad(
    key: impl Into<String>,
    value: impl std::fmt::Display,
    reason: impl Into<String>,
) -> SimError {
    SimError::Setting {
        key: key.into(),
        value: crate::num::short(value.to_string()),
        reason: reason.into(),
    }
}

fn check_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), SimError> {
    if !v.is_finite() || v < lo || v > hi {
        return Err(bad(key, v, format!("must be finite and in [{lo}, {hi}]")));
    }
    Ok(())
}

fn check_positive(key: &str, v: f64, hi: f64) -> Result<(), SimError> {
    if !v.is_finite() || v <= 0.0 || v > hi {
        return Err(bad(key, v, format!("must be finite and in (0, {hi}]")));
    }
    Ok(())
}

fn check_size(key: &str, v: u32) -> Result<(), SimError> {
    if !(8..=8192).contains(&v) {
        return Err(bad(key, v, "must be in 8..=8192 pixels"));
    }
    Ok(())
}

/// One Gaussian term of the long-range transport kernel: `weight · N(0, sigma_mm²)` in 2D.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaussianTerm {
    /// Fraction of the channel's global transport carried by this term (terms sum to 1).
    pub weight: f64,
    /// Standard deviation on the subject, in mm.
    pub sigma_mm: f64,
}

/// The normalised long-range transport kernel K, one sum of Gaussians per channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransportKernel {
    pub red: Vec<GaussianTerm>,
    pub green: Vec<GaussianTerm>,
    pub blue: Vec<GaussianTerm>,
}

impl Default for TransportKernel {
    /// Red light travels furthest in skin (least absorbed by haemoglobin and melanin), blue the
    /// least: widths of a few mm for red and 1 to 2 mm for blue.
    ///
    /// Every default term is at least 1 mm wide, so the default checkerboard (period 1.6 mm on
    /// the subject) leaks K̂(f) < 0.1 % of the global transport into "direct" and the
    /// simulator's ground truth is what Nayar separation can recover at that period. Real skin
    /// also scatters over sub-millimetre distances; add narrower terms to study that frequency
    /// dependence (the manifest records K̂ at the pattern frequency per channel).
    fn default() -> Self {
        let t = |weight, sigma_mm| GaussianTerm { weight, sigma_mm };
        Self {
            red: vec![t(0.5, 1.2), t(0.35, 2.2), t(0.15, 4.0)],
            green: vec![t(0.6, 1.0), t(0.3, 1.8), t(0.1, 3.0)],
            blue: vec![t(0.7, 1.0), t(0.25, 1.4), t(0.05, 2.0)],
        }
    }
}

impl TransportKernel {
    /// The terms of channel 0 (R), 1 (G) or 2 (B).
    pub fn channel(&self, channel: SceneChannel) -> &[GaussianTerm] {
        match channel {
            SceneChannel::Red => &self.red,
            SceneChannel::Green => &self.green,
            SceneChannel::Blue => &self.blue,
        }
    }

    /// The continuous kernel's modulation transfer K̂(f) = Σ wᵢ·exp(−2π²σᵢ²f²) at a spatial
    /// frequency in cycles per mm: the fraction of the global transport that a pattern of period
    /// 1/f fails to average out (it leaks into "direct" in a separation).
    pub fn mtf(&self, channel: SceneChannel, freq_per_mm: f64) -> f64 {
        let a = 2.0 * std::f64::consts::PI * std::f64::consts::PI * freq_per_mm * freq_per_mm;
        self.channel(channel)
            .iter()
            .map(|t| t.weight * (-a * t.sigma_mm * t.sigma_mm).exp())
            .sum()
    }

    /// Checks weights (non-negative, summing to 1) and widths (positive, at most 50 mm).
    pub fn validate(&self) -> Result<(), SimError> {
        for ch in SceneChannel::ALL {
            let name = ch.name();
            let terms = self.channel(ch);
            if terms.is_empty() {
                return Err(bad(
                    format!("scene.kernel.{name}"),
                    "[]",
                    "needs at least one Gaussian term",
                ));
            }
            let mut sum = 0.0;
            for (i, t) in terms.iter().enumerate() {
                check_range(
                    &format!("scene.kernel.{name}[{i}].weight"),
                    t.weight,
                    0.0,
                    1.0,
                )?;
                check_positive(
                    &format!("scene.kernel.{name}[{i}].sigma_mm"),
                    t.sigma_mm,
                    50.0,
                )?;
                sum += t.weight;
            }
            if (sum - 1.0).abs() > 1e-6 {
                return Err(bad(
                    format!("scene.kernel.{name}"),
                    format!("weights summing to {sum}"),
                    "the kernel is normalised: weights must sum to 1",
                ));
            }
        }
        Ok(())
    }
}

/// A colour channel of the scene (the subject's spectral bands).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneChannel {
    Red,
    Green,
    Blue,
}

impl SceneChannel {
    /// R, G, B in order.
    pub const ALL: [SceneChannel; 3] = [Self::Red, Self::Green, Self::Blue];

    /// 0, 1, 2.
    pub fn index(self) -> usize {
        match self {
            Self::Red => 0,
            Self::Green => 1,
            Self::Blue => 2,
        }
    }

    /// "red", "green", "blue" (as in the settings keys).
    pub fn name(self) -> &'static str {
        match self {
            Self::Red => "red",
            Self::Green => "green",
            Self::Blue => "blue",
        }
    }
}

/// Skin parameters of one region, per channel R, G, B.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkinParams {
    /// Direct (local, shallow) reflectance ρd that survives the cross-polariser.
    pub direct_rgb: [f64; 3],
    /// Global albedo t² (fraction of light re-emerging after long-range transport).
    pub global_albedo_rgb: [f64; 3],
}

impl SkinParams {
    const fn new(direct_rgb: [f64; 3], global_albedo_rgb: [f64; 3]) -> Self {
        Self {
            direct_rgb,
            global_albedo_rgb,
        }
    }

    fn validate(&self, key: &str) -> Result<(), SimError> {
        for c in 0..3 {
            let d = self.direct_rgb[c];
            let g = self.global_albedo_rgb[c];
            check_range(&format!("{key}.direct_rgb[{c}]"), d, 0.0, 1.0)?;
            check_range(&format!("{key}.global_albedo_rgb[{c}]"), g, 0.0, 1.0)?;
            if d + g > 1.0 {
                return Err(bad(
                    format!("{key}[{c}]"),
                    format!("direct {d} + global {g}"),
                    "a passive surface cannot return more light than it receives (sum ≤ 1)",
                ));
            }
        }
        Ok(())
    }
}

/// The subject's outline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneShape {
    /// The face-like subject: an ellipse with regions, on the dark `background`.
    #[default]
    Face,
    /// A phantom: `skin` fills the whole projector frame, with no regions and no background.
    /// Light that a face's outline would cut off within a diffusion length of the middle
    /// (red's reaches 30 mm) stays in the medium, as in a phantom larger than the view.
    Slab,
    /// A close-up of a face: skin fills the frame in three horizontal bands, `forehead` above
    /// 37.5 % of the height, `cheeks` to 62.5 %, plain `skin` (the chin) below; no background.
    /// Each band is wide enough for a line profile across it away from the others.
    Bands,
}

/// The synthetic face-like subject (see docs/simulator.md for the layout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneSettings {
    /// Size of one projector pixel on the subject plane, in mm.
    pub pitch_mm_per_px: f64,
    /// What the projector lights: a face on a dark background, or a slab of plain skin.
    pub shape: SceneShape,
    /// Relative amplitude of the smooth low-frequency variation over the face (0 = flat regions).
    pub variation_amplitude: f64,
    /// Everything outside the face (must stay dark: total reflectance ≤ 0.02).
    pub background: SkinParams,
    /// The face outside any sub-region.
    pub skin: SkinParams,
    pub forehead: SkinParams,
    pub cheeks: SkinParams,
    pub lips: SkinParams,
    pub eyebrows: SkinParams,
    pub mole: SkinParams,
    /// Long-range transport kernel (replaced per channel in two-layer mode).
    pub kernel: TransportKernel,
    /// Physically based two-layer skin, opt-in: when present, each channel's kernel, the plain
    /// skin's direct reflectance and global albedo come from it (see [`super::skin`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub two_layer: Option<super::skin::TwoLayerSkin>,
}

impl Default for SceneSettings {
    fn default() -> Self {
        Self {
            pitch_mm_per_px: 0.1,
            shape: SceneShape::Face,
            variation_amplitude: 0.06,
            background: SkinParams::new([0.005, 0.005, 0.005], [0.001, 0.001, 0.001]),
            skin: SkinParams::new([0.16, 0.10, 0.075], [0.46, 0.26, 0.17]),
            forehead: SkinParams::new([0.18, 0.115, 0.085], [0.48, 0.29, 0.19]),
            cheeks: SkinParams::new([0.15, 0.085, 0.07], [0.47, 0.21, 0.15]),
            lips: SkinParams::new([0.13, 0.05, 0.05], [0.36, 0.10, 0.09]),
            eyebrows: SkinParams::new([0.05, 0.035, 0.03], [0.06, 0.04, 0.03]),
            mole: SkinParams::new([0.07, 0.045, 0.035], [0.14, 0.07, 0.05]),
            kernel: TransportKernel::default(),
            two_layer: None,
        }
    }
}

impl SceneSettings {
    /// Checks ranges, energy conservation and a dark background.
    pub fn validate(&self) -> Result<(), SimError> {
        check_positive("scene.pitch_mm_per_px", self.pitch_mm_per_px, 10.0)?;
        check_range(
            "scene.variation_amplitude",
            self.variation_amplitude,
            0.0,
            0.3,
        )?;
        for (key, p) in [
            ("scene.background", &self.background),
            ("scene.skin", &self.skin),
            ("scene.forehead", &self.forehead),
            ("scene.cheeks", &self.cheeks),
            ("scene.lips", &self.lips),
            ("scene.eyebrows", &self.eyebrows),
            ("scene.mole", &self.mole),
        ] {
            p.validate(key)?;
        }
        for c in 0..3 {
            let total = self.background.direct_rgb[c] + self.background.global_albedo_rgb[c];
            if total > 0.02 {
                return Err(bad(
                    format!("scene.background[{c}]"),
                    total,
                    "the background must be dark (direct + global ≤ 0.02) to end up in the mask",
                ));
            }
        }
        if let Some(t) = &self.two_layer {
            t.validate()?;
        }
        self.kernel.validate()
    }
}

/// The simulated projector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimProjectorSettings {
    pub width: u32,
    pub height: u32,
    /// True power-law gamma from drive value to light (binary 0/255 patterns do not see it).
    pub gamma: f64,
    /// Light emitted by a pixel driven at 0, as a fraction of a pixel driven at 255.
    pub black_level: f64,
    /// Per-channel (R, G, B) emission gain (colour balance of the lamp).
    pub colour_gain_rgb: [f64; 3],
    /// Optical blur of the projector lens on the subject, Gaussian σ in projector pixels.
    pub blur_sigma_px: f64,
    /// Display input lag; used by the device wrapper, not by the optics.
    pub input_lag_ms: f64,
}

impl Default for SimProjectorSettings {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            gamma: 2.2,
            black_level: 0.02,
            colour_gain_rgb: [1.0, 1.0, 1.0],
            blur_sigma_px: 0.5,
            input_lag_ms: 100.0,
        }
    }
}

impl SimProjectorSettings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        check_size("projector.width", self.width)?;
        check_size("projector.height", self.height)?;
        check_range("projector.gamma", self.gamma, 0.1, 10.0)?;
        if !self.black_level.is_finite() || !(0.0..0.5).contains(&self.black_level) {
            return Err(bad(
                "projector.black_level",
                self.black_level,
                "must be in [0, 0.5)",
            ));
        }
        for c in 0..3 {
            check_positive(
                &format!("projector.colour_gain_rgb[{c}]"),
                self.colour_gain_rgb[c],
                10.0,
            )?;
        }
        check_range("projector.blur_sigma_px", self.blur_sigma_px, 0.0, 20.0)?;
        check_range("projector.input_lag_ms", self.input_lag_ms, 0.0, 10_000.0)?;
        Ok(())
    }
}

/// The simulated camera and its sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimCameraSettings {
    pub width: u32,
    pub height: u32,
    /// 1 (mono) or 3 (R, G, B).
    pub channels: u32,
    /// Exposure the ground truth is rendered for (captures may use another one).
    pub exposure_us: f64,
    /// Photo-electrons per µs of exposure for a subject radiance of 1 (a white-lit perfect
    /// diffuser) in a channel of relative response 1.
    pub electrons_per_unit_radiance_per_us: f64,
    /// Relative response (quantum efficiency × filter) of the R, G, B channels.
    pub response_rgb: [f64; 3],
    /// Spectral weights of a mono sensor over the scene's R, G, B bands.
    pub mono_weights_rgb: [f64; 3],
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// Conversion gain, DN per electron.
    pub gain_dn_per_e: f64,
    /// Black offset added to every pixel, DN.
    pub black_offset_dn: f64,
    /// ADC bit depth; values saturate at 2^bit_depth − 1.
    pub bit_depth: u32,
    /// Response nonlinearity k: signal DN' = DN·(1 + k·DN/full_scale) (0 = linear).
    pub nonlinearity_k: f64,
    /// Camera optical blur, Gaussian σ in camera pixels.
    pub blur_sigma_px: f64,
    /// Samples per camera pixel along each axis when integrating the pixel footprint.
    pub supersample: u32,
    /// Turns photon and read noise off (quantisation and saturation stay).
    pub noise_free: bool,
    /// Rounds every sample to an integer DN, as an ADC does. Off, a noise-free camera reports
    /// the sensor's mean output (still clamped to the ADC's range): what averaging many frames
    /// converges to when their noise dithers the rounding. Without noise the rounding of a
    /// flat region is common to its pixels and never averages out.
    pub quantise: bool,
}

impl Default for SimCameraSettings {
    fn default() -> Self {
        Self {
            width: 512,
            height: 384,
            channels: 3,
            exposure_us: 10_000.0,
            electrons_per_unit_radiance_per_us: 1.6,
            response_rgb: [1.0, 1.35, 1.9],
            mono_weights_rgb: [0.4, 0.7, 0.5],
            read_noise_e: 3.0,
            gain_dn_per_e: 0.24,
            black_offset_dn: 64.0,
            bit_depth: 12,
            nonlinearity_k: 0.0,
            blur_sigma_px: 0.6,
            supersample: 2,
            noise_free: false,
            quantise: true,
        }
    }
}

impl SimCameraSettings {
    /// Largest DN the ADC can report, 2^bit_depth − 1.
    pub fn full_scale_dn(&self) -> f64 {
        ((1u64 << self.bit_depth.min(32)) - 1) as f64
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), SimError> {
        check_size("camera.width", self.width)?;
        check_size("camera.height", self.height)?;
        if self.channels != 1 && self.channels != 3 {
            return Err(bad(
                "camera.channels",
                self.channels,
                "must be 1 (mono) or 3 (RGB)",
            ));
        }
        check_positive("camera.exposure_us", self.exposure_us, 1e8)?;
        check_positive(
            "camera.electrons_per_unit_radiance_per_us",
            self.electrons_per_unit_radiance_per_us,
            1e6,
        )?;
        for c in 0..3 {
            check_positive(
                &format!("camera.response_rgb[{c}]"),
                self.response_rgb[c],
                100.0,
            )?;
            check_range(
                &format!("camera.mono_weights_rgb[{c}]"),
                self.mono_weights_rgb[c],
                0.0,
                100.0,
            )?;
        }
        if self.mono_weights_rgb.iter().sum::<f64>() <= 0.0 {
            return Err(bad(
                "camera.mono_weights_rgb",
                format!("{:?}", self.mono_weights_rgb),
                "at least one weight must be positive",
            ));
        }
        check_range("camera.read_noise_e", self.read_noise_e, 0.0, 1e4)?;
        check_positive("camera.gain_dn_per_e", self.gain_dn_per_e, 1e3)?;
        if !(1..=16).contains(&self.bit_depth) {
            return Err(bad("camera.bit_depth", self.bit_depth, "must be in 1..=16"));
        }
        let fs = self.full_scale_dn();
        if !self.black_offset_dn.is_finite()
            || self.black_offset_dn < 0.0
            || self.black_offset_dn >= fs
        {
            return Err(bad(
                "camera.black_offset_dn",
                self.black_offset_dn,
                format!("must be in [0, {fs}) for a {}-bit sensor", self.bit_depth),
            ));
        }
        check_range("camera.nonlinearity_k", self.nonlinearity_k, -0.5, 1.0)?;
        check_range("camera.blur_sigma_px", self.blur_sigma_px, 0.0, 20.0)?;
        if !(1..=8).contains(&self.supersample) {
            return Err(bad(
                "camera.supersample",
                self.supersample,
                "must be in 1..=8",
            ));
        }
        Ok(())
    }

    /// The same camera with electrons-per-radiance and gain rescaled (inversely, so every DN
    /// level, the ground truth and saturation stay where they are) such that a noise-free signal
    /// of `white_dn` DN above the offset has a relative noise (RMS / signal) of `relative_noise`,
    /// counting photon noise, read noise and quantisation (1/√12 DN):
    ///
    /// `ε²·D² = D²/N + D²·r²/N² + 1/12` with `D = white_dn`, `r = read_noise_e`, solved for the
    /// electron count `N`, then `gain = D/N`. Nonlinearity is ignored. Fails when quantisation
    /// alone is noisier than asked or the result leaves the valid ranges.
    pub fn with_relative_noise(
        &self,
        relative_noise: f64,
        white_dn: f64,
    ) -> Result<Self, SimError> {
        check_positive("relative_noise", relative_noise, 1.0)?;
        check_positive("white_dn", white_dn, self.full_scale_dn())?;
        let c = relative_noise * relative_noise - 1.0 / (12.0 * white_dn * white_dn);
        if c <= 0.0 {
            return Err(bad(
                "relative_noise",
                relative_noise,
                format!("quantisation alone gives more than that at {white_dn} DN"),
            ));
        }
        let r2 = self.read_noise_e * self.read_noise_e;
        // u = 1/N solves r²u² + u − c = 0 (the positive root; u = c without read noise).
        let u = if r2 > 0.0 {
            (-1.0 + (1.0 + 4.0 * r2 * c).sqrt()) / (2.0 * r2)
        } else {
            c
        };
        let electrons = 1.0 / u;
        let old_electrons = white_dn / self.gain_dn_per_e;
        let scale = electrons / old_electrons;
        let mut out = self.clone();
        out.electrons_per_unit_radiance_per_us *= scale;
        out.gain_dn_per_e /= scale;
        out.noise_free = false;
        out.validate()?;
        Ok(out)
    }
}

/// Where the camera looks: the camera-from-projector homography.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometrySettings {
    /// 3×3 row-major homography from projector pixel coordinates to camera pixel coordinates
    /// (continuous coordinates: pixel (i, j) covers [i, i+1)×[j, j+1), its centre is at +0.5).
    pub camera_from_projector: [[f64; 3]; 3],
}

impl Default for GeometrySettings {
    /// Projector centre (320, 240) → camera centre (256, 192) plus a sub-pixel offset, scale
    /// 1.1 camera px per projector px, 3° rotation and a mild keystone.
    fn default() -> Self {
        Self {
            camera_from_projector: default_homography(
                (320.0, 240.0),
                (256.0 + 0.37, 192.0 - 0.21),
                1.1,
                3.0,
                [2.0e-5, -1.5e-5],
            ),
        }
    }
}

/// Builds `T(camera centre) · P · R(rot) · S(scale) · T(−projector centre)` where P is a small
/// projective term acting on centred coordinates.
pub fn default_homography(
    projector_centre: (f64, f64),
    camera_centre: (f64, f64),
    scale: f64,
    rotation_deg: f64,
    perspective: [f64; 2],
) -> [[f64; 3]; 3] {
    let (s, c) = rotation_deg.to_radians().sin_cos();
    let a = [
        [scale * c, -scale * s, 0.0],
        [scale * s, scale * c, 0.0],
        [perspective[0], perspective[1], 1.0],
    ];
    let t_in = [
        [1.0, 0.0, -projector_centre.0],
        [0.0, 1.0, -projector_centre.1],
        [0.0, 0.0, 1.0],
    ];
    let t_out = [
        [1.0, 0.0, camera_centre.0],
        [0.0, 1.0, camera_centre.1],
        [0.0, 0.0, 1.0],
    ];
    mat_mul(&t_out, &mat_mul(&a, &t_in))
}

/// 3×3 matrix product.
pub fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

impl GeometrySettings {
    /// Checks that the homography is finite and invertible (the camera-side checks need the
    /// camera size and are done by `SimConfig::validate`).
    pub fn validate(&self) -> Result<(), SimError> {
        let m = &self.camera_from_projector;
        if m.iter().flatten().any(|v| !v.is_finite()) {
            return Err(bad(
                "geometry.camera_from_projector",
                format!("{m:?}"),
                "all entries must be finite",
            ));
        }
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        let norm: f64 = m.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
        if det.abs() <= 1e-12 * norm * norm * norm {
            return Err(bad(
                "geometry.camera_from_projector",
                format!("{m:?}"),
                format!("the homography is singular (det = {det:e})"),
            ));
        }
        Ok(())
    }
}

/// Failures injected per capture, for the capture loop to detect.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultSettings {
    /// Probability that a capture delivers no frame.
    pub drop_probability: f64,
    /// Probability that a capture re-delivers the previous buffer.
    pub stale_probability: f64,
    /// Probability that a capture's frame arrives `late_ms` late.
    pub late_probability: f64,
    /// How late a late frame arrives, ms: longer than the capture loop's receive timeout.
    pub late_ms: f64,
    /// The camera goes away (unplugged) after this many exposures, the last one's frame still
    /// unread: every later call fails.
    pub disconnect_after: Option<u64>,
}

impl Default for FaultSettings {
    fn default() -> Self {
        Self {
            drop_probability: 0.0,
            stale_probability: 0.0,
            late_probability: 0.0,
            late_ms: 1000.0,
            disconnect_after: None,
        }
    }
}

impl FaultSettings {
    /// Probabilities in [0, 1], summing to at most 1.
    pub fn validate(&self) -> Result<(), SimError> {
        check_range("faults.drop_probability", self.drop_probability, 0.0, 1.0)?;
        check_range("faults.stale_probability", self.stale_probability, 0.0, 1.0)?;
        check_range("faults.late_probability", self.late_probability, 0.0, 1.0)?;
        check_range("faults.late_ms", self.late_ms, 0.0, 600_000.0)?;
        let sum = self.drop_probability + self.stale_probability + self.late_probability;
        if sum > 1.0 {
            return Err(bad(
                "faults",
                format!(
                    "drop {} + stale {} + late {}",
                    self.drop_probability, self.stale_probability, self.late_probability
                ),
                "probabilities must sum to at most 1",
            ));
        }
        Ok(())
    }
}
