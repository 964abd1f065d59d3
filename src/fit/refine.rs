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
//! The residuals are ln(model) − ln(observed), weighted by stderr/value (unit weights and the
//! covariance scaled by the reduced χ² without stderr); samples within
//! [`SeedSettings::exclude_mean_free_paths`]·min(l1, d) of the source are dropped (l1 = 1/σ't1 at
//! the fitted value; fit, drop, refit while the set changes, at most twice), non-positive
//! samples skipped.

use serde::Serialize;

use super::error::FitError;
use super::lm::{minimize, FitOutcome, ParamSpec};
use super::profile::Profile;
use super::seed::{
    log_data, r2_from, top_totals, two_layer_value, LayerEstimate, SeedResult, SeedSettings,
    StageFit, Totals, TwoLayerEstimate,
};
use crate::model::inverse::dipole_albedo;
use crate::model::{Medium, TwoLayer};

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
}

/// The two-layer estimate at (σ't1, σ't2) under the totals' constraints.
pub fn layers_at(
    sigma_t1: f64,
    sigma_t2: f64,
    totals: Totals,
    settings: &SeedSettings,
) -> Result<TwoLayerEstimate, FitError> {
    let b = settings.boundary;
    let d = settings.thickness_mm;
    let top = top_totals(totals.r_direct, sigma_t1, d, settings.eta, b)?;
    let r2 = r2_from(totals.r_indirect, &top);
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

/// Refines from the seed: its estimate when valid, else its best partial values (the slab's
/// σ't1 or the box's geometric mean; the far dipole's σ't).
pub fn refine(
    profile: &Profile,
    totals: Totals,
    seed: &SeedResult,
    settings: &SeedSettings,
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
    refine_from(profile, totals, start, settings)
}

/// Refines from a given start (σ't1, σ't2), 1/mm.
pub fn refine_from(
    profile: &Profile,
    totals: Totals,
    start: (f64, f64),
    settings: &SeedSettings,
) -> Result<Refined, FitError> {
    settings.validate()?;
    let g = profile.geometry();
    let s = profile.samples();
    let (lo, hi) = settings.sigma_t_prime_range_per_mm;
    let mut lm = settings.lm;
    lm.absolute_weights = profile.has_stderr();
    let all: Vec<usize> = (0..s.len()).collect();
    let observed = |i: usize| s[i].value;
    let k = settings.exclude_mean_free_paths;
    let solve = |pos: &[f64], ln_y: &[f64], sigma: &[f64], p0: (f64, f64)| -> FitOutcome {
        let spec = [
            ParamSpec::log("sigma_t1_prime_per_mm", p0.0, lo, hi),
            ParamSpec::log("sigma_t2_prime_per_mm", p0.1, lo, hi),
        ];
        minimize(&spec, pos.len(), &lm, |p, r| {
            let Ok(e) = layers_at(p[0], p[1], totals, settings) else {
                return false;
            };
            let Ok(model) = two_layer_model(&e, settings) else {
                return false;
            };
            for (i, ri) in r.iter_mut().enumerate() {
                let v = two_layer_value(&model, g, pos[i]);
                if !(v > 0.0 && v.is_finite()) {
                    return false;
                }
                *ri = (v.ln() - ln_y[i]) / sigma[i];
            }
            true
        })
    };
    let exclusion = |st: f64| k * (1.0 / st).min(settings.thickness_mm);
    let mut excl = exclusion(start.0.clamp(lo, hi));
    let (mut data, mut nonpos, mut nexcl) = log_data(profile, &all, &observed, excl);
    if data.idx.len() < 3 {
        return Err(FitError::TooFewSamples {
            region: "whole",
            found: data.idx.len(),
            needed: 3,
            rule: format!("positive samples beyond {excl:.3} mm of the source"),
        });
    }
    // A start where the model cannot be evaluated (R_direct unattainable for the slab, or
    // R2 > 1: the seed flags the latter) is replaced by the best point of a log grid, first
    // over σ't1 alone, then over both.
    let cost = |p: (f64, f64)| -> f64 {
        let Ok(e) = layers_at(p.0, p.1, totals, settings) else {
            return f64::INFINITY;
        };
        let Ok(model) = two_layer_model(&e, settings) else {
            return f64::INFINITY;
        };
        let mut c = 0.0;
        for i in 0..data.pos.len() {
            let v = two_layer_value(&model, g, data.pos[i]);
            if !(v > 0.0 && v.is_finite()) {
                return f64::INFINITY;
            }
            c += ((v.ln() - data.ln_y[i]) / data.sigma[i]).powi(2);
        }
        0.5 * c
    };
    // σ't1 values where both totals can be met (R_direct attainable, R2 ≤ 1): this depends on
    // σ't1 alone, and the window can be narrow (weakly absorbing bottom layers).
    let n_scan = 97;
    let valid_t1: Vec<f64> = (0..n_scan)
        .map(|j| lo * (hi / lo).powf(j as f64 / (n_scan - 1) as f64))
        .filter(|&a| layers_at(a, 1.0, totals, settings).is_ok())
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
    let mut out = solve(&data.pos, &data.ln_y, &data.sigma, p0);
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
            let mut again = solve(&data.pos, &data.ln_y, &data.sigma, p);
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
        let (d2, n2, x2) = log_data(profile, &all, &observed, e);
        if d2.idx == data.idx || d2.idx.len() < 3 {
            break;
        }
        excl = e;
        data = d2;
        nonpos = n2;
        nexcl = x2;
        let prev = out.evaluations;
        out = solve(
            &data.pos,
            &data.ln_y,
            &data.sigma,
            (out.params[0], out.params[1]),
        );
        out.evaluations += prev;
    }
    let (st1, st2) = (out.params[0], out.params[1]);
    let mut problems = Vec::new();
    if !out.stop.converged() {
        problems.push(format!("refinement: {:?}", out.stop));
    }
    if out.at_bound.iter().any(|&b| b) {
        problems.push(format!(
            "refinement: a σ't ended on the box [{lo}, {hi}] /mm: {:?}",
            out.params
        ));
    }
    let estimate = match layers_at(st1, st2, totals, settings) {
        Ok(e) => Some(e),
        Err(e) => {
            problems.push(format!(
                "refinement: the end point cannot be evaluated: {e}"
            ));
            None
        }
    };
    let uncertainties = match (&estimate, &out.covariance) {
        (Some(_), Some(c)) => propagate(st1, st2, c, totals, settings),
        _ => None,
    };
    let thin_top = settings.thickness_mm * st1 < 1.0;
    if thin_top {
        problems.push(format!(
            "refinement: l1 = 1/σ't1 = {:.3} mm exceeds d = {} mm (thin-slab regime: diffusion does not hold)",
            1.0 / st1,
            settings.thickness_mm
        ));
    }
    if valid_t1.is_empty() {
        problems.push(format!(
            "refinement: no σ't1 in [{lo}, {hi}] /mm reproduces both totals (R_direct attainable and R2 ≤ 1)"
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
            "refinement: the model cannot be evaluated at the start {start:?}; started from the grid point {p0:?}"
        ));
    }
    Ok(Refined {
        start_sigma_t_prime_per_mm: p0,
        start_searched,
        valid: estimate.is_some()
            && out.stop.converged()
            && !out.at_bound.iter().any(|&b| b)
            && !thin_top,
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
/// of [`layers_at`] (relative step 1e-5).
fn propagate(
    st1: f64,
    st2: f64,
    cov: &[Vec<f64>],
    totals: Totals,
    settings: &SeedSettings,
) -> Option<(LayerUncertainty, LayerUncertainty)> {
    let f = |a: f64, b: f64| -> Option<[f64; 9]> {
        let e = layers_at(a, b, totals, settings).ok()?;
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
    use crate::fit::bench::{synthetic_profile, uniform_positions, Noise, Truth};
    use crate::fit::profile::Geometry;
    use crate::fit::seed::{seed, FarRegion};
    use crate::model::Boundary;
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
