//! The seed procedure: a two-layer estimate from a measured profile and the separated totals
//! R_direct (= R1, the top layer's reflectance) and R_indirect (the light that passed the top
//! layer), step by step, each step returned with its own fit (`docs/fit.md`, "The seed
//! procedure").
//!
//! 1. **Far dipole.** The far part of the profile ([`FarRegion`]) is fitted with a dipole
//!    facing air (η) whose total reflectance is R_indirect: α' = `dipole_albedo(R_indirect)`
//!    is fixed, the only free parameter is σ't (log scale).
//! 2. **Near slab.** The residual (observed − far model) on the near region (every sample not
//!    in the far region) is fitted with a multipole slab of `thickness_mm` whose total
//!    reflectance is R1 = R_direct: the free parameter is σ't1, α'1 follows from R1. The slab
//!    is the one the forward model uses: top face against air (η), bottom face index-matched to
//!    the layer below (η = 1, [`crate::model::TwoLayer::index_matched`]), so α'1 is solved on
//!    that slab here (with equal faces it would be `model::inverse::slab_albedo`).
//! 3. **T1** (and, for the unequal faces, R1' and T1' seen from below) from that slab.
//! 4. **R2** = R_indirect / (T1·T1' + R1'·R_indirect), the Kubelka–Munk inversion of
//!    R_indirect = T1·T1'·R2/(1 − R1'·R2); for a symmetric slab this is the issue's
//!    R_indirect/(T1² + R1·R_indirect). Valid only where R_indirect·(1 − R1') ≤ T1·T1' (else
//!    R2 > 1): flagged, and the procedure stops there.
//! 5. **Refit dipole.** The far region again, now with the bottom layer's dipole (facing the
//!    index-matched interface) whose total is R2: α'2 = `dipole_albedo(R2)`, free σ't2. The
//!    far profile is the bottom layer's light seen through the top one, so the dipole is
//!    scaled by R_indirect/R2 (the k = 0 Kubelka–Munk factor T1T1'/(1 − R1'R2)) and keeps the
//!    measured total R_indirect.
//!
//! Steps 2–5 are then repeated ([`SeedSettings::max_fixed_point_iterations`] more passes) with
//! the residual of step 2 taken against the step-5 far model, until σ't1 and σ't2 change by
//! less than [`SeedSettings::fixed_point_tolerance`] (relative); [`FixedPoint`] reports whether
//! that happened.
//!
//! Every fit is in log space, weighted by the sample's relative uncertainty (stderr/value; unit
//! weights, and the covariance scaled by the reduced χ², when the profile has no stderr);
//! non-positive samples cannot be fitted in log space and are skipped and counted. Diffusion
//! fails within about one transport mean free path of the source, so every stage drops the
//! samples closer than [`SeedSettings::exclude_mean_free_paths`]·min(l', d) (l' = 1/σ't of the
//! layer the stage fits, at its own fitted value: fit, drop, refit while the set changes, at
//! most twice).

use std::cell::RefCell;
use std::fmt;
use std::str::FromStr;

use serde::Serialize;

use super::error::FitError;
use super::lm::{minimize, FitOutcome, LmSettings, ParamSpec};
use super::profile::{Geometry, Profile};
use crate::model::convolved::{LineCache, LineGrid};
use crate::model::error::{InputError, ModelError};
use crate::model::inverse::dipole_albedo;
use crate::model::multipole::DEFAULT_TOLERANCE;
use crate::model::{Boundary, Dipole, Medium, Slab, TwoLayer};
use crate::num::Num;

/// Which samples form the far region of step 1 (and step 5).
///
/// The seed method's "lower 2/3" is ambiguous. The default reads it as **the outer two thirds
/// of the profile's extent**: samples at distance |pos| ≥ (1 − 2/3)·max|pos| from the source
/// (the line centre or the beam), i.e. beyond the first third of the measured extent. With the
/// usual 0.5 mm top layer its own light has fallen by three or more decades beyond ~2 mm, so a
/// profile measured to ≥ 6 mm keeps the top layer out of the far fit. The other readings are
/// offered: by value (below a fraction of the peak, or the lower part of the decades the
/// profile spans) and by a fixed distance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", content = "value", rename_all = "snake_case")]
pub enum FarRegion {
    /// |pos| ≥ (1 − f)·max|pos|: the outer fraction f of the extent (default f = 2/3).
    OuterFraction(f64),
    /// value ≤ f·peak.
    BelowPeakFraction(f64),
    /// ln value ≤ ln v_min + f·(ln peak − ln v_min), v_min the smallest positive value: the
    /// lower fraction f of the decades the profile spans.
    LowerDecades(f64),
    /// |pos| ≥ x mm.
    BeyondMm(f64),
}

impl Default for FarRegion {
    fn default() -> Self {
        FarRegion::OuterFraction(2.0 / 3.0)
    }
}

impl fmt::Display for FarRegion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FarRegion::OuterFraction(v) => write!(f, "outer:{v}"),
            FarRegion::BelowPeakFraction(v) => write!(f, "below-peak:{v}"),
            FarRegion::LowerDecades(v) => write!(f, "decades:{v}"),
            FarRegion::BeyondMm(v) => write!(f, "beyond-mm:{v}"),
        }
    }
}

impl FromStr for FarRegion {
    type Err = FitError;

    /// `outer:F`, `below-peak:F`, `decades:F` (F in (0, 1)) or `beyond-mm:X` (X ≥ 0).
    fn from_str(s: &str) -> Result<Self, FitError> {
        let bad = |why: &str| FitError::BadSetting {
            name: "far_region",
            text: s.to_string(),
            why: why.to_string(),
        };
        let expected = "expected outer:F, below-peak:F, decades:F (0 < F < 1) or beyond-mm:X";
        let (kind, val) = s.split_once(':').ok_or_else(|| bad(expected))?;
        let v: f64 = val
            .trim()
            .parse()
            .map_err(|_| bad(&format!("`{val}` is not a number; {expected}")))?;
        let frac = |v: f64| {
            if v > 0.0 && v < 1.0 {
                Ok(v)
            } else {
                Err(bad("the fraction must lie strictly between 0 and 1"))
            }
        };
        match kind.trim() {
            "outer" => Ok(FarRegion::OuterFraction(frac(v)?)),
            "below-peak" => Ok(FarRegion::BelowPeakFraction(frac(v)?)),
            "decades" => Ok(FarRegion::LowerDecades(frac(v)?)),
            "beyond-mm" if v >= 0.0 && v.is_finite() => Ok(FarRegion::BeyondMm(v)),
            "beyond-mm" => Err(bad("the distance must be finite and at least 0")),
            _ => Err(bad(expected)),
        }
    }
}

impl FarRegion {
    /// Indices of the profile's samples in the far region (by |pos| or value as the variant
    /// says; positivity is checked by the stages, not here).
    pub fn select(&self, profile: &Profile) -> Vec<usize> {
        let s = profile.samples();
        let extent = s.iter().map(|p| p.pos_mm.abs()).fold(0.0, f64::max);
        let peak = s.iter().map(|p| p.value).fold(f64::NEG_INFINITY, f64::max);
        let vmin = s
            .iter()
            .map(|p| p.value)
            .filter(|&v| v > 0.0)
            .fold(f64::INFINITY, f64::min);
        let keep = |i: usize| -> bool {
            let p = &s[i];
            match *self {
                FarRegion::OuterFraction(f) => p.pos_mm.abs() >= (1.0 - f) * extent,
                FarRegion::BelowPeakFraction(f) => p.value <= f * peak,
                FarRegion::LowerDecades(f) => {
                    if !(peak > 0.0 && vmin.is_finite()) {
                        return false;
                    }
                    let cut = vmin.ln() + f * (peak.ln() - vmin.ln());
                    p.value <= 0.0 || p.value.ln() <= cut
                }
                FarRegion::BeyondMm(x) => p.pos_mm.abs() >= x,
            }
        };
        (0..s.len()).filter(|&i| keep(i)).collect()
    }
}

/// Settings of the seed procedure and of the joint refinement.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeedSettings {
    /// Relative refractive index of both layers against air (skin ≈ 1.4); the interface
    /// between them is index-matched (η = 1).
    pub eta: f64,
    /// Thickness of the top layer, mm (0.5 by default).
    pub thickness_mm: f64,
    /// Boundary treatment of every dipole and slab.
    #[serde(serialize_with = "super::report::serialize_boundary")]
    pub boundary: Boundary,
    /// The far region of steps 1 and 5.
    pub far_region: FarRegion,
    /// Samples closer to the source than this many transport mean free paths of the layer a
    /// stage fits are dropped from that stage (1 by default).
    pub exclude_mean_free_paths: f64,
    /// The projected pattern's period on the subject, mm, if known. Recorded in the report; the
    /// refinement uses it only with a pattern ([`crate::fit::refine::RefineInputs::response`],
    /// `docs/fit.md`).
    pub period_mm: Option<f64>,
    /// Extra passes of steps 2–5 after the first (0: the plain seed).
    pub max_fixed_point_iterations: usize,
    /// Relative change of σ't1 and σ't2 below which the passes stop.
    pub fixed_point_tolerance: f64,
    /// The box every σ't is fitted in, 1/mm.
    pub sigma_t_prime_range_per_mm: (f64, f64),
    /// Log-spaced start points tried before a one-parameter stage's first solve.
    pub grid_points: usize,
    /// The least-squares solver's settings (`absolute_weights` is set from the profile).
    pub lm: LmSettings,
}

impl Default for SeedSettings {
    fn default() -> Self {
        Self {
            eta: 1.4,
            thickness_mm: 0.5,
            boundary: Boundary::Classical,
            far_region: FarRegion::default(),
            exclude_mean_free_paths: 1.0,
            period_mm: None,
            max_fixed_point_iterations: 0,
            fixed_point_tolerance: 1e-4,
            sigma_t_prime_range_per_mm: (0.05, 500.0),
            grid_points: 13,
            lm: LmSettings::default(),
        }
    }
}

impl SeedSettings {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), FitError> {
        let bad = |name, value, why| Err(FitError::BadParameter { name, value, why });
        crate::model::fresnel::validate_eta(self.eta)?;
        if !(self.thickness_mm > 0.0 && self.thickness_mm.is_finite()) {
            return bad("thickness_mm", self.thickness_mm, "must be finite and > 0");
        }
        if !(self.exclude_mean_free_paths >= 0.0 && self.exclude_mean_free_paths.is_finite()) {
            return bad(
                "exclude_mean_free_paths",
                self.exclude_mean_free_paths,
                "must be finite and >= 0",
            );
        }
        if let Some(p) = self.period_mm {
            if !(p > 0.0 && p.is_finite()) {
                return bad("period_mm", p, "must be finite and > 0");
            }
        }
        if !(self.fixed_point_tolerance > 0.0 && self.fixed_point_tolerance.is_finite()) {
            return bad(
                "fixed_point_tolerance",
                self.fixed_point_tolerance,
                "must be finite and > 0",
            );
        }
        let (lo, hi) = self.sigma_t_prime_range_per_mm;
        if !(lo > 0.0 && hi > lo && hi.is_finite()) {
            return bad(
                "sigma_t_prime_range_per_mm",
                lo,
                "must be 0 < lower < upper < ∞",
            );
        }
        match self.far_region {
            FarRegion::OuterFraction(f)
            | FarRegion::BelowPeakFraction(f)
            | FarRegion::LowerDecades(f)
                if !(f > 0.0 && f < 1.0) =>
            {
                return bad("far_region", f, "the fraction must lie strictly in (0, 1)");
            }
            FarRegion::BeyondMm(x) if !(x >= 0.0 && x.is_finite()) => {
                return bad("far_region", x, "the distance must be finite and >= 0");
            }
            _ => {}
        }
        Ok(())
    }
}

/// The measured totals, validated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Totals {
    /// R_direct = R1 (the top layer's reflectance).
    pub r_direct: f64,
    /// R_indirect (the light that crossed the top layer and came back).
    pub r_indirect: f64,
}

impl Totals {
    /// Both in (0, 1), their sum at most 1.
    pub fn new(r_direct: f64, r_indirect: f64) -> Result<Self, FitError> {
        for (name, v) in [("r_direct", r_direct), ("r_indirect", r_indirect)] {
            if !(v > 0.0 && v < 1.0) {
                return Err(FitError::BadParameter {
                    name,
                    value: v,
                    why: "must lie strictly between 0 and 1",
                });
            }
        }
        if r_direct + r_indirect > 1.0 {
            return Err(FitError::BadParameter {
                name: "r_direct + r_indirect",
                value: r_direct + r_indirect,
                why: "a total reflectance cannot exceed 1",
            });
        }
        Ok(Self {
            r_direct,
            r_indirect,
        })
    }
}

/// How a stage used the samples offered to it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageFit {
    /// The solver's result (`params[0]` is the stage's σ't, 1/mm, for the one-parameter
    /// stages).
    pub outcome: FitOutcome,
    /// Samples in the fit.
    pub samples_used: usize,
    /// Samples of the region skipped because their value (or residual) was not positive.
    pub samples_nonpositive: usize,
    /// Samples of the region dropped for lying within the source exclusion.
    pub samples_excluded_near_source: usize,
    /// The source exclusion radius, mm.
    pub exclusion_mm: f64,
    /// Indices (into the profile) of the samples used.
    pub used: Vec<usize>,
}

/// A fitted dipole stage (steps 1 and 5): the model is `scale` × the dipole of (α', σ't) with
/// its top face at `face_eta`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DipoleStage {
    /// α', fixed by the stage's total.
    pub albedo: f64,
    /// σ't, fitted (1/mm).
    pub sigma_t_prime_per_mm: f64,
    /// The dipole's total reflectance (R_indirect in step 1, R2 in step 5).
    pub total_reflectance: f64,
    /// Relative index of the face the dipole sees (η in step 1, 1 in step 5).
    pub face_eta: f64,
    /// Factor on the dipole's profile (1 in step 1, R_indirect/R2 in step 5).
    pub scale: f64,
    /// The fit.
    pub fit: StageFit,
}

/// The fitted slab of step 2 with the totals of step 3.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SlabStage {
    /// α'1, fixed by R1 = R_direct.
    pub albedo: f64,
    /// σ't1, fitted (1/mm).
    pub sigma_t_prime_per_mm: f64,
    /// d (mm).
    pub thickness_mm: f64,
    /// R1 (= R_direct).
    pub reflectance: f64,
    /// Step 3: T1, for light from above.
    pub transmittance: f64,
    /// R1' for light from below (the index-matched face).
    pub reflectance_from_below: f64,
    /// T1' for light from below.
    pub transmittance_from_below: f64,
    /// Whether l = 1/σ't1 > d (the thin-slab regime, where diffusion does not hold).
    pub thin: bool,
    /// The fit (of the residual observed − far model).
    pub fit: StageFit,
}

/// Step 4.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct R2Stage {
    /// R2 = R_indirect/(T1T1' + R1'R_indirect).
    pub r2: f64,
    /// Whether R_indirect(1 − R1') ≤ T1T1' (R2 ≤ 1).
    pub valid: bool,
    /// T1T1' − R_indirect(1 − R1') (≥ 0 when valid).
    pub margin: f64,
}

/// One pass of steps 2–5.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FixedPointStep {
    /// σ't1 after step 2 (1/mm).
    pub sigma_t1_per_mm: f64,
    /// σ't2 after step 5 (1/mm).
    pub sigma_t2_per_mm: f64,
    /// R2 of step 4.
    pub r2: f64,
}

/// The fixed-point iteration of steps 2–5.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FixedPoint {
    /// Passes done (1 = the plain seed).
    pub passes: usize,
    /// Whether the last pass changed σ't1 and σ't2 by less than the tolerance; `None` when no
    /// extra pass was requested.
    pub converged: Option<bool>,
    /// Every pass's values.
    pub history: Vec<FixedPointStep>,
}

/// One layer's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LayerEstimate {
    /// σa (1/mm).
    pub sigma_a_per_mm: f64,
    /// σ's (1/mm).
    pub sigma_s_prime_per_mm: f64,
    /// σ't = σa + σ's (1/mm).
    pub sigma_t_prime_per_mm: f64,
    /// α' = σ's/σ't.
    pub albedo: f64,
    /// The layer's own total reflectance (R1 or R2).
    pub reflectance: f64,
    /// The layer's total transmittance (T1; `None` for the semi-infinite bottom).
    pub transmittance: Option<f64>,
    /// Thickness (mm; `None` = semi-infinite).
    pub thickness_mm: Option<f64>,
}

impl LayerEstimate {
    fn new(
        albedo: f64,
        sigma_t: f64,
        reflectance: f64,
        transmittance: Option<f64>,
        thickness_mm: Option<f64>,
    ) -> Self {
        Self {
            sigma_a_per_mm: (1.0 - albedo) * sigma_t,
            sigma_s_prime_per_mm: albedo * sigma_t,
            sigma_t_prime_per_mm: sigma_t,
            albedo,
            reflectance,
            transmittance,
            thickness_mm,
        }
    }

    /// The layer as a medium of index `eta`.
    pub fn medium(&self, eta: f64) -> Result<Medium, FitError> {
        Ok(Medium::from_albedo(
            self.albedo,
            self.sigma_t_prime_per_mm,
            eta,
        )?)
    }
}

/// A two-layer estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TwoLayerEstimate {
    /// The top layer (finite thickness).
    pub top: LayerEstimate,
    /// The bottom layer (semi-infinite).
    pub bottom: LayerEstimate,
}

/// Everything the seed procedure did, step by step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeedResult {
    /// The totals the procedure was constrained by.
    pub totals: Totals,
    /// Indices of the far region's samples (before positivity and exclusion).
    pub far_region: Vec<usize>,
    /// Indices of the near region's samples.
    pub near_region: Vec<usize>,
    /// Step 1.
    pub far_dipole: DipoleStage,
    /// Steps 2 and 3 (of the last pass); `None` if not reached.
    pub slab: Option<SlabStage>,
    /// Step 4 (of the last pass).
    pub r2: Option<R2Stage>,
    /// Step 5 (of the last pass).
    pub refit: Option<DipoleStage>,
    /// The passes of steps 2–5.
    pub fixed_point: FixedPoint,
    /// The estimate, when every step succeeded.
    pub estimate: Option<TwoLayerEstimate>,
    /// Whether every step succeeded, R2 was valid and the slab is not in the thin-slab regime.
    pub valid: bool,
    /// What went wrong, in words (empty when valid). Stages that did not converge are
    /// listed here too but do not make the result invalid.
    pub problems: Vec<String>,
}

/// Model value of a dipole at |pos| in the profile's geometry.
pub(crate) fn dipole_value(d: &Dipole, g: Geometry, pos: f64) -> f64 {
    match g {
        Geometry::Line => d.line_profile(pos.abs()),
        Geometry::Point => d.reflectance_r(pos.abs()),
    }
}

/// Model value of the top slab's reflectance at |pos|: the diffusion solution the forward
/// model layers ([`Slab::diffusion`]).
pub(crate) fn slab_value(s: &Slab, g: Geometry, pos: f64) -> f64 {
    match g {
        Geometry::Line => s.diffusion().line_reflectance(pos.abs()),
        Geometry::Point => s.diffusion().reflectance_r(pos.abs()),
    }
}

/// Model value of the two-layer model at |pos|.
pub(crate) fn two_layer_value(t: &TwoLayer, g: Geometry, pos: f64) -> f64 {
    match g {
        Geometry::Line => t.line_profile(pos.abs()),
        Geometry::Point => t.profile(pos.abs()),
    }
}

impl DipoleStage {
    /// The stage's dipole.
    pub fn dipole(&self, boundary: Boundary) -> Result<Dipole, FitError> {
        let m = Medium::from_albedo(self.albedo, self.sigma_t_prime_per_mm, self.face_eta)?;
        Ok(Dipole::new(m, boundary)?)
    }

    /// The stage's model at `pos` (scale × dipole).
    pub fn value(&self, boundary: Boundary, g: Geometry, pos: f64) -> Result<f64, FitError> {
        Ok(self.scale * dipole_value(&self.dipole(boundary)?, g, pos))
    }
}

impl SlabStage {
    /// The stage's slab (top face η, bottom face index-matched), as the forward model builds it.
    pub fn slab(&self, eta: f64, boundary: Boundary) -> Result<Slab, FitError> {
        top_slab(
            self.albedo,
            self.sigma_t_prime_per_mm,
            self.thickness_mm,
            eta,
            boundary,
            DEFAULT_TOLERANCE,
        )
    }
}

/// The top layer's slab as [`TwoLayer::index_matched`] builds it for two layers of equal η.
pub(crate) fn top_slab(
    albedo: f64,
    sigma_t: f64,
    d: f64,
    eta: f64,
    boundary: Boundary,
    tolerance: f64,
) -> Result<Slab, FitError> {
    let m = Medium::from_albedo(albedo, sigma_t, eta)?;
    Ok(Slab::with_bottom_eta(m, d, boundary, 1.0, tolerance)?)
}

/// α' of the top slab (σ't, d, η over an index-matched interface) whose total reflectance is
/// `r1`, by a safeguarded secant (Illinois) search on [0, 1]; R1 is monotone in α'.
pub fn top_slab_albedo(
    r1: f64,
    sigma_t: f64,
    d: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<f64, FitError> {
    // Totals come from closed forms that do not depend on the tolerance; 0.1 keeps the pair
    // search of each trial slab short.
    let total = |a: f64| -> Result<f64, FitError> {
        Ok(top_slab(a, sigma_t, d, eta, boundary, 0.1)?
            .diffusion()
            .total_reflectance())
    };
    let max = total(1.0)?;
    if !(r1 >= 0.0 && r1 <= max) {
        return Err(ModelError::from(InputError::Unattainable {
            name: "r_direct",
            value: r1,
            min: 0.0,
            max,
        })
        .into());
    }
    let (mut a, mut b) = (0.0f64, 1.0f64);
    let (mut fa, mut fb) = (total(a)? - r1, max - r1);
    if fb == 0.0 {
        return Ok(1.0);
    }
    if fa >= 0.0 {
        return Ok(0.0);
    }
    let mut side = 0i8;
    for _ in 0..200 {
        let c = if fb != fa {
            (a * fb - b * fa) / (fb - fa)
        } else {
            0.5 * (a + b)
        };
        let c = if c > a && c < b { c } else { 0.5 * (a + b) };
        let fc = total(c)? - r1;
        if fc == 0.0 || (b - a) <= 4.0 * f64::EPSILON * b.max(1e-300) {
            return Ok(c);
        }
        if fc < 0.0 {
            a = c;
            fa = fc;
            if side == -1 {
                fb *= 0.5;
            }
            side = -1;
        } else {
            b = c;
            fb = fc;
            if side == 1 {
                fa *= 0.5;
            }
            side = 1;
        }
        if (b - a) <= 2.0 * f64::EPSILON * b.max(1e-300) {
            return Ok(0.5 * (a + b));
        }
    }
    Ok(0.5 * (a + b))
}

/// The layering quantities at (σ't1, R1): α'1, T1, R1', T1'.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TopTotals {
    pub albedo: f64,
    pub t1: f64,
    pub r1_below: f64,
    pub t1_below: f64,
}

pub(crate) fn top_totals(
    r1: f64,
    sigma_t1: f64,
    d: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<TopTotals, FitError> {
    let albedo = top_slab_albedo(r1, sigma_t1, d, eta, boundary)?;
    // Light from below: the slab with its faces swapped (index-matched face on top).
    let m = Medium::from_albedo(albedo, sigma_t1, 1.0)?;
    let up = top_slab(albedo, sigma_t1, d, eta, boundary, 0.1)?;
    let below = Slab::with_bottom_eta(m, d, boundary, eta, 0.1)?;
    Ok(TopTotals {
        albedo,
        t1: up.diffusion().total_transmittance(),
        r1_below: below.diffusion().total_reflectance(),
        t1_below: below.diffusion().total_transmittance(),
    })
}

/// Step 4: (R2, valid, margin).
pub(crate) fn r2_from(r_indirect: f64, top: &TopTotals) -> R2Stage {
    let tt = top.t1 * top.t1_below;
    let margin = tt - r_indirect * (1.0 - top.r1_below);
    let den = tt + top.r1_below * r_indirect;
    let r2 = if den > 0.0 {
        r_indirect / den
    } else {
        f64::INFINITY
    };
    R2Stage {
        r2: if r2.is_finite() { r2 } else { f64::MAX },
        valid: margin >= 0.0 && r2.is_finite(),
        margin,
    }
}

/// A sample set in log space (and, for the refinement's linear residual, as measured).
pub(crate) struct LogData {
    pub pos: Vec<f64>,
    /// ln y (NaN for a kept non-positive sample, see [`linear_data`]).
    pub ln_y: Vec<f64>,
    /// stderr/y (NaN for a kept non-positive sample).
    pub sigma: Vec<f64>,
    /// y.
    pub y: Vec<f64>,
    /// The absolute stderr (NaN without one).
    pub stderr: Vec<f64>,
    pub idx: Vec<usize>,
}

/// Builds the log-space data of `cands` from values `y` (and absolute stderrs), skipping
/// non-positive values and samples with |pos| < `exclusion_mm`. Returns (data, nonpositive,
/// excluded).
pub(crate) fn log_data(
    profile: &Profile,
    cands: &[usize],
    y: &dyn Fn(usize) -> f64,
    exclusion_mm: f64,
) -> (LogData, usize, usize) {
    sample_data(profile, cands, y, exclusion_mm, false)
}

/// [`log_data`] that also keeps finite non-positive samples that have a stderr: the linear
/// residual (y − model)/stderr needs no logarithm, and dropping the samples that noise pushed
/// below zero would lift a noisy tail.
pub(crate) fn linear_data(
    profile: &Profile,
    cands: &[usize],
    y: &dyn Fn(usize) -> f64,
    exclusion_mm: f64,
) -> (LogData, usize, usize) {
    sample_data(profile, cands, y, exclusion_mm, true)
}

fn sample_data(
    profile: &Profile,
    cands: &[usize],
    y: &dyn Fn(usize) -> f64,
    exclusion_mm: f64,
    keep_nonpositive: bool,
) -> (LogData, usize, usize) {
    let s = profile.samples();
    let mut d = LogData {
        pos: Vec::new(),
        ln_y: Vec::new(),
        sigma: Vec::new(),
        y: Vec::new(),
        stderr: Vec::new(),
        idx: Vec::new(),
    };
    let (mut nonpos, mut excl) = (0, 0);
    for &i in cands {
        let v = y(i);
        if s[i].pos_mm.abs() < exclusion_mm {
            excl += 1;
            continue;
        }
        let kept_nonpositive = keep_nonpositive
            && v.is_finite()
            && s[i].stderr.is_some_and(|e| e > 0.0 && e.is_finite());
        let positive = v > 0.0 && v.is_finite();
        if !(positive || kept_nonpositive) {
            nonpos += 1;
            continue;
        }
        d.pos.push(s[i].pos_mm);
        d.ln_y.push(if v > 0.0 { v.ln() } else { f64::NAN });
        // Relative uncertainty = σ of ln y to first order; unit weights without stderr.
        d.sigma.push(match s[i].stderr {
            Some(e) if v > 0.0 => e / v,
            Some(_) => f64::NAN,
            None => 1.0,
        });
        d.y.push(v);
        d.stderr.push(s[i].stderr.unwrap_or(f64::NAN));
        d.idx.push(i);
    }
    (d, nonpos, excl)
}

/// A stage's model: fills the values at the positions for a σ't; false if it cannot.
pub(crate) type StageModel<'a> = dyn Fn(f64, &[f64], &mut [f64]) -> bool + 'a;

/// A one-parameter stage: σ't (log scale) of a model `values(σ't, pos) -> Option<value>`,
/// with the source exclusion at `k/σ't` (fit, drop, refit once).
pub(crate) fn fit_sigma_t_stage(
    profile: &Profile,
    cands: &[usize],
    y: &dyn Fn(usize) -> f64,
    start: Option<f64>,
    settings: &SeedSettings,
    model: &StageModel<'_>,
) -> StageFit {
    let (lo, hi) = settings.sigma_t_prime_range_per_mm;
    let mut lm = settings.lm;
    lm.absolute_weights = profile.has_stderr();
    let solve = |data: &LogData, p0: f64| -> FitOutcome {
        let spec = [ParamSpec::log("sigma_t_prime_per_mm", p0, lo, hi)];
        let mut vals = vec![0.0; data.pos.len()];
        minimize(&spec, data.pos.len(), &lm, |p, r| {
            if !model(p[0], &data.pos, &mut vals) {
                return false;
            }
            for (i, ri) in r.iter_mut().enumerate() {
                let v = vals[i];
                if !(v > 0.0 && v.is_finite()) {
                    return false;
                }
                *ri = (v.ln() - data.ln_y[i]) / data.sigma[i];
            }
            true
        })
    };
    let cost_at = |data: &LogData, p: f64, vals: &mut [f64]| -> f64 {
        if !model(p, &data.pos, vals) {
            return f64::INFINITY;
        }
        let mut c = 0.0;
        for (i, &v) in vals.iter().enumerate() {
            if !(v > 0.0 && v.is_finite()) {
                return f64::INFINITY;
            }
            c += ((v.ln() - data.ln_y[i]) / data.sigma[i]).powi(2);
        }
        0.5 * c
    };
    // The exclusion is k·l' of the stage's layer, never more than k·d: within the top layer's
    // thickness light has met the interface, and a poor start (a tiny σ't) must not exclude
    // the whole region.
    let k = settings.exclude_mean_free_paths;
    let d = settings.thickness_mm;
    let exclusion = |st: f64| k * (1.0 / st).min(d);
    let (all, _, _) = log_data(profile, cands, y, 0.0);
    let p0 = match start {
        Some(p) => p.clamp(lo, hi),
        None => {
            // Coarse log grid over the box: the best point starts the solver, so a stage
            // does not depend on a guessed start.
            let n = settings.grid_points.max(2);
            let mut vals = vec![0.0; all.pos.len()];
            let mut best = (f64::INFINITY, (lo * hi).sqrt());
            for j in 0..n {
                let p = lo * (hi / lo).powf(j as f64 / (n - 1) as f64);
                let c = cost_at(&all, p, &mut vals);
                if c < best.0 {
                    best = (c, p);
                }
            }
            best.1
        }
    };
    let mut excl = exclusion(p0);
    let (mut data, mut nonpos, mut nexcl) = log_data(profile, cands, y, excl);
    let mut out = solve(&data, p0);
    for _ in 0..2 {
        let e = exclusion(out.params[0]);
        let (d2, n2, x2) = log_data(profile, cands, y, e);
        if d2.idx == data.idx {
            break;
        }
        excl = e;
        let p = out.params[0];
        data = d2;
        nonpos = n2;
        nexcl = x2;
        let prev_evals = out.evaluations;
        out = solve(&data, p);
        out.evaluations += prev_evals;
    }
    StageFit {
        samples_used: data.idx.len(),
        samples_nonpositive: nonpos,
        samples_excluded_near_source: nexcl,
        exclusion_mm: excl,
        used: data.idx,
        outcome: out,
    }
}

/// Runs the seed procedure (steps 1–5 and the fixed-point passes) on `profile` with the
/// measured `totals`. Errors are the caller's: settings out of range, or a region with too few
/// usable samples; a step that fails is reported in the result.
pub fn seed(
    profile: &Profile,
    totals: Totals,
    settings: &SeedSettings,
) -> Result<SeedResult, FitError> {
    settings.validate()?;
    let g = profile.geometry();
    let s = profile.samples();
    let eta = settings.eta;
    let b = settings.boundary;
    let d = settings.thickness_mm;
    let far = settings.far_region.select(profile);
    let near: Vec<usize> = (0..s.len()).filter(|i| !far.contains(i)).collect();
    let far_pos = far.iter().filter(|&&i| s[i].value > 0.0).count();
    if far_pos < 3 {
        return Err(FitError::TooFewSamples {
            region: "far",
            found: far_pos,
            needed: 3,
            rule: format!("far region {}", settings.far_region),
        });
    }
    let near_pos = near.iter().filter(|&&i| s[i].value > 0.0).count();
    if near_pos < 2 {
        return Err(FitError::TooFewSamples {
            region: "near",
            found: near_pos,
            needed: 2,
            rule: format!(
                "every sample outside the far region {}",
                settings.far_region
            ),
        });
    }
    let mut problems = Vec::new();
    let observed = |i: usize| s[i].value;

    // Step 1.
    let albedo_ind = dipole_albedo(totals.r_indirect, eta, b)?;
    let dipole_model = |albedo: f64, face_eta: f64, scale: f64| {
        move |st: f64, pos: &[f64], out: &mut [f64]| -> bool {
            let Ok(m) = Medium::from_albedo(albedo, st, face_eta) else {
                return false;
            };
            let Ok(dp) = Dipole::new(m, b) else {
                return false;
            };
            for (o, &x) in out.iter_mut().zip(pos) {
                *o = scale * dipole_value(&dp, g, x);
            }
            true
        }
    };
    let m1 = dipole_model(albedo_ind, eta, 1.0);
    let fit1 = fit_sigma_t_stage(profile, &far, &observed, None, settings, &m1);
    if !fit1.outcome.stop.converged() {
        problems.push(format!("step 1 (far dipole): {:?}", fit1.outcome.stop));
    }
    let far_dipole = DipoleStage {
        albedo: albedo_ind,
        sigma_t_prime_per_mm: fit1.outcome.params[0],
        total_reflectance: totals.r_indirect,
        face_eta: eta,
        scale: 1.0,
        fit: fit1,
    };

    // A line profile's slab is evaluated on one shared k grid (one set of R̂(k) values for
    // every sample) instead of one cosine transform per sample: at the session's 90–180
    // samples the per-sample transforms were 85 % of the seed's time.
    let slab_line = RefCell::new(LineCache::new());
    let slab_model = |st: f64, pos: &[f64], out: &mut [f64]| -> bool {
        let Ok(a) = top_slab_albedo(totals.r_direct, st, d, eta, b) else {
            return false;
        };
        let Ok(slab) = top_slab(a, st, d, eta, b, DEFAULT_TOLERANCE) else {
            return false;
        };
        match g {
            Geometry::Line => {
                let x_max = pos.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                let need = LineGrid::for_slab(&slab, x_max);
                slab_line
                    .borrow_mut()
                    .line_for(pos, None, need)
                    .evaluate(|k| slab.diffusion().hankel_reflectance(k), out);
                // The grid's sum carries ~1e-15 of the peak in rounding: samples far down a
                // strongly absorbing trial's tail take the per-sample transform instead, so
                // they stay positive as before.
                let peak = out.iter().fold(0.0f64, |m, &v| m.max(v));
                for (o, &x) in out.iter_mut().zip(pos) {
                    if *o <= 1e-12 * peak {
                        *o = slab_value(&slab, g, x);
                    }
                }
            }
            Geometry::Point => {
                for (o, &x) in out.iter_mut().zip(pos) {
                    *o = slab_value(&slab, g, x);
                }
            }
        }
        true
    };

    let mut far_model = far_dipole.clone();
    let mut slab_stage: Option<SlabStage> = None;
    let mut r2_stage: Option<R2Stage> = None;
    let mut refit: Option<DipoleStage> = None;
    let mut history: Vec<FixedPointStep> = Vec::new();
    let mut converged = None;
    let mut failed = false;
    let passes_max = 1 + settings.max_fixed_point_iterations;
    for pass in 0..passes_max {
        // Step 2: the residual near the peak.
        let far_vals: Vec<f64> = match (0..s.len())
            .map(|i| {
                if near.contains(&i) {
                    far_model.value(b, g, s[i].pos_mm)
                } else {
                    Ok(0.0)
                }
            })
            .collect::<Result<Vec<f64>, FitError>>()
        {
            Ok(v) => v,
            Err(e) => {
                problems.push(format!("far model could not be evaluated: {e}"));
                failed = true;
                break;
            }
        };
        let residual = |i: usize| s[i].value - far_vals[i];
        let start1 = slab_stage.as_ref().map(|st| st.sigma_t_prime_per_mm);
        let fit2 = fit_sigma_t_stage(profile, &near, &residual, start1, settings, &slab_model);
        if fit2.samples_used < 2 || fit2.outcome.stop == super::lm::StopReason::InvalidStart {
            problems.push(format!(
                "step 2 (near slab), pass {}: {} usable residual samples, {:?}",
                pass + 1,
                fit2.samples_used,
                fit2.outcome.stop
            ));
            failed = true;
            break;
        }
        if !fit2.outcome.stop.converged() {
            problems.push(format!(
                "step 2 (near slab), pass {}: {:?}",
                pass + 1,
                fit2.outcome.stop
            ));
        }
        let st1 = fit2.outcome.params[0];
        // Step 3.
        let top = match top_totals(totals.r_direct, st1, d, eta, b) {
            Ok(t) => t,
            Err(e) => {
                problems.push(format!("step 3 (T1): {e}"));
                failed = true;
                break;
            }
        };
        slab_stage = Some(SlabStage {
            albedo: top.albedo,
            sigma_t_prime_per_mm: st1,
            thickness_mm: d,
            reflectance: totals.r_direct,
            transmittance: top.t1,
            reflectance_from_below: top.r1_below,
            transmittance_from_below: top.t1_below,
            thin: 1.0 / st1 > d,
            fit: fit2,
        });
        // Step 4.
        let r2 = r2_from(totals.r_indirect, &top);
        r2_stage = Some(r2);
        if !r2.valid {
            problems.push(format!(
                "step 4: R2 = {:.4} is invalid: R_indirect·(1 − R1') = {:.4} exceeds T1·T1' = {:.4}",
                Num(r2.r2),
                Num(totals.r_indirect * (1.0 - top.r1_below)),
                Num(top.t1 * top.t1_below)
            ));
            failed = true;
            break;
        }
        // Step 5.
        let albedo2 = match dipole_albedo(r2.r2, 1.0, b) {
            Ok(a) => a,
            Err(e) => {
                problems.push(format!("step 5: α'2 from R2 = {:.4}: {e}", Num(r2.r2)));
                failed = true;
                break;
            }
        };
        let scale = totals.r_indirect / r2.r2;
        let m5 = dipole_model(albedo2, 1.0, scale);
        let start2 = Some(
            refit
                .as_ref()
                .map_or(far_dipole.sigma_t_prime_per_mm, |r| r.sigma_t_prime_per_mm),
        );
        let fit5 = fit_sigma_t_stage(profile, &far, &observed, start2, settings, &m5);
        if !fit5.outcome.stop.converged() {
            problems.push(format!(
                "step 5 (refit dipole), pass {}: {:?}",
                pass + 1,
                fit5.outcome.stop
            ));
        }
        let st2 = fit5.outcome.params[0];
        let stage5 = DipoleStage {
            albedo: albedo2,
            sigma_t_prime_per_mm: st2,
            total_reflectance: r2.r2,
            face_eta: 1.0,
            scale,
            fit: fit5,
        };
        far_model = stage5.clone();
        refit = Some(stage5);
        let step = FixedPointStep {
            sigma_t1_per_mm: st1,
            sigma_t2_per_mm: st2,
            r2: r2.r2,
        };
        if let Some(prev) = history.last() {
            let rel = |a: f64, b: f64| ((a - b) / b).abs();
            let ok = rel(step.sigma_t1_per_mm, prev.sigma_t1_per_mm)
                <= settings.fixed_point_tolerance
                && rel(step.sigma_t2_per_mm, prev.sigma_t2_per_mm)
                    <= settings.fixed_point_tolerance;
            converged = Some(ok);
            history.push(step);
            if ok {
                break;
            }
        } else {
            history.push(step);
        }
    }
    if let Some(sl) = slab_stage.as_ref().filter(|sl| sl.thin && !failed) {
        // Diffusion does not hold in a slab thinner than its transport length: such an
        // estimate is flagged and not returned (the refinement restarts elsewhere).
        problems.push(format!(
            "step 2: l1 = 1/σ't1 = {:.3} mm exceeds d = {} mm (thin-slab regime: not trusted)",
            Num(1.0 / sl.sigma_t_prime_per_mm),
            Num(d)
        ));
        failed = true;
    }
    if settings.max_fixed_point_iterations > 0 && converged.is_none() && !failed {
        converged = Some(false);
    }
    if converged == Some(false) && !failed {
        problems.push(format!(
            "the passes of steps 2–5 did not reach a fixed point within {} passes",
            history.len()
        ));
    }
    let estimate = match (&slab_stage, &refit, failed) {
        (Some(sl), Some(rf), false) => Some(TwoLayerEstimate {
            top: LayerEstimate::new(
                sl.albedo,
                sl.sigma_t_prime_per_mm,
                sl.reflectance,
                Some(sl.transmittance),
                Some(d),
            ),
            bottom: LayerEstimate::new(
                rf.albedo,
                rf.sigma_t_prime_per_mm,
                rf.total_reflectance,
                None,
                None,
            ),
        }),
        _ => None,
    };
    Ok(SeedResult {
        totals,
        far_region: far,
        near_region: near,
        far_dipole,
        slab: slab_stage,
        r2: r2_stage,
        refit,
        fixed_point: FixedPoint {
            passes: history.len(),
            converged: if settings.max_fixed_point_iterations > 0 {
                converged
            } else {
                None
            },
            history,
        },
        valid: estimate.is_some() && !failed,
        estimate,
        problems,
    })
}

impl SeedResult {
    /// The final far model (step 5 when reached, else step 1).
    pub fn far_model(&self) -> &DipoleStage {
        self.refit.as_ref().unwrap_or(&self.far_dipole)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn far_region_parses_and_refuses() {
        assert_eq!(
            "outer:0.5".parse::<FarRegion>().unwrap(),
            FarRegion::OuterFraction(0.5)
        );
        assert_eq!(
            "beyond-mm:2".parse::<FarRegion>().unwrap(),
            FarRegion::BeyondMm(2.0)
        );
        assert_eq!(
            "decades:0.66".parse::<FarRegion>().unwrap(),
            FarRegion::LowerDecades(0.66)
        );
        for bad in [
            "outer",
            "outer:1.5",
            "near:0.3",
            "below-peak:x",
            "beyond-mm:-1",
        ] {
            let e = bad.parse::<FarRegion>().unwrap_err().to_string();
            assert!(e.contains("far_region") && e.contains(bad), "{e}");
        }
        let f = FarRegion::default();
        assert_eq!(f.to_string().parse::<FarRegion>().unwrap(), f);
    }

    #[test]
    fn top_slab_albedo_round_trips() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for (a, st) in [(0.9, 4.3), (0.5, 2.0), (0.99, 10.0), (0.2, 3.0)] {
                let slab = top_slab(a, st, 0.5, 1.4, b, 0.1).unwrap();
                let r = slab.diffusion().total_reflectance();
                let back = top_slab_albedo(r, st, 0.5, 1.4, b).unwrap();
                assert!((back - a).abs() < 1e-12, "{b:?} {a} {st}: {back}");
            }
        }
        let e = top_slab_albedo(0.99, 2.0, 0.5, 1.4, Boundary::Classical).unwrap_err();
        assert!(e.to_string().contains("r_direct"), "{e}");
    }

    /// The layering inversion of step 4 is exact for the forward model's totals.
    #[test]
    fn r2_inverts_the_forward_totals() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let top = Medium::new(0.2, 4.0, 1.4).unwrap();
            let bottom = Medium::new(0.03, 1.5, 1.4).unwrap();
            let tl = TwoLayer::index_matched(top, 0.5, bottom, b).unwrap();
            let r1 = tl.direct_reflectance();
            let t = top_totals(r1, top.sigma_t_prime_per_mm(), 0.5, 1.4, b).unwrap();
            assert!((t.albedo - top.albedo()).abs() < 1e-10);
            let r2 = r2_from(tl.indirect_reflectance(), &t);
            assert!(r2.valid);
            assert!(
                (r2.r2 - tl.bottom().total_reflectance()).abs() < 1e-10,
                "{} vs {}",
                r2.r2,
                tl.bottom().total_reflectance()
            );
        }
    }

    #[test]
    fn totals_are_validated() {
        assert!(Totals::new(0.1, 0.3).is_ok());
        for (a, b) in [(0.0, 0.3), (0.1, 1.0), (0.6, 0.5), (f64::NAN, 0.2)] {
            assert!(Totals::new(a, b).is_err(), "{a} {b}");
        }
    }
}
