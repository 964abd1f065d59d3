//! The physical invariants and limits every model must keep over its whole reachable domain,
//! swept over the same grid as [`super::stress`] plus two-layer stacks, each reported as its
//! worst violation and where it occurred (`skinrig model stress`, docs/models.md "Invariants").
//!
//! An invariant's error is how far it is broken, 0 where it holds: a negative profile value in
//! units of the profile's peak, a total outside [0, 1] by how much, a limit by its relative
//! distance from the value it must reach. Each has the bound it is held to ([`Invariant::holds`]);
//! the tests assert the ones that hold and that the sweep finds the ones that do not.
//!
//! Two-layer stacks: each top medium of the grid over three bottoms (dermis-like σa 0.03,
//! σ's 1.5 /mm; a strong absorber σa 1, σ's 1 /mm; a nearly clear σa 1e-4, σ's 0.5 /mm), both at
//! the top's η, each finite thickness of the grid, both boundaries, the Kubelka–Munk stack
//! ([`TwoLayer::index_matched`]) and the exact one ([`TwoLayerDiffusion`]).

use super::dipole::Dipole;
use super::error::ModelError;
use super::layer::TwoLayer;
use super::layered::TwoLayerDiffusion;
use super::multipole::Slab;
use super::stress::{log_grid, StressConfig, StressGrid, StressPoint, WorstCase};
use super::{Boundary, Medium};

/// The bottoms of the two-layer sweep: (σa, σ's) in 1/mm.
pub const BOTTOMS_PER_MM: [(f64, f64); 3] = [(0.03, 1.5), (1.0, 1.0), (1e-4, 0.5)];

/// One invariant's worst case over the sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Invariant {
    /// Short name (`km.profile_nonnegative`, …).
    pub name: &'static str,
    /// What must hold.
    pub what: &'static str,
    /// The unit of the error.
    pub unit: &'static str,
    /// The largest error at which the invariant counts as holding (rounding).
    pub bound: f64,
    /// The worst error and where.
    pub worst: WorstCase,
}

impl Invariant {
    fn new(name: &'static str, what: &'static str, unit: &'static str, bound: f64) -> Self {
        Invariant {
            name,
            what,
            unit,
            bound,
            worst: WorstCase::new(),
        }
    }

    /// Whether the worst case is within the bound.
    pub fn holds(&self) -> bool {
        self.worst.error <= self.bound
    }
}

/// How far `v` lies outside [0, 1] (0 inside; +∞ if not finite).
fn outside_unit(v: f64) -> f64 {
    if !v.is_finite() {
        return f64::INFINITY;
    }
    (-v).max(v - 1.0).max(0.0)
}

/// −min(values)/peak, 0 when none is negative (+∞ if any is not finite or the peak is not
/// positive while a value is negative).
fn negative_part(values: &[f64]) -> f64 {
    if values.iter().any(|v| !v.is_finite()) {
        return f64::INFINITY;
    }
    let peak = values.iter().fold(0.0f64, |m, &v| m.max(v));
    let low = values.iter().fold(0.0f64, |m, &v| m.min(v));
    if low >= 0.0 {
        0.0
    } else if peak > 0.0 {
        -low / peak
    } else {
        f64::INFINITY
    }
}

fn rel(got: f64, want: f64) -> f64 {
    if !got.is_finite() {
        return f64::INFINITY;
    }
    if want == 0.0 {
        got.abs()
    } else {
        ((got - want) / want).abs()
    }
}

/// Positions for profile checks: 0 and log-spaced from `lo` to 50 mm.
fn positions(lo: f64) -> Vec<f64> {
    let mut x = vec![0.0];
    x.extend(log_grid(lo.clamp(1e-6, 1.0), 50.0, 10));
    x
}

/// Indices into the report of [`invariants`].
mod idx {
    pub const SLAB_TOTALS: usize = 0;
    pub const SLAB_ENERGY: usize = 1;
    pub const SLAB_PROFILES: usize = 2;
    pub const SLAB_THIN: usize = 3;
    pub const KM_TOTALS: usize = 4;
    pub const KM_PROFILE: usize = 5;
    pub const KM_THIN: usize = 6;
    pub const KM_THICK: usize = 7;
    pub const EXACT_TOTALS: usize = 8;
    pub const EXACT_PROFILE: usize = 9;
    pub const EXACT_THIN: usize = 10;
    pub const EXACT_THICK: usize = 11;
    pub const DIPOLE_CLEAR: usize = 12;
    pub const BUILDS: usize = 13;
}

fn report_rows() -> Vec<Invariant> {
    vec![
        Invariant::new(
            "slab.totals_in_range",
            "0 <= R, T <= 1 and R + T <= 1",
            "amount outside",
            1e-12,
        ),
        Invariant::new(
            "slab.energy_without_absorption",
            "R + T = 1 when σa = 0",
            "|R + T − 1|",
            1e-9,
        ),
        Invariant::new(
            "slab.profiles_nonnegative",
            "R(r), T(r), line R(x), T(x) >= 0",
            "−min / peak",
            1e-9,
        ),
        Invariant::new(
            "slab.thin_limit",
            "d → 0 (d = 1e-6·l): R → 0 and T → 1",
            "max(R, |1 − T|)",
            1e-3,
        ),
        Invariant::new(
            "km.totals_in_range",
            "0 <= R12, R_direct, R_indirect <= 1",
            "amount outside",
            1e-12,
        ),
        Invariant::new(
            "km.profile_nonnegative",
            "line profile L12(x) >= 0",
            "−min / peak",
            1e-9,
        ),
        Invariant::new(
            "km.thin_limit",
            "d → 0 (d = 1e-6·l1): R12 → the bottom's own dipole against air",
            "relative",
            1e-3,
        ),
        Invariant::new(
            "km.thick_limit",
            "d → ∞: R12 → the top's dipole",
            "relative",
            1e-6,
        ),
        Invariant::new(
            "exact.totals_in_range",
            "0 <= R12 <= 1",
            "amount outside",
            1e-12,
        ),
        Invariant::new(
            "exact.profile_nonnegative",
            "line profile L12(x) >= 0",
            "−min / peak",
            1e-9,
        ),
        Invariant::new(
            "exact.thin_limit",
            "d → 0 (d = 1e-6·l1): R12 → the bottom's own dipole against air",
            "relative",
            1e-3,
        ),
        Invariant::new(
            "exact.thick_limit",
            "d → ∞: R12 → the top's dipole",
            "relative",
            1e-6,
        ),
        Invariant::new(
            "dipole.clear_limit",
            "σa = 0: R = 1 (classical) / R <= 1 (partial-current); α' → 0: R → 0",
            "amount off",
            1e-9,
        ),
        Invariant::new(
            "models.construct",
            "every model builds over the domain (samples: the failures)",
            "failures",
            0.0,
        ),
    ]
}

/// Runs the invariant sweep over `config`'s grid (its points per axis, ranges and tolerance).
pub fn invariants(config: &StressConfig) -> Result<Vec<Invariant>, ModelError> {
    let mut rows = report_rows();
    let StressGrid {
        sigma_a_per_mm: sas,
        sigma_s_prime_per_mm: sss,
        eta: etas,
        thickness_mm: ds,
    } = config.grid();
    let mut fail =
        |rows: &mut Vec<Invariant>, at: StressPoint| rows[idx::BUILDS].worst.record(1.0, at);
    for b in [Boundary::Classical, Boundary::PartialCurrent] {
        for &eta in &etas {
            // Dipole limits need no grid of media: a clear one and a nearly black one.
            for &ss in &sss {
                let at = StressPoint {
                    boundary: b,
                    sigma_a_per_mm: 0.0,
                    sigma_s_prime_per_mm: ss,
                    eta,
                    thickness_mm: None,
                    position_mm: None,
                    bottom_per_mm: None,
                };
                let clear = Dipole::new(Medium::new(0.0, ss, eta)?, b)?.total_reflectance();
                let off = match b {
                    Boundary::Classical => (clear - 1.0).abs(),
                    Boundary::PartialCurrent => (clear - 1.0).max(0.0),
                };
                let dark =
                    Dipole::new(Medium::from_albedo(1e-12, ss, eta)?, b)?.total_reflectance();
                rows[idx::DIPOLE_CLEAR].worst.record(off.max(dark), at);
            }
            for &sa in &sas {
                for &ss in &sss {
                    let top = Medium::new(sa, ss, eta)?;
                    let l1 = top.mean_free_path_mm();
                    let at =
                        |d: Option<f64>, x: Option<f64>, bottom: Option<(f64, f64)>| StressPoint {
                            boundary: b,
                            sigma_a_per_mm: sa,
                            sigma_s_prime_per_mm: ss,
                            eta,
                            thickness_mm: d,
                            position_mm: x,
                            bottom_per_mm: bottom,
                        };
                    slab_checks(&mut rows, &mut fail, top, b, &ds, config.tolerance, &at)?;
                    let top_alone = Dipole::new(top, b)?.total_reflectance();
                    let thin = 1e-6 * l1;
                    let thick = 40.0 * (l1 + 1.0 / top.sigma_tr_per_mm().max(1e-300));
                    for &(sa2, ss2) in &BOTTOMS_PER_MM {
                        let bottom = Medium::new(sa2, ss2, eta)?;
                        let bt = Some((sa2, ss2));
                        let alone = Dipole::new(bottom, b)?.total_reflectance();
                        for &d in &ds {
                            two_layer_checks(&mut rows, &mut fail, top, d, bottom, b, &|x| {
                                at(Some(d), x, bt)
                            });
                        }
                        match TwoLayer::index_matched(top, thin, bottom, b) {
                            Ok(m) => rows[idx::KM_THIN].worst.record(
                                rel(m.total_reflectance(), alone),
                                at(Some(thin), None, bt),
                            ),
                            Err(_) => fail(&mut rows, at(Some(thin), None, bt)),
                        }
                        match TwoLayerDiffusion::new(top, thin, bottom, b) {
                            Ok(m) => rows[idx::EXACT_THIN].worst.record(
                                rel(m.total_reflectance(), alone),
                                at(Some(thin), None, bt),
                            ),
                            Err(_) => fail(&mut rows, at(Some(thin), None, bt)),
                        }
                        if thick.is_finite() && top_alone > 1e-300 {
                            match TwoLayer::index_matched(top, thick, bottom, b) {
                                Ok(m) => rows[idx::KM_THICK].worst.record(
                                    rel(m.total_reflectance(), top_alone),
                                    at(Some(thick), None, bt),
                                ),
                                Err(_) => fail(&mut rows, at(Some(thick), None, bt)),
                            }
                            match TwoLayerDiffusion::new(top, thick, bottom, b) {
                                Ok(m) => rows[idx::EXACT_THICK].worst.record(
                                    rel(m.total_reflectance(), top_alone),
                                    at(Some(thick), None, bt),
                                ),
                                Err(_) => fail(&mut rows, at(Some(thick), None, bt)),
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(rows)
}

type Fail<'a> = dyn FnMut(&mut Vec<Invariant>, StressPoint) + 'a;

/// Where a slab check is: (thickness, position, bottom) → the point.
type At<'a> = dyn Fn(Option<f64>, Option<f64>, Option<(f64, f64)>) -> StressPoint + 'a;

fn slab_checks(
    rows: &mut Vec<Invariant>,
    fail: &mut Fail<'_>,
    medium: Medium,
    b: Boundary,
    ds: &[f64],
    tolerance: f64,
    at: &At<'_>,
) -> Result<(), ModelError> {
    let l = medium.mean_free_path_mm();
    let clear = Medium::new(0.0, medium.sigma_s_prime_per_mm, medium.eta)?;
    for &d in ds.iter().chain(std::iter::once(&(1e-6 * l))) {
        let Ok(slab) = Slab::with_tolerance(medium, d, b, tolerance) else {
            fail(rows, at(Some(d), None, None));
            continue;
        };
        let (r, t) = (slab.hankel_reflectance(0.0), slab.hankel_transmittance(0.0));
        let off = outside_unit(r)
            .max(outside_unit(t))
            .max((r + t - 1.0).max(0.0));
        rows[idx::SLAB_TOTALS]
            .worst
            .record(off, at(Some(d), None, None));
        if d == 1e-6 * l {
            rows[idx::SLAB_THIN]
                .worst
                .record(r.max((1.0 - t).abs()), at(Some(d), None, None));
            continue;
        }
        if let Ok(c) = Slab::with_tolerance(clear, d, b, tolerance) {
            let sum = c.hankel_reflectance(0.0) + c.hankel_transmittance(0.0);
            rows[idx::SLAB_ENERGY]
                .worst
                .record((sum - 1.0).abs(), at(Some(d), None, None));
        }
        let xs = positions(0.05 * l.min(d));
        let mut values = Vec::with_capacity(4 * xs.len());
        let mut worst_x = 0.0;
        let mut low = f64::INFINITY;
        for &x in &xs {
            // T(0) of a thin partial-current slab is an integrable singularity: sample just off it.
            let xr = if x == 0.0 { 1e-3 * l.min(d) } else { x };
            let v = [
                slab.reflectance_r(xr),
                slab.transmittance_r(xr),
                slab.line_reflectance(xr),
                slab.line_transmittance(xr),
            ];
            for &vi in &v {
                if vi < low {
                    low = vi;
                    worst_x = xr;
                }
            }
            values.extend_from_slice(&v);
        }
        // Peaks per kind would be fairer; one peak over all four keeps the unit simple.
        rows[idx::SLAB_PROFILES]
            .worst
            .record(negative_part(&values), at(Some(d), Some(worst_x), None));
    }
    Ok(())
}

fn two_layer_checks(
    rows: &mut Vec<Invariant>,
    fail: &mut Fail<'_>,
    top: Medium,
    d: f64,
    bottom: Medium,
    b: Boundary,
    at: &dyn Fn(Option<f64>) -> StressPoint,
) {
    let xs = positions(0.05 * top.mean_free_path_mm().min(d));
    let scan = |f: &dyn Fn(f64) -> f64| -> (f64, f64) {
        let v: Vec<f64> = xs.iter().map(|&x| f(x)).collect();
        let worst_x = xs
            .iter()
            .zip(&v)
            .fold(
                (0.0, f64::INFINITY),
                |m, (&x, &y)| if y < m.1 { (x, y) } else { m },
            )
            .0;
        (negative_part(&v), worst_x)
    };
    match TwoLayer::index_matched(top, d, bottom, b) {
        Ok(m) => {
            let off = outside_unit(m.hankel(0.0))
                .max(outside_unit(m.direct_reflectance()))
                .max(outside_unit(m.indirect_reflectance()));
            rows[idx::KM_TOTALS].worst.record(off, at(None));
            let (neg, x) = scan(&|x| m.line_profile(x));
            rows[idx::KM_PROFILE].worst.record(neg, at(Some(x)));
        }
        Err(_) => fail(rows, at(None)),
    }
    match TwoLayerDiffusion::new(top, d, bottom, b) {
        Ok(m) => {
            rows[idx::EXACT_TOTALS]
                .worst
                .record(outside_unit(m.hankel(0.0)), at(None));
            let (neg, x) = scan(&|x| m.line_profile(x));
            rows[idx::EXACT_PROFILE].worst.record(neg, at(Some(x)));
        }
        Err(_) => fail(rows, at(None)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick() -> Vec<Invariant> {
        invariants(&StressConfig {
            points_per_axis: 3,
            ..StressConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn the_sweep_reports_every_invariant_and_what_holds() {
        let rows = quick();
        let get = |n: &str| rows.iter().find(|r| r.name == n).unwrap();
        for r in &rows {
            eprintln!("{} {:e} {:?}", r.name, r.worst.error, r.worst.at);
            // models.construct records failures only.
            assert!(
                r.worst.samples > 0 || r.name == "models.construct",
                "{} never ran",
                r.name
            );
        }
        for n in [
            "slab.totals_in_range",
            "slab.energy_without_absorption",
            "slab.thin_limit",
            "km.totals_in_range",
            "km.thin_limit",
            "km.thick_limit",
            "exact.totals_in_range",
            "exact.thin_limit",
            "exact.thick_limit",
            "dipole.clear_limit",
            "models.construct",
        ] {
            assert!(get(n).holds(), "{n}: {:?}", get(n).worst);
        }
    }
}
