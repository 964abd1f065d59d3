//! Physically based skin for the simulator (opt-in): a two-layer model per colour channel —
//! a top slab (epidermis-like) over a semi-infinite layer (dermis-like) — from which each
//! channel's transport kernel, global albedo and direct reflectance are derived.
//!
//! Per channel, with `m = TwoLayer::index_matched(top, thickness, bottom, boundary)`:
//! - the transport kernel is the normalised radial **indirect** profile `I(r)/Î(0)` of `m`
//!   (the light that crossed the top layer), tabulated in r and point-sampled on the projector
//!   grid in mm, truncated at the radius holding `1 − energy_cutoff` of its light (at most
//!   `max_radius_mm`), then renormalised to sum 1;
//! - the plain-skin global albedo `t²` is the indirect total `Î(0)` and its direct reflectance
//!   `ρd` is the top layer's total reflectance `R1`;
//! - every other face region is scaled by the same per-channel factors (`R1/ρd_skin` for direct,
//!   `Î(0)/t²_skin` for global), so the regions keep their relative variation; the background
//!   is left as configured.
//!
//! With `direct_spread` (the default) the direct light gets a kernel of its own,
//! `Kd(r) = R1(r)/R1`: the top slab's reflectance profile (the model's slab, with its
//! index-matched bottom face), point-sampled at the projector pixels' centres like the indirect
//! kernel (not averaged over their area: see [`direct_kernel`]), truncated like it and
//! renormalised to sum 1. A line profile on the
//! simulated subject is then the model's `TwoLayer::line_profile` (blurred by the optics). With
//! `direct_spread = false` the direct light is local (ρd·E), as before: `R1·line + I_line(x)`.

use serde::{Deserialize, Serialize};

use super::settings::{SceneChannel, SceneSettings, SkinParams};
use super::SimError;
use crate::model::hankel::HankelQuadrature;
use crate::model::transport::{skin_table, TransportError, TransportKernel};
use crate::model::{Boundary, Medium, SlabDiffusion, TwoLayer};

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

/// The boundary model of the two-layer skin (see [`crate::model::Boundary`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SkinBoundary {
    /// Extrapolated boundary, exitance = flux (Jensen et al. 2001).
    #[default]
    Classical,
    /// Exact Fresnel moments, exitance from fluence and flux (Kienle & Patterson 1997).
    PartialCurrent,
}

impl SkinBoundary {
    /// The model's boundary.
    pub fn model(self) -> Boundary {
        match self {
            Self::Classical => Boundary::Classical,
            Self::PartialCurrent => Boundary::PartialCurrent,
        }
    }
}

/// Where the two-layer skin's kernels (R̂1 and Î, and so R1 and Î(0)) come from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KernelSource {
    /// The diffusion models (`model::TwoLayer`): the fitter's own, so a fit of them is exact.
    #[default]
    Diffusion,
    /// The built-in Monte Carlo transport table (`model::transport::skin_table`: g = 0.9,
    /// η = 1.4), which the diffusion fit does not invert.
    Transport,
}

impl KernelSource {
    /// "diffusion" or "transport".
    pub fn name(self) -> &'static str {
        match self {
            Self::Diffusion => "diffusion",
            Self::Transport => "transport",
        }
    }
}

/// Both layers' optical coefficients for one colour channel, 1/mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoLayerChannel {
    /// Top layer absorption σa, 1/mm.
    pub top_sigma_a_per_mm: f64,
    /// Top layer reduced scattering σ's, 1/mm.
    pub top_sigma_s_prime_per_mm: f64,
    /// Bottom (semi-infinite) layer absorption σa, 1/mm.
    pub bottom_sigma_a_per_mm: f64,
    /// Bottom layer reduced scattering σ's, 1/mm.
    pub bottom_sigma_s_prime_per_mm: f64,
}

/// The `[scene.two_layer]` table: present = two-layer mode on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwoLayerSkin {
    /// Top layer thickness, mm.
    pub thickness_mm: f64,
    /// Refractive index of both layers against air.
    pub eta: f64,
    /// Boundary model of both layers' faces (diffusion kernels only).
    pub boundary: SkinBoundary,
    /// Where every medium's kernels come from.
    pub kernels: KernelSource,
    /// Coefficients of the red channel.
    pub red: TwoLayerChannel,
    /// Coefficients of the green channel.
    pub green: TwoLayerChannel,
    /// Coefficients of the blue channel.
    pub blue: TwoLayerChannel,
    /// Largest kernel radius, mm (the FFT grid grows with it).
    pub max_radius_mm: f64,
    /// The kernel ends where the light left outside falls below this fraction of Î(0), or where
    /// the last millimetre of radius holds less than that (the same for the direct kernel,
    /// against R1).
    pub energy_cutoff: f64,
    /// Render the top layer's own spread R1(r) (`true`), or keep the direct light local, ρd·E
    /// (`false`, the simulator before the direct kernel existed).
    pub direct_spread: bool,
    /// The forehead's own layers (absent: plain skin's, scaled by the region's ratios).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forehead: Option<TwoLayerMedia>,
    /// The cheeks' own layers (absent: plain skin's, scaled by the region's ratios).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cheeks: Option<TwoLayerMedia>,
}

/// One region's own two-layer medium: its coefficients per channel (thickness, η and
/// boundary are the skin's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoLayerMedia {
    pub red: TwoLayerChannel,
    pub green: TwoLayerChannel,
    pub blue: TwoLayerChannel,
}

fn of_channel(channel: SceneChannel, rgb: [&TwoLayerChannel; 3]) -> &TwoLayerChannel {
    rgb[channel.index()]
}

impl TwoLayerMedia {
    /// The coefficients of one channel.
    pub fn channel(&self, channel: SceneChannel) -> &TwoLayerChannel {
        of_channel(channel, [&self.red, &self.green, &self.blue])
    }
}

/// The config key of a medium's channel (`region` indexes [`crate::sim::scene::REGIONS`]).
fn medium_key(region: usize, ch: SceneChannel) -> String {
    match region {
        0 => format!("scene.two_layer.{}", ch.name()),
        r => format!(
            "scene.two_layer.{}.{}",
            crate::sim::scene::REGIONS[r],
            ch.name()
        ),
    }
}

/// The media of a two-layer scene: plain skin first, then each region with its own layers.
/// Regions index [`crate::sim::scene::REGIONS`].
pub fn media_of(skin: &TwoLayerSkin) -> Vec<(usize, TwoLayerMedia)> {
    let base = TwoLayerMedia {
        red: skin.red,
        green: skin.green,
        blue: skin.blue,
    };
    let mut out = vec![(0, base)];
    for (region, m) in [(1, &skin.forehead), (2, &skin.cheeks)] {
        if let Some(m) = m {
            out.push((region, *m));
        }
    }
    out
}

impl Default for TwoLayerSkin {
    /// `epi/Skin1` of `skinrig model compare`: a 0.5 mm epidermis-like slab (σa = 0.3,
    /// σ's = 4.0 /mm in every channel) over Jensen et al.'s (2001) Skin1 (σ's = 0.74, 0.88,
    /// 1.01 /mm; σa = 0.032, 0.17, 0.48 /mm for R, G, B), η = 1.3.
    fn default() -> Self {
        let ch = |sp: f64, sa: f64| TwoLayerChannel {
            top_sigma_a_per_mm: 0.3,
            top_sigma_s_prime_per_mm: 4.0,
            bottom_sigma_a_per_mm: sa,
            bottom_sigma_s_prime_per_mm: sp,
        };
        Self {
            thickness_mm: 0.5,
            eta: 1.3,
            boundary: SkinBoundary::Classical,
            kernels: KernelSource::Diffusion,
            red: ch(0.74, 0.032),
            green: ch(0.88, 0.17),
            blue: ch(1.01, 0.48),
            max_radius_mm: 20.0,
            energy_cutoff: 1e-5,
            direct_spread: true,
            forehead: None,
            cheeks: None,
        }
    }
}

impl TwoLayerSkin {
    /// The coefficients of one channel.
    pub fn channel(&self, channel: SceneChannel) -> &TwoLayerChannel {
        of_channel(channel, [&self.red, &self.green, &self.blue])
    }

    /// The two-layer model of one channel.
    pub fn model(&self, channel: SceneChannel) -> Result<TwoLayer, SimError> {
        let key = format!("scene.two_layer.{}", channel.name());
        channel_model(
            self.channel(channel),
            self.thickness_mm,
            self.eta,
            self.boundary,
            &key,
        )
    }

    /// The continuous kernels of one channel of plain skin, from [`TwoLayerSkin::kernels`].
    pub fn kernel(&self, channel: SceneChannel) -> Result<SkinKernel, SimError> {
        let key = format!("scene.two_layer.{}", channel.name());
        channel_kernel(self.channel(channel), self, &key)
    }

    /// Range checks (the models' own checks run when the rig is built).
    pub fn validate(&self) -> Result<(), SimError> {
        let pos = |key: &str, v: f64, hi: f64| {
            if !v.is_finite() || v <= 0.0 || v > hi {
                return Err(bad(key, v, format!("must be finite and in (0, {hi}]")));
            }
            Ok(())
        };
        pos("scene.two_layer.thickness_mm", self.thickness_mm, 10.0)?;
        pos("scene.two_layer.max_radius_mm", self.max_radius_mm, 200.0)?;
        pos("scene.two_layer.energy_cutoff", self.energy_cutoff, 0.5)?;
        if !self.eta.is_finite() || !(1.0..=2.0).contains(&self.eta) {
            return Err(bad("scene.two_layer.eta", self.eta, "must be in [1, 2]"));
        }
        for (region, media) in media_of(self) {
            for ch in SceneChannel::ALL {
                let c = media.channel(ch);
                let key = medium_key(region, ch);
                for (name, v) in [
                    ("top_sigma_a_per_mm", c.top_sigma_a_per_mm),
                    ("top_sigma_s_prime_per_mm", c.top_sigma_s_prime_per_mm),
                    ("bottom_sigma_a_per_mm", c.bottom_sigma_a_per_mm),
                    ("bottom_sigma_s_prime_per_mm", c.bottom_sigma_s_prime_per_mm),
                ] {
                    if !v.is_finite() || !(0.0..=1000.0).contains(&v) {
                        return Err(bad(format!("{key}.{name}"), v, "must be in [0, 1000] /mm"));
                    }
                }
                // The semi-infinite layer needs absorption, or its kernel never decays.
                if c.bottom_sigma_a_per_mm <= 0.0 {
                    return Err(bad(
                        format!("{key}.bottom_sigma_a_per_mm"),
                        c.bottom_sigma_a_per_mm,
                        "must be > 0 (a non-absorbing half-space has an unbounded kernel)",
                    ));
                }
                // A medium outside the table is a config error, not a failure at render time.
                if self.kernels == KernelSource::Transport {
                    transport_kernel(c, self.thickness_mm, self.eta, &key)?;
                }
            }
        }
        Ok(())
    }
}

/// The true two-layer parameters of one channel and what the simulator made of them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwoLayerTruth {
    /// "red", "green" or "blue".
    pub channel: String,
    /// Top layer σa, 1/mm.
    pub top_sigma_a_per_mm: f64,
    /// Top layer σ's, 1/mm.
    pub top_sigma_s_prime_per_mm: f64,
    /// Top layer thickness, mm.
    pub thickness_mm: f64,
    /// Bottom layer σa, 1/mm.
    pub bottom_sigma_a_per_mm: f64,
    /// Bottom layer σ's, 1/mm.
    pub bottom_sigma_s_prime_per_mm: f64,
    /// Refractive index of both layers.
    pub eta: f64,
    /// Boundary model.
    pub boundary: SkinBoundary,
    /// Where the kernels came from (`diffusion` in manifests written before the choice).
    #[serde(default)]
    pub kernels: KernelSource,
    /// R1: the top layer's total reflectance = plain skin's direct reflectance ρd.
    pub direct_reflectance: f64,
    /// Î(0) = T1T1'R2/(1 − R1'R2) = plain skin's global albedo t².
    pub indirect_reflectance: f64,
    /// Scale applied to every face region's configured direct reflectance.
    pub direct_scale: f64,
    /// Scale applied to every face region's configured global albedo.
    pub global_scale: f64,
    /// Truncation radius of the sampled kernel, mm.
    pub kernel_radius_mm: f64,
    /// Share of Î(0) inside the truncation radius (the sampled kernel is renormalised to 1).
    pub kernel_energy_in_radius: f64,
    /// Whether the direct light was spread by the top layer's kernel R1(r)/R1 (false: local, and
    /// in manifests written before the direct kernel existed).
    #[serde(default)]
    pub direct_spread: bool,
    /// Truncation radius of the sampled direct kernel, mm (absent when the direct light is
    /// local).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direct_kernel_radius_mm: Option<f64>,
    /// Share of R1 inside the direct kernel's radius, as the point-sampled sum of R1(r) (the
    /// sampled kernel is renormalised to 1, so the direct total is R1 exactly).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direct_kernel_energy_in_radius: Option<f64>,
}

/// The index-matched two-layer model of one channel's coefficients (`key` names them in errors).
fn channel_model(
    c: &TwoLayerChannel,
    thickness_mm: f64,
    eta: f64,
    boundary: SkinBoundary,
    key: &str,
) -> Result<TwoLayer, SimError> {
    let top = Medium::new(c.top_sigma_a_per_mm, c.top_sigma_s_prime_per_mm, eta)
        .map_err(|e| bad(format!("{key}.top"), format!("{c:?}"), e.to_string()))?;
    let bottom = Medium::new(c.bottom_sigma_a_per_mm, c.bottom_sigma_s_prime_per_mm, eta)
        .map_err(|e| bad(format!("{key}.bottom"), format!("{c:?}"), e.to_string()))?;
    TwoLayer::index_matched(top, thickness_mm, bottom, boundary.model())
        .map_err(|e| bad(key, format!("{c:?}"), e.to_string()))
}

impl TwoLayerTruth {
    /// The layers' coefficients and the key that names them in errors.
    fn layers(&self) -> (TwoLayerChannel, String) {
        let c = TwoLayerChannel {
            top_sigma_a_per_mm: self.top_sigma_a_per_mm,
            top_sigma_s_prime_per_mm: self.top_sigma_s_prime_per_mm,
            bottom_sigma_a_per_mm: self.bottom_sigma_a_per_mm,
            bottom_sigma_s_prime_per_mm: self.bottom_sigma_s_prime_per_mm,
        };
        (c, format!("truth.two_layer.{}", self.channel))
    }

    /// The diffusion model of these true layers (as [`TwoLayerSkin::model`] built it).
    pub fn model(&self) -> Result<TwoLayer, SimError> {
        let (c, key) = self.layers();
        channel_model(&c, self.thickness_mm, self.eta, self.boundary, &key)
    }

    /// The kernels the simulator rendered these layers with (the diffusion model or the
    /// transport table, as [`TwoLayerTruth::kernels`] says).
    pub fn kernel(&self) -> Result<SkinKernel, SimError> {
        let (c, key) = self.layers();
        match self.kernels {
            KernelSource::Diffusion => self.model().map(|m| SkinKernel::Diffusion(Box::new(m))),
            KernelSource::Transport => {
                transport_kernel(&c, self.thickness_mm, self.eta, &key).map(SkinKernel::Transport)
            }
        }
    }
}

/// The direct (top-layer) kernel `Kd = R1(r)/R1` sampled on the projector grid.
#[derive(Debug, Clone)]
pub struct RadialKernel {
    /// Kernel half-size in projector pixels.
    pub radius_px: usize,
    /// `(2r+1)²` taps, row-major, summing to 1.
    pub taps: Vec<f64>,
    /// Truncation radius, mm (`radius_px·pitch`).
    pub radius_mm: f64,
    /// `Σ p²·R1(r)` over the pixels of the disc, divided by R1.
    pub energy_in_radius: f64,
}

/// Samples the top slab's reflectance profile as a kernel (its diffusion solution: the stack
/// weighs it by a thin top's share ρ, which leaves its shape alone): the truncation radius from a radial
/// table of R(r) (trapezoid at pitch/20, out to `max_radius_mm`), then `p²·R(r)` at each pixel's
/// centre within it, computed on one octant and mirrored (the profile is radial and the pixel
/// grid has the square's eight symmetries).
///
/// Point samples, as the rest of the simulator takes the subject: the white target's radiance is
/// the illumination's samples themselves and the indirect kernel is point-sampled, so a tap set
/// whose sums are the continuous kernel's moments makes the face's response the continuous
/// R1(r) convolved with whatever the white target sees. R1(r) is analytic, with its nearest
/// complex singularity one transport length (≈ 2.3 px at 0.1 mm) off the real axis, so the
/// rectangle rule's error — the kernel's transform at the grid's first alias, 2π/p — is about
/// e^{−2π·2.3} ≈ 10⁻⁶ of the total and of ⟨r²⟩. Regression: averaging over each pixel's area
/// (what this did before) convolved the direct light with the pixel box, adding p²/12 per axis
/// that the white target's LSF does not have; the face's line profile was then wider than the
/// model ∗ LSF by 9 % of the LSF's variance, and the checkerboard's direct part smaller.
pub fn direct_kernel(
    slab: SlabDiffusion<'_>,
    pitch_mm: f64,
    max_radius_mm: f64,
    energy_cutoff: f64,
    key: &str,
) -> Result<RadialKernel, SimError> {
    let r1 = slab.total_reflectance();
    if !(r1.is_finite() && r1 > 0.0) {
        return Err(bad(
            key,
            r1,
            "the top layer reflects nothing: no direct kernel to sample (set direct_spread = false)",
        ));
    }
    // The whole table out to max_radius_mm (cheap: closed-form image sums), and the radius
    // holding 1 − energy_cutoff of its own integral. Against the table's integral rather than
    // the closed-form R1: the truncated image sum integrates to R1 only within its truncation
    // bound (0.2 % for thin, absorbing slabs), which would otherwise stop the kernel early.
    let two_pi = 2.0 * std::f64::consts::PI;
    let h = pitch_mm / 20.0;
    let n_max = (max_radius_mm / h).ceil() as usize;
    let mut prev = slab.reflectance_r(0.0).max(0.0);
    let mut cums = Vec::with_capacity(n_max + 1);
    let mut cum = 0.0f64;
    cums.push(0.0);
    for k in 1..=n_max {
        let (ra, rb) = ((k - 1) as f64 * h, k as f64 * h);
        let v = slab.reflectance_r(rb).max(0.0);
        cum += 0.5 * (prev * ra + v * rb) * two_pi * h;
        prev = v;
        cums.push(cum);
    }
    let k_end = cums
        .iter()
        .position(|&c| c >= (1.0 - energy_cutoff) * cum)
        .unwrap_or(n_max);
    let radius_mm = (k_end as f64 * h).min(max_radius_mm);
    let radius_px = ((radius_mm / pitch_mm).ceil() as usize).max(1);
    if radius_px > super::transport::MAX_FFT_AXIS {
        return Err(bad(
            "scene.two_layer.max_radius_mm",
            max_radius_mm,
            format!("the direct kernel needs {radius_px} px at pitch {pitch_mm} mm/px"),
        ));
    }
    let rmax = radius_px as f64 * pitch_mm;
    let side = 2 * radius_px + 1;
    let mut taps = vec![0.0f64; side * side];
    let c = radius_px as isize;
    for i in 0..=radius_px {
        for j in 0..=i {
            let (x, y) = (i as f64 * pitch_mm, j as f64 * pitch_mm);
            let r = (x * x + y * y).sqrt();
            let v = if r <= rmax {
                slab.reflectance_r(r).max(0.0) * pitch_mm * pitch_mm
            } else {
                0.0
            };
            let (i, j) = (i as isize, j as isize);
            for (a, b) in [(i, j), (j, i)] {
                for (sa, sb) in [(1, 1), (1, -1), (-1, 1), (-1, -1)] {
                    let (x, y) = ((c + sa * a) as usize, (c + sb * b) as usize);
                    taps[y * side + x] = v;
                }
            }
        }
    }
    let sum: f64 = taps.iter().sum();
    if !(sum.is_finite() && sum > 0.0) {
        return Err(bad(key, sum, "the sampled direct kernel is empty"));
    }
    taps.iter_mut().for_each(|t| *t /= sum);
    Ok(RadialKernel {
        radius_px,
        taps,
        radius_mm: rmax,
        energy_in_radius: sum / r1,
    })
}

/// A channel's sampled kernel, model and truth.
#[derive(Debug, Clone)]
pub struct ChannelSkin {
    /// The diffusion model of the channel's layers (the kernels' source only with
    /// `kernels = "diffusion"`).
    pub model: TwoLayer,
    /// The continuous kernels the taps sample (R̂1 and Î, for K̂(f) and the truth).
    pub kernel: SkinKernel,
    /// Kernel half-size in projector pixels.
    pub radius_px: usize,
    /// `(2r+1)²` taps, row-major, summing to 1.
    pub taps: Vec<f64>,
    /// The direct kernel R1(r)/R1 (`direct_spread`), else `None` (local direct light).
    pub direct: Option<RadialKernel>,
    /// What the manifest records.
    pub truth: TwoLayerTruth,
}

impl ChannelSkin {
    /// K̂(f) of the continuous normalised indirect kernel at `freq_per_mm` cycles/mm.
    pub fn mtf(&self, freq_per_mm: f64) -> f64 {
        self.kernel.indirect_mtf(freq_per_mm)
    }

    /// K̂d(f) = R̂1(2πf)/R1 of the continuous direct kernel at `freq_per_mm` cycles/mm; 1 (a
    /// local reflectance) when the direct light is not spread.
    pub fn direct_mtf(&self, freq_per_mm: f64) -> f64 {
        if self.direct.is_none() {
            return 1.0;
        }
        self.kernel.direct_mtf(freq_per_mm)
    }
}

/// A medium's continuous kernels for one channel: the light that stayed in the top layer,
/// R̂1(k), and the light that crossed it, Î(k) (k in 1/mm).
#[derive(Debug, Clone)]
pub enum SkinKernel {
    /// The diffusion model (boxed: it is six times the table kernel's size).
    Diffusion(Box<TwoLayer>),
    /// The Monte Carlo transport table at the medium.
    Transport(TransportKernel),
}

impl SkinKernel {
    /// R1 = R̂1(0).
    pub fn direct_reflectance(&self) -> f64 {
        match self {
            Self::Diffusion(m) => m.direct_reflectance(),
            Self::Transport(t) => t.direct_reflectance(),
        }
    }

    /// Î(0).
    pub fn indirect_reflectance(&self) -> f64 {
        match self {
            Self::Diffusion(m) => m.indirect_reflectance(),
            Self::Transport(t) => t.indirect_reflectance(),
        }
    }

    /// R̂1(k).
    pub fn direct_hankel(&self, k_per_mm: f64) -> f64 {
        match self {
            Self::Diffusion(m) => m.direct_hankel(k_per_mm),
            Self::Transport(t) => t.direct_hankel(k_per_mm),
        }
    }

    /// Î(k).
    pub fn indirect_hankel(&self, k_per_mm: f64) -> f64 {
        match self {
            Self::Diffusion(m) => m.indirect_hankel(k_per_mm),
            Self::Transport(t) => t.indirect_hankel(k_per_mm),
        }
    }

    /// Î(2πf)/Î(0) (0 for a kernel without light).
    pub fn indirect_mtf(&self, freq_per_mm: f64) -> f64 {
        let i0 = self.indirect_reflectance();
        if i0 > 0.0 {
            self.indirect_hankel(2.0 * std::f64::consts::PI * freq_per_mm) / i0
        } else {
            0.0
        }
    }

    /// R̂1(2πf)/R1 (0 for a top layer without light).
    pub fn direct_mtf(&self, freq_per_mm: f64) -> f64 {
        let r1 = self.direct_reflectance();
        if r1 > 0.0 {
            self.direct_hankel(2.0 * std::f64::consts::PI * freq_per_mm) / r1
        } else {
            0.0
        }
    }
}

/// The built-in transport table's parameter behind one of its axes' names, as the config key.
fn table_key(name: &str) -> &'static str {
    match name {
        "σ's1" => "top_sigma_s_prime_per_mm",
        "σ's2" => "bottom_sigma_s_prime_per_mm",
        "σa1/σ's1" => "top_sigma_a_per_mm",
        "σa2/σ's2" => "bottom_sigma_a_per_mm",
        _ => "thickness_mm",
    }
}

/// One channel's kernels from `skin.kernels` (`key` names the medium's channel in errors).
fn channel_kernel(
    c: &TwoLayerChannel,
    skin: &TwoLayerSkin,
    key: &str,
) -> Result<SkinKernel, SimError> {
    match skin.kernels {
        KernelSource::Diffusion => Ok(SkinKernel::Diffusion(Box::new(channel_model(
            c,
            skin.thickness_mm,
            skin.eta,
            skin.boundary,
            key,
        )?))),
        KernelSource::Transport => {
            transport_kernel(c, skin.thickness_mm, skin.eta, key).map(SkinKernel::Transport)
        }
    }
}

/// The built-in transport table at one channel's layers.
fn transport_kernel(
    c: &TwoLayerChannel,
    thickness_mm: f64,
    eta: f64,
    key: &str,
) -> Result<TransportKernel, SimError> {
    let table =
        skin_table().map_err(|e| bad("scene.two_layer.kernels", "transport", e.to_string()))?;
    let g = table.settings().g;
    table.check_medium(g, eta).map_err(|e| {
        bad(
            "scene.two_layer.eta",
            eta,
            format!(
                "{e} (kernels = \"transport\": set eta = {} or kernels = \"diffusion\")",
                table.settings().eta
            ),
        )
    })?;
    table
        .kernel(
            thickness_mm,
            c.top_sigma_s_prime_per_mm,
            c.top_sigma_a_per_mm,
            c.bottom_sigma_s_prime_per_mm,
            c.bottom_sigma_a_per_mm,
        )
        .map_err(|e| {
            let (field, value) = match &e {
                TransportError::OutOfTable { name, .. } => {
                    let field = table_key(name);
                    let value = match field {
                        "top_sigma_s_prime_per_mm" => c.top_sigma_s_prime_per_mm,
                        "bottom_sigma_s_prime_per_mm" => c.bottom_sigma_s_prime_per_mm,
                        "top_sigma_a_per_mm" => c.top_sigma_a_per_mm,
                        "bottom_sigma_a_per_mm" => c.bottom_sigma_a_per_mm,
                        _ => thickness_mm,
                    };
                    (format!("{key}.{field}"), value)
                }
                _ => ("scene.two_layer.thickness_mm".to_string(), thickness_mm),
            };
            bad(
                field,
                value,
                format!("{e} (the built-in transport table, g = {g}, η = {eta})"),
            )
        })
}

/// Builds the sampled kernels and truth of every medium (plain skin first, then each region
/// with its own layers, as [`media_of`]) at `pitch_mm` per projector pixel.
pub fn build_media(
    skin: &TwoLayerSkin,
    base: &SceneSettings,
    pitch_mm: f64,
) -> Result<Vec<(usize, [ChannelSkin; 3])>, SimError> {
    skin.validate()?;
    media_of(skin)
        .into_iter()
        .map(|(region, media)| Ok((region, build(skin, &media, region, base, pitch_mm)?)))
        .collect()
}

/// Builds the sampled kernel and truth of every channel of one medium at `pitch_mm` per
/// projector pixel. This is where the kernels' source is chosen, for every medium
/// ([`TwoLayerSkin::kernels`]): the diffusion model's radial indirect profile and its top slab's
/// R1(r), or the transport table's Î(k) and R̂1(k) sampled band-limited ([`hankel_kernel`]).
pub fn build(
    skin: &TwoLayerSkin,
    media: &TwoLayerMedia,
    region: usize,
    base: &SceneSettings,
    pitch_mm: f64,
) -> Result<[ChannelSkin; 3], SimError> {
    let one = |ch: SceneChannel| -> Result<ChannelSkin, SimError> {
        let key = medium_key(region, ch);
        let c = media.channel(ch);
        let model = channel_model(c, skin.thickness_mm, skin.eta, skin.boundary, &key)?;
        let kernel = channel_kernel(c, skin, &key)?;
        let r1 = kernel.direct_reflectance();
        let i0 = kernel.indirect_reflectance();
        if !(r1.is_finite() && i0.is_finite() && i0 > 0.0 && r1 >= 0.0 && r1 + i0 <= 1.0) {
            return Err(bad(
                key,
                format!("R1 = {r1}, indirect = {i0}"),
                "the two-layer totals are not a passive reflectance",
            ));
        }
        let indirect = match &kernel {
            SkinKernel::Diffusion(m) => diffusion_indirect_kernel(m, i0, skin, pitch_mm, &key, ch)?,
            SkinKernel::Transport(t) => hankel_kernel(
                |k| t.indirect_hankel(k),
                pitch_mm,
                skin.max_radius_mm,
                skin.energy_cutoff,
                &key,
            )?,
        };
        let i = ch.index();
        let (d0, g0) = (base.skin.direct_rgb[i], base.skin.global_albedo_rgb[i]);
        if d0 <= 0.0 || g0 <= 0.0 {
            return Err(bad(
                format!("scene.skin[{i}]"),
                format!("direct {d0}, global {g0}"),
                "two-layer mode scales every region by the plain skin's values: they must be > 0",
            ));
        }
        let direct_key = format!("{key}.direct");
        let direct = match (&kernel, skin.direct_spread) {
            (_, false) => None,
            (SkinKernel::Diffusion(m), true) => Some(direct_kernel(
                m.top().diffusion(),
                pitch_mm,
                skin.max_radius_mm,
                skin.energy_cutoff,
                &direct_key,
            )?),
            (SkinKernel::Transport(t), true) => Some(hankel_kernel(
                |k| t.direct_hankel(k),
                pitch_mm,
                skin.max_radius_mm,
                skin.energy_cutoff,
                &direct_key,
            )?),
        };
        Ok(ChannelSkin {
            model,
            kernel,
            radius_px: indirect.radius_px,
            taps: indirect.taps,
            truth: TwoLayerTruth {
                channel: ch.name().into(),
                top_sigma_a_per_mm: c.top_sigma_a_per_mm,
                top_sigma_s_prime_per_mm: c.top_sigma_s_prime_per_mm,
                thickness_mm: skin.thickness_mm,
                bottom_sigma_a_per_mm: c.bottom_sigma_a_per_mm,
                bottom_sigma_s_prime_per_mm: c.bottom_sigma_s_prime_per_mm,
                eta: skin.eta,
                boundary: skin.boundary,
                kernels: skin.kernels,
                direct_reflectance: r1,
                indirect_reflectance: i0,
                direct_scale: r1 / d0,
                global_scale: i0 / g0,
                kernel_radius_mm: indirect.radius_mm,
                kernel_energy_in_radius: indirect.energy_in_radius,
                direct_spread: direct.is_some(),
                direct_kernel_radius_mm: direct.as_ref().map(|d| d.radius_mm),
                direct_kernel_energy_in_radius: direct.as_ref().map(|d| d.energy_in_radius),
            },
            direct,
        })
    };
    Ok([
        one(SceneChannel::Red)?,
        one(SceneChannel::Green)?,
        one(SceneChannel::Blue)?,
    ])
}

/// The diffusion model's normalised indirect kernel `I(r)/Î(0)`, point-sampled on the projector
/// grid from a radial table (see the module docs).
fn diffusion_indirect_kernel(
    model: &TwoLayer,
    i0: f64,
    skin: &TwoLayerSkin,
    pitch_mm: f64,
    key: &str,
    ch: SceneChannel,
) -> Result<RadialKernel, SimError> {
    let q = HankelQuadrature::standard();
    // Radial table at a quarter pixel: the indirect profile is smooth on that scale (it
    // crossed the top layer twice), so linear interpolation is ample.
    let h = pitch_mm / 4.0;
    let n_max = (skin.max_radius_mm / h).ceil() as usize + 1;
    let mut table = vec![model.indirect_profile_with(0.0, q).max(0.0)];
    let mut cum = 0.0;
    // Cumulative light per table entry; the tail test compares the last millimetre's share
    // (the quadrature's own error keeps `cum` from ever reaching Î(0) exactly).
    let mut cums = vec![0.0f64];
    let per_mm = (1.0 / h).round().max(1.0) as usize;
    let mut radius_mm = skin.max_radius_mm;
    // Tabulate outwards only as far as the kernel's light reaches (the table is the costly
    // part: one inverse Hankel transform per entry).
    for k in 1..n_max {
        let (ra, rb) = ((k - 1) as f64 * h, k as f64 * h);
        let v = model.indirect_profile_with(rb, q).max(0.0);
        cum += 0.5 * (table[k - 1] * ra + v * rb) * 2.0 * std::f64::consts::PI * h;
        table.push(v);
        cums.push(cum);
        let last_mm = k
            .checked_sub(per_mm)
            .and_then(|j| cums.get(j))
            .map(|&c0| cum - c0);
        let faint_tail = last_mm.is_some_and(|d| d < skin.energy_cutoff * i0);
        if cum >= (1.0 - skin.energy_cutoff) * i0 || faint_tail {
            radius_mm = rb;
            break;
        }
    }
    // One more pixel of table so that every tap inside the radius interpolates.
    let last = table.len();
    for k in last..last + 5 {
        table.push(model.indirect_profile_with(k as f64 * h, q).max(0.0));
    }
    let radius_px = ((radius_mm / pitch_mm).ceil() as usize).max(1);
    if radius_px > super::transport::MAX_FFT_AXIS {
        return Err(bad(
            "scene.two_layer.max_radius_mm",
            skin.max_radius_mm,
            format!(
                "the {} kernel needs {radius_px} px at pitch {pitch_mm} mm/px, more than \
                 the FFT limit of {} px",
                ch.name(),
                super::transport::MAX_FFT_AXIS
            ),
        ));
    }
    let interp = |r: f64| -> f64 {
        let u = r / h;
        let k = u.floor() as usize;
        match (table.get(k), table.get(k + 1)) {
            (Some(&a), Some(&b)) => a + (b - a) * (u - k as f64),
            (Some(&a), None) => a,
            _ => 0.0,
        }
    };
    let side = 2 * radius_px + 1;
    let rmax = radius_px as f64 * pitch_mm;
    let mut taps = vec![0.0f64; side * side];
    for j in 0..side {
        for i in 0..side {
            let dx = i as f64 - radius_px as f64;
            let dy = j as f64 - radius_px as f64;
            let r = pitch_mm * (dx * dx + dy * dy).sqrt();
            if r <= rmax {
                taps[j * side + i] = interp(r) * pitch_mm * pitch_mm;
            }
        }
    }
    let sum: f64 = taps.iter().sum();
    if !(sum.is_finite() && sum > 0.0) {
        return Err(bad(
            key,
            sum,
            "the sampled indirect kernel is empty (pitch too coarse for the profile?)",
        ));
    }
    taps.iter_mut().for_each(|t| *t /= sum);
    Ok(RadialKernel {
        radius_px,
        taps,
        radius_mm: rmax,
        energy_in_radius: sum / i0,
    })
}

/// The radial kernel whose 2-D Hankel transform is `hat` (k in 1/mm), sampled **band-limited**
/// on the projector grid: the taps whose discrete-time Fourier transform is `hat(|k|)` on the
/// grid's Nyquist cell |kx|, |ky| ≤ π/p, computed as the inverse DFT of `hat` on an M × M
/// frequency grid (the kernel periodised with period M·p, M ≥ 3× the largest radius so that no
/// copy reaches the kernel's disc), then truncated like the diffusion kernel (the disc holding
/// `1 − energy_cutoff` of hat(0), or where the last millimetre holds less than that share, at
/// most `max_radius_mm`) and renormalised to sum 1.
///
/// Band-limited rather than point-sampled because a transport kernel has a single-scattering
/// part whose R̂(k) falls only as 1/k (R(r) ∝ 1/r at the entry point): point samples would alias
/// all of it back into the cell (the alias sum diverges), while the band-limited taps render
/// exactly the continuous kernel's response at every frequency the grid carries, total and
/// second moment included. The taps may ring slightly negative near the centre (the cut at the
/// cell's edge); the rendered radiance stays non-negative because the kernel's positive part
/// dominates every half-plane sum.
pub fn hankel_kernel(
    hat: impl Fn(f64) -> f64 + Sync,
    pitch_mm: f64,
    max_radius_mm: f64,
    energy_cutoff: f64,
    key: &str,
) -> Result<RadialKernel, SimError> {
    use rayon::prelude::*;
    let total = hat(0.0);
    if !(total.is_finite() && total > 0.0) {
        return Err(bad(key, total, "the kernel carries no light"));
    }
    let r_max = ((max_radius_mm / pitch_mm).ceil() as usize).max(1);
    if r_max > super::transport::MAX_FFT_AXIS {
        return Err(bad(
            "scene.two_layer.max_radius_mm",
            max_radius_mm,
            format!("the kernel needs {r_max} px at pitch {pitch_mm} mm/px"),
        ));
    }
    let m = (3 * r_max).max(64).next_multiple_of(2);
    let half = m / 2;
    let dk = 2.0 * std::f64::consts::PI / (m as f64 * pitch_mm);
    // hat on the quarter of the frequency grid (a, b ≥ 0), evaluated on one octant.
    let n = half + 1;
    let mut s = vec![0.0f64; n * n];
    for a in 0..n {
        for b in 0..=a {
            let v = hat(dk * ((a * a + b * b) as f64).sqrt());
            s[a * n + b] = v;
            s[b * n + a] = v;
        }
    }
    // The even DFT folds ±a into 2cos; the zero and Nyquist rows appear once.
    let w = |a: usize| if a == 0 || a == half { 1.0 } else { 2.0 };
    let cos_table: Vec<f64> = (0..m)
        .map(|j| (2.0 * std::f64::consts::PI * j as f64 / m as f64).cos())
        .collect();
    let cos_at = |a: usize, x: usize| cos_table[(a * x) % m];
    // Outwards in windows: most kernels (every direct one) end far inside max_radius_mm, and the
    // cost grows with the window.
    let mut window = r_max.min(64);
    loop {
        let wx: Vec<f64> = (0..=window)
            .flat_map(|x| (0..n).map(move |a| (x, a)))
            .map(|(x, a)| w(a) * cos_at(a, x))
            .collect();
        // t[b][x] = Σ_a w_a·hat(a, b)·cos(2πax/M)
        let t: Vec<f64> = (0..n)
            .into_par_iter()
            .flat_map_iter(|b| {
                let row = &s[b * n..(b + 1) * n];
                let wx = &wx;
                (0..=window).map(move |x| {
                    let c = &wx[x * n..(x + 1) * n];
                    row.iter().zip(c).map(|(p, q)| p * q).sum::<f64>()
                })
            })
            .collect();
        let norm = 1.0 / (m * m) as f64;
        let side_w = window + 1;
        // Octant taps q[x][y], y ≤ x: Σ_b w_b·t[b][x]·cos(2πby/M).
        let mut q = vec![0.0f64; side_w * side_w];
        for x in 0..=window {
            for y in 0..=x {
                let v: f64 = (0..n)
                    .map(|b| w(b) * t[b * side_w + x] * cos_at(b, y))
                    .sum::<f64>()
                    * norm;
                q[x * side_w + y] = v;
                q[y * side_w + x] = v;
            }
        }
        // Light inside each radius (in px), by squared distance.
        let mut by_r2 = vec![0.0f64; 2 * window * window + 1];
        for x in 0..=window {
            for y in 0..=window {
                let mult = match (x, y) {
                    (0, 0) => 1.0,
                    (0, _) | (_, 0) => 2.0,
                    _ => 4.0,
                };
                by_r2[x * x + y * y] += mult * q[x * side_w + y];
            }
        }
        let mut cum = vec![0.0f64; window + 1];
        let mut acc = 0.0;
        let mut next = 0usize;
        for (j, c) in cum.iter_mut().enumerate() {
            while next <= j * j {
                acc += by_r2[next];
                next += 1;
            }
            *c = acc;
        }
        let per_mm = ((1.0 / pitch_mm).round() as usize).max(1);
        let end = (1..=window).find(|&j| {
            let faint_tail = j
                .checked_sub(per_mm)
                .is_some_and(|j0| (cum[j] - cum[j0]).abs() < energy_cutoff * total);
            cum[j] >= (1.0 - energy_cutoff) * total || faint_tail
        });
        let radius_px = match end {
            Some(r) => r,
            None if window < r_max => {
                window = r_max;
                continue;
            }
            None => r_max,
        };
        let side = 2 * radius_px + 1;
        let c = radius_px as isize;
        let mut taps = vec![0.0f64; side * side];
        for j in 0..side {
            for i in 0..side {
                let (dx, dy) = (
                    (i as isize - c).unsigned_abs(),
                    (j as isize - c).unsigned_abs(),
                );
                if dx * dx + dy * dy <= radius_px * radius_px {
                    taps[j * side + i] = q[dx * side_w + dy];
                }
            }
        }
        let sum: f64 = taps.iter().sum();
        if !(sum.is_finite() && sum > 0.0) {
            return Err(bad(key, sum, "the sampled kernel is empty"));
        }
        taps.iter_mut().for_each(|t| *t /= sum);
        return Ok(RadialKernel {
            radius_px,
            taps,
            radius_mm: radius_px as f64 * pitch_mm,
            energy_in_radius: sum / total,
        });
    }
}

/// The scene settings with every face region scaled by the channels' factors (see the module
/// docs); the background stays as configured. Values are clamped to [0, 1].
pub fn scaled_scene(base: &SceneSettings, media: &[(usize, [ChannelSkin; 3])]) -> SceneSettings {
    let mut s = base.clone();
    let Some((_, channels)) = media.first() else {
        return s;
    };
    let scale = |p: &mut SkinParams| {
        for (c, ch) in channels.iter().enumerate() {
            p.direct_rgb[c] = (p.direct_rgb[c] * ch.truth.direct_scale).clamp(0.0, 1.0);
            p.global_albedo_rgb[c] =
                (p.global_albedo_rgb[c] * ch.truth.global_scale).clamp(0.0, 1.0);
        }
    };
    for p in [
        &mut s.skin,
        &mut s.forehead,
        &mut s.cheeks,
        &mut s.lips,
        &mut s.eyebrows,
        &mut s.mole,
    ] {
        scale(p);
    }
    // A region with its own medium returns that medium's totals, not plain skin's scaled; plain
    // skin's too, set rather than scaled, so that a region given plain skin's medium renders
    // bit for bit like plain skin.
    for (region, chans) in media {
        let p = match region {
            0 => &mut s.skin,
            1 => &mut s.forehead,
            2 => &mut s.cheeks,
            _ => continue,
        };
        for (c, ch) in chans.iter().enumerate() {
            p.direct_rgb[c] = ch.truth.direct_reflectance.clamp(0.0, 1.0);
            p.global_albedo_rgb[c] = ch.truth.indirect_reflectance.clamp(0.0, 1.0);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_sums_to_one_and_matches_the_model() {
        let skin = TwoLayerSkin::default();
        let base = SceneSettings::default();
        let media = build_media(&skin, &base, 0.1).unwrap();
        let chans = &media[0].1;
        for c in chans {
            let s: f64 = c.taps.iter().sum();
            assert!((s - 1.0).abs() < 1e-12);
            let t = &c.truth;
            assert!(
                t.kernel_energy_in_radius > 0.98 && t.kernel_energy_in_radius < 1.01,
                "{t:?}"
            );
            assert!(t.direct_reflectance > 0.0 && t.indirect_reflectance > 0.0);
            // The central tap is I(0)·pitch²/sum.
            let r = c.radius_px;
            let side = 2 * r + 1;
            let centre = c.taps[r * side + r];
            let want = c
                .model
                .indirect_profile_with(0.0, HankelQuadrature::standard())
                * 0.01
                / (t.kernel_energy_in_radius * t.indirect_reflectance);
            assert!((centre / want - 1.0).abs() < 1e-6, "{centre} vs {want}");
            // K̂(0) = 1, decreasing with frequency.
            assert!((c.mtf(0.0) - 1.0).abs() < 1e-9);
            assert!(c.mtf(0.5) < c.mtf(0.1));
        }
        // Red travels furthest.
        assert!(chans[0].truth.kernel_radius_mm > chans[2].truth.kernel_radius_mm);
        // Plain skin becomes exactly R1 and Î(0).
        let s = scaled_scene(&base, &media);
        for (c, ch) in chans.iter().enumerate() {
            assert!((s.skin.direct_rgb[c] - ch.truth.direct_reflectance).abs() < 1e-12);
            assert!((s.skin.global_albedo_rgb[c] - ch.truth.indirect_reflectance).abs() < 1e-12);
        }
        assert_eq!(s.background, base.background);
    }

    /// Second moment ⟨r²⟩ of the continuous R(r) over r ≤ r_max (Simpson at r_max/4000) and
    /// its total there.
    fn continuous_moments(slab: SlabDiffusion<'_>, rmax: f64) -> (f64, f64) {
        let n = 4000;
        let h = rmax / n as f64;
        let (mut m0, mut m2) = (0.0, 0.0);
        for k in 0..=n {
            let r = k as f64 * h;
            let w = if k == 0 || k == n {
                1.0
            } else if k % 2 == 1 {
                4.0
            } else {
                2.0
            };
            let f = slab.reflectance_r(r).max(0.0) * 2.0 * std::f64::consts::PI * r;
            m0 += w * f;
            m2 += w * f * r * r;
        }
        (m0 * h / 3.0, m2 / m0)
    }

    /// The direct kernel of two tops (the default epidermis and a thin, absorbing one whose
    /// kernel is only a few pixels wide): unit sum, radial, and the second moment of the
    /// continuous R1(r) (point samples: the rectangle rule on an analytic kernel). Allowed
    /// 10⁻⁴ relative. Regression: the pixel-area average had p²/6 more (a convolution with the
    /// pixel box, which the white target's light does not get).
    #[test]
    fn direct_kernel_sums_to_one_is_radial_and_has_the_profiles_second_moment() {
        let pitch = 0.1;
        for (sa, sp, d) in [(0.3, 4.0, 0.5), (1.0, 2.0, 0.2)] {
            let top = Medium::new(sa, sp, 1.3).unwrap();
            let bottom = Medium::new(0.03, 1.0, 1.3).unwrap();
            let m = TwoLayer::index_matched(top, d, bottom, Boundary::Classical).unwrap();
            let k = direct_kernel(m.top().diffusion(), pitch, 20.0, 1e-5, "t").unwrap();
            let r = k.radius_px;
            let side = 2 * r + 1;
            let s: f64 = k.taps.iter().sum();
            assert!((s - 1.0).abs() < 1e-12, "{s}");
            let at = |i: isize, j: isize| {
                k.taps[((r as isize + j) as usize) * side + (r as isize + i) as usize]
            };
            // Mirror images are equal, and so are pixels at the same radius off the mirror lines.
            assert_eq!(at(3, 1), at(-1, 3));
            assert_eq!(at(3, 1), at(-3, -1));
            for ((a, b), (c, e)) in [((5, 0), (4, 3)), ((5, 0), (3, -4)), ((10, 0), (6, 8))] {
                if a.max(c) as usize <= r {
                    let q = at(a, b) / at(c, e);
                    assert!((q - 1.0).abs() < 1e-12, "({a},{b})/({c},{e}) = {q}");
                }
            }
            // Decreasing outwards along an axis.
            assert!((1..r as isize).all(|i| at(i, 0) < at(i - 1, 0)));
            let m2s: f64 = (0..side * side)
                .map(|q| {
                    let (i, j) = ((q % side) as f64 - r as f64, (q / side) as f64 - r as f64);
                    k.taps[q] * (i * i + j * j) * pitch * pitch
                })
                .sum();
            let (total, m2c) = continuous_moments(m.top().diffusion(), k.radius_mm);
            assert!(
                (m2s / m2c - 1.0).abs() < 1e-4,
                "top ({sa}, {sp}, {d}): ⟨r²⟩ sampled {m2s}, continuous {m2c}"
            );
            // With the pixel box (the area average) they would be off by 50× the tolerance.
            assert!((m2s / (m2c + pitch * pitch / 6.0) - 1.0).abs() > 5e-3);
            // The kernel holds what the continuous profile has inside its radius (the slab's
            // own: a thin top's share ρ scales the kernel's weight, not its shape).
            let r1 = m.top().diffusion().total_reflectance();
            assert!((k.energy_in_radius - total / r1).abs() < 1e-4, "{k:?}");
            assert!((0.99..1.01).contains(&k.energy_in_radius));
        }
    }

    #[test]
    fn direct_spread_is_a_setting_and_its_mtf_starts_at_one() {
        let base = SceneSettings::default();
        let on = build_media(&TwoLayerSkin::default(), &base, 0.1).unwrap();
        let on = &on[0].1;
        let off = TwoLayerSkin {
            direct_spread: false,
            ..TwoLayerSkin::default()
        };
        let off = build_media(&off, &base, 0.1).unwrap();
        for (a, b) in on.iter().zip(&off[0].1) {
            let d = a.direct.as_ref().unwrap();
            assert!(b.direct.is_none());
            assert!(a.truth.direct_spread && !b.truth.direct_spread);
            assert_eq!(a.truth.direct_kernel_radius_mm, Some(d.radius_mm));
            assert_eq!(b.truth.direct_kernel_radius_mm, None);
            // The indirect kernel does not depend on the setting.
            assert_eq!(a.taps, b.taps);
            // The epidermis' light stays within a few mm, far inside the indirect kernel.
            assert!(d.radius_mm > 1.0 && d.radius_mm < a.truth.kernel_radius_mm);
            assert!((a.direct_mtf(0.0) - 1.0).abs() < 1e-12);
            let f = 1.0 / 1.6;
            assert!(a.direct_mtf(f) < 1.0 && a.direct_mtf(f) > a.direct_mtf(2.5));
            assert_eq!(b.direct_mtf(f), 1.0);
        }
        // Old configs (no key) get the spread; the key turns it off.
        let t: TwoLayerSkin = toml::from_str("direct_spread = false").unwrap();
        assert!(!t.direct_spread);
        let t: TwoLayerSkin = toml::from_str("eta = 1.3").unwrap();
        assert!(t.direct_spread);
    }

    /// DTFT of a tap set along x at `freq_per_mm` (the kernel is radial and real).
    fn taps_response(taps: &[f64], radius_px: usize, pitch: f64, freq_per_mm: f64) -> f64 {
        let side = 2 * radius_px + 1;
        let w = 2.0 * std::f64::consts::PI * freq_per_mm * pitch;
        (0..side * side)
            .map(|q| taps[q] * (w * ((q % side) as f64 - radius_px as f64)).cos())
            .sum()
    }

    /// The transport medium's rendered kernels are the table's: totals R1 = R̂1(0) and
    /// Î(0), and the taps' frequency response R̂1(2πf)/R1, Î(2πf)/Î(0) up to the grid's
    /// Nyquist frequency (5 /mm at 0.1 mm), to the truncation's 10⁻⁵ of the light and the
    /// periodisation.
    #[test]
    fn transport_kernels_render_the_tables_totals_and_response() {
        let skin = TwoLayerSkin {
            kernels: KernelSource::Transport,
            eta: 1.4,
            ..TwoLayerSkin::default()
        };
        let base = SceneSettings::default();
        let pitch = 0.1;
        // The build's cost against the diffusion kernels' (docs/simulator.md quotes it).
        let t0 = std::time::Instant::now();
        let media = build_media(&skin, &base, pitch).unwrap();
        let transport_s = t0.elapsed();
        let diffusion = TwoLayerSkin {
            eta: 1.4,
            ..TwoLayerSkin::default()
        };
        let t0 = std::time::Instant::now();
        build_media(&diffusion, &base, pitch).unwrap();
        eprintln!(
            "one medium's kernels: transport {transport_s:?}, diffusion {:?}",
            t0.elapsed()
        );
        let table = skin_table().unwrap();
        for (ch, c) in SceneChannel::ALL.iter().zip(&media[0].1) {
            let l = skin.channel(*ch);
            let t = table
                .kernel(
                    skin.thickness_mm,
                    l.top_sigma_s_prime_per_mm,
                    l.top_sigma_a_per_mm,
                    l.bottom_sigma_s_prime_per_mm,
                    l.bottom_sigma_a_per_mm,
                )
                .unwrap();
            assert_eq!(c.truth.kernels, KernelSource::Transport);
            assert_eq!(c.truth.direct_reflectance, t.direct_reflectance());
            assert_eq!(c.truth.indirect_reflectance, t.indirect_reflectance());
            // The transport's R1 is not the diffusion model's: the render is not the fit's.
            let dr = c.truth.direct_reflectance / c.model.direct_reflectance() - 1.0;
            assert!(dr.abs() > 0.02, "{ch:?}: R1 within {dr} of diffusion");
            let d = c.direct.as_ref().unwrap();
            // Red's dermal light reaches max_radius_mm (0.13 % beyond it); the renormalised
            // taps then differ from the table by up to twice that share at low frequencies.
            let lost = (1.0 - c.truth.kernel_energy_in_radius).abs();
            assert!(lost < 2e-3, "{:?}", c.truth);
            assert!((d.energy_in_radius - 1.0).abs() < 1e-4, "{d:?}");
            for f in [0.0, 0.05, 0.2, 0.5, 1.0, 2.0, 3.5, 4.9] {
                let k = 2.0 * std::f64::consts::PI * f;
                let want_i = t.indirect_hankel(k) / t.indirect_reflectance();
                let want_d = t.direct_hankel(k) / t.direct_reflectance();
                let got_i = taps_response(&c.taps, c.radius_px, pitch, f);
                let got_d = taps_response(&d.taps, d.radius_px, pitch, f);
                assert!(
                    (got_i - want_i).abs() < 1e-4 + 2.0 * lost,
                    "{ch:?} Î at {f}: {got_i} vs {want_i}"
                );
                assert!(
                    (got_d - want_d).abs() < 1e-4,
                    "{ch:?} R̂1 at {f}: {got_d} vs {want_d}"
                );
                assert!((c.mtf(f) - want_i).abs() < 1e-12);
                assert!((c.direct_mtf(f) - want_d).abs() < 1e-12);
            }
        }
        // The truth rebuilds the same kernels.
        let truth = &media[0].1[0].truth;
        let k = truth.kernel().unwrap();
        assert_eq!(k.direct_reflectance(), truth.direct_reflectance);
    }

    #[test]
    fn transport_media_outside_the_table_name_the_medium_and_parameter() {
        let mut skin = TwoLayerSkin {
            kernels: KernelSource::Transport,
            eta: 1.4,
            ..TwoLayerSkin::default()
        };
        skin.validate().unwrap();
        skin.eta = 1.3;
        let e = skin.validate().unwrap_err().to_string();
        assert!(
            e.contains("scene.two_layer.eta") && e.contains("1.4"),
            "{e}"
        );
        skin.eta = 1.4;
        let mut forehead = TwoLayerMedia {
            red: skin.red,
            green: skin.green,
            blue: skin.blue,
        };
        forehead.green.bottom_sigma_s_prime_per_mm = 9.0;
        skin.forehead = Some(forehead);
        let e = skin.validate().unwrap_err().to_string();
        assert!(
            e.contains("scene.two_layer.forehead.green.bottom_sigma_s_prime_per_mm"),
            "{e}"
        );
        forehead.green.bottom_sigma_s_prime_per_mm = 1.0;
        forehead.blue.top_sigma_a_per_mm = 10.0;
        skin.forehead = Some(forehead);
        let e = skin.validate().unwrap_err().to_string();
        assert!(
            e.contains("scene.two_layer.forehead.blue.top_sigma_a_per_mm"),
            "{e}"
        );
        // The key parses; the diffusion kernels stay the default.
        let t: TwoLayerSkin = toml::from_str("kernels = \"transport\"").unwrap();
        assert_eq!(t.kernels, KernelSource::Transport);
        assert_eq!(TwoLayerSkin::default().kernels, KernelSource::Diffusion);
    }

    #[test]
    fn bad_settings_name_their_key() {
        let skin = TwoLayerSkin {
            thickness_mm: -1.0,
            ..TwoLayerSkin::default()
        };
        let e = skin.validate().unwrap_err().to_string();
        assert!(e.contains("scene.two_layer.thickness_mm"), "{e}");
        let mut skin = TwoLayerSkin::default();
        skin.green.bottom_sigma_a_per_mm = 0.0;
        let e = skin.validate().unwrap_err().to_string();
        assert!(
            e.contains("scene.two_layer.green.bottom_sigma_a_per_mm"),
            "{e}"
        );
    }
}
