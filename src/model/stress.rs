//! A dense sweep over the supported parameter ranges that reports, for each check, the worst
//! disagreement with an independent high-precision reference and where it occurred.
//!
//! Checks (each a [`WorstCase`]):
//! - `dipole_total_vs_integral`: closed-form total R̂(0) against ∫R(r)2πr dr by an exp-sinh rule
//!   (relative);
//! - `dipole_profile_transform`: R(r) by the inverse Hankel transform of R̂(k) against the closed
//!   form (relative where R(r) > 1e-9·R(0), else absolute in units of R(0));
//! - `dipole_line_transform`: the same for the line profile and the cosine transform;
//! - `slab_pairs_vs_more_pairs`: R(r), T(r) with the tolerance's pairs against 4n + 16 pairs, in
//!   units of the certified bound tolerance·S (must stay <= 1);
//! - `slab_images_vs_transform`: R(r) by the image sum against the exact Green's function (leading
//!   dipole plus the inverse transform of the remainder), in units of S;
//! - `dipole_inverse_round_trip`, `slab_inverse_round_trip`: α' → R → α' (relative).
//!
//! Every evaluated value is also checked for finiteness and totals for [0, 1]; violations are
//! counted and the first one is recorded.

use super::dipole::{dipole_total_reflectance, Dipole};
use super::error::{check_range, check_within, ModelError};
use super::hankel::HankelQuadrature;
use super::inverse::{dipole_albedo, slab_albedo};
use super::multipole::Slab;
use super::{Boundary, Medium};
use std::f64::consts::{FRAC_PI_2, PI};

/// What to sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct StressConfig {
    /// Points per axis of the grid (σa, σ's, thickness; eta uses half as many, at least 2).
    pub points_per_axis: usize,
    /// Multipole tolerance.
    pub tolerance: f64,
    /// σa range (1/mm), log-spaced.
    pub sigma_a_range_per_mm: (f64, f64),
    /// σ's range (1/mm), log-spaced.
    pub sigma_s_prime_range_per_mm: (f64, f64),
    /// eta range, linear.
    pub eta_range: (f64, f64),
    /// Slab thickness range (mm), log-spaced; an infinite slab is added.
    pub thickness_range_mm: (f64, f64),
}

impl Default for StressConfig {
    fn default() -> Self {
        StressConfig {
            points_per_axis: 7,
            tolerance: 1e-6,
            sigma_a_range_per_mm: (1e-6, 1e3),
            sigma_s_prime_range_per_mm: (1e-3, 1e4),
            eta_range: (1.0, 2.0),
            thickness_range_mm: (1e-4, 1e2),
        }
    }
}

/// Where a worst case occurred.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StressPoint {
    /// Boundary variant.
    pub boundary: Boundary,
    /// σa (1/mm).
    pub sigma_a_per_mm: f64,
    /// σ's (1/mm).
    pub sigma_s_prime_per_mm: f64,
    /// eta.
    pub eta: f64,
    /// Slab thickness (mm), if a slab.
    pub thickness_mm: Option<f64>,
    /// r or x (mm), if a profile value.
    pub position_mm: Option<f64>,
    /// Layer 2's (σa, σ's) (1/mm), if a two-layer stack ([`super::invariants`]).
    pub bottom_per_mm: Option<(f64, f64)>,
}

/// The worst error of one check and where it occurred.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorstCase {
    /// The error, in the unit the check states.
    pub error: f64,
    /// Where; `None` if the check never ran.
    pub at: Option<StressPoint>,
    /// How many comparisons the check made.
    pub samples: usize,
}

impl WorstCase {
    pub(crate) fn new() -> Self {
        WorstCase {
            error: 0.0,
            at: None,
            samples: 0,
        }
    }

    pub(crate) fn record(&mut self, error: f64, at: StressPoint) {
        self.samples += 1;
        let e = if error.is_nan() { f64::INFINITY } else { error };
        if e > self.error || self.at.is_none() {
            self.error = e;
            self.at = Some(at);
        }
    }
}

/// The report of [`stress`].
#[derive(Debug, Clone, PartialEq)]
pub struct StressReport {
    /// See the module docs.
    pub dipole_total_vs_integral: WorstCase,
    /// See the module docs.
    pub dipole_profile_transform: WorstCase,
    /// See the module docs.
    pub dipole_line_transform: WorstCase,
    /// See the module docs.
    pub slab_pairs_vs_more_pairs: WorstCase,
    /// See the module docs.
    pub slab_images_vs_transform: WorstCase,
    /// See the module docs.
    pub dipole_inverse_round_trip: WorstCase,
    /// See the module docs.
    pub slab_inverse_round_trip: WorstCase,
    /// The largest image-pair count met.
    pub max_pairs: usize,
    /// Values that were not finite, totals outside [0, 1], or negative profiles.
    pub violations: usize,
    /// The first violation, described.
    pub first_violation: Option<String>,
}

pub(crate) fn log_grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n <= 1 {
        return vec![lo];
    }
    (0..n)
        .map(|i| (lo.ln() + (hi.ln() - lo.ln()) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

/// ∫₀^∞ f(r) 2πr dr with r = scale·exp(π/2·sinh t).
fn integrate_radial(f: impl Fn(f64) -> f64, scale: f64) -> f64 {
    let h = 1.0 / 64.0;
    let mut sum = 0.0;
    let mut t: f64 = -6.0;
    while t <= 6.0 {
        let r = scale * (FRAC_PI_2 * t.sinh()).exp();
        sum += f(r) * 2.0 * PI * r * r * FRAC_PI_2 * t.cosh();
        t += h;
    }
    sum * h
}

/// The axes of a sweep over a [`StressConfig`].
pub(crate) struct StressGrid {
    pub sigma_a_per_mm: Vec<f64>,
    pub sigma_s_prime_per_mm: Vec<f64>,
    pub eta: Vec<f64>,
    /// Finite thicknesses only.
    pub thickness_mm: Vec<f64>,
}

impl StressConfig {
    /// The grid's axes: σa, σ's and d log-spaced, η linear with half as many points (at
    /// least 2), each axis `points_per_axis` clamped to 2…64.
    pub(crate) fn grid(&self) -> StressGrid {
        let n = self.points_per_axis.clamp(2, 64);
        let log_axis = |(lo, hi): (f64, f64)| log_grid(lo.max(1e-300), hi, n);
        let ne = (n / 2).max(2);
        let (e0, e1) = self.eta_range;
        StressGrid {
            sigma_a_per_mm: log_axis(self.sigma_a_range_per_mm),
            sigma_s_prime_per_mm: log_axis(self.sigma_s_prime_range_per_mm),
            eta: (0..ne)
                .map(|i| e0 + (e1 - e0) * i as f64 / (ne - 1) as f64)
                .collect(),
            thickness_mm: log_axis(self.thickness_range_mm),
        }
    }
}

/// Runs the sweep. Fails only on an invalid configuration.
pub fn stress(config: &StressConfig) -> Result<StressReport, ModelError> {
    check_range(
        "sigma_a_range_per_mm",
        config.sigma_a_range_per_mm.0,
        config.sigma_a_range_per_mm.1,
    )?;
    check_range(
        "sigma_s_prime_range_per_mm",
        config.sigma_s_prime_range_per_mm.0,
        config.sigma_s_prime_range_per_mm.1,
    )?;
    check_range("eta_range", config.eta_range.0, config.eta_range.1)?;
    check_range(
        "thickness_range_mm",
        config.thickness_range_mm.0,
        config.thickness_range_mm.1,
    )?;
    check_within("tolerance", config.tolerance, 1e-15, 0.1)?;
    let mut rep = StressReport {
        dipole_total_vs_integral: WorstCase::new(),
        dipole_profile_transform: WorstCase::new(),
        dipole_line_transform: WorstCase::new(),
        slab_pairs_vs_more_pairs: WorstCase::new(),
        slab_images_vs_transform: WorstCase::new(),
        dipole_inverse_round_trip: WorstCase::new(),
        slab_inverse_round_trip: WorstCase::new(),
        max_pairs: 0,
        violations: 0,
        first_violation: None,
    };
    let violate = |rep: &mut StressReport, what: String| {
        rep.violations += 1;
        if rep.first_violation.is_none() {
            rep.first_violation = Some(what);
        }
    };
    let q = HankelQuadrature::standard();
    let StressGrid {
        sigma_a_per_mm: sas,
        sigma_s_prime_per_mm: sss,
        eta: etas,
        thickness_mm: mut ds,
    } = config.grid();
    ds.push(f64::INFINITY);
    for b in [Boundary::Classical, Boundary::PartialCurrent] {
        for &eta in &etas {
            for &sa in &sas {
                for &ss in &sss {
                    let medium = Medium::new(sa, ss, eta)?;
                    let at = |thickness_mm: Option<f64>, position_mm: Option<f64>| StressPoint {
                        boundary: b,
                        sigma_a_per_mm: sa,
                        sigma_s_prime_per_mm: ss,
                        eta,
                        thickness_mm,
                        position_mm,
                        bottom_per_mm: None,
                    };
                    let dip = Dipole::new(medium, b)?;
                    let l = dip.z_r_mm();
                    let tot = dip.total_reflectance();
                    if !(0.0..=1.0).contains(&tot) {
                        violate(
                            &mut rep,
                            format!("dipole total {tot} at {:?}", at(None, None)),
                        );
                    }
                    if tot > 1e-300 {
                        let num = integrate_radial(|r| dip.reflectance_r(r), l);
                        rep.dipole_total_vs_integral
                            .record(((num - tot) / tot).abs(), at(None, None));
                    }
                    // Profiles and transforms over r from l/20 to 1e3 mm.
                    let r0 = dip.reflectance_r(0.0);
                    let x0 = dip.line_profile(0.0);
                    let mut prev = f64::INFINITY;
                    for r in log_grid(0.05 * l, 1e3, 12) {
                        let exact = dip.reflectance_r(r);
                        if !exact.is_finite() || exact < 0.0 || exact > prev * (1.0 + 1e-12) {
                            violate(
                                &mut rep,
                                format!(
                                    "dipole R({r}) = {exact} (prev {prev}) at {:?}",
                                    at(None, Some(r))
                                ),
                            );
                        }
                        prev = exact;
                        if r0 > 1e-290 {
                            let got = q.inverse_2d(|k| dip.hankel(k), l, r);
                            let err = if exact > 1e-9 * r0 {
                                ((got - exact) / exact).abs()
                            } else {
                                (got - exact).abs() / r0
                            };
                            rep.dipole_profile_transform.record(err, at(None, Some(r)));
                        }
                        let lx = dip.line_profile(r);
                        if !lx.is_finite() || lx < 0.0 {
                            violate(
                                &mut rep,
                                format!("dipole line({r}) = {lx} at {:?}", at(None, Some(r))),
                            );
                        }
                        if x0 > 1e-290 {
                            let got = q.inverse_cosine(|k| dip.hankel(k), l, r);
                            let err = if lx > 1e-9 * x0 {
                                ((got - lx) / lx).abs()
                            } else {
                                (got - lx).abs() / x0
                            };
                            rep.dipole_line_transform.record(err, at(None, Some(r)));
                        }
                    }
                    let a = medium.albedo();
                    let rd = dipole_total_reflectance(a, eta, b)?;
                    if let Ok(back) = dipole_albedo(rd, eta, b) {
                        let err = if a > 0.0 {
                            ((back - a) / a).abs()
                        } else {
                            back.abs()
                        };
                        rep.dipole_inverse_round_trip.record(err, at(None, None));
                    } else {
                        violate(
                            &mut rep,
                            format!("dipole inverse failed for R = {rd} at {:?}", at(None, None)),
                        );
                    }
                    for &d in &ds {
                        let slab = match Slab::with_tolerance(medium, d, b, config.tolerance) {
                            Ok(s) => s,
                            Err(e) => {
                                violate(
                                    &mut rep,
                                    format!(
                                        "slab construction failed: {e} at {:?}",
                                        at(Some(d), None)
                                    ),
                                );
                                continue;
                            }
                        };
                        rep.max_pairs = rep.max_pairs.max(slab.pairs());
                        let rt = slab.total_reflectance();
                        let (rr, tr) =
                            (slab.hankel_reflectance(0.0), slab.hankel_transmittance(0.0));
                        if !(0.0..=1.0).contains(&rr)
                            || !(0.0..=1.0).contains(&tr)
                            || rr + tr > 1.0 + 1e-12
                        {
                            violate(
                                &mut rep,
                                format!("slab totals R {rr} T {tr} at {:?}", at(Some(d), None)),
                            );
                        }
                        // The image sums' numerics, on the solution before the thin-layer split
                        // (which only scales it).
                        let diffusion = slab.diffusion();
                        let unit = config.tolerance * slab.scale();
                        let more = 4 * slab.pairs() + 16;
                        for r in log_grid(0.05 * l.min(d), 1e3, 8) {
                            let rv = diffusion.reflectance_r(r);
                            let tv = diffusion.transmittance_r(r);
                            if !rv.is_finite() || !tv.is_finite() {
                                violate(
                                    &mut rep,
                                    format!("slab R {rv} T {tv} at {:?}", at(Some(d), Some(r))),
                                );
                            }
                            if slab.scale() > 1e-290 && d.is_finite() {
                                let e1 =
                                    (rv - diffusion.reflectance_r_with_pairs(r, more)).abs() / unit;
                                let e2 = (tv - diffusion.transmittance_r_with_pairs(r, more)).abs()
                                    / unit;
                                rep.slab_pairs_vs_more_pairs
                                    .record(e1.max(e2), at(Some(d), Some(r)));
                                let via = diffusion.reflectance_r_via_transform(r, q);
                                rep.slab_images_vs_transform
                                    .record((rv - via).abs() / slab.scale(), at(Some(d), Some(r)));
                            }
                        }
                        if d.is_finite() && rt > 0.0 {
                            let stp = medium.sigma_t_prime_per_mm();
                            if let Ok(back) = slab_albedo(rt, stp, d, eta, b) {
                                let err = if a > 0.0 {
                                    ((back - a) / a).abs()
                                } else {
                                    back.abs()
                                };
                                // Where R no longer depends on α' to working precision the
                                // inverse is ill-posed; compare the reflectance instead.
                                let again = Slab::new(Medium::from_albedo(back, stp, eta)?, d, b)?
                                    .total_reflectance();
                                let err = if (again - rt).abs() <= 4.0 * f64::EPSILON * rt {
                                    err.min(((again - rt) / rt).abs())
                                } else {
                                    err
                                };
                                rep.slab_inverse_round_trip.record(err, at(Some(d), None));
                            } else {
                                violate(
                                    &mut rep,
                                    format!(
                                        "slab inverse failed for R = {rt} at {:?}",
                                        at(Some(d), None)
                                    ),
                                );
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quick_stress_sweep_is_clean() {
        let cfg = StressConfig {
            points_per_axis: 3,
            ..StressConfig::default()
        };
        let rep = stress(&cfg).unwrap();
        assert_eq!(rep.violations, 0, "{:?}", rep.first_violation);
        assert!(
            rep.dipole_total_vs_integral.error < 1e-9,
            "{:?}",
            rep.dipole_total_vs_integral
        );
        assert!(
            rep.dipole_profile_transform.error < 1e-6,
            "{:?}",
            rep.dipole_profile_transform
        );
        assert!(
            rep.dipole_line_transform.error < 1e-6,
            "{:?}",
            rep.dipole_line_transform
        );
        assert!(
            rep.slab_pairs_vs_more_pairs.error <= 1.0,
            "{:?}",
            rep.slab_pairs_vs_more_pairs
        );
        assert!(
            rep.slab_images_vs_transform.error < 2e-6,
            "{:?}",
            rep.slab_images_vs_transform
        );
        assert!(
            rep.dipole_inverse_round_trip.error < 1e-12,
            "{:?}",
            rep.dipole_inverse_round_trip
        );
        assert!(
            rep.slab_inverse_round_trip.error < 1e-12,
            "{:?}",
            rep.slab_inverse_round_trip
        );
        assert!(rep.dipole_profile_transform.samples > 100);
    }

    #[test]
    fn bad_config_is_rejected() {
        let cfg = StressConfig {
            eta_range: (2.0, 1.0),
            ..StressConfig::default()
        };
        let e = stress(&cfg).unwrap_err();
        assert!(e.to_string().contains("eta_range"), "{e}");
    }
}

#[cfg(test)]
mod measurements {
    //! Prints the figures quoted in docs/models.md: `cargo test --release --lib
    //! model::stress::measurements -- --ignored --nocapture`.
    use super::*;
    use crate::model::inverse::InverseTable;
    use crate::model::layer::TwoLayer;
    use std::time::Instant;

    #[test]
    #[ignore]
    fn print_measurements() {
        let m = Medium::new(0.001, 2.0, 1.4).unwrap();
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for tol in [1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12] {
                let s = Slab::with_tolerance(m, 0.5, b, tol).unwrap();
                let s2 =
                    Slab::with_tolerance(Medium::new(0.1, 2.0, 1.4).unwrap(), 0.5, b, tol).unwrap();
                let s3 = Slab::with_tolerance(Medium::new(1.0, 10.0, 1.4).unwrap(), 0.5, b, tol)
                    .unwrap();
                println!(
                    "pairs {b:?} tol {tol:e}: σa=0.001: {}  σa=0.1: {}  σa=1,σ's=10: {}",
                    s.pairs(),
                    s2.pairs(),
                    s3.pairs()
                );
            }
        }
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for knots in [64, 128, 256, 512] {
                let t0 = Instant::now();
                let t = InverseTable::dipole(1.4, b, knots).unwrap();
                let dt = t0.elapsed();
                let c = t.measured_error();
                println!("dipole table {b:?} knots {knots}: build {:?}, {c:?}", dt);
                let t0 = Instant::now();
                let t = InverseTable::slab(3.0, 0.5, 1.4, b, knots).unwrap();
                let dt = t0.elapsed();
                println!(
                    "slab table {b:?} knots {knots}: build {:?}, {:?}",
                    dt,
                    t.measured_error()
                );
            }
        }
        let t0 = Instant::now();
        let rep = stress(&StressConfig::default()).unwrap();
        println!("stress default ({:?}): {rep:#?}", t0.elapsed());
        // Two-layer: Ogata step 0.0025 against 0.0005, and slab transform against tight images.
        let fine = HankelQuadrature::new(0.0005);
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let top = Slab::new(Medium::new(0.3, 4.0, 1.4).unwrap(), 0.5, b).unwrap();
            let bottom = Dipole::new(Medium::new(0.02, 1.5, 1.4).unwrap(), b).unwrap();
            let two = TwoLayer::new(top, bottom).unwrap();
            let p0 = two.profile(0.0);
            for i in 0..=30 {
                let r = 0.05 * 1000f64.powf(i as f64 / 30.0);
                let a = two.profile(r);
                let c = two.profile_with(r, &fine);
                let la = two.line_profile(r);
                println!("two-layer {b:?} r {r:.4}: R12/R12(0) {:.3e} rel diff (step 0.0025 vs 0.0005) {:.2e}  line {la:.6e}", c / p0, ((a - c) / c).abs());
            }
            for &(sa, ss, d) in &[(0.3, 4.0, 0.5), (0.001, 2.0, 0.5), (0.01, 0.2, 0.5)] {
                let s =
                    Slab::with_tolerance(Medium::new(sa, ss, 1.4).unwrap(), d, b, 1e-13).unwrap();
                let mut w: f64 = 0.0;
                for i in 0..=60 {
                    let r = 0.01 * 5000f64.powf(i as f64 / 60.0);
                    w = w.max(
                        (s.reflectance_r(r)
                            - s.reflectance_r_via_transform(r, HankelQuadrature::standard()))
                        .abs()
                            / s.scale(),
                    );
                }
                println!("slab {b:?} σa {sa} σ's {ss} d {d}: images (1e-13) vs transform, max |Δ|/S over 0.01..50 mm: {w:e}");
            }
        }
        for row in crate::model::bench::bench_models(20_000).unwrap() {
            println!(
                "bench {:>12.0} ns  {}  {}",
                row.ns_per_call, row.name, row.detail
            );
        }
        // Costs.
        let b = Boundary::Classical;
        let dip = Dipole::new(Medium::new(0.02, 1.5, 1.4).unwrap(), b).unwrap();
        let n = 100_000;
        let t0 = Instant::now();
        let mut acc = 0.0;
        for i in 0..n {
            acc += dip.reflectance_r(0.01 * i as f64);
        }
        println!("dipole R(r): {:?}/sample ({acc})", t0.elapsed() / n);
        for tol in [1e-4, 1e-6, 1e-8] {
            let s = Slab::with_tolerance(Medium::new(0.3, 4.0, 1.4).unwrap(), 0.5, b, tol).unwrap();
            let t0 = Instant::now();
            for i in 0..n / 10 {
                acc += s.reflectance_r(0.01 * i as f64);
            }
            println!(
                "slab R(r) tol {tol:e} ({} pairs): {:?}/sample",
                s.pairs(),
                t0.elapsed() / (n / 10)
            );
        }
        let top = Slab::new(Medium::new(0.3, 4.0, 1.4).unwrap(), 0.5, b).unwrap();
        let two = TwoLayer::new(top, dip).unwrap();
        let t0 = Instant::now();
        for i in 0..1000 {
            acc += two.profile(0.05 + 0.01 * i as f64);
        }
        println!("two-layer profile: {:?}/sample", t0.elapsed() / 1000);
        let t0 = Instant::now();
        for i in 0..1000 {
            acc += two.line_profile(0.05 + 0.01 * i as f64);
        }
        println!("two-layer line: {:?}/sample ({acc})", t0.elapsed() / 1000);
    }
}
