//! Timing of the models, for `skinrig bench models` (the CLI wires it; this only measures).
//!
//! Each row is the mean wall time of one call over `samples` calls on representative skin-like
//! parameters (a 0.5 mm epidermis-like slab, a dermis-like dipole, η = 1.4).

use super::dipole::Dipole;
use super::error::ModelError;
use super::inverse::{dipole_albedo, InverseTable};
use super::layer::TwoLayer;
use super::layered::TwoLayerDiffusion;
use super::multipole::Slab;
use super::{Boundary, Medium};
use std::hint::black_box;
use std::time::Instant;

/// One timed operation.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchRow {
    /// What was timed.
    pub name: String,
    /// Mean time per call (ns).
    pub ns_per_call: f64,
    /// Context: pair count, knots, measured error, …
    pub detail: String,
}

fn time_per_call(samples: usize, mut f: impl FnMut(usize) -> f64) -> f64 {
    let n = samples.max(1);
    let t0 = Instant::now();
    let mut acc = 0.0;
    for i in 0..n {
        acc += f(i);
    }
    black_box(acc);
    t0.elapsed().as_secs_f64() * 1e9 / n as f64
}

/// Times profile samples, totals, line samples, two-layer samples and the inverse tables, for
/// both boundary variants. `samples` calls per row (a few thousand give stable numbers).
pub fn bench_models(samples: usize) -> Result<Vec<BenchRow>, ModelError> {
    let mut rows = Vec::new();
    let top_m = Medium::new(0.3, 4.0, 1.4)?;
    let bottom_m = Medium::new(0.02, 1.5, 1.4)?;
    let r_of = |i: usize| 0.05 + 10.0 * (i % 1000) as f64 / 1000.0;
    for b in [Boundary::Classical, Boundary::PartialCurrent] {
        let dip = Dipole::new(bottom_m, b)?;
        rows.push(BenchRow {
            name: format!("dipole R(r) [{b:?}]"),
            ns_per_call: time_per_call(samples, |i| dip.reflectance_r(black_box(r_of(i)))),
            detail: String::new(),
        });
        rows.push(BenchRow {
            name: format!("dipole line L(x) [{b:?}]"),
            ns_per_call: time_per_call(samples, |i| dip.line_profile(black_box(r_of(i)))),
            detail: String::new(),
        });
        rows.push(BenchRow {
            name: format!("dipole total [{b:?}]"),
            ns_per_call: time_per_call(samples, |i| {
                Dipole::new(
                    Medium {
                        sigma_a_per_mm: 0.02 + 1e-6 * (i % 7) as f64,
                        ..bottom_m
                    },
                    b,
                )
                .map(|d| d.total_reflectance())
                .unwrap_or(0.0)
            }),
            detail: "includes Dipole::new".into(),
        });
        for tol in [1e-4, 1e-6, 1e-8, 1e-10] {
            let slab = Slab::with_tolerance(top_m, 0.5, b, tol)?;
            rows.push(BenchRow {
                name: format!("slab R(r), tolerance {tol:e} [{b:?}]"),
                ns_per_call: time_per_call(samples, |i| slab.reflectance_r(black_box(r_of(i)))),
                detail: format!("{} pairs", slab.pairs()),
            });
        }
        let slab = Slab::new(top_m, 0.5, b)?;
        rows.push(BenchRow {
            name: format!("slab totals R, T [{b:?}]"),
            ns_per_call: time_per_call(samples, |i| {
                let s = black_box(1e-9 * (i % 3) as f64);
                slab.hankel_reflectance(s) + slab.hankel_transmittance(s)
            }),
            detail: "closed form".into(),
        });
        rows.push(BenchRow {
            name: format!("slab construction [{b:?}]"),
            ns_per_call: time_per_call(samples.div_ceil(10), |i| {
                Slab::new(
                    Medium {
                        sigma_a_per_mm: 0.3 + 1e-6 * (i % 7) as f64,
                        ..top_m
                    },
                    0.5,
                    b,
                )
                .map(|s| s.pairs() as f64)
                .unwrap_or(0.0)
            }),
            detail: "pair search at tolerance 1e-6".into(),
        });
        rows.push(BenchRow {
            name: format!("slab line L(x) [{b:?}]"),
            ns_per_call: time_per_call(samples.div_ceil(10), |i| {
                slab.line_reflectance(black_box(r_of(i)))
            }),
            detail: "closed-form dipole + cosine transform".into(),
        });
        let two = TwoLayer::new(slab.clone(), dip)?;
        rows.push(BenchRow {
            name: format!("two-layer R12(r) [{b:?}]"),
            ns_per_call: time_per_call(samples.div_ceil(10), |i| two.profile(black_box(r_of(i)))),
            detail: "image sum + inverse Hankel".into(),
        });
        rows.push(BenchRow {
            name: format!("two-layer line [{b:?}]"),
            ns_per_call: time_per_call(samples.div_ceil(10), |i| {
                two.line_profile(black_box(r_of(i)))
            }),
            detail: "cosine transform".into(),
        });
        rows.push(BenchRow {
            name: format!("two-layer total [{b:?}]"),
            ns_per_call: time_per_call(samples, |_| two.total_reflectance()),
            detail: String::new(),
        });
        let exact = TwoLayerDiffusion::new(top_m, 0.5, bottom_m, b)?;
        rows.push(BenchRow {
            name: format!("two-layer exact R(r) [{b:?}]"),
            ns_per_call: time_per_call(samples.div_ceil(10), |i| exact.profile(black_box(r_of(i)))),
            detail: "top dipole + inverse Hankel of the remainder".into(),
        });
        rows.push(BenchRow {
            name: format!("two-layer exact line [{b:?}]"),
            ns_per_call: time_per_call(samples.div_ceil(10), |i| {
                exact.line_profile(black_box(r_of(i)))
            }),
            detail: "cosine transform".into(),
        });
        rows.push(BenchRow {
            name: format!("two-layer exact total [{b:?}]"),
            ns_per_call: time_per_call(samples, |i| {
                TwoLayerDiffusion::new(top_m, 0.5 + 1e-9 * (i % 7) as f64, bottom_m, b)
                    .map(|t| t.total_reflectance())
                    .unwrap_or(0.0)
            }),
            detail: "includes TwoLayerDiffusion::new".into(),
        });
        rows.push(BenchRow {
            name: format!("dipole albedo, exact (Brent) [{b:?}]"),
            ns_per_call: time_per_call(samples, |i| {
                dipole_albedo(black_box(0.01 + 0.98 * (i % 1000) as f64 / 1000.0), 1.4, b)
                    .unwrap_or(0.0)
            }),
            detail: String::new(),
        });
        for knots in [64, 256] {
            let t0 = Instant::now();
            let table = InverseTable::dipole(1.4, b, knots)?;
            let build = t0.elapsed().as_secs_f64() * 1e9;
            let c = table.measured_error();
            rows.push(BenchRow {
                name: format!("dipole inverse table build, {knots} knots [{b:?}]"),
                ns_per_call: build,
                detail: format!(
                    "max |Δα'| {:.1e} (before Newton {:.1e}) on {} points",
                    c.max_abs_error, c.max_abs_error_before_newton, c.points
                ),
            });
            rows.push(BenchRow {
                name: format!("dipole inverse table lookup, {knots} knots [{b:?}]"),
                ns_per_call: time_per_call(samples, |i| {
                    table
                        .albedo(black_box(0.01 + 0.98 * (i % 1000) as f64 / 1000.0))
                        .unwrap_or(0.0)
                }),
                detail: String::new(),
            });
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_rows_are_produced() {
        let rows = bench_models(20).unwrap();
        assert!(rows.len() > 20);
        assert!(rows
            .iter()
            .all(|r| r.ns_per_call.is_finite() && r.ns_per_call > 0.0));
        assert!(rows.iter().any(|r| r.detail.contains("pairs")));
    }
}
