//! Joint refinement: the full two-layer forward model ([`TwoLayer::index_matched`], a
//! multipole slab of the given thickness over a dipole, layered with Kubelka–Munk in Hankel
//! space) fitted to the whole profile, started from the seed estimate (`docs/fit.md`, "Joint
//! refinement").
//!
//! The free parameters are σ't1 and σ't2 (log scale, in the box of
//! [`SeedSettings::sigma_t_prime_range_per_mm`]). The measured totals are **hard constraints**,
//! imposed by the parameterisation: for a trial σ't1, α'1 is the albedo whose slab reflectance
//! is R_direct; T1, R1', T1' follow; R2 = R_indirect/(T1T1' + R1'R_indirect) inverts the
//! layering at k = 0 and α'2 = `dipole_albedo(R2)` at the index-matched interface. So every
//! trial model reproduces both measured totals exactly, and the profile fixes only the two
//! length scales. A trial where R_direct is not attainable for the slab, or R2 > 1, cannot be
//! evaluated and counts as an infinite cost.
//!
//! What is identifiable: with d and η given and both totals measured, the profile's shape
//! determines σ't1 (the width of the near-peak part) and σ't2 (the far decay); σa and σ's of
//! each layer follow. The thickness is *not* fitted: d and σ't1 trade against each other in
//! the near-peak shape (a thicker, less scattering layer looks alike), so d must come from
//! elsewhere. The uncertainties reported are those of the profile fit only; the totals are
//! taken as exact (their own uncertainty, unknown here, would add to every parameter's).
//!
//! With per-sample stderr the residuals are (model − observed)/stderr, non-positive samples
//! included (the log residual to first order, without its noise bias); without stderr they are
//! ln(model) − ln(observed) with unit weights and the covariance scaled by the reduced χ²,
//! non-positive samples skipped. Samples within
//! [`SeedSettings::exclude_mean_free_paths`]·min(l1, d) of the source are dropped (l1 = 1/σ't1 at
//! the fitted value; fit, drop, refit while the set changes, at most twice). With a noise model
//! and a sampled split the totals are corrected for the max/min's noise bias and the fit solved
//! again ([`RefineInputs::noise`]).

use serde::Serialize;

use std::cell::RefCell;

use super::error::FitError;
use super::lm::{minimize, FitOutcome, ParamSpec};
use super::profile::{Geometry, Profile};
use super::seed::{
    linear_data, log_data, r2_from, top_totals, two_layer_value, LayerEstimate, LogData,
    SeedResult, SeedSettings, StageFit, Totals, TwoLayerEstimate,
};
use crate::model::convolved::{LineCache, LineGrid, LineSpread};
use crate::model::inverse::dipole_albedo;
use crate::model::separation::noise::{SplitBias, SplitNoise};
use crate::model::{Medium, SeparationResponse, TwoLayer};
use crate::num::Num;

/// What the refinement is given beyond the profile, the totals and the settings
/// (`docs/fit.md`, "Joint refinement"). `RefineInputs::default()` is today's refinement: no LSF,
/// R1 = R_direct, the settings' source exclusion.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RefineInputs {
    /// The line spread function the measured line profile is convolved with (line geometry
    /// only); the model is convolved with it and fitted to the whole profile.
    pub lsf: Option<LineSpread>,
    /// The separation that produced the totals: the model's split at its period is constrained
    /// to (R_direct, R_indirect). `None`: the `total` constraint, R1 = R_direct.
    pub response: Option<SeparationResponse>,
    /// Overrides [`SeedSettings::exclude_mean_free_paths`] for the refinement; `None`: 0 with an
    /// LSF (the convolved model describes the near-peak samples), the setting without.
    pub exclude_mean_free_paths: Option<f64>,
    /// The camera noise of the separation's frames (with a sampled `response` only): the
    /// max/min of noisy frames reads R_direct high, so the measured totals are corrected by the
    /// noise's expected bias at the refined estimate ([`SeparationResponse::noise_bias`]) and
    /// the fit is solved again (`docs/fit.md`, "The noise's max/min bias"). `None`: the totals
    /// are taken as the noise-free split.
    pub noise: Option<SplitNoise>,
}

impl RefineInputs {
    /// The line spread function from a `lsf-<C>.csv` profile (`x_mm,L[,stderr]`, any
    /// normalisation; stderr is ignored), clipped, windowed and normalised by
    /// [`LineSpread::from_samples`] with its default tail fraction.
    pub fn lsf_from_profile(lsf: &Profile) -> Result<LineSpread, FitError> {
        if lsf.geometry() != Geometry::Line {
            return Err(FitError::BadProfile {
                source_name: "line spread function".into(),
                what: "a line spread function must be a line profile (`x_mm,L[,stderr]`)".into(),
            });
        }
        let x: Vec<f64> = lsf.samples().iter().map(|s| s.pos_mm).collect();
        let v: Vec<f64> = lsf.samples().iter().map(|s| s.value).collect();
        Ok(LineSpread::from_samples(
            &x,
            &v,
            LineSpread::DEFAULT_TAIL_FRACTION,
        )?)
    }

    /// The source exclusion in mean free paths these inputs use with `settings`.
    pub fn exclusion_mean_free_paths(&self, settings: &SeedSettings) -> f64 {
        match (self.exclude_mean_free_paths, &self.lsf) {
            (Some(k), _) => k,
            (None, Some(_)) => 0.0,
            (None, None) => settings.exclude_mean_free_paths,
        }
    }

    /// "total" or the pattern's name.
    pub fn constraint_name(&self) -> &'static str {
        self.response.as_ref().map_or("total", |r| r.kind().name())
    }
}

/// The refinement's inputs as used, for `fit.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefineSummary {
    /// "total" (R1 = R_direct) or the pattern whose split is constrained ("checker", "stripes",
    /// "sinusoid").
    pub constraint: &'static str,
    /// The pattern period of the split constraint (mm).
    pub period_mm: Option<f64>,
    /// Shifts of a sampled split (the set's shifts and the optics' blur modelled); `None`: the
    /// ideal split (continuous shifts, no blur) or no split.
    pub shifts: Option<usize>,
    /// Whether the model was convolved with a line spread function.
    pub lsf: bool,
    /// LSF samples after windowing.
    pub lsf_samples: Option<usize>,
    /// Fraction of the LSF's area its window dropped.
    pub lsf_discarded_fraction: Option<f64>,
    /// The source exclusion used, in mean free paths of the top layer.
    pub exclude_mean_free_paths: f64,
    /// k nodes of the line evaluator at the end (0: per-sample transforms, point geometry).
    pub k_nodes: usize,
    /// Model evaluations (each one set of R̂12 on the grid for line profiles).
    pub model_evaluations: usize,
    /// At the estimate with a split constraint: the model's R1 and Î(0) (what the totals mean
    /// once the period's split is undone).
    pub model_r1: Option<f64>,
    /// See [`RefineSummary::model_r1`].
    pub model_r_indirect: Option<f64>,
    /// At the estimate with a split constraint: the fraction of R1 the split calls direct,
    /// D(R̂1)/R1 (the maps undo the split per pixel with it).
    pub model_direct_fraction_r1: Option<f64>,
    /// The fraction of Î(0) the split calls direct, D(Î)/Î(0).
    pub model_direct_fraction_indirect: Option<f64>,
    /// The totals' correction for the separation's noise, where [`RefineInputs::noise`] was
    /// given and the split is sampled.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_correction: Option<NoiseCorrection>,
}

/// How the refinement corrected the measured totals for the noise of the separation's frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoiseCorrection {
    /// The noise model and DN scale used.
    pub noise: SplitNoise,
    /// The expected bias the last solve subtracted (at the previous solve's estimate).
    pub bias: SplitBias,
    /// The totals the last solve was constrained to: measured − bias.
    pub r_direct: f64,
    /// See [`NoiseCorrection::r_direct`].
    pub r_indirect: f64,
    /// Solves: the first with the measured totals, then one per correction.
    pub solves: usize,
    /// Whether the bias at the final estimate is within 1 % of the one its solve used, in both
    /// ΔD and ΔG (the correction is self-consistent); false also where the loop stopped for
    /// another reason, which `problems` then names.
    pub settled: bool,
}

/// Corrections of the totals for the noise at most (each one a solve started at the last
/// estimate); the bias moves little with the estimate, so the second settles it.
pub const NOISE_CORRECTIONS: usize = 2;

/// Above this reduced χ² (profiles with per-sample uncertainties) the refined estimate is not
/// valid: the residuals are about 30× the stated uncertainties, the model does not describe the
/// profile. Noise-free simulated two-layer sessions, whose uncertainties come only from the
/// spread along the line, reach 60–170; the default simulated scene (a Gaussian kernel, not a
/// two-layer medium) about 3000.
pub const MAX_REDUCED_CHI2: f64 = 1000.0;

/// One-sigma uncertainties of one layer's parameters (propagated from the σ't covariance).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LayerUncertainty {
    /// Of σa (1/mm).
    pub sigma_a_per_mm: f64,
    /// Of σ's (1/mm).
    pub sigma_s_prime_per_mm: f64,
    /// Of σ't (1/mm).
    pub sigma_t_prime_per_mm: f64,
    /// Of α'.
    pub albedo: f64,
    /// Of the layer's reflectance (0 for the top layer: R1 is measured; R2 for the bottom).
    pub reflectance: f64,
}

/// The refined fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refined {
    /// Where the solver started (σ't1, σ't2), 1/mm.
    pub start_sigma_t_prime_per_mm: (f64, f64),
    /// Whether the given start could not be evaluated and a grid search chose it instead.
    pub start_searched: bool,
    /// The estimate at the end; `None` if the model could not be evaluated there.
    pub estimate: Option<TwoLayerEstimate>,
    /// Uncertainties of [`Refined::estimate`] (top, bottom); `None` where the covariance is.
    pub uncertainties: Option<(LayerUncertainty, LayerUncertainty)>,
    /// The fit (`params` = σ't1, σ't2).
    pub fit: StageFit,
    /// Whether the solver converged, off the σ't box, outside the thin-slab regime, with an
    /// estimate that can be evaluated.
    pub valid: bool,
    /// Whether l1 = 1/σ't1 > d (the thin-slab regime, where diffusion does not hold).
    pub thin_top: bool,
    /// What went wrong, in words.
    pub problems: Vec<String>,
    /// The inputs used (LSF, constraint, exclusion) and the evaluator's size.
    pub inputs: RefineSummary,
}

/// The two-layer estimate at (σ't1, σ't2) under the totals' constraints.
pub fn layers_at(
    sigma_t1: f64,
    sigma_t2: f64,
    totals: Totals,
    settings: &SeedSettings,
) -> Result<TwoLayerEstimate, FitError> {
    layers_at_impl(sigma_t1, sigma_t2, totals, settings, false)
}

/// R2 of the proxy model the split's fixed point starts from when the totals ask for R2 > 1.
const PROXY_R2_MAX: f64 = 0.999;

fn layers_at_impl(
    sigma_t1: f64,
    sigma_t2: f64,
    totals: Totals,
    settings: &SeedSettings,
    clamp_r2: bool,
) -> Result<TwoLayerEstimate, FitError> {
    let b = settings.boundary;
    let d = settings.thickness_mm;
    let top = top_totals(totals.r_direct, sigma_t1, d, settings.eta, b)?;
    let mut r2 = r2_from(totals.r_indirect, &top);
    if clamp_r2 && !r2.valid {
        r2.r2 = PROXY_R2_MAX;
        r2.valid = true;
    }
    if !r2.valid {
        return Err(FitError::BadParameter {
            name: "r2",
            value: r2.r2,
            why: "R_indirect·(1 − R1') exceeds T1·T1' at this σ't1: no bottom layer reproduces R_indirect",
        });
    }
    let a2 = dipole_albedo(r2.r2, 1.0, b)?;
    Ok(TwoLayerEstimate {
        top: LayerEstimate {
            sigma_a_per_mm: (1.0 - top.albedo) * sigma_t1,
            sigma_s_prime_per_mm: top.albedo * sigma_t1,
            sigma_t_prime_per_mm: sigma_t1,
            albedo: top.albedo,
            reflectance: totals.r_direct,
            transmittance: Some(top.t1),
            thickness_mm: Some(d),
        },
        bottom: LayerEstimate {
            sigma_a_per_mm: (1.0 - a2) * sigma_t2,
            sigma_s_prime_per_mm: a2 * sigma_t2,
            sigma_t_prime_per_mm: sigma_t2,
            albedo: a2,
            reflectance: r2.r2,
            transmittance: None,
            thickness_mm: None,
        },
    })
}

/// The forward model of an estimate.
pub fn two_layer_model(
    e: &TwoLayerEstimate,
    settings: &SeedSettings,
) -> Result<TwoLayer, FitError> {
    let top = Medium::from_albedo(e.top.albedo, e.top.sigma_t_prime_per_mm, settings.eta)?;
    let bottom = Medium::from_albedo(e.bottom.albedo, e.bottom.sigma_t_prime_per_mm, settings.eta)?;
    Ok(TwoLayer::index_matched(
        top,
        settings.thickness_mm,
        bottom,
        settings.boundary,
    )?)
}

#[cfg(test)]
thread_local! {
    /// Tests: evaluate the split by the reference sums ([`SeparationResponse::direct`]).
    static REFERENCE_SPLIT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether the split is evaluated by [`SeparationResponse::direct`] (tests' reference) rather
/// than [`SeparationResponse::direct_fast`].
#[inline]
fn reference_split() -> bool {
    #[cfg(test)]
    {
        REFERENCE_SPLIT.with(|c| c.get())
    }
    #[cfg(not(test))]
    {
        false
    }
}

/// Most fixed-point passes of the split constraint.
const SPLIT_ITERATIONS: usize = 40;

/// The two-layer estimate at (σ't1, σ't2) whose split by `response` is the measured totals:
/// D(R̂12) = R_direct and R̂12(0) − D = R_indirect (`None`: [`layers_at`], R1 = R_direct).
///
/// A scalar root search on the model's own R1 (with I = R_direct + R_indirect − R1, so the
/// total is always met): D(R1) = R_direct, each trial being [`layers_at`] at (R1, I). With
/// c1 = D(R̂1)/R1 and c2 = D(Î)/I (the fractions of each part the separation calls direct) the
/// first step solves R1·c1 + I·c2 = R_direct with the fractions frozen; secant steps follow.
/// Stops when R1 moves by less than 1e-12 (relative). The passes use a proxy whose R2 is capped below 1 (the measured
/// R_indirect contains top-layer light, so R1 = R_direct, I = R_indirect can ask for R2 > 1 where
/// the split's answer is valid); the end point must be valid without the cap.
pub fn layers_at_with(
    sigma_t1: f64,
    sigma_t2: f64,
    totals: Totals,
    settings: &SeedSettings,
    response: Option<&SeparationResponse>,
) -> Result<TwoLayerEstimate, FitError> {
    split_layers(sigma_t1, sigma_t2, totals, settings, response, None).map(|(e, _)| e)
}

/// [`layers_at_with`] starting the fixed point at R1 = `r1_start` (the last trial's, in the
/// refinement; R_direct if `None`); returns the estimate and its R1.
fn split_layers(
    sigma_t1: f64,
    sigma_t2: f64,
    totals: Totals,
    settings: &SeedSettings,
    response: Option<&SeparationResponse>,
    r1_start: Option<f64>,
) -> Result<(TwoLayerEstimate, f64), FitError> {
    let Some(resp) = response else {
        return layers_at(sigma_t1, sigma_t2, totals, settings).map(|e| (e, totals.r_direct));
    };
    let fail = |why: String| FitError::SplitConstraint {
        sigma_t1,
        sigma_t2,
        why,
    };
    let total = totals.r_direct + totals.r_indirect;
    // The model's direct part at R1 = r (I = total − r), with c1, c2.
    let direct_at = |r: f64| -> Result<(f64, f64, f64), FitError> {
        let t = Totals::new(r, total - r)?;
        let e = layers_at_impl(sigma_t1, sigma_t2, t, settings, true)?;
        let model = two_layer_model(&e, settings)?;
        let (d1, di) = if reference_split() {
            (
                resp.direct(|k| model.direct_hankel(k)).0,
                resp.direct(|k| model.indirect_hankel(k)).0,
            )
        } else {
            (
                resp.direct_fast(|k| model.direct_hankel(k)),
                resp.direct_fast(|k| model.indirect_hankel(k)),
            )
        };
        let c1 = d1 / model.direct_reflectance();
        let c2 = di / model.indirect_reflectance();
        if !(c1 > c2 && c1.is_finite() && c2.is_finite()) {
            return Err(fail(format!(
                "the top layer's direct fraction {:.4} does not exceed the indirect light's {:.4}",
                Num(c1),
                Num(c2)
            )));
        }
        Ok((d1 + di, c1, c2))
    };
    let inside = |r: f64| r > 0.0 && r < total;
    let mut ra = r1_start.filter(|&r| inside(r)).unwrap_or(totals.r_direct);
    let (mut da, c1, c2) = direct_at(ra)?;
    // First step: the fixed point of R1·c1 + I·c2 = R_direct with the fractions frozen; then
    // secant steps on D(R1) = R_direct (the plain fixed point converges slowly where c1 is
    // small and depends on the albedo, e.g. partial-current slabs at short periods).
    let mut rb = (totals.r_direct - c2 * total) / (c1 - c2);
    for _ in 0..SPLIT_ITERATIONS {
        if !inside(rb) {
            return Err(fail(format!(
                "R1 = {:.4} (outside (0, {:.4})) would be needed for a direct part of {:.4}",
                Num(rb),
                Num(total),
                Num(totals.r_direct)
            )));
        }
        if (rb - ra).abs() <= 1e-12 * rb {
            let e = layers_at(sigma_t1, sigma_t2, Totals::new(rb, total - rb)?, settings)?;
            return Ok((e, rb));
        }
        let (db, c1, c2) = direct_at(rb)?;
        let next = if db != da {
            rb - (db - totals.r_direct) * (rb - ra) / (db - da)
        } else {
            (totals.r_direct - c2 * total) / (c1 - c2)
        };
        let next = if inside(next) {
            next
        } else {
            (totals.r_direct - c2 * total) / (c1 - c2)
        };
        (ra, da) = (rb, db);
        rb = next;
    }
    Err(fail(format!(
        "no fixed point in {SPLIT_ITERATIONS} passes (last R1 = {:.4})",
        Num(rb)
    )))
}

/// (σ't1, σ't2) for a message, four decimals each.
fn pair(a: f64, b: f64) -> String {
    format!("({:.4}, {:.4})", Num(a), Num(b))
}

/// Values of a model at the profile's positions: the shared k grid for line profiles (with
/// or without an LSF, rebuilt only when a trial model needs a finer or longer grid or the
/// positions change), per-sample transforms for point profiles.
struct Evaluator<'a> {
    geometry: Geometry,
    lsf: Option<&'a LineSpread>,
    line: RefCell<LineCache>,
    evaluations: std::cell::Cell<usize>,
}

impl Evaluator<'_> {
    fn values(&self, model: &TwoLayer, pos: &[f64], out: &mut [f64]) {
        self.evaluations.set(self.evaluations.get() + 1);
        if self.geometry == Geometry::Point {
            for (o, &x) in out.iter_mut().zip(pos) {
                *o = two_layer_value(model, Geometry::Point, x);
            }
            return;
        }
        let x_max = pos.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        let half = self.lsf.map_or(0.0, |l| l.half_support_mm());
        let need = LineGrid::for_model(model, x_max, half);
        self.line
            .borrow_mut()
            .line_for(pos, self.lsf, need)
            .two_layer(model, out);
    }

    fn k_nodes(&self) -> usize {
        self.line.borrow().k_nodes()
    }
}

/// Refines from the seed: its estimate when valid, else its best partial values (the slab's
/// σ't1 or the box's geometric mean; the far dipole's σ't).
pub fn refine(
    profile: &Profile,
    totals: Totals,
    seed: &SeedResult,
    settings: &SeedSettings,
) -> Result<Refined, FitError> {
    refine_with(profile, totals, seed, settings, &RefineInputs::default())
}

/// [`refine`] with an LSF, a separation response and an exclusion override.
pub fn refine_with(
    profile: &Profile,
    totals: Totals,
    seed: &SeedResult,
    settings: &SeedSettings,
    inputs: &RefineInputs,
) -> Result<Refined, FitError> {
    let (lo, hi) = settings.sigma_t_prime_range_per_mm;
    let start = match &seed.estimate {
        Some(e) => (e.top.sigma_t_prime_per_mm, e.bottom.sigma_t_prime_per_mm),
        None => (
            seed.slab
                .as_ref()
                .map_or((lo * hi).sqrt(), |s| s.sigma_t_prime_per_mm),
            seed.far_dipole.sigma_t_prime_per_mm,
        ),
    };
    refine_from_with(profile, totals, start, settings, inputs)
}

/// Refines from a given start (σ't1, σ't2), 1/mm.
pub fn refine_from(
    profile: &Profile,
    totals: Totals,
    start: (f64, f64),
    settings: &SeedSettings,
) -> Result<Refined, FitError> {
    refine_from_with(profile, totals, start, settings, &RefineInputs::default())
}

/// [`refine_from`] with an LSF, a separation response, an exclusion override and the
/// separation's noise.
pub fn refine_from_with(
    profile: &Profile,
    totals: Totals,
    start: (f64, f64),
    settings: &SeedSettings,
    inputs: &RefineInputs,
) -> Result<Refined, FitError> {
    let mut cur = refine_solve(profile, totals, start, settings, inputs)?;
    let (Some(noise), Some(response)) = (&inputs.noise, &inputs.response) else {
        return Ok(cur);
    };
    let mut used: Option<NoiseCorrection> = None;
    let mut solves = 1;
    let mut problems = Vec::new();
    let mut exhausted = false;
    // Within 1 % of the bias (or 1e-9 of reflectance): the correction is self-consistent.
    let close = |a: f64, b: f64| (a - b).abs() <= 0.01 * b.abs().max(1e-7);
    while let Some(e) = cur.estimate {
        let bias = match two_layer_model(&e, settings).and_then(|m| {
            let k_hat = |k: f64| m.direct_hankel(k) + m.indirect_hankel(k);
            Ok(response.noise_bias(k_hat, noise)?)
        }) {
            Ok(Some(b)) => b,
            Ok(None) => break,
            Err(err) => {
                problems.push(format!(
                    "noise correction: the bias cannot be evaluated: {err}"
                ));
                break;
            }
        };
        if let Some(u) = used.as_mut() {
            u.settled = close(bias.direct, u.bias.direct) && close(bias.global, u.bias.global);
            if u.settled {
                break;
            }
        }
        if solves > NOISE_CORRECTIONS {
            exhausted = true;
            break;
        }
        let t = match Totals::new(
            totals.r_direct - bias.direct,
            totals.r_indirect - bias.global,
        ) {
            Ok(t) => t,
            Err(err) => {
                problems.push(format!(
                    "noise correction: the corrected totals are not valid: {err}"
                ));
                break;
            }
        };
        let st = (e.top.sigma_t_prime_per_mm, e.bottom.sigma_t_prime_per_mm);
        // A solve with the corrected totals replaces the last one only if it is as valid:
        // the correction must not turn a good fit into an error.
        let next = match refine_solve(profile, t, st, settings, inputs) {
            Ok(r) if r.valid || !cur.valid => r,
            Ok(r) => {
                problems.push(format!(
                    "noise correction: the solve with the corrected totals is not valid ({}); the previous solve is kept",
                    r.problems.join("; ")
                ));
                break;
            }
            Err(err) => {
                problems.push(format!(
                    "noise correction: the solve with the corrected totals failed ({err}); the previous solve is kept"
                ));
                break;
            }
        };
        let evaluations = cur.inputs.model_evaluations;
        cur = next;
        cur.inputs.model_evaluations += evaluations;
        solves += 1;
        used = Some(NoiseCorrection {
            noise: *noise,
            bias,
            r_direct: t.r_direct,
            r_indirect: t.r_indirect,
            solves,
            settled: false,
        });
    }
    if let Some(u) = used
        .as_ref()
        .filter(|u| !u.settled && !exhausted && problems.is_empty())
    {
        problems.push(format!(
            "noise correction: the last solve has no estimate to check its bias at (ΔR_direct used = {:.3e})",
            u.bias.direct
        ));
    }
    if let Some(u) = used.as_ref().filter(|_| exhausted) {
        problems.push(format!(
            "noise correction: the bias had not settled after {} corrections (last ΔR_direct = {:.3e})",
            u.solves - 1,
            u.bias.direct
        ));
    }
    cur.problems.extend(problems);
    cur.inputs.noise_correction = used;
    Ok(cur)
}

/// One solve of the refinement at fixed totals.
fn refine_solve(
    profile: &Profile,
    totals: Totals,
    start: (f64, f64),
    settings: &SeedSettings,
    inputs: &RefineInputs,
) -> Result<Refined, FitError> {
    settings.validate()?;
    let g = profile.geometry();
    if inputs.lsf.is_some() && g != Geometry::Line {
        return Err(FitError::BadProfile {
            source_name: "refinement input".into(),
            what: "a line spread function applies to line profiles only; this is a point profile"
                .into(),
        });
    }
    let k = inputs.exclusion_mean_free_paths(settings);
    if !(k >= 0.0 && k.is_finite()) {
        return Err(FitError::BadParameter {
            name: "exclude_mean_free_paths",
            value: k,
            why: "must be finite and >= 0",
        });
    }
    let response = inputs.response.as_ref();
    // The split's fixed point starts where the last trial's ended (trials move little).
    let last_r1 = std::cell::Cell::new(None);
    let layers = |a: f64, b: f64| {
        split_layers(a, b, totals, settings, response, last_r1.get()).map(|(e, r1)| {
            last_r1.set(Some(r1));
            e
        })
    };
    let ev = Evaluator {
        geometry: g,
        lsf: inputs.lsf.as_ref(),
        line: RefCell::new(LineCache::new()),
        evaluations: std::cell::Cell::new(0),
    };
    let s = profile.samples();
    let (lo, hi) = settings.sigma_t_prime_range_per_mm;
    let mut lm = settings.lm;
    lm.absolute_weights = profile.has_stderr();
    let all: Vec<usize> = (0..s.len()).collect();
    let observed = |i: usize| s[i].value;
    // With per-sample uncertainties the residual is (model − y)/stderr: the log residual
    // (ln model − ln y)·y/stderr to first order, but without its noise bias. A sample at SNR 3
    // has E[ln y] ≈ ln μ − 1/18, and its weight y²/stderr² grows when it happens to be high:
    // both lift a noisy tail, which on the simulated phantom moved blue's σ's2 by −5 %
    // (docs/fit.md, "The noise's max/min bias"). Without uncertainties: unit log weights.
    let linear = lm.absolute_weights;
    let residual = move |v: f64, data: &LogData, i: usize| -> f64 {
        if linear {
            (v - data.y[i]) / data.stderr[i]
        } else {
            (v.ln() - data.ln_y[i]) / data.sigma[i]
        }
    };
    let samples = |exclusion_mm: f64| {
        if linear {
            linear_data(profile, &all, &observed, exclusion_mm)
        } else {
            log_data(profile, &all, &observed, exclusion_mm)
        }
    };
    let solve = |data: &LogData, p0: (f64, f64)| -> FitOutcome {
        let pos = &data.pos;
        let spec = [
            ParamSpec::log("sigma_t1_prime_per_mm", p0.0, lo, hi),
            ParamSpec::log("sigma_t2_prime_per_mm", p0.1, lo, hi),
        ];
        let mut v = vec![0.0; pos.len()];
        minimize(&spec, pos.len(), &lm, |p, r| {
            let Ok(e) = layers(p[0], p[1]) else {
                return false;
            };
            let Ok(model) = two_layer_model(&e, settings) else {
                return false;
            };
            ev.values(&model, pos, &mut v);
            for (i, ri) in r.iter_mut().enumerate() {
                if !(v[i] > 0.0 && v[i].is_finite()) {
                    return false;
                }
                *ri = residual(v[i], data, i);
            }
            true
        })
    };
    let exclusion = |st: f64| k * (1.0 / st).min(settings.thickness_mm);
    let mut excl = exclusion(start.0.clamp(lo, hi));
    let (mut data, mut nonpos, mut nexcl) = samples(excl);
    if data.idx.len() < 3 {
        return Err(FitError::TooFewSamples {
            region: "whole",
            found: data.idx.len(),
            needed: 3,
            rule: format!("positive samples beyond {:.3} mm of the source", Num(excl)),
        });
    }
    // A start where the model cannot be evaluated (R_direct unattainable for the slab, or
    // R2 > 1: the seed flags the latter) is replaced by the best point of a log grid, first
    // over σ't1 alone, then over both.
    let cost = |p: (f64, f64)| -> f64 {
        let Ok(e) = layers(p.0, p.1) else {
            return f64::INFINITY;
        };
        let Ok(model) = two_layer_model(&e, settings) else {
            return f64::INFINITY;
        };
        let mut v = vec![0.0; data.pos.len()];
        ev.values(&model, &data.pos, &mut v);
        let mut c = 0.0;
        for (i, &vi) in v.iter().enumerate() {
            if !(vi > 0.0 && vi.is_finite()) {
                return f64::INFINITY;
            }
            c += residual(vi, &data, i).powi(2);
        }
        0.5 * c
    };
    // σ't1 values where both totals can be met (R_direct attainable, R2 ≤ 1): this depends on
    // σ't1 alone under the total constraint, and the window can be narrow (weakly absorbing
    // bottom layers). Under a split constraint it depends on σ't2 too: scanned at the start's.
    let scan_t2 = if response.is_some() {
        start.1.clamp(lo, hi)
    } else {
        1.0
    };
    let n_scan = 97;
    let valid_t1: Vec<f64> = (0..n_scan)
        .map(|j| lo * (hi / lo).powf(j as f64 / (n_scan - 1) as f64))
        .filter(|&a| layers(a, scan_t2).is_ok())
        .collect();
    let n = settings.grid_points.clamp(2, 9);
    let pick = |v: &[f64]| -> Vec<f64> {
        if v.len() <= n {
            return v.to_vec();
        }
        (0..n).map(|j| v[j * (v.len() - 1) / (n - 1)]).collect()
    };
    let grid2: Vec<f64> = (0..n)
        .map(|j| lo * (hi / lo).powf(j as f64 / (n - 1) as f64))
        .collect();
    // Thin-slab σ't1 (l1 > d) are tried last: diffusion does not hold there, and a second,
    // spurious minimum can lie in that regime.
    let thick_t1: Vec<f64> = valid_t1
        .iter()
        .copied()
        .filter(|&a| a * settings.thickness_mm >= 1.0)
        .collect();
    let grid_start = |around2: f64, both: bool| -> Option<(f64, f64)> {
        let mut best = (f64::INFINITY, None);
        let t1s = if thick_t1.is_empty() {
            &valid_t1
        } else {
            &thick_t1
        };
        for &a in &pick(t1s) {
            let c = cost((a, around2));
            if c < best.0 {
                best = (c, Some((a, around2)));
            }
            if both {
                for &b2 in &grid2 {
                    let c = cost((a, b2));
                    if c < best.0 {
                        best = (c, Some((a, b2)));
                    }
                }
            }
        }
        best.1
    };
    let mut start_searched = false;
    let mut p0 = (start.0.clamp(lo, hi), start.1.clamp(lo, hi));
    if !cost(p0).is_finite() {
        start_searched = true;
        if let Some(p) = grid_start(p0.1, false).or_else(|| grid_start(p0.1, true)) {
            p0 = p;
        }
    }
    let mut out = solve(&data, p0);
    // A solve that stalls or ends on the box is restarted once from the best point of a grid
    // over both σ't (the valid σ't1 window × a log grid of σ't2); the better end is kept.
    let mut restarted = false;
    let d = settings.thickness_mm;
    // Ranked by: converged off the box, outside the thin-slab regime, lower cost.
    let rank = |o: &FitOutcome| {
        (
            o.stop.converged() && !o.at_bound.iter().any(|&b| b),
            o.params[0] * d >= 1.0,
            -o.cost,
        )
    };
    let (ok, thick, _) = rank(&out);
    if !ok || !thick {
        if let Some(p) = grid_start(p0.1, true) {
            restarted = true;
            let mut again = solve(&data, p);
            again.evaluations += out.evaluations;
            let better = rank(&again).partial_cmp(&rank(&out)) == Some(std::cmp::Ordering::Greater);
            if better {
                out = again;
            } else {
                out.evaluations = again.evaluations;
            }
        }
    }
    for _ in 0..2 {
        let e = exclusion(out.params[0]);
        let (d2, n2, x2) = samples(e);
        if d2.idx == data.idx || d2.idx.len() < 3 {
            break;
        }
        excl = e;
        data = d2;
        nonpos = n2;
        nexcl = x2;
        let prev = out.evaluations;
        out = solve(&data, (out.params[0], out.params[1]));
        out.evaluations += prev;
    }
    let (st1, st2) = (out.params[0], out.params[1]);
    let mut problems = Vec::new();
    if !out.stop.converged() {
        problems.push(format!("refinement: {:?}", out.stop));
    }
    // With per-sample uncertainties the reduced χ² says whether the two-layer model describes
    // the profile at all; a profile from another kind of medium can still be matched in its
    // totals, and its layers would mean nothing.
    let poor_fit = lm.absolute_weights && out.reduced_chi2 > MAX_REDUCED_CHI2;
    if poor_fit {
        problems.push(format!(
            "refinement: the two-layer model does not describe the profile: reduced χ² = {:.0} \
             (above {MAX_REDUCED_CHI2}, i.e. residuals ≈ {:.0}× the samples' uncertainty)",
            out.reduced_chi2,
            out.reduced_chi2.sqrt()
        ));
    }
    if out.at_bound.iter().any(|&b| b) {
        problems.push(format!(
            "refinement: a σ't ended on the box [{}, {}] /mm: {}",
            Num(lo),
            Num(hi),
            pair(out.params[0], out.params[1])
        ));
    }
    let estimate = match layers(st1, st2) {
        Ok(e) => Some(e),
        Err(e) => {
            problems.push(format!(
                "refinement: the end point cannot be evaluated: {e}"
            ));
            None
        }
    };
    let uncertainties = match (&estimate, &out.covariance) {
        (Some(_), Some(c)) => propagate(st1, st2, c, &layers),
        _ => None,
    };
    let thin_top = settings.thickness_mm * st1 < 1.0;
    if thin_top {
        problems.push(format!(
            "refinement: l1 = 1/σ't1 = {:.3} mm exceeds d = {} mm (thin-slab regime: diffusion does not hold)",
            Num(1.0 / st1),
            Num(settings.thickness_mm)
        ));
    }
    if valid_t1.is_empty() {
        problems.push(format!(
            "refinement: no σ't1 in [{}, {}] /mm reproduces both totals (R_direct attainable and R2 ≤ 1)",
            Num(lo),
            Num(hi)
        ));
    }
    if restarted {
        problems.push(
            "refinement: the first solve did not converge; restarted from a grid point".into(),
        );
    }
    if let Some(e) = &estimate {
        if e.bottom.albedo >= 1.0 - 1e-9 {
            problems.push("refinement: layer 2's albedo reached 1 (R2 at its limit)".into());
        }
    }
    if start_searched {
        problems.push(format!(
            "refinement: the model cannot be evaluated at the start {}; started from the grid point {}",
            pair(start.0, start.1),
            pair(p0.0, p0.1)
        ));
    }
    // With a split: the model's R1 and Î(0), and the fractions of each the split calls direct.
    let split_totals = match (&estimate, response) {
        (Some(e), Some(r)) => two_layer_model(e, settings).ok().map(|m| {
            let (r1, ind) = (m.direct_reflectance(), m.indirect_reflectance());
            let d1 = r.direct_fast(|k| m.direct_hankel(k));
            let d2 = r.direct_fast(|k| m.indirect_hankel(k));
            (r1, ind, d1 / r1, d2 / ind)
        }),
        _ => None,
    };
    let summary = RefineSummary {
        constraint: inputs.constraint_name(),
        period_mm: response.map(|r| r.period_mm()),
        shifts: response.and_then(|r| r.sampled_shifts()),
        lsf: inputs.lsf.is_some(),
        lsf_samples: inputs.lsf.as_ref().map(|l| l.samples().0.len()),
        lsf_discarded_fraction: inputs.lsf.as_ref().map(|l| l.discarded_fraction()),
        exclude_mean_free_paths: k,
        k_nodes: ev.k_nodes(),
        model_evaluations: ev.evaluations.get(),
        model_r1: split_totals.map(|t| t.0),
        model_r_indirect: split_totals.map(|t| t.1),
        model_direct_fraction_r1: split_totals.map(|t| t.2).filter(|v| v.is_finite()),
        model_direct_fraction_indirect: split_totals.map(|t| t.3).filter(|v| v.is_finite()),
        noise_correction: None,
    };
    Ok(Refined {
        inputs: summary,
        start_sigma_t_prime_per_mm: p0,
        start_searched,
        valid: estimate.is_some()
            && out.stop.converged()
            && !out.at_bound.iter().any(|&b| b)
            && !thin_top
            && !poor_fit,
        estimate,
        uncertainties,
        thin_top,
        fit: StageFit {
            samples_used: data.idx.len(),
            samples_nonpositive: nonpos,
            samples_excluded_near_source: nexcl,
            exclusion_mm: excl,
            used: data.idx,
            outcome: out,
        },
        problems,
    })
}

/// Propagates the covariance of (σ't1, σ't2) to every layer parameter by central differences
/// of the constraint's `layers` (relative step 1e-5).
fn propagate(
    st1: f64,
    st2: f64,
    cov: &[Vec<f64>],
    layers: &dyn Fn(f64, f64) -> Result<TwoLayerEstimate, FitError>,
) -> Option<(LayerUncertainty, LayerUncertainty)> {
    let f = |a: f64, b: f64| -> Option<[f64; 9]> {
        let e = layers(a, b).ok()?;
        Some([
            e.top.sigma_a_per_mm,
            e.top.sigma_s_prime_per_mm,
            e.top.sigma_t_prime_per_mm,
            e.top.albedo,
            e.bottom.sigma_a_per_mm,
            e.bottom.sigma_s_prime_per_mm,
            e.bottom.sigma_t_prime_per_mm,
            e.bottom.albedo,
            e.bottom.reflectance,
        ])
    };
    let h = 1e-5;
    let p = [st1, st2];
    let mut grad = [[0.0f64; 2]; 9];
    for j in 0..2 {
        let mut up = p;
        let mut dn = p;
        up[j] *= 1.0 + h;
        dn[j] *= 1.0 - h;
        let fu = f(up[0], up[1])?;
        let fd = f(dn[0], dn[1])?;
        for i in 0..9 {
            grad[i][j] = (fu[i] - fd[i]) / (up[j] - dn[j]);
        }
    }
    let var = |i: usize| -> f64 {
        let gi = grad[i];
        let v =
            gi[0] * gi[0] * cov[0][0] + 2.0 * gi[0] * gi[1] * cov[0][1] + gi[1] * gi[1] * cov[1][1];
        v.max(0.0).sqrt()
    };
    let sd: Vec<f64> = (0..9).map(var).collect();
    if sd.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some((
        LayerUncertainty {
            sigma_a_per_mm: sd[0],
            sigma_s_prime_per_mm: sd[1],
            sigma_t_prime_per_mm: sd[2],
            albedo: sd[3],
            reflectance: 0.0,
        },
        LayerUncertainty {
            sigma_a_per_mm: sd[4],
            sigma_s_prime_per_mm: sd[5],
            sigma_t_prime_per_mm: sd[6],
            albedo: sd[7],
            reflectance: sd[8],
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::bench::{
        box_gaussian_lsf, synthetic_measured_line, synthetic_profile, uniform_positions, Noise,
        Truth,
    };
    use crate::fit::profile::Geometry;
    use crate::fit::seed::{seed, FarRegion};
    use crate::model::Boundary;
    use crate::model::PatternKind;
    use proptest::prelude::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b) / b
    }

    fn errors(e: &TwoLayerEstimate, t: &Truth) -> [f64; 4] {
        [
            rel(e.top.sigma_a_per_mm, t.top_sigma_a_per_mm),
            rel(e.top.sigma_s_prime_per_mm, t.top_sigma_s_prime_per_mm),
            rel(e.bottom.sigma_a_per_mm, t.bottom_sigma_a_per_mm),
            rel(e.bottom.sigma_s_prime_per_mm, t.bottom_sigma_s_prime_per_mm),
        ]
    }

    fn cases() -> Vec<(Truth, Boundary)> {
        let t = |a1, s1, a2, s2, eta| Truth {
            top_sigma_a_per_mm: a1,
            top_sigma_s_prime_per_mm: s1,
            bottom_sigma_a_per_mm: a2,
            bottom_sigma_s_prime_per_mm: s2,
            thickness_mm: 0.5,
            eta,
        };
        vec![
            (t(0.3, 4.0, 0.03, 1.5, 1.4), Boundary::Classical),
            (t(0.05, 2.5, 0.005, 0.8, 1.3), Boundary::Classical),
            (t(0.5, 6.0, 0.1, 3.0, 1.35), Boundary::Classical),
            (t(0.1, 3.0, 0.06, 2.0, 1.4), Boundary::PartialCurrent),
            (t(0.2, 5.0, 0.01, 1.0, 1.3), Boundary::PartialCurrent),
        ]
    }

    /// Noise-free forward-model profiles: the refined fit recovers every layer parameter within
    /// 1 % (line and point geometry, both boundaries); the seed's bias is printed.
    #[test]
    fn refined_fit_recovers_forward_model_parameters() {
        for (truth, b) in cases() {
            for g in [Geometry::Line, Geometry::Point] {
                let settings = SeedSettings {
                    eta: truth.eta,
                    boundary: b,
                    ..SeedSettings::default()
                };
                let pos = uniform_positions(8.0, 64);
                let (p, totals) = synthetic_profile(&truth, b, g, &pos, None).unwrap();
                let sd = seed(&p, totals, &settings).unwrap();
                let rf = refine(&p, totals, &sd, &settings).unwrap();
                let Some(e) = rf.estimate else {
                    panic!(
                        "{b:?} {g:?} {truth:?}: no refined estimate: {:?} / seed {:?}",
                        rf.problems, sd.problems
                    );
                };
                let err = errors(&e, &truth);
                let seed_err = sd.estimate.map(|s| errors(&s, &truth));
                println!(
                    "  seed problems: {:?}; far dipole σ't = {:.4}, {:?}",
                    sd.problems, sd.far_dipole.sigma_t_prime_per_mm, sd.far_dipole.fit.outcome.stop
                );
                println!(
                    "{b:?} {g:?} {truth:?}\n  seed bias (σa1, σ's1, σa2, σ's2) {seed_err:?}, passes {}\n  refined {err:?}, {:?}, {} iterations",
                    sd.fixed_point.passes, rf.fit.outcome.stop, rf.fit.outcome.iterations
                );
                for v in err {
                    assert!(v.abs() < 0.01, "{b:?} {g:?} {truth:?}: {err:?}");
                }
            }
        }
    }

    /// Started far from the answer (σ't1 × 4, σ't2 / 4), the refinement lands or says it did
    /// not converge.
    #[test]
    fn far_start_lands_or_reports_failure() {
        for (truth, b) in cases().into_iter().take(3) {
            let settings = SeedSettings {
                eta: truth.eta,
                boundary: b,
                ..SeedSettings::default()
            };
            let pos = uniform_positions(8.0, 48);
            let (p, totals) = synthetic_profile(&truth, b, Geometry::Line, &pos, None).unwrap();
            let st1 = truth.top_sigma_a_per_mm + truth.top_sigma_s_prime_per_mm;
            let st2 = truth.bottom_sigma_a_per_mm + truth.bottom_sigma_s_prime_per_mm;
            for start in [(4.0 * st1, st2 / 4.0), (st1 / 3.0, 5.0 * st2)] {
                let rf = refine_from(&p, totals, start, &settings).unwrap();
                let landed = rf
                    .estimate
                    .map(|e| errors(&e, &truth).iter().all(|v| v.abs() < 0.01))
                    .unwrap_or(false);
                assert!(
                    landed || !rf.valid,
                    "{truth:?} from {start:?}: converged elsewhere: {:?}",
                    rf.estimate
                );
                assert!(rf.fit.outcome.params.iter().all(|v| v.is_finite()));
            }
        }
    }

    fn measured_lsf() -> LineSpread {
        // A 0.1 mm line blurred by σ = 0.04 mm, sampled every 0.01 mm, peak 1 (unnormalised).
        let (x, v) = box_gaussian_lsf(0.1, 0.04, 0.01);
        LineSpread::from_samples(&x, &v, LineSpread::DEFAULT_TAIL_FRACTION).unwrap()
    }

    /// Profiles convolved with a known LSF and totals split at a known period (or not): the
    /// refinement with the matching inputs recovers every layer parameter within 1 %
    /// noise-free, fitting every sample (no exclusion), and the one that ignores them does not.
    #[test]
    fn refined_fit_recovers_parameters_through_the_lsf_and_the_split() {
        let lsf = measured_lsf();
        let checker = SeparationResponse::new(PatternKind::Checker, 2.0).unwrap();
        let stripes = SeparationResponse::new(PatternKind::Stripes, 1.0).unwrap();
        let all = cases();
        let pos: Vec<f64> = uniform_positions(8.0, 64);
        for (ci, (truth, b)) in [all[0], all[3]].into_iter().enumerate() {
            for (with_lsf, resp) in [
                (true, None),
                (true, Some(checker.clone())),
                (false, Some(stripes.clone())),
            ] {
                let settings = SeedSettings {
                    eta: truth.eta,
                    boundary: b,
                    ..SeedSettings::default()
                };
                let l = with_lsf.then(|| lsf.clone());
                let (p, totals) =
                    synthetic_measured_line(&truth, b, &pos, l.as_ref(), resp.as_ref(), None)
                        .unwrap();
                let inputs = RefineInputs {
                    lsf: l,
                    response: resp.clone(),
                    exclude_mean_free_paths: None,
                    noise: None,
                };
                let sd = seed(&p, totals, &settings).unwrap();
                let rf = refine_with(&p, totals, &sd, &settings, &inputs).unwrap();
                let tag = format!(
                    "case {ci} {b:?} lsf {with_lsf} {:?}",
                    resp.as_ref().map(|r| r.kind())
                );
                let Some(e) = rf.estimate else {
                    panic!("{tag}: no estimate: {:?}", rf.problems);
                };
                let err = errors(&e, &truth);
                println!(
                    "{tag}: {err:?}, {} evaluations, {} k nodes, {:?}",
                    rf.inputs.model_evaluations, rf.inputs.k_nodes, rf.fit.outcome.stop
                );
                assert!(rf.valid, "{tag}: {:?}", rf.problems);
                if with_lsf {
                    assert_eq!(rf.fit.samples_excluded_near_source, 0, "{tag}");
                    assert_eq!(rf.fit.samples_used, pos.len(), "{tag}");
                }
                for v in err {
                    assert!(v.abs() < 0.01, "{tag}: {err:?}");
                }
                if let Some(r) = resp {
                    // The model's own R1 is not the measured R_direct: the period's split moved
                    // light between them.
                    let r1 = rf.inputs.model_r1.unwrap();
                    assert!((r1 - totals.r_direct).abs() > 1e-3 * r1, "{tag}: {r1}");
                    assert_eq!(rf.inputs.constraint, r.kind().name());
                    // Ignoring the split (R1 = R_direct) misses by more than 1 % somewhere.
                    let plain = RefineInputs {
                        response: None,
                        ..inputs.clone()
                    };
                    let rf0 = refine_with(&p, totals, &sd, &settings, &plain).unwrap();
                    if let Some(e0) = rf0.estimate {
                        let worst = errors(&e0, &truth)
                            .iter()
                            .fold(0.0f64, |a, v| a.max(v.abs()));
                        assert!(
                            worst > 0.01,
                            "{tag}: the total constraint also lands ({worst})"
                        );
                    }
                }
            }
        }
    }

    /// Totals that carry the noise's expected max/min bias (a sampled checker split, a camera
    /// at 1500 DN per unit reflectance): with the noise model the refinement subtracts the bias
    /// it predicts at its estimate, settles in one correction, and recovers the layers as from
    /// noise-free totals; without it the same totals move the layers by over 1 %.
    /// With uncertainties the refinement's residual is (model − y)/stderr, so a tail sample
    /// that noise pushed to or below zero is fitted, not dropped (dropping it lifts the tail);
    /// without uncertainties the log fit still skips it.
    #[test]
    fn nonpositive_samples_with_stderr_enter_the_linear_residual() {
        use crate::fit::profile::ProfileSample;
        let (truth, b) = cases()[0];
        let settings = SeedSettings {
            eta: truth.eta,
            boundary: b,
            ..SeedSettings::default()
        };
        let pos: Vec<f64> = uniform_positions(8.0, 64);
        let (clean, totals) = synthetic_measured_line(&truth, b, &pos, None, None, None).unwrap();
        let with_stderr = |floor: f64, last: Option<f64>| {
            let n = clean.samples().len();
            let samples: Vec<ProfileSample> = clean
                .samples()
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let e = 0.01 * s.value + floor;
                    ProfileSample {
                        pos_mm: s.pos_mm,
                        value: if i + 1 == n {
                            last.unwrap_or(s.value)
                        } else {
                            s.value
                        },
                        stderr: Some(e),
                    }
                })
                .collect();
            Profile::new(Geometry::Line, samples, "test").unwrap()
        };
        let floor = clean.samples().last().unwrap().value;
        let p = with_stderr(floor, Some(-0.5 * floor));
        let sd = seed(&p, totals, &settings).unwrap();
        let rf = refine_with(&p, totals, &sd, &settings, &RefineInputs::default()).unwrap();
        assert_eq!(rf.fit.samples_nonpositive, 0, "{:?}", rf.fit);
        assert!(rf.fit.used.contains(&(pos.len() - 1)));
        assert!(rf.valid, "{:?}", rf.problems);
        // Without stderr the same sample cannot enter a log fit.
        let bare: Vec<ProfileSample> = p
            .samples()
            .iter()
            .map(|s| ProfileSample { stderr: None, ..*s })
            .collect();
        let bare = Profile::new(Geometry::Line, bare, "test").unwrap();
        let rf0 = refine_with(&bare, totals, &sd, &settings, &RefineInputs::default()).unwrap();
        assert_eq!(rf0.fit.samples_nonpositive, 1);
    }

    #[test]
    fn noise_correction_takes_the_max_min_bias_out_of_the_totals() {
        use crate::model::SampledGeometry;
        let (truth, b) = cases()[0];
        let settings = SeedSettings {
            eta: truth.eta,
            boundary: b,
            ..SeedSettings::default()
        };
        let offsets = SeparationResponse::equal_offsets(PatternKind::Checker, 5);
        let resp = SampledGeometry::new(PatternKind::Checker, 1.6, &offsets)
            .unwrap()
            .blurred(|k| (-0.5 * (0.05 * k).powi(2)).exp())
            .unwrap();
        let pos: Vec<f64> = uniform_positions(8.0, 64);
        let (p, clean) = synthetic_measured_line(&truth, b, &pos, None, Some(&resp), None).unwrap();
        let noise = crate::model::separation::noise::test_camera(1500.0);
        let m = truth.model(b).unwrap();
        let bias = resp
            .noise_bias(|k| m.direct_hankel(k) + m.indirect_hankel(k), &noise)
            .unwrap()
            .unwrap();
        assert!(bias.direct > 2e-3 * clean.r_direct, "{bias:?} vs {clean:?}");
        let noisy =
            Totals::new(clean.r_direct + bias.direct, clean.r_indirect + bias.global).unwrap();
        let with = RefineInputs {
            response: Some(resp.clone()),
            noise: Some(noise),
            ..RefineInputs::default()
        };
        let sd = seed(&p, noisy, &settings).unwrap();
        let rf = refine_with(&p, noisy, &sd, &settings, &with).unwrap();
        assert!(rf.valid, "{:?}", rf.problems);
        let nc = rf.inputs.noise_correction.expect("corrected");
        assert!(nc.settled && (2..=3).contains(&nc.solves), "{nc:?}");
        assert!(
            (nc.r_direct / clean.r_direct - 1.0).abs() < 2e-4,
            "{nc:?} vs {clean:?}"
        );
        let err = errors(rf.estimate.as_ref().unwrap(), &truth);
        println!("corrected: {err:?}");
        for v in err {
            assert!(v.abs() < 0.005, "{err:?}");
        }
        let without = RefineInputs {
            noise: None,
            ..with.clone()
        };
        let rf0 = refine_with(&p, noisy, &sd, &settings, &without).unwrap();
        assert_eq!(rf0.inputs.noise_correction, None);
        let err0 = errors(rf0.estimate.as_ref().unwrap(), &truth);
        println!("uncorrected: {err0:?}");
        assert!(err0.iter().any(|v| v.abs() > 0.01), "{err0:?}");
    }

    /// With 1 % noise (given as stderr), an LSF and a checker split, the refinement converges
    /// and lands near the truth.
    #[test]
    fn noisy_convolved_split_profile_lands() {
        let lsf = measured_lsf();
        let resp = SeparationResponse::new(PatternKind::Checker, 2.0).unwrap();
        let (truth, b) = cases()[0];
        let settings = SeedSettings {
            eta: truth.eta,
            boundary: b,
            ..SeedSettings::default()
        };
        let pos = uniform_positions(8.0, 64);
        for seed_n in [1u64, 2, 3] {
            let nz = Noise {
                relative: 0.01,
                floor_relative_to_peak: 1e-4,
                seed: seed_n,
            };
            let (p, totals) =
                synthetic_measured_line(&truth, b, &pos, Some(&lsf), Some(&resp), Some(nz))
                    .unwrap();
            let inputs = RefineInputs {
                lsf: Some(lsf.clone()),
                response: Some(resp.clone()),
                exclude_mean_free_paths: None,
                noise: None,
            };
            let sd = seed(&p, totals, &settings).unwrap();
            let rf = refine_with(&p, totals, &sd, &settings, &inputs).unwrap();
            assert!(rf.valid, "seed {seed_n}: {:?}", rf.problems);
            let err = errors(&rf.estimate.unwrap(), &truth);
            println!("noise seed {seed_n}: {err:?}");
            for v in err {
                assert!(v.abs() < 0.15, "seed {seed_n}: {err:?}");
            }
        }
    }

    /// The refinement with the fast split (`direct_fast`) against the reference sums, side by
    /// side on the same noisy profiles: every fitted parameter within 1e-6 relative (sampled
    /// checker and stripes, sparse and dense shifts, blurred by the LSF or not, and the ideal
    /// checker). Prints the time ratio (the split's share only; the rest is shared).
    #[test]
    fn fast_split_refines_like_the_reference_sums() {
        let lsf = measured_lsf();
        let (truth, b) = cases()[0];
        let settings = SeedSettings {
            eta: truth.eta,
            boundary: b,
            ..SeedSettings::default()
        };
        let pos = uniform_positions(8.0, 48);
        let nayar: Vec<[f64; 2]> = [0.0, 3.0, 6.0, 10.0, 13.0]
            .iter()
            .flat_map(|&y| [0.0, 3.0, 6.0, 10.0, 13.0].map(|x: f64| [x / 16.0, y / 16.0]))
            .collect();
        let checker =
            crate::model::SampledGeometry::new(PatternKind::Checker, 2.0, &nayar).unwrap();
        let dense = crate::model::SampledGeometry::new(
            PatternKind::Checker,
            1.6,
            &SeparationResponse::equal_offsets(PatternKind::Checker, 16),
        )
        .unwrap();
        let stripes = crate::model::SampledGeometry::new(
            PatternKind::Stripes,
            1.0,
            &[[0.0, 0.0], [0.3, 0.0], [0.6, 0.0]],
        )
        .unwrap();
        let responses = [
            checker.blurred_through(Some(&lsf), 0.1).unwrap(),
            checker.blurred_through(None, 0.0).unwrap(),
            dense.blurred_through(Some(&lsf), 0.1).unwrap(),
            stripes.blurred_through(None, 0.0).unwrap(),
            SeparationResponse::new(PatternKind::Checker, 2.0).unwrap(),
        ];
        let (mut t_fast, mut t_ref, mut worst) = (0.0, 0.0, 0.0f64);
        for (ri, resp) in responses.iter().enumerate() {
            let with_lsf = ri != 1 && ri != 3;
            let l = with_lsf.then(|| lsf.clone());
            let nz = Noise {
                relative: 0.01,
                floor_relative_to_peak: 1e-4,
                seed: 7 + ri as u64,
            };
            let (p, totals) =
                synthetic_measured_line(&truth, b, &pos, l.as_ref(), Some(resp), Some(nz)).unwrap();
            let inputs = RefineInputs {
                lsf: l,
                response: Some(resp.clone()),
                exclude_mean_free_paths: None,
                noise: None,
            };
            let sd = seed(&p, totals, &settings).unwrap();
            let run = |reference: bool| {
                REFERENCE_SPLIT.with(|c| c.set(reference));
                let t = std::time::Instant::now();
                let rf = refine_with(&p, totals, &sd, &settings, &inputs).unwrap();
                REFERENCE_SPLIT.with(|c| c.set(false));
                (rf, t.elapsed().as_secs_f64())
            };
            let (fast, tf) = run(false);
            let (slow, ts) = run(true);
            t_fast += tf;
            t_ref += ts;
            let tag = format!(
                "response {ri} ({:?}, {:?} shifts)",
                resp.kind(),
                resp.sampled_shifts()
            );
            assert_eq!(fast.valid, slow.valid, "{tag}");
            let (ef, es) = (fast.estimate.unwrap(), slow.estimate.unwrap());
            let params = |e: &TwoLayerEstimate| {
                [
                    e.top.sigma_a_per_mm,
                    e.top.sigma_s_prime_per_mm,
                    e.top.albedo,
                    e.bottom.sigma_a_per_mm,
                    e.bottom.sigma_s_prime_per_mm,
                    e.bottom.albedo,
                    e.bottom.reflectance,
                ]
            };
            for (a, r) in params(&ef).iter().zip(params(&es)) {
                let d = ((a - r) / r).abs();
                worst = worst.max(d);
                assert!(d <= 1e-6, "{tag}: {a} vs {r} ({d:e})");
            }
            let (mf, ms) = (fast.inputs.model_r1.unwrap(), slow.inputs.model_r1.unwrap());
            assert!(((mf - ms) / ms).abs() <= 1e-6, "{tag}: R1 {mf} vs {ms}");
            println!(
                "{tag}: {:.1} ms fast vs {:.1} ms reference, {} / {} evaluations",
                1e3 * tf,
                1e3 * ts,
                fast.inputs.model_evaluations,
                slow.inputs.model_evaluations
            );
        }
        println!(
            "fast split: {:.2}× less refinement time; worst parameter difference {worst:e}",
            t_ref / t_fast
        );
    }

    #[test]
    fn lsf_on_a_point_profile_is_refused() {
        let (truth, b) = cases()[0];
        let pos = uniform_positions(8.0, 32);
        let (p, totals) = synthetic_profile(&truth, b, Geometry::Point, &pos, None).unwrap();
        let inputs = RefineInputs {
            lsf: Some(measured_lsf()),
            ..RefineInputs::default()
        };
        let settings = SeedSettings::default();
        let e = refine_from_with(&p, totals, (4.0, 1.5), &settings, &inputs).unwrap_err();
        assert!(e.to_string().contains("line profiles only"), "{e}");
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 32, .. ProptestConfig::default() })]

        /// Random skin-like truths, noise levels and far regions: no panic, nothing NaN, and a
        /// result that is not valid says so.
        #[test]
        fn random_truths_and_noise_never_give_nan(
            a1 in 0.05f64..0.5, s1 in 2.0f64..6.0, a2 in 0.005f64..0.1, s2 in 0.8f64..3.0,
            eta in 1.3f64..1.4, noise in 0.0f64..0.1, floor in 0.0f64..1e-3,
            region in 0usize..4, seed_n in 0u64..1000, pc in proptest::bool::ANY,
        ) {
            let truth = Truth {
                top_sigma_a_per_mm: a1,
                top_sigma_s_prime_per_mm: s1,
                bottom_sigma_a_per_mm: a2,
                bottom_sigma_s_prime_per_mm: s2,
                thickness_mm: 0.5,
                eta,
            };
            let b = if pc { Boundary::PartialCurrent } else { Boundary::Classical };
            let far_region = [
                FarRegion::OuterFraction(2.0 / 3.0),
                FarRegion::BelowPeakFraction(0.05),
                FarRegion::LowerDecades(2.0 / 3.0),
                FarRegion::BeyondMm(1.5),
            ][region];
            let settings = SeedSettings { eta, boundary: b, far_region, ..SeedSettings::default() };
            let pos = uniform_positions(8.0, 40);
            let nz = Noise { relative: noise, floor_relative_to_peak: floor, seed: seed_n };
            let (p, totals) = synthetic_profile(&truth, b, Geometry::Line, &pos, Some(nz)).unwrap();
            match seed(&p, totals, &settings) {
                Err(FitError::TooFewSamples { .. }) => {}
                Err(e) => prop_assert!(false, "unexpected error {e}"),
                Ok(sd) => {
                    prop_assert_eq!(sd.valid, sd.estimate.is_some());
                    prop_assert!(sd.valid || !sd.problems.is_empty());
                    if let Some(e) = &sd.estimate {
                        for v in [e.top.sigma_a_per_mm, e.top.sigma_s_prime_per_mm,
                                  e.bottom.sigma_a_per_mm, e.bottom.sigma_s_prime_per_mm] {
                            prop_assert!(v.is_finite() && v >= 0.0);
                        }
                    }
                    prop_assert!(sd.far_dipole.sigma_t_prime_per_mm.is_finite());
                    let rf = refine(&p, totals, &sd, &settings).unwrap();
                    prop_assert!(rf.fit.outcome.params.iter().all(|v| v.is_finite()));
                    prop_assert!(rf.valid || !rf.problems.is_empty());
                    if let Some(e) = &rf.estimate {
                        for v in [e.top.sigma_a_per_mm, e.top.sigma_s_prime_per_mm,
                                  e.bottom.sigma_a_per_mm, e.bottom.sigma_s_prime_per_mm,
                                  e.bottom.reflectance] {
                            prop_assert!(v.is_finite() && v >= 0.0);
                        }
                    }
                    if let Some((u1, u2)) = &rf.uncertainties {
                        prop_assert!(u1.sigma_a_per_mm.is_finite() && u2.sigma_a_per_mm.is_finite());
                    }
                    let report = crate::fit::report::FitReport::new(&p, &settings, &sd, Some(&rf));
                    let json = serde_json::to_string(&report).unwrap();
                    prop_assert!(!json.contains("NaN"));
                    let svg = crate::fit::report::svg(&p, &settings, &sd, Some(&rf));
                    prop_assert!(svg.starts_with("<svg") && !svg.contains("NaN"));
                }
            }
        }
    }
}
