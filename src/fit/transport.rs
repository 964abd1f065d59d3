//! The transport stage: the two-layer fit against the Monte Carlo transport table
//! ([`crate::model::transport`]) instead of the diffusion models, started from the diffusion
//! refinement (`docs/fit.md`, "The transport stage").
//!
//! Free parameters: σ's1 and σ's2 (log scale, in the table's box at the given thickness). For a
//! trial, σa1 is the absorption whose top-layer light R̂1(0) is R1 and σa2 the one whose
//! indirect light Î(0) is I (both monotone one-dimensional roots in the table). Without a
//! separation response R1 = R_direct and I = R_indirect: the totals are hard constraints, as in
//! the diffusion refinement. With one, R1 is a third free parameter, I = R_direct + R_indirect −
//! R1, and the split's direct part D(R̂1) + D(Î) = R_direct is a residual row of uncertainty
//! [`SPLIT_SIGMA`]·R_direct (met hard, it holds only in a narrow band of (σ's1, σ's2) that a
//! solver started outside cannot step into); starts take the R1 of the split's root there.
//!
//! Residuals are the refinement's: (model − y)/stderr with per-sample uncertainties, ln model −
//! ln y with unit weights without. Transport holds at the source, so no sample is excluded
//! unless [`RefineInputs::exclude_mean_free_paths`] asks for it.

use std::cell::{Cell, OnceCell};

use serde::Serialize;

use super::error::FitError;
use super::lm::{minimize, FitOutcome, ParamSpec, StopReason};
use super::profile::{Geometry, Profile};
use super::refine::{RefineInputs, MAX_REDUCED_CHI2};
use super::seed::{
    linear_data, log_data, LayerEstimate, LogData, SeedSettings, StageFit, Totals, TwoLayerEstimate,
};
use crate::model::convolved::{ConvolvedLine, LineGrid};
use crate::model::transport::{TransportError, TransportKernel, TransportTable};
use crate::model::SeparationResponse;

/// Most root-finding passes of the split constraint.
const SPLIT_ITERATIONS: usize = 60;
/// The table's line profile is trusted to this fraction of the profile's peak, added in
/// quadrature to every sample's uncertainty (docs/transport.md, "Accuracy"; `skinrig model table
/// check` shows errors of ~1e-5 of the peak beyond 5 mm).
pub const MODEL_FLOOR: f64 = 3e-5;

/// The split's residual row has this uncertainty, relative to R_direct (the separation's
/// own error on a region mean is of this order or larger).
pub const SPLIT_SIGMA: f64 = 1e-3;

/// Most fresh solves that continue a stalled one.
const STALL_RESTARTS: usize = 4;

/// Points per axis of the grid the extra starts are chosen from.
const GRID_POINTS: usize = 9;
/// Solves from the best grid points besides the one from the start.
const GRID_STARTS: usize = 2;

/// Points of the scan that brackets the split's R1 when the last trial's does not.
const SPLIT_SCAN: usize = 24;

/// What the transport stage needs beyond the refinement's inputs.
#[derive(Debug, Clone, Copy)]
pub struct TransportInputs<'a> {
    /// The table (its g and η are the medium's).
    pub table: &'a TransportTable,
    /// The medium's Henyey–Greenstein g (must be the table's).
    pub g: f64,
    /// Samples are averages over bins of this width (mm) centred on their positions (a Monte
    /// Carlo line tally); `None`: point values (an LSF, if any, already holds the camera's bin).
    pub bin_mm: Option<f64>,
}

/// The table a stage used, for `fit.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableSummary {
    /// Henyey–Greenstein g of the table's media.
    pub g: f64,
    /// Refractive index of both layers.
    pub eta: f64,
    /// Photons per table node.
    pub photons_per_node: u64,
    /// (σ's1·d, σ's2·d) runs.
    pub runs: usize,
    /// Largest relative standard error of a tabulated total.
    pub max_relative_stderr_total: f64,
}

/// The transport stage's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransportStage {
    /// The table used.
    pub table: TableSummary,
    /// Where the solver started (σ's1, σ's2), 1/mm.
    pub start_sigma_s_prime_per_mm: (f64, f64),
    /// Whether the start could not be evaluated and a grid search chose it instead.
    pub start_searched: bool,
    /// The estimate at the end (`transmittance` is not tabulated: `None`; layer 2's
    /// `reflectance` is the light that entered it and came back, Î(0)).
    pub estimate: Option<TwoLayerEstimate>,
    /// The fit (`params` = σ's1, σ's2).
    pub fit: StageFit,
    /// Converged, off the box, with an evaluable estimate and a reduced χ² within bounds.
    pub valid: bool,
    /// What went wrong, in words.
    pub problems: Vec<String>,
    /// The model's R1 = R̂1(0) and Î(0) at the estimate.
    pub model_r1: Option<f64>,
    /// Î(0) at the estimate.
    pub model_r_indirect: Option<f64>,
    /// With a split: the fractions of R1 and Î the separation calls direct.
    pub model_direct_fraction_r1: Option<f64>,
    /// With a split: likewise for Î.
    pub model_direct_fraction_indirect: Option<f64>,
    /// Kernel evaluations.
    pub model_evaluations: usize,
}

/// The medium at (σ's1, σ's2) that meets the totals, and its kernel.
#[derive(Debug, Clone)]
struct Trial {
    sigma_a1: f64,
    sigma_a2: f64,
    kernel: TransportKernel,
}

struct Problem<'a> {
    table: &'a TransportTable,
    d_mm: f64,
    totals: Totals,
    response: Option<&'a SeparationResponse>,
    last_r1: Cell<Option<f64>>,
}

impl Problem<'_> {
    /// The medium with R1 = `r1`, I = `indirect` at (σ's1, σ's2).
    fn at(&self, s1: f64, s2: f64, r1: f64, indirect: f64) -> Result<Trial, TransportError> {
        let a1 = self.table.sigma_a1_for(self.d_mm, s1, r1)?;
        let a2 = self.table.sigma_a2_for(self.d_mm, s1, a1, s2, indirect)?;
        let kernel = self.table.kernel(self.d_mm, s1, a1, s2, a2)?;
        Ok(Trial {
            sigma_a1: a1,
            sigma_a2: a2,
            kernel,
        })
    }

    /// The medium with R1 = `r` and I = total − r, and how far its split's direct part is from
    /// R_direct (with a response; 0 without).
    fn soft(&self, s1: f64, s2: f64, r: f64) -> Option<(Trial, f64)> {
        let t = self.totals;
        let total = t.r_direct + t.r_indirect;
        let tr = self.at(s1, s2, r, total - r).ok()?;
        let g = match self.response {
            Some(resp) => {
                resp.direct_fast(|k| tr.kernel.direct_hankel(k))
                    + resp.direct_fast(|k| tr.kernel.indirect_hankel(k))
                    - t.r_direct
            }
            None => 0.0,
        };
        g.is_finite().then_some((tr, g))
    }

    /// The R1 at (σ's1, σ's2) whose split comes nearest R_direct: the root of D(R1) = R_direct
    /// where one is bracketed (from the last root's neighbourhood, trials move little, else by a
    /// scan of (0, total); the direct part grows with R1, the top layer's light following the
    /// pattern more than the light from below), else the scan point nearest it. Without a split
    /// R1 is R_direct: nothing else meets the totals.
    fn best_r(&self, s1: f64, s2: f64) -> Option<f64> {
        if self.response.is_none() {
            return self
                .trial(s1, s2)
                .ok()
                .map(|t| t.kernel.direct_reflectance());
        }
        let total = self.totals.r_direct + self.totals.r_indirect;
        let point = |r: f64| self.soft(s1, s2, r).map(|(_, g)| (r, g));
        let scan = || -> Vec<(f64, f64)> {
            (1..SPLIT_SCAN)
                .filter_map(|j| point(total * j as f64 / SPLIT_SCAN as f64))
                .collect()
        };
        let bracket = |pts: &[(f64, f64)]| -> Option<((f64, f64), (f64, f64))> {
            let mut v: Vec<(f64, f64)> = pts.to_vec();
            v.sort_by(|a, b| a.0.total_cmp(&b.0));
            v.windows(2)
                .find(|w| w[0].1 <= 0.0 && w[1].1 >= 0.0)
                .map(|w| (w[0], w[1]))
        };
        let mut points: Vec<(f64, f64)> = Vec::new();
        if let Some(r) = self.last_r1.get().filter(|&r| r > 0.0 && r < total) {
            points.extend(
                [1.0, 0.98, 1.02]
                    .iter()
                    .filter_map(|f| point((r * f).min(total * (1.0 - 1e-9)))),
            );
        }
        let mut scanned = None;
        if bracket(&points).is_none() {
            let sc = scan();
            points.extend_from_slice(&sc);
            scanned = Some(sc);
        }
        if let Some(root) = bracket(&points).and_then(|br| self.split_root(s1, s2, br)) {
            return Some(root);
        }
        scanned
            .unwrap_or_else(scan)
            .into_iter()
            .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .map(|(r, _)| r)
    }

    /// The root of D(R1) = R_direct in a bracket ((a, g(a)), (b, g(b))) by Illinois steps, as
    /// the R1 = R̂1(0) of the medium there; `None` where a step cannot be evaluated or the steps
    /// run out.
    fn split_root(&self, s1: f64, s2: f64, br: ((f64, f64), (f64, f64))) -> Option<f64> {
        let ((mut a, mut ga), (mut b, mut gb)) = br;
        let mut side = 0i8;
        for _ in 0..SPLIT_ITERATIONS {
            let mut c = if gb != ga {
                (a * gb - b * ga) / (gb - ga)
            } else {
                0.5 * (a + b)
            };
            if !(c > a && c < b) {
                c = 0.5 * (a + b);
            }
            let (tr, gc) = self.soft(s1, s2, c)?;
            if gc.abs() <= 1e-13 || (b - a) <= 1e-12 * c {
                self.last_r1.set(Some(c));
                return Some(tr.kernel.direct_reflectance());
            }
            if gc < 0.0 {
                (a, ga) = (c, gc);
                if side == -1 {
                    gb *= 0.5;
                }
                side = -1;
            } else {
                (b, gb) = (c, gc);
                if side == 1 {
                    ga *= 0.5;
                }
                side = 1;
            }
        }
        None
    }

    /// The medium meeting the totals without a split: R1 = R_direct, I = R_indirect.
    fn trial(&self, s1: f64, s2: f64) -> Result<Trial, String> {
        let t = self.totals;
        self.at(s1, s2, t.r_direct, t.r_indirect)
            .map_err(|e| e.to_string())
    }
}

/// Fits the transport table to `profile` from `start` = (σ's1, σ's2) (1/mm), with the LSF,
/// response and exclusion of `inputs` (its noise correction is not applied here: give the
/// corrected totals).
pub fn refine_transport(
    profile: &Profile,
    totals: Totals,
    start: (f64, f64),
    settings: &SeedSettings,
    inputs: &RefineInputs,
    transport: TransportInputs<'_>,
) -> Result<TransportStage, FitError> {
    settings.validate()?;
    let table = transport.table;
    table
        .check_medium(transport.g, settings.eta)
        .map_err(|e| FitError::BadSetting {
            name: "transport table",
            text: format!("g = {}, eta = {}", transport.g, settings.eta),
            why: e.to_string(),
        })?;
    if profile.geometry() != Geometry::Line {
        return Err(FitError::BadProfile {
            source_name: "transport stage".into(),
            what: "the transport stage fits line profiles; this is a point profile".into(),
        });
    }
    let d = settings.thickness_mm;
    let problem = Problem {
        table,
        d_mm: d,
        totals,
        response: inputs.response.as_ref(),
        last_r1: Cell::new(None),
    };
    let [(lo1, hi1), (lo2, hi2), ..] = table.ranges(d);
    let s = profile.samples();
    let mut lm = settings.lm;
    lm.absolute_weights = profile.has_stderr();
    // The table is piecewise polynomial in the parameters (its stencils move at the nodes):
    // differences over 1e-4 (relative) see its slope, not its kinks.
    lm.diff_step = lm.diff_step.max(1e-4);
    lm.xtol = lm.xtol.max(1e-8);
    let linear = lm.absolute_weights;
    let all: Vec<usize> = (0..s.len()).collect();
    let observed = |i: usize| s[i].value;
    let exclusion_mm =
        inputs.exclude_mean_free_paths.unwrap_or(0.0).max(0.0) * (1.0 / start.0.max(1e-9)).min(d);
    let (mut data, nonpos, nexcl) = if linear {
        linear_data(profile, &all, &observed, exclusion_mm)
    } else {
        log_data(profile, &all, &observed, exclusion_mm)
    };
    // The table's line profile is good to about MODEL_FLOOR of its peak (its photons' noise,
    // Fourier-summed from R̂(k)): far-tail samples measured more precisely than that would
    // otherwise weigh the fit with the table's noise.
    let peak = data.y.iter().fold(0.0f64, |a, &y| a.max(y));
    let floor = MODEL_FLOOR * peak;
    for i in 0..data.y.len() {
        if linear {
            data.stderr[i] = data.stderr[i].hypot(floor);
        } else if data.y[i] > 0.0 {
            data.sigma[i] = data.sigma[i].hypot(floor / data.y[i]);
        }
    }
    if data.idx.len() < 3 {
        return Err(FitError::TooFewSamples {
            region: "whole",
            found: data.idx.len(),
            needed: 3,
            rule: format!("positive samples beyond {exclusion_mm:.3} mm of the source"),
        });
    }
    let residual = |v: f64, data: &LogData, i: usize| -> f64 {
        if linear {
            (v - data.y[i]) / data.stderr[i]
        } else {
            (v.ln() - data.ln_y[i]) / data.sigma[i]
        }
    };
    let lsf = inputs.lsf.as_ref();
    let half = lsf.map_or(0.0, |l| l.half_support_mm());
    let x_max = data.pos.iter().fold(0.0f64, |a, x| a.max(x.abs()));
    // One k grid for the whole fit, chosen at the first kernel evaluated (its decay halved, so
    // trials that absorb less still do not alias): every trial is summed the same way, so the
    // cost is smooth in the parameters.
    let line: OnceCell<ConvolvedLine> = OnceCell::new();
    let evaluations = Cell::new(0usize);
    let values = |k: &TransportKernel, out: &mut [f64]| {
        evaluations.set(evaluations.get() + 1);
        let line = line.get_or_init(|| {
            let mut grid = k.line_grid(x_max, half, transport.bin_mm);
            grid = LineGrid::new(grid.k_max_per_mm, 0.5 * grid.decay_per_mm, grid.reach_mm);
            ConvolvedLine::new(&data.pos, lsf, grid)
        });
        k.line_with(line, transport.bin_mm, out);
    };
    // With a split, R1 is a third parameter and the split a residual row of uncertainty
    // SPLIT_SIGMA·R_direct: as a hard constraint it can be met only in a narrow band of
    // (σ's1, σ's2), and a solver started outside the band cannot step into it.
    let split = problem.response.is_some();
    let split_row = |g: f64| g / (SPLIT_SIGMA * totals.r_direct);
    let cost = |p: (f64, f64)| -> f64 {
        let Some((tr, g)) = problem
            .best_r(p.0, p.1)
            .and_then(|r| problem.soft(p.0, p.1, r))
        else {
            return f64::INFINITY;
        };
        let mut v = vec![0.0; data.pos.len()];
        values(&tr.kernel, &mut v);
        let mut c = split_row(g).powi(2);
        for (i, &vi) in v.iter().enumerate() {
            if !(vi > 0.0 && vi.is_finite()) {
                return f64::INFINITY;
            }
            c += residual(vi, &data, i).powi(2);
        }
        0.5 * c
    };
    // The best point of a log grid over the table's box (computed only when needed) whose
    // neighbourhood also meets the totals: a point on the edge of the region where they can be
    // met gives the solver no finite differences to step on.
    let grid_starts = || -> Vec<(f64, f64)> {
        let n = GRID_POINTS;
        let node = |lo: f64, hi: f64, j: usize| lo * (hi / lo).powf(j as f64 / (n - 1) as f64);
        let mut pts: Vec<(f64, (f64, f64))> = Vec::with_capacity(n * n);
        for i in 0..n {
            for j in 0..n {
                let p = (node(lo1, hi1, i), node(lo2, hi2, j));
                let c = cost(p);
                if c.is_finite() {
                    pts.push((c, p));
                }
            }
        }
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let inner = |p: (f64, f64)| {
            [
                (1.0 + 1e-3, 1.0),
                (1.0 - 1e-3, 1.0),
                (1.0, 1.0 + 1e-3),
                (1.0, 1.0 - 1e-3),
            ]
            .iter()
            .all(|&(f1, f2)| cost((p.0 * f1, p.1 * f2)).is_finite())
        };
        let mut best: Vec<(f64, f64)> = pts
            .iter()
            .map(|&(_, p)| p)
            .filter(|&p| inner(p))
            .take(GRID_STARTS)
            .collect();
        if best.is_empty() {
            best.extend(pts.first().map(|&(_, p)| p));
        }
        best
    };
    let starts_cell: OnceCell<Vec<(f64, f64)>> = OnceCell::new();
    let starts = || starts_cell.get_or_init(grid_starts);
    let mut p0 = (start.0.clamp(lo1, hi1), start.1.clamp(lo2, hi2));
    let mut start_searched = false;
    if !cost(p0).is_finite() {
        start_searched = true;
        if let Some(&p) = starts().first() {
            p0 = p;
        }
    }
    let mut v = vec![0.0; data.pos.len()];
    let total = totals.r_direct + totals.r_indirect;
    let mut solve = |p0: (f64, f64), r_start: Option<f64>| -> FitOutcome {
        let mut spec = vec![
            ParamSpec::log("sigma_s1_prime_per_mm", p0.0, lo1, hi1),
            ParamSpec::log("sigma_s2_prime_per_mm", p0.1, lo2, hi2),
        ];
        if split {
            let r0 = r_start
                .or_else(|| problem.best_r(p0.0, p0.1))
                .unwrap_or(totals.r_direct);
            spec.push(ParamSpec::log("r1", r0, 1e-3 * total, total * (1.0 - 1e-9)));
        }
        let m = data.pos.len() + usize::from(split);
        minimize(&spec, m, &lm, |p, r| {
            let trial = if split {
                problem.soft(p[0], p[1], p[2])
            } else {
                problem.trial(p[0], p[1]).ok().map(|t| (t, 0.0))
            };
            let Some((tr, g)) = trial else {
                return false;
            };
            values(&tr.kernel, &mut v);
            for (i, ri) in r.iter_mut().enumerate().take(v.len()) {
                if !(v[i] > 0.0 && v[i].is_finite()) {
                    return false;
                }
                *ri = residual(v[i], &data, i);
            }
            if split {
                r[v.len()] = split_row(g);
            }
            true
        })
    };
    // Ranked by: converged off the box with a plausible χ², then lower cost.
    let rank = |o: &FitOutcome| {
        let good = o.stop.converged()
            && !o.at_bound.iter().any(|&b| b)
            && !(linear && o.reduced_chi2 > MAX_REDUCED_CHI2);
        (good, -o.cost)
    };
    // A stall (no step lowers the cost at the finite-difference scale: the table's stencils
    // move at its nodes) is continued by fresh solves from where it stopped while they gain.
    let mut solve_on = |p0: (f64, f64)| -> FitOutcome {
        let mut out = solve(p0, None);
        for _ in 0..STALL_RESTARTS {
            if out.stop != StopReason::Stalled {
                break;
            }
            let r = split.then(|| out.params[2]);
            let mut again = solve((out.params[0], out.params[1]), r);
            again.evaluations += out.evaluations;
            again.iterations += out.iterations;
            if again.cost < out.cost * (1.0 - 1e-9) {
                out = again;
            } else {
                out.evaluations = again.evaluations;
                break;
            }
        }
        out
    };
    let mut out = solve_on(p0);
    // A solve that stalls, ends on the box or cannot describe the profile is repeated from the
    // best grid points, and the best end kept: the totals can be met in a narrow band of
    // (σ's1, σ's2) only, and the refinement's start can lie outside it or in another basin.
    let mut restarted = false;
    let retry = !rank(&out).0;
    let extra: &[(f64, f64)] = if retry { starts() } else { &[] };
    for &p in extra.iter().filter(|&&p| p != p0) {
        let mut again = solve_on(p);
        again.evaluations += out.evaluations;
        if rank(&again).partial_cmp(&rank(&out)) == Some(std::cmp::Ordering::Greater) {
            restarted = true;
            out = again;
        } else {
            out.evaluations = again.evaluations;
        }
    }
    let mut problems = Vec::new();
    if !out.stop.converged() {
        problems.push(format!("transport stage: {:?}", out.stop));
    }
    let poor_fit = linear && out.reduced_chi2 > MAX_REDUCED_CHI2;
    if poor_fit {
        problems.push(format!(
            "transport stage: the two-layer transport model does not describe the profile: reduced χ² = {:.0} (above {MAX_REDUCED_CHI2})",
            out.reduced_chi2
        ));
    }
    let on_box = out.at_bound.iter().any(|&b| b);
    if on_box {
        problems.push(format!(
            "transport stage: a σ's ended on the table's box (σ's1 in [{lo1:.3}, {hi1:.3}], σ's2 in [{lo2:.3}, {hi2:.3}] /mm at d = {d} mm)"
        ));
    }
    if restarted {
        problems.push(
            "transport stage: a solve from a grid point ended better than the one from the start"
                .into(),
        );
    }
    if start_searched {
        problems.push(format!(
            "transport stage: the start ({:.3}, {:.3}) /mm cannot meet the totals; started from the grid point ({:.3}, {:.3})",
            start.0, start.1, p0.0, p0.1
        ));
    }
    let (s1, s2) = (out.params[0], out.params[1]);
    let end = if split {
        let r1 = out.params[2];
        match problem.soft(s1, s2, r1) {
            Some((tr, g)) => {
                if split_row(g).abs() > 3.0 {
                    problems.push(format!(
                        "transport stage: the model's split misses R_direct by {:.2} % at the end",
                        100.0 * g / totals.r_direct
                    ));
                }
                Ok(tr)
            }
            None => Err(format!("no medium has R1 = {r1:.4} at this scattering")),
        }
    } else {
        problem.trial(s1, s2)
    };
    let (estimate, split) = match &end {
        Ok(tr) => {
            let layer = |sa: f64, sp: f64, refl: f64, thickness: Option<f64>| LayerEstimate {
                sigma_a_per_mm: sa,
                sigma_s_prime_per_mm: sp,
                sigma_t_prime_per_mm: sa + sp,
                albedo: sp / (sa + sp),
                reflectance: refl,
                transmittance: None,
                thickness_mm: thickness,
            };
            let k = &tr.kernel;
            let e = TwoLayerEstimate {
                top: layer(tr.sigma_a1, s1, k.direct_reflectance(), Some(d)),
                bottom: layer(tr.sigma_a2, s2, k.indirect_reflectance(), None),
            };
            let split = inputs.response.as_ref().map(|r| {
                let d1 = r.direct_fast(|q| k.direct_hankel(q));
                let di = r.direct_fast(|q| k.indirect_hankel(q));
                (d1 / k.direct_reflectance(), di / k.indirect_reflectance())
            });
            (Some(e), split)
        }
        Err(why) => {
            problems.push(format!(
                "transport stage: the end point cannot be evaluated: {why}"
            ));
            (None, None)
        }
    };
    let q = table.quality();
    let ts = table.settings();
    Ok(TransportStage {
        table: TableSummary {
            g: ts.g,
            eta: ts.eta,
            photons_per_node: ts.photons_per_node,
            runs: ts.runs(),
            max_relative_stderr_total: q.max_relative_stderr_total,
        },
        start_sigma_s_prime_per_mm: p0,
        start_searched,
        valid: estimate.is_some() && out.stop.converged() && !on_box && !poor_fit,
        model_r1: end.as_ref().ok().map(|t| t.kernel.direct_reflectance()),
        model_r_indirect: end.as_ref().ok().map(|t| t.kernel.indirect_reflectance()),
        model_direct_fraction_r1: split.map(|s| s.0).filter(|v| v.is_finite()),
        model_direct_fraction_indirect: split.map(|s| s.1).filter(|v| v.is_finite()),
        estimate,
        fit: StageFit {
            samples_used: data.idx.len(),
            samples_nonpositive: nonpos,
            samples_excluded_near_source: nexcl,
            exclusion_mm,
            used: data.idx.clone(),
            outcome: out,
        },
        problems,
        model_evaluations: evaluations.get(),
    })
}

#[cfg(test)]
mod tests_support {
    use super::*;
    use crate::fit::profile::ProfileSample;
    use crate::model::transport::test_table::small;

    pub(super) const TRUTH: (f64, f64, f64, f64, f64) = (0.5, 2.9, 0.25, 1.35, 0.1);

    pub(super) fn truth_kernel() -> TransportKernel {
        let (d, s1, a1, s2, a2) = TRUTH;
        small().kernel(d, s1, a1, s2, a2).expect("truth kernel")
    }

    /// The table's own line profile of the truth, bin averages of 0.1 mm, 1 % stderr.
    pub(super) fn profile() -> Profile {
        let x: Vec<f64> = (0..50).map(|i| 0.05 + 0.1 * i as f64).collect();
        let v = truth_kernel().line_profile(&x, None, Some(0.1));
        let samples = x
            .iter()
            .zip(&v)
            .map(|(&x, &v)| ProfileSample {
                pos_mm: x,
                value: v,
                stderr: Some(0.01 * v),
            })
            .collect();
        Profile::new(Geometry::Line, samples, "test").expect("profile")
    }

    pub(super) fn settings() -> SeedSettings {
        SeedSettings {
            eta: 1.4,
            thickness_mm: TRUTH.0,
            ..SeedSettings::default()
        }
    }

    pub(super) fn inputs() -> TransportInputs<'static> {
        TransportInputs {
            table: small(),
            g: 0.9,
            bin_mm: Some(0.1),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::*;
    use super::*;
    use crate::model::PatternKind;

    fn assert_recovered(st: &TransportStage) {
        assert!(st.valid, "{:?}", st.problems);
        let e = st.estimate.expect("estimate");
        let (_, s1, a1, s2, a2) = TRUTH;
        let got = [
            e.top.sigma_a_per_mm,
            e.top.sigma_s_prime_per_mm,
            e.bottom.sigma_a_per_mm,
            e.bottom.sigma_s_prime_per_mm,
        ];
        // The profile was summed on the truth's own k grid and the fit sums every trial on
        // the start's: that, and the interpolation's stencils moving between table nodes, leave
        // the model ~1e-4 (relative) from the data at the truth, which the four parameters
        // amplify to ~1e-3. Table noise is ~1e-2: these do not limit the fit.
        for (g, w) in got.iter().zip([a1, s1, a2, s2]) {
            assert!(
                (g / w - 1.0).abs() < 3e-3,
                "{got:?} vs {:?}",
                [a1, s1, a2, s2]
            );
        }
    }

    #[test]
    fn the_transport_stage_recovers_its_own_forward_model() {
        let k = truth_kernel();
        let totals = Totals::new(k.direct_reflectance(), k.indirect_reflectance()).expect("totals");
        let st = refine_transport(
            &profile(),
            totals,
            (2.3, 1.1),
            &settings(),
            &RefineInputs::default(),
            inputs(),
        )
        .expect("stage");
        assert_recovered(&st);
        assert!(
            st.fit.outcome.reduced_chi2 < 0.01,
            "{}",
            st.fit.outcome.reduced_chi2
        );
    }

    #[test]
    fn the_transport_stage_meets_a_separations_split() {
        let k = truth_kernel();
        let resp = SeparationResponse::new(PatternKind::Checker, 2.0).expect("response");
        let direct =
            resp.direct_fast(|q| k.direct_hankel(q)) + resp.direct_fast(|q| k.indirect_hankel(q));
        let total = k.direct_reflectance() + k.indirect_reflectance();
        let totals = Totals::new(direct, total - direct).expect("totals");
        let ri = RefineInputs {
            response: Some(resp),
            ..RefineInputs::default()
        };
        let st = refine_transport(&profile(), totals, (3.5, 1.7), &settings(), &ri, inputs())
            .expect("stage");
        assert_recovered(&st);
        let r1 = st.model_r1.expect("model R1");
        assert!((r1 / k.direct_reflectance() - 1.0).abs() < 3e-3, "{r1}");
        let (c1, c2) = (
            st.model_direct_fraction_r1.expect("c1"),
            st.model_direct_fraction_indirect.expect("c2"),
        );
        assert!(c1 > c2 && c1 < 1.0, "{c1} {c2}");
    }

    #[test]
    fn a_start_that_cannot_meet_the_totals_is_replaced_by_a_grid_point() {
        let k = truth_kernel();
        let totals = Totals::new(k.direct_reflectance(), k.indirect_reflectance()).expect("totals");
        // Far outside the table: clamped to its corner, where the totals cannot be met.
        let st = refine_transport(
            &profile(),
            totals,
            (100.0, 0.01),
            &settings(),
            &RefineInputs::default(),
            inputs(),
        )
        .expect("stage");
        assert_recovered(&st);
        assert!(st.start_searched);
        assert!(
            st.problems.iter().any(|p| p.contains("grid point")),
            "{:?}",
            st.problems
        );
    }

    #[test]
    fn point_profiles_and_other_media_are_refused() {
        let k = truth_kernel();
        let totals = Totals::new(k.direct_reflectance(), k.indirect_reflectance()).expect("totals");
        let s = profile().samples().to_vec();
        let point = Profile::new(Geometry::Point, s, "test").expect("point profile");
        let err = refine_transport(
            &point,
            totals,
            (2.9, 1.35),
            &settings(),
            &RefineInputs::default(),
            inputs(),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("line profiles"), "{err}");
        let other = TransportInputs { g: 0.8, ..inputs() };
        let err = refine_transport(
            &profile(),
            totals,
            (2.9, 1.35),
            &settings(),
            &RefineInputs::default(),
            other,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("g = 0.9, not 0.8"), "{err}");
    }
}
