//! What `skinrig fit --profile` writes: the serialisable [`FitReport`] (`fit.json`) and a
//! hand-written SVG plot of the measured profile against every model stage (`fit.svg`).
//!
//! The plot draws each stage as it was fitted: the seed's stages are fitted unblurred (the seed
//! never sees the line spread function; it drops the samples nearest the source, where the blur
//! matters most), the refinement with an LSF is fitted as the model convolved with it, so its
//! curve is the convolved model, with the unblurred refined model beside it for comparison.
//!
//! The report's `layer1`/`layer2` are the transport stage's estimate when it ran and is valid,
//! else the refined one when the refinement converged, else the seed's (`layers_from` says
//! which); every stage's estimate is in `seed`, `refined` and `transport`.
//! Non-finite numbers never appear: a value that does not exist is `null`.

use std::fmt::Write as _;

use serde::Serialize;

use super::lm::StopReason;
use super::profile::{Geometry, Profile};
use super::refine::{two_layer_model, LayerUncertainty, RefineSummary, Refined};
use super::seed::{
    slab_value, two_layer_value, FarRegion, LayerEstimate, SeedResult, SeedSettings, StageFit,
};
use super::transport::{TableSummary, TransportStage};
use crate::model::convolved::{ConvolvedLine, LineGrid, LineSpread};
use crate::model::{Boundary, TwoLayer};
use crate::num::Num;

/// One layer's parameters with their uncertainties (one sigma; `null` where unknown).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LayerReport {
    /// σa (1/mm).
    pub sigma_a_per_mm: f64,
    /// Uncertainty of σa (1/mm).
    pub sigma_a_per_mm_stderr: Option<f64>,
    /// σ's (1/mm).
    pub sigma_s_prime_per_mm: f64,
    /// Uncertainty of σ's (1/mm).
    pub sigma_s_prime_per_mm_stderr: Option<f64>,
    /// σ't (1/mm).
    pub sigma_t_prime_per_mm: f64,
    /// Uncertainty of σ't (1/mm).
    pub sigma_t_prime_per_mm_stderr: Option<f64>,
    /// α'.
    pub albedo: f64,
    /// Uncertainty of α'.
    pub albedo_stderr: Option<f64>,
    /// The layer's total reflectance (R1 = R_direct, measured; R2, derived).
    pub reflectance: f64,
    /// Uncertainty of the reflectance (R2 only).
    pub reflectance_stderr: Option<f64>,
    /// The layer's total transmittance (T1; `null` for the semi-infinite layer 2).
    pub transmittance: Option<f64>,
    /// Thickness (mm; `null` = semi-infinite).
    pub thickness_mm: Option<f64>,
}

impl LayerReport {
    fn new(e: &LayerEstimate, u: Option<&LayerUncertainty>, is_top: bool) -> Self {
        Self {
            sigma_a_per_mm: e.sigma_a_per_mm,
            sigma_a_per_mm_stderr: u.map(|u| u.sigma_a_per_mm),
            sigma_s_prime_per_mm: e.sigma_s_prime_per_mm,
            sigma_s_prime_per_mm_stderr: u.map(|u| u.sigma_s_prime_per_mm),
            sigma_t_prime_per_mm: e.sigma_t_prime_per_mm,
            sigma_t_prime_per_mm_stderr: u.map(|u| u.sigma_t_prime_per_mm),
            albedo: e.albedo,
            albedo_stderr: u.map(|u| u.albedo),
            reflectance: e.reflectance,
            reflectance_stderr: if is_top {
                None
            } else {
                u.map(|u| u.reflectance)
            },
            transmittance: e.transmittance,
            thickness_mm: e.thickness_mm,
        }
    }
}

/// Diagnostics of one fit stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageReport {
    /// The stage ("far_dipole", "near_slab", "refit_dipole", "refined").
    pub stage: &'static str,
    /// Fitted parameter names (with units).
    pub names: Vec<&'static str>,
    /// Fitted values.
    pub params: Vec<f64>,
    /// Their one-sigma uncertainties.
    pub params_stderr: Option<Vec<f64>>,
    /// ½Σ r² at the end.
    pub cost: Option<f64>,
    /// Reduced χ².
    pub reduced_chi2: f64,
    /// Solver iterations.
    pub iterations: usize,
    /// Model evaluations.
    pub evaluations: usize,
    /// Why the solver stopped.
    pub stop: StopReason,
    /// Whether it converged.
    pub converged: bool,
    /// Samples used.
    pub samples_used: usize,
    /// Samples skipped as non-positive (log residuals only: the refinement with stderr fits
    /// them).
    pub samples_nonpositive: usize,
    /// Samples dropped within the source exclusion.
    pub samples_excluded_near_source: usize,
    /// The exclusion radius (mm).
    pub exclusion_mm: f64,
}

impl StageReport {
    fn new(stage: &'static str, f: &StageFit) -> Self {
        let o = &f.outcome;
        Self {
            stage,
            names: o.names.clone(),
            params: o.params.clone(),
            params_stderr: o.uncertainties.clone(),
            cost: o.cost.is_finite().then_some(o.cost),
            reduced_chi2: o.reduced_chi2,
            iterations: o.iterations,
            evaluations: o.evaluations,
            stop: o.stop,
            converged: o.stop.converged(),
            samples_used: f.samples_used,
            samples_nonpositive: f.samples_nonpositive,
            samples_excluded_near_source: f.samples_excluded_near_source,
            exclusion_mm: f.exclusion_mm,
        }
    }
}

/// The seed's part of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeedReport {
    /// Whether every step succeeded.
    pub valid: bool,
    /// What went wrong.
    pub problems: Vec<String>,
    /// Layer 1 (`null` if the seed is invalid).
    pub layer1: Option<LayerReport>,
    /// Layer 2.
    pub layer2: Option<LayerReport>,
    /// Step 3: T1 (light from above), R1' and T1' (from below).
    pub t1: Option<f64>,
    /// R1' (from below).
    pub r1_from_below: Option<f64>,
    /// T1' (from below).
    pub t1_from_below: Option<f64>,
    /// Step 4: R2.
    pub r2: Option<f64>,
    /// Step 4: whether R_indirect(1 − R1') ≤ T1T1'.
    pub r2_valid: Option<bool>,
    /// Passes of steps 2–5.
    pub fixed_point_passes: usize,
    /// Whether they reached the fixed point (`null`: not requested).
    pub fixed_point_converged: Option<bool>,
    /// Per-stage diagnostics: far_dipole, near_slab, refit_dipole (of the last pass).
    pub stages: Vec<StageReport>,
}

/// The refinement's part of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefinedReport {
    /// Whether it converged with an estimate.
    pub valid: bool,
    /// What went wrong.
    pub problems: Vec<String>,
    /// Whether the top layer ended in the thin-slab regime.
    pub thin_top: bool,
    /// Layer 1.
    pub layer1: Option<LayerReport>,
    /// Layer 2.
    pub layer2: Option<LayerReport>,
    /// Diagnostics.
    pub stage: StageReport,
    /// The refinement's inputs as used: the totals' constraint ("total" or the pattern and its
    /// period), the LSF, the source exclusion, the evaluator's size.
    pub inputs: RefineSummary,
}

/// `fit.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitReport {
    /// "line" or "point".
    pub geometry: &'static str,
    /// Relative index of both layers against air.
    pub eta: f64,
    /// "classical" or "partial-current".
    pub boundary: &'static str,
    /// Top layer thickness (mm).
    pub thickness_mm: f64,
    /// The measured R_direct (= R1).
    pub r_direct: f64,
    /// The measured R_indirect.
    pub r_indirect: f64,
    /// The pattern period on the subject (mm), as given; used by the refinement only with a
    /// pattern (see `refined.inputs`).
    pub period_mm: Option<f64>,
    /// The far region of the seed.
    pub far_region: FarRegion,
    /// Samples in the profile.
    pub samples: usize,
    /// Non-positive samples in the profile (never fitted in log space).
    pub samples_nonpositive: usize,
    /// Whether the profile carried per-sample stderr (absolute weights) or not (unit weights,
    /// uncertainties scaled by the reduced χ²).
    pub has_stderr: bool,
    /// "transport", "refined" or "seed": where `layer1`/`layer2` come from, the last valid stage
    /// ("none" if none is).
    pub layers_from: &'static str,
    /// Layer 1 (top).
    pub layer1: Option<LayerReport>,
    /// Layer 2 (bottom, semi-infinite).
    pub layer2: Option<LayerReport>,
    /// The seed procedure.
    pub seed: SeedReport,
    /// The joint refinement (`null` if not run).
    pub refined: Option<RefinedReport>,
    /// The transport stage (absent unless a transport table was given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub transport: Option<TransportReport>,
}

/// The transport stage's part of the report (`docs/fit.md`, "The transport stage").
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransportReport {
    /// Converged off the table's box with an estimate and a reduced χ² within bounds.
    pub valid: bool,
    /// What went wrong.
    pub problems: Vec<String>,
    /// Layer 1 (`reflectance` = R̂1(0), the light that never entered layer 2).
    pub layer1: Option<LayerReport>,
    /// Layer 2 (`reflectance` = Î(0), the light that entered it and came back).
    pub layer2: Option<LayerReport>,
    /// Diagnostics (`params` = σ's1, σ's2).
    pub stage: StageReport,
    /// The table used.
    pub table: TableSummary,
    /// Where the solver started (σ's1, σ's2), 1/mm, and whether a grid search chose it.
    pub start_sigma_s_prime_per_mm: (f64, f64),
    /// Whether the start could not meet the totals and a grid point replaced it.
    pub start_searched: bool,
    /// R̂1(0) at the estimate.
    pub model_r1: Option<f64>,
    /// Î(0) at the estimate.
    pub model_r_indirect: Option<f64>,
    /// With a split: the fraction of R̂1 the separation calls direct.
    pub model_direct_fraction_r1: Option<f64>,
    /// With a split: the fraction of Î the separation calls direct.
    pub model_direct_fraction_indirect: Option<f64>,
    /// Kernel evaluations.
    pub model_evaluations: usize,
}

/// "classical" or "partial-current".
pub fn boundary_name(b: Boundary) -> &'static str {
    match b {
        Boundary::Classical => "classical",
        Boundary::PartialCurrent => "partial-current",
    }
}

/// Serialises a [`Boundary`] by [`boundary_name`] (for `#[serde(serialize_with)]`).
pub fn serialize_boundary<S: serde::Serializer>(b: &Boundary, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(boundary_name(*b))
}

/// Serialises a [`Geometry`] by its name (for `#[serde(serialize_with)]`).
pub fn serialize_geometry<S: serde::Serializer>(g: &Geometry, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(g.name())
}

impl FitReport {
    /// Collects the report.
    pub fn new(
        profile: &Profile,
        settings: &SeedSettings,
        seed: &SeedResult,
        refined: Option<&Refined>,
    ) -> Self {
        let mut stages = vec![StageReport::new("far_dipole", &seed.far_dipole.fit)];
        if let Some(s) = &seed.slab {
            stages.push(StageReport::new("near_slab", &s.fit));
        }
        if let Some(r) = &seed.refit {
            stages.push(StageReport::new("refit_dipole", &r.fit));
        }
        let seed_l1 = seed.estimate.map(|e| LayerReport::new(&e.top, None, true));
        let seed_l2 = seed
            .estimate
            .map(|e| LayerReport::new(&e.bottom, None, false));
        let seed_report = SeedReport {
            valid: seed.valid,
            problems: seed.problems.clone(),
            layer1: seed_l1,
            layer2: seed_l2,
            t1: seed.slab.as_ref().map(|s| s.transmittance),
            r1_from_below: seed.slab.as_ref().map(|s| s.reflectance_from_below),
            t1_from_below: seed.slab.as_ref().map(|s| s.transmittance_from_below),
            r2: seed.r2.map(|r| r.r2),
            r2_valid: seed.r2.map(|r| r.valid),
            fixed_point_passes: seed.fixed_point.passes,
            fixed_point_converged: seed.fixed_point.converged,
            stages,
        };
        let refined_report = refined.map(|r| {
            let u = r.uncertainties.as_ref();
            RefinedReport {
                valid: r.valid,
                problems: r.problems.clone(),
                thin_top: r.thin_top,
                layer1: r
                    .estimate
                    .map(|e| LayerReport::new(&e.top, u.map(|u| &u.0), true)),
                layer2: r
                    .estimate
                    .map(|e| LayerReport::new(&e.bottom, u.map(|u| &u.1), false)),
                stage: StageReport::new("refined", &r.fit),
                inputs: r.inputs.clone(),
            }
        });
        let (layers_from, layer1, layer2) = match &refined_report {
            Some(r) if r.valid => ("refined", r.layer1, r.layer2),
            _ if seed.valid => ("seed", seed_l1, seed_l2),
            _ => ("none", None, None),
        };
        Self {
            geometry: profile.geometry().name(),
            eta: settings.eta,
            boundary: boundary_name(settings.boundary),
            thickness_mm: settings.thickness_mm,
            r_direct: seed.totals.r_direct,
            r_indirect: seed.totals.r_indirect,
            period_mm: settings.period_mm,
            far_region: settings.far_region,
            samples: profile.samples().len(),
            samples_nonpositive: profile.samples().iter().filter(|s| s.value <= 0.0).count(),
            has_stderr: profile.has_stderr(),
            layers_from,
            layer1,
            layer2,
            seed: seed_report,
            refined: refined_report,
            transport: None,
        }
    }

    /// Adds the transport stage; where it is valid, `layer1`/`layer2` come from it
    /// (`layers_from` = "transport").
    pub fn with_transport(mut self, t: Option<&TransportStage>) -> Self {
        let Some(t) = t else {
            return self;
        };
        let r = TransportReport {
            valid: t.valid,
            problems: t.problems.clone(),
            layer1: t.estimate.map(|e| LayerReport::new(&e.top, None, true)),
            layer2: t.estimate.map(|e| LayerReport::new(&e.bottom, None, false)),
            stage: StageReport::new("transport", &t.fit),
            table: t.table.clone(),
            start_sigma_s_prime_per_mm: t.start_sigma_s_prime_per_mm,
            start_searched: t.start_searched,
            model_r1: t.model_r1,
            model_r_indirect: t.model_r_indirect,
            model_direct_fraction_r1: t.model_direct_fraction_r1,
            model_direct_fraction_indirect: t.model_direct_fraction_indirect,
            model_evaluations: t.model_evaluations,
        };
        if r.valid {
            self.layers_from = "transport";
            self.layer1 = r.layer1;
            self.layer2 = r.layer2;
        }
        self.transport = Some(r);
        self
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The SVG plot without an LSF: [`svg_with`] with `None` (a refinement that used one is then
/// drawn unblurred and labelled so).
pub fn svg(
    profile: &Profile,
    settings: &SeedSettings,
    seed: &SeedResult,
    refined: Option<&Refined>,
) -> String {
    svg_with(profile, settings, seed, refined, None)
}

/// Legend label of the refined model as fitted with an LSF.
pub const LABEL_REFINED_LSF: &str = "refined two-layer ∗ LSF";
/// Legend label of the refined model without an LSF (the fitted curve when none was used).
pub const LABEL_REFINED: &str = "refined two-layer";
/// Legend label of the unblurred refined model drawn beside [`LABEL_REFINED_LSF`].
pub const LABEL_REFINED_NO_BLUR: &str = "refined, no blur";
/// Legend label of the refined model when the refinement used an LSF the plot was not given.
pub const LABEL_REFINED_LSF_MISSING: &str = "refined, no blur (LSF not drawn)";

/// The model's line profile convolved with `lsf` at `xs` (signed positions, mm), on the k grid
/// the refinement's evaluator would choose for it; `None` where a value is not positive.
fn convolved_curve(model: &TwoLayer, lsf: &LineSpread, xs: &[f64]) -> Vec<Option<f64>> {
    let x_max = xs.iter().fold(0.0f64, |a, x| a.max(x.abs()));
    let grid = LineGrid::for_model(model, x_max, lsf.half_support_mm());
    let ev = ConvolvedLine::new(xs, Some(lsf), grid);
    let mut v = vec![0.0; xs.len()];
    ev.two_layer(model, &mut v);
    v.into_iter()
        .map(|v| (v.is_finite() && v > 0.0).then_some(v))
        .collect()
}

/// The SVG plot: log-y against position, measured samples with error bars, the far dipole
/// stage (the final far model), the near slab stage, the seed's sum and the refined model.
/// When the refinement was convolved with a line spread function (`refined.inputs.lsf`) and
/// `lsf` is that function (line profiles), the refined curve is the convolved model — what
/// was fitted — and the unblurred refined model is drawn thinner and dashed beside it. The seed
/// stages are always unblurred: that is how the seed fits them. A curve that cannot be
/// evaluated is left out; the plot itself always exists. Each curve's `<path>` carries a
/// `data-curve` attribute (`far`, `slab`, `seed-sum`, `refined`, `refined-no-blur`).
pub fn svg_with(
    profile: &Profile,
    settings: &SeedSettings,
    seed: &SeedResult,
    refined: Option<&Refined>,
    lsf: Option<&LineSpread>,
) -> String {
    let g = profile.geometry();
    let b = settings.boundary;
    let s = profile.samples();
    let (w, h) = (820.0f64, 560.0f64);
    let (ml, mr, mt, mb) = (80.0, 200.0, 40.0, 60.0);
    let x0 = s.first().map_or(0.0, |p| p.pos_mm);
    let x1 = s.last().map_or(1.0, |p| p.pos_mm);
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let n_curve = 200;
    let xs: Vec<f64> = (0..=n_curve)
        .map(|i| x0 + (x1 - x0) * i as f64 / n_curve as f64)
        .collect();
    let eval = |f: &dyn Fn(f64) -> Option<f64>| -> Vec<Option<f64>> {
        xs.iter()
            .map(|&x| f(x).filter(|v| v.is_finite() && *v > 0.0))
            .collect()
    };
    let far = seed.far_model();
    let far_curve = eval(&|x| far.value(b, g, x).ok());
    let slab = seed
        .slab
        .as_ref()
        .and_then(|st| st.slab(settings.eta, b).ok());
    let slab_curve = slab
        .as_ref()
        .map(|sl| eval(&|x| Some(slab_value(sl, g, x))));
    let sum_curve = slab.as_ref().map(|sl| {
        eval(&|x| {
            let f = far.value(b, g, x).ok()?;
            Some(f + slab_value(sl, g, x))
        })
    });
    let refined_model = refined
        .and_then(|r| r.estimate.as_ref())
        .and_then(|e| two_layer_model(e, settings).ok());
    let refined_curve = refined_model
        .as_ref()
        .map(|m| eval(&|x| Some(two_layer_value(m, g, x))));
    let fitted_with_lsf = refined.is_some_and(|r| r.inputs.lsf);
    // What the refinement fitted: the convolved model where it used the LSF and the plot has it.
    let refined_lsf_curve = match (&refined_model, lsf) {
        (Some(m), Some(l)) if fitted_with_lsf && g == Geometry::Line => {
            Some(convolved_curve(m, l, &xs))
        }
        _ => None,
    };

    // The y range: the measured positive values (and their bars), at least one decade.
    let mut ymax = f64::MIN_POSITIVE;
    let mut ymin = f64::INFINITY;
    for p in s {
        if p.value > 0.0 {
            ymax = ymax.max(p.value + p.stderr.unwrap_or(0.0));
            ymin = ymin.min(p.value);
        }
    }
    if !ymin.is_finite() {
        ymin = ymax * 1e-3;
    }
    let mut lmax = ymax.log10().ceil();
    let mut lmin = ymin.log10().floor();
    if !(lmax.is_finite() && lmin.is_finite()) {
        (lmin, lmax) = (-6.0, 0.0);
    }
    if lmax - lmin < 1.0 {
        lmin = lmax - 1.0;
    }
    let pw = w - ml - mr;
    let ph = h - mt - mb;
    let px = |x: f64| ml + (x - x0) / (x1 - x0) * pw;
    let py = |y: f64| {
        let l = y.max(10f64.powf(lmin)).log10();
        mt + (lmax - l) / (lmax - lmin) * ph
    };
    let mut o = String::new();
    let _ = writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(o, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = writeln!(
        o,
        r##"<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>"##
    );
    // Decade grid and labels.
    let mut l = lmin;
    while l <= lmax + 1e-9 {
        let y = py(10f64.powf(l));
        let _ = writeln!(
            o,
            r##"<line x1="{ml}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/><text x="{:.1}" y="{:.1}" text-anchor="end">1e{}</text>"##,
            ml + pw,
            ml - 6.0,
            y + 4.0,
            l as i64
        );
        l += 1.0;
    }
    for i in 0..=5 {
        let x = x0 + (x1 - x0) * i as f64 / 5.0;
        let xp = px(x);
        let _ = writeln!(
            o,
            r##"<line x1="{xp:.1}" y1="{:.1}" x2="{xp:.1}" y2="{:.1}" stroke="#333"/><text x="{xp:.1}" y="{:.1}" text-anchor="middle">{x:.2}</text>"##,
            mt + ph,
            mt + ph + 5.0,
            mt + ph + 20.0
        );
    }
    let (pname, vname) = match g {
        Geometry::Line => ("x (mm)", "L (1/mm)"),
        Geometry::Point => ("r (mm)", "R (1/mm²)"),
    };
    let _ = writeln!(
        o,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{pname}</text>"#,
        ml + pw / 2.0,
        h - 15.0
    );
    let _ = writeln!(
        o,
        r#"<text x="18" y="{:.1}" text-anchor="middle" transform="rotate(-90 18 {:.1})">{vname}</text>"#,
        mt + ph / 2.0,
        mt + ph / 2.0
    );
    let title = format!(
        "skinrig fit: {} profile, η = {}, d = {} mm, {} boundary",
        g.name(),
        Num(settings.eta),
        Num(settings.thickness_mm),
        boundary_name(b)
    );
    let _ = writeln!(
        o,
        r#"<text x="{ml}" y="24" font-size="14">{}</text>"#,
        xml_escape(&title)
    );
    // Measured samples with error bars.
    let _ = writeln!(o, r##"<g stroke="#000" fill="#000">"##);
    for p in s.iter().filter(|p| p.value > 0.0) {
        let (x, y) = (px(p.pos_mm), py(p.value));
        if let Some(e) = p.stderr {
            let (lo, hi) = (py((p.value - e).max(0.0)), py(p.value + e));
            let _ = writeln!(
                o,
                r#"<line x1="{x:.1}" y1="{lo:.1}" x2="{x:.1}" y2="{hi:.1}" stroke-width="0.8"/>"#
            );
        }
        let _ = writeln!(o, r#"<circle cx="{x:.1}" cy="{y:.1}" r="2"/>"#);
    }
    let _ = writeln!(o, "</g>");
    let mut legend: Vec<(&str, &str, &str, f64)> = vec![("measured", "#000", "", 1.6)];
    let path = |o: &mut String,
                c: &[Option<f64>],
                id: &str,
                color: &str,
                dash: &str,
                width: f64| {
        let mut d = String::new();
        let mut pen = false;
        for (x, v) in xs.iter().zip(c) {
            match v {
                Some(v) if 10f64.powf(lmin) <= *v => {
                    let _ = write!(
                        d,
                        "{}{:.1},{:.1} ",
                        if pen { "L" } else { "M" },
                        px(*x),
                        py(*v)
                    );
                    pen = true;
                }
                _ => pen = false,
            }
        }
        if !d.is_empty() {
            let _ = writeln!(
                o,
                r#"<path data-curve="{id}" d="{d}" fill="none" stroke="{color}" stroke-width="{width}" stroke-dasharray="{dash}" clip-path="url(#plot)"/>"#
            );
        }
    };
    let _ = writeln!(
        o,
        r#"<clipPath id="plot"><rect x="{ml}" y="{mt}" width="{pw}" height="{ph}"/></clipPath>"#
    );
    let far_label = if seed.refit.is_some() {
        "dipole (step 5)"
    } else {
        "dipole (step 1)"
    };
    path(&mut o, &far_curve, "far", "#1f77b4", "6 3", 1.6);
    legend.push((far_label, "#1f77b4", "6 3", 1.6));
    if let Some(c) = &slab_curve {
        path(&mut o, c, "slab", "#2ca02c", "2 3", 1.6);
        legend.push(("slab (step 2)", "#2ca02c", "2 3", 1.6));
    }
    if let Some(c) = &sum_curve {
        path(&mut o, c, "seed-sum", "#ff7f0e", "", 1.6);
        legend.push(("seed sum", "#ff7f0e", "", 1.6));
    }
    match (&refined_lsf_curve, &refined_curve) {
        (Some(conv), Some(plain)) => {
            path(&mut o, plain, "refined-no-blur", "#d62728", "4 2", 0.9);
            path(&mut o, conv, "refined", "#d62728", "", 1.6);
            legend.push((LABEL_REFINED_LSF, "#d62728", "", 1.6));
            legend.push((LABEL_REFINED_NO_BLUR, "#d62728", "4 2", 0.9));
        }
        (_, Some(plain)) => {
            path(&mut o, plain, "refined", "#d62728", "", 1.6);
            let label = if fitted_with_lsf && g == Geometry::Line {
                LABEL_REFINED_LSF_MISSING
            } else {
                LABEL_REFINED
            };
            legend.push((label, "#d62728", "", 1.6));
        }
        _ => {}
    }
    let lx = ml + pw + 15.0;
    for (i, (name, color, dash, width)) in legend.iter().enumerate() {
        let y = mt + 15.0 + 20.0 * i as f64;
        if i == 0 {
            let _ = writeln!(
                o,
                r#"<circle cx="{:.1}" cy="{y:.1}" r="2.5" fill="{color}"/>"#,
                lx + 12.0
            );
        } else {
            let _ = writeln!(
                o,
                r#"<line x1="{lx:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{color}" stroke-width="{width}" stroke-dasharray="{dash}"/>"#,
                lx + 24.0
            );
        }
        let _ = writeln!(
            o,
            r#"<text x="{:.1}" y="{:.1}">{}</text>"#,
            lx + 30.0,
            y + 4.0,
            xml_escape(name)
        );
    }
    let status = match refined {
        Some(r) if r.valid => "refined: converged".to_string(),
        Some(r) => format!("refined: {:?}", r.fit.outcome.stop),
        None => "refined: not run".to_string(),
    };
    let seed_status = if seed.valid {
        "seed: valid".to_string()
    } else {
        "seed: INVALID".to_string()
    };
    let mut notes = vec![seed_status, status];
    if fitted_with_lsf {
        // The seed never sees the LSF; its curves are unblurred by construction.
        notes.push("seed stages: no blur".to_string());
    }
    for (i, t) in notes.iter().enumerate() {
        let _ = writeln!(
            o,
            r#"<text x="{lx:.1}" y="{:.1}">{}</text>"#,
            mt + 15.0 + 20.0 * (legend.len() + 1 + i) as f64,
            xml_escape(t)
        );
    }
    o.push_str("</svg>\n");
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::bench::{box_gaussian_lsf, synthetic_measured_line, uniform_positions, Truth};
    use crate::fit::refine::{refine_with, RefineInputs};
    use crate::fit::seed::seed;

    /// The first point (x, y) of the `<path data-curve="{id}">`, in pixels.
    fn first_point(svg: &str, id: &str) -> Option<(f64, f64)> {
        let tag = format!(r#"data-curve="{id}" d="M"#);
        let rest = &svg[svg.find(&tag)? + tag.len()..];
        let pt = rest.split(' ').next()?;
        let (x, y) = pt.split_once(',')?;
        Some((x.parse().ok()?, y.parse().ok()?))
    }

    /// The first measured sample's circle centre, in pixels.
    fn first_sample(svg: &str) -> (f64, f64) {
        let rest = &svg[svg.find(r#"<circle cx=""#).unwrap() + 12..];
        let x: f64 = rest[..rest.find('"').unwrap()].parse().unwrap();
        let rest = &rest[rest.find(r#"cy=""#).unwrap() + 4..];
        let y: f64 = rest[..rest.find('"').unwrap()].parse().unwrap();
        (x, y)
    }

    /// Pixels per decade of the y axis, from the first two decade grid lines.
    fn px_per_decade(svg: &str) -> f64 {
        let ys: Vec<f64> = svg
            .lines()
            .filter(|l| l.contains(r##"stroke="#ddd""##))
            .take(2)
            .map(|l| {
                let r = &l[l.find(r#"y1=""#).unwrap() + 4..];
                r[..r.find('"').unwrap()].parse().unwrap()
            })
            .collect();
        (ys[0] - ys[1]).abs()
    }

    /// value(curve)/value(sample) at the first sample (the peak: the curves start there).
    fn ratio_at_peak(svg: &str, id: &str) -> Option<f64> {
        let (cx, cy) = first_sample(svg);
        let (x, y) = first_point(svg, id)?;
        assert!(
            (x - cx).abs() < 0.05,
            "{id}: the curve starts at {x}, the sample at {cx}"
        );
        Some(10f64.powf((cy - y) / px_per_decade(svg)))
    }

    /// A noise-free line profile through a 0.2 mm line ∗ σ = 0.06 mm LSF, refined with that LSF:
    /// the plotted refined curve is the convolved model (within 2 % of the measured peak; the
    /// unblurred model, which the plot used to draw as "refined", is 9 % above it there), the
    /// legend names both refined curves and says the seed is unblurred. Without the LSF the plot
    /// says the blur is not drawn; a refinement without an LSF keeps the one plain curve.
    #[test]
    fn plot_draws_the_refined_model_through_the_lsf_it_was_fitted_with() {
        let truth = Truth::skin();
        let b = Boundary::Classical;
        let (lx, lv) = box_gaussian_lsf(0.2, 0.06, 0.01);
        let lsf = LineSpread::from_samples(&lx, &lv, LineSpread::DEFAULT_TAIL_FRACTION).unwrap();
        let pos = uniform_positions(8.0, 64);
        let (p, totals) = synthetic_measured_line(&truth, b, &pos, Some(&lsf), None, None).unwrap();
        let settings = SeedSettings {
            eta: truth.eta,
            boundary: b,
            ..SeedSettings::default()
        };
        let sd = seed(&p, totals, &settings).unwrap();
        let inputs = RefineInputs {
            lsf: Some(lsf.clone()),
            ..RefineInputs::default()
        };
        let rf = refine_with(&p, totals, &sd, &settings, &inputs).unwrap();
        assert!(rf.valid, "{:?}", rf.problems);

        let plot = svg_with(&p, &settings, &sd, Some(&rf), Some(&lsf));
        assert!(!plot.contains("NaN"));
        let conv = ratio_at_peak(&plot, "refined").unwrap();
        let plain = ratio_at_peak(&plot, "refined-no-blur").unwrap();
        println!("at the peak: refined ∗ LSF / measured = {conv}, unblurred / measured = {plain}");
        assert!(
            (conv - 1.0).abs() < 0.02,
            "refined ∗ LSF at the peak: {conv}"
        );
        assert!(plain > 1.05, "the unblurred model at the peak: {plain}");
        for label in [
            LABEL_REFINED_LSF,
            LABEL_REFINED_NO_BLUR,
            "seed stages: no blur",
        ] {
            assert!(plot.contains(&format!(">{label}<")), "legend lacks {label}");
        }

        // The plot not given the LSF draws the unblurred model and says so.
        let bare = svg(&p, &settings, &sd, Some(&rf));
        assert!(bare.contains(&format!(">{LABEL_REFINED_LSF_MISSING}<")));
        assert!(first_point(&bare, "refined-no-blur").is_none());
        let bare_ratio = ratio_at_peak(&bare, "refined").unwrap();
        assert!((bare_ratio - plain).abs() < 0.01 * plain);

        // A refinement without an LSF: one refined curve, labelled as before, even when the
        // plot is handed an LSF (it draws what was fitted).
        let rf0 = refine_with(&p, totals, &sd, &settings, &RefineInputs::default()).unwrap();
        let plot0 = svg_with(&p, &settings, &sd, Some(&rf0), Some(&lsf));
        assert!(plot0.contains(&format!(">{LABEL_REFINED}<")));
        assert!(!plot0.contains("∗ LSF") && !plot0.contains("no blur"));
        assert!(first_point(&plot0, "refined-no-blur").is_none());
    }
}
