//! Inversions the fitter needs: α' from a total reflectance (dipole, or slab of given σ't and
//! d), T from (R, σ't, d), and a tabulated inverse for per-pixel use.
//!
//! The totals are monotone in α'. Near α' → 1 their derivative in α' blows up, so the unknown is
//! s = √(3(1 − α')) for α' >= 1/2 and α' itself below (which keeps α' relatively accurate as
//! α' → 0). Exact inverses use Brent's method to full precision (round trip <= 1e-12 relative in
//! α', tested over α' from 1e-12 to 1). [`InverseTable`] interpolates s(R) with a monotone cubic
//! (Fritsch–Carlson) on knots uniform in s and applies one Newton step on the exact forward
//! model; [`InverseTable::check`] measures the resulting error on a dense grid.

use super::dipole::total_reflectance_in_s;
use super::error::{check_above, check_at_least, InputError, ModelError, NumericalError};
use super::fresnel::BoundaryTerms;
use super::multipole::Slab;
use super::{Boundary, Medium};

const SQRT3: f64 = 1.732_050_807_568_877_2;
/// s at α' = 1/2.
const S_HALF: f64 = 1.224_744_871_391_589;

/// The forward model of an inversion: total(s, α') with s = √(3(1 − α')).
#[derive(Debug, Clone)]
enum Forward {
    Dipole(BoundaryTerms),
    Slab {
        sigma_t_prime: f64,
        thickness: f64,
        terms: BoundaryTerms,
    },
}

impl Forward {
    fn slab(
        sigma_t_prime: f64,
        thickness: f64,
        eta: f64,
        boundary: Boundary,
    ) -> Result<Self, ModelError> {
        check_above("sigma_t_prime_per_mm", sigma_t_prime, 0.0, false)?;
        check_above("thickness_mm", thickness, 0.0, true)?;
        Ok(Forward::Slab {
            sigma_t_prime,
            thickness,
            terms: BoundaryTerms::new(boundary, eta)?,
        })
    }

    /// (R, T) at (s, α').
    fn totals(&self, s: f64, albedo: f64) -> (f64, f64) {
        match self {
            Forward::Dipole(t) => (total_reflectance_in_s(s, albedo, t), 0.0),
            Forward::Slab {
                sigma_t_prime,
                thickness,
                terms,
            } => {
                let medium = Medium {
                    sigma_a_per_mm: s * s / 3.0 * sigma_t_prime,
                    sigma_s_prime_per_mm: albedo * sigma_t_prime,
                    eta: terms.eta,
                };
                match Slab::closed_form_only(medium, *thickness, *terms) {
                    Ok(slab) => (slab.total_reflectance(), slab.total_transmittance()),
                    Err(_) => (f64::NAN, f64::NAN),
                }
            }
        }
    }

    /// Whether R has a branch point at α' = 1 (semi-infinite media), making s the smooth variable.
    fn branch_in_s(&self) -> bool {
        match self {
            Forward::Dipole(_) => true,
            Forward::Slab { thickness, .. } => thickness.is_infinite(),
        }
    }

    fn reflectance_s(&self, s: f64) -> f64 {
        self.totals(s, 1.0 - s * s / 3.0).0
    }

    fn reflectance_albedo(&self, albedo: f64) -> f64 {
        self.totals((3.0 * (1.0 - albedo)).max(0.0).sqrt(), albedo)
            .0
    }

    /// α' whose total reflectance is `target`.
    fn invert(&self, target: f64, name: &'static str) -> Result<f64, ModelError> {
        check_at_least(name, target, 0.0)?;
        let max = self.reflectance_s(0.0);
        if target > max {
            return Err(InputError::Unattainable {
                name,
                value: target,
                min: 0.0,
                max,
            }
            .into());
        }
        if target == max {
            return Ok(1.0);
        }
        if target == 0.0 {
            return Ok(0.0);
        }
        let mid = self.reflectance_s(S_HALF);
        if target >= mid {
            let s = brent(
                |s| self.reflectance_s(s) - target,
                0.0,
                S_HALF,
                name,
                target,
            )?;
            Ok(1.0 - s * s / 3.0)
        } else {
            brent(
                |a| self.reflectance_albedo(a) - target,
                0.0,
                0.5,
                name,
                target,
            )
        }
    }
}

/// Up to three Newton steps on f(x) = target within [lo, hi], derivative by second-order finite
/// differences with step h (one-sided near the ends).
fn newton_steps(f: impl Fn(f64) -> f64, x0: f64, lo: f64, hi: f64, h: f64, target: f64) -> f64 {
    let mut x = x0;
    for _ in 0..3 {
        let fx = f(x);
        let r = fx - target;
        if r == 0.0 {
            break;
        }
        let d = if x - h >= lo && x + h <= hi {
            (f(x + h) - f(x - h)) / (2.0 * h)
        } else if x + 2.0 * h <= hi {
            (-3.0 * fx + 4.0 * f(x + h) - f(x + 2.0 * h)) / (2.0 * h)
        } else {
            (3.0 * fx - 4.0 * f(x - h) + f(x - 2.0 * h)) / (2.0 * h)
        };
        if !(d.is_finite()) || d == 0.0 {
            break;
        }
        let next = (x - r / d).clamp(lo, hi);
        let step = (next - x).abs();
        x = next;
        if step <= 4.0 * f64::EPSILON * x.abs().max(1e-300) {
            break;
        }
    }
    x
}

/// Brent's method on a bracket with a sign change, to full double precision.
fn brent(
    f: impl Fn(f64) -> f64,
    lo: f64,
    hi: f64,
    what: &'static str,
    target: f64,
) -> Result<f64, ModelError> {
    const EPS: f64 = f64::EPSILON;
    let (mut a, mut b) = (lo, hi);
    let (mut fa, mut fb) = (f(a), f(b));
    if fa == 0.0 {
        return Ok(a);
    }
    if fb == 0.0 {
        return Ok(b);
    }
    if !(fa.is_finite() && fb.is_finite()) || fa.signum() == fb.signum() {
        return Err(NumericalError::NoConvergence {
            what,
            iterations: 0,
            target,
        }
        .into());
    }
    let (mut c, mut fc) = (b, fb);
    let (mut d, mut e) = (b - a, b - a);
    for _ in 0..200 {
        if (fb > 0.0 && fc > 0.0) || (fb < 0.0 && fc < 0.0) {
            c = a;
            fc = fa;
            d = b - a;
            e = d;
        }
        if fc.abs() < fb.abs() {
            a = b;
            b = c;
            c = a;
            fa = fb;
            fb = fc;
            fc = fa;
        }
        let tol1 = 2.0 * EPS * b.abs() + 1e-300;
        let xm = 0.5 * (c - b);
        if xm.abs() <= tol1 || fb == 0.0 {
            return Ok(b);
        }
        if e.abs() >= tol1 && fa.abs() > fb.abs() {
            let s = fb / fa;
            let (mut p, mut q);
            if a == c {
                p = 2.0 * xm * s;
                q = 1.0 - s;
            } else {
                let qq = fa / fc;
                let r = fb / fc;
                p = s * (2.0 * xm * qq * (qq - r) - (b - a) * (r - 1.0));
                q = (qq - 1.0) * (r - 1.0) * (s - 1.0);
            }
            if p > 0.0 {
                q = -q;
            }
            p = p.abs();
            let min1 = 3.0 * xm * q - (tol1 * q).abs();
            let min2 = (e * q).abs();
            if 2.0 * p < min1.min(min2) {
                e = d;
                d = p / q;
            } else {
                d = xm;
                e = d;
            }
        } else {
            d = xm;
            e = d;
        }
        a = b;
        fa = fb;
        if d.abs() > tol1 {
            b += d;
        } else {
            b += tol1.copysign(xm);
        }
        fb = f(b);
    }
    Err(NumericalError::NoConvergence {
        what,
        iterations: 200,
        target,
    }
    .into())
}

/// α' of a semi-infinite medium whose total diffuse reflectance is `total_reflectance`
/// (in [0, R(α'=1)] = [0, 1]).
pub fn dipole_albedo(
    total_reflectance: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<f64, ModelError> {
    Forward::Dipole(BoundaryTerms::new(boundary, eta)?)
        .invert(total_reflectance, "total_reflectance")
}

/// α' of a slab of reduced extinction `sigma_t_prime_per_mm` and `thickness_mm` whose total
/// reflectance is `total_reflectance`.
pub fn slab_albedo(
    total_reflectance: f64,
    sigma_t_prime_per_mm: f64,
    thickness_mm: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<f64, ModelError> {
    Forward::slab(sigma_t_prime_per_mm, thickness_mm, eta, boundary)?
        .invert(total_reflectance, "total_reflectance")
}

/// The slab's total transmittance given its total reflectance, σ't and d; also returns α'.
pub fn slab_transmittance_from_reflectance(
    total_reflectance: f64,
    sigma_t_prime_per_mm: f64,
    thickness_mm: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<SlabInversion, ModelError> {
    let fwd = Forward::slab(sigma_t_prime_per_mm, thickness_mm, eta, boundary)?;
    let albedo = fwd.invert(total_reflectance, "total_reflectance")?;
    let s = (3.0 * (1.0 - albedo)).max(0.0).sqrt();
    let (_, t) = fwd.totals(s, albedo);
    Ok(SlabInversion {
        albedo,
        total_transmittance: t,
    })
}

/// Result of [`slab_transmittance_from_reflectance`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlabInversion {
    /// The reduced albedo α' that reproduces the total reflectance.
    pub albedo: f64,
    /// The slab's total transmittance at that albedo.
    pub total_transmittance: f64,
}

/// Error of an [`InverseTable`] measured on a dense grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableCheck {
    /// Number of check points (none of them a knot).
    pub points: usize,
    /// max |α'_table − α'| over the grid.
    pub max_abs_error: f64,
    /// max |α'_table − α'|/α' over the grid.
    pub max_rel_error: f64,
    /// The total reflectance where `max_rel_error` occurs.
    pub worst_total: f64,
    /// max |α'_interpolated − α'| before the Newton step (the interpolation alone).
    pub max_abs_error_before_newton: f64,
}

/// A tabulated inverse α'(R) for per-pixel use, with its measured error.
#[derive(Debug, Clone)]
pub struct InverseTable {
    forward: Forward,
    totals: Vec<f64>,
    s: Vec<f64>,
    slopes: Vec<f64>,
    check: TableCheck,
}

impl InverseTable {
    /// Table for the semi-infinite dipole with `knots` (>= 8) knots uniform in s.
    pub fn dipole(eta: f64, boundary: Boundary, knots: usize) -> Result<Self, ModelError> {
        Self::build(Forward::Dipole(BoundaryTerms::new(boundary, eta)?), knots)
    }

    /// Table for a slab of fixed σ't and thickness.
    pub fn slab(
        sigma_t_prime_per_mm: f64,
        thickness_mm: f64,
        eta: f64,
        boundary: Boundary,
        knots: usize,
    ) -> Result<Self, ModelError> {
        Self::build(
            Forward::slab(sigma_t_prime_per_mm, thickness_mm, eta, boundary)?,
            knots,
        )
    }

    fn build(forward: Forward, knots: usize) -> Result<Self, ModelError> {
        check_within_usize("knots", knots, 8, 1 << 20)?;
        // Knots in increasing R: s from √3 (R = 0) down to 0 (R max).
        let mut s = Vec::with_capacity(knots);
        let mut totals = Vec::with_capacity(knots);
        for i in 0..knots {
            let si = SQRT3 * (1.0 - i as f64 / (knots - 1) as f64);
            s.push(si);
            totals.push(forward.reflectance_s(si));
        }
        for w in totals.windows(2) {
            if w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater) {
                return Err(NumericalError::NonFinite {
                    what: "tabulated total reflectance (not strictly increasing)",
                    value: w[1],
                }
                .into());
            }
        }
        let slopes = pchip_slopes(&totals, &s);
        let mut table = InverseTable {
            forward,
            totals,
            s,
            slopes,
            check: TableCheck {
                points: 0,
                max_abs_error: 0.0,
                max_rel_error: 0.0,
                worst_total: 0.0,
                max_abs_error_before_newton: 0.0,
            },
        };
        table.check = table.check(16);
        Ok(table)
    }

    /// The range of totals the table covers, [0, R(α' = 1)].
    pub fn range(&self) -> (f64, f64) {
        (self.totals[0], self.totals[self.totals.len() - 1])
    }

    /// Number of knots.
    pub fn knots(&self) -> usize {
        self.totals.len()
    }

    /// The error measured when the table was built (16 check points per knot interval).
    pub fn measured_error(&self) -> TableCheck {
        self.check
    }

    fn interpolate_s(&self, total: f64) -> f64 {
        let x = &self.totals;
        let i = match x.binary_search_by(|v| v.total_cmp(&total)) {
            Ok(i) => return self.s[i],
            Err(i) => i.clamp(1, x.len() - 1) - 1,
        };
        let h = x[i + 1] - x[i];
        let t = (total - x[i]) / h;
        let (y0, y1) = (self.s[i], self.s[i + 1]);
        let (m0, m1) = (self.slopes[i] * h, self.slopes[i + 1] * h);
        let t2 = t * t;
        let t3 = t2 * t;
        (2.0 * t3 - 3.0 * t2 + 1.0) * y0
            + (t3 - 2.0 * t2 + t) * m0
            + (-2.0 * t3 + 3.0 * t2) * y1
            + (t3 - t2) * m1
    }

    /// Newton on the exact forward model from the interpolated s0. The unknown is s for the
    /// semi-infinite dipole at α' >= 1/2 (R has a branch point in α' at 1 but is smooth in s),
    /// α' otherwise (a finite slab's R is analytic in α' and even in s, so s would be the wrong
    /// variable near α' = 1). One step from the interpolant is normally enough; up to three are
    /// taken, stopping once the step is below 4 ulp. Derivatives by second-order differences.
    fn newton(&self, s0: f64, total: f64) -> f64 {
        let s0 = s0.clamp(0.0, SQRT3);
        let a0 = (SQRT3 - s0) * (SQRT3 + s0) / 3.0;
        let in_s = a0 >= 0.5 && self.forward.branch_in_s();
        if in_s {
            let f = |s: f64| self.forward.reflectance_s(s);
            1.0 - {
                let s = newton_steps(f, s0, 0.0, SQRT3, 1e-5, total);
                s * s / 3.0
            }
        } else {
            let f = |a: f64| self.forward.reflectance_albedo(a);
            let h = 1e-5 * a0.clamp(1e-6, 1.0);
            newton_steps(f, a0, 0.0, 1.0, h, total)
        }
    }

    /// α' for `total` (in [`InverseTable::range`]).
    pub fn albedo(&self, total: f64) -> Result<f64, ModelError> {
        let (lo, hi) = self.range();
        check_at_least("total_reflectance", total, 0.0)?;
        if total > hi {
            return Err(InputError::Unattainable {
                name: "total_reflectance",
                value: total,
                min: lo,
                max: hi,
            }
            .into());
        }
        if total == 0.0 {
            return Ok(0.0);
        }
        Ok(self.newton(self.interpolate_s(total), total))
    }

    /// Measures the error on `per_interval` points strictly inside every knot interval (in s),
    /// against the exact α' at those points.
    pub fn check(&self, per_interval: usize) -> TableCheck {
        let per = per_interval.max(1);
        let mut out = TableCheck {
            points: 0,
            max_abs_error: 0.0,
            max_rel_error: 0.0,
            worst_total: 0.0,
            max_abs_error_before_newton: 0.0,
        };
        for w in self.s.windows(2) {
            for j in 1..=per {
                let s = w[0] + (w[1] - w[0]) * j as f64 / (per + 1) as f64;
                let albedo = (SQRT3 - s) * (SQRT3 + s) / 3.0;
                let total = self.forward.reflectance_s(s);
                if total <= 0.0 {
                    continue;
                }
                let s0 = self.interpolate_s(total);
                let a0 = (SQRT3 - s0) * (SQRT3 + s0) / 3.0;
                let a1 = self.newton(s0, total);
                let abs = (a1 - albedo).abs();
                let rel = abs / albedo;
                out.points += 1;
                out.max_abs_error = out.max_abs_error.max(abs);
                out.max_abs_error_before_newton =
                    out.max_abs_error_before_newton.max((a0 - albedo).abs());
                if rel > out.max_rel_error {
                    out.max_rel_error = rel;
                    out.worst_total = total;
                }
            }
        }
        out
    }
}

fn check_within_usize(
    name: &'static str,
    v: usize,
    lo: usize,
    hi: usize,
) -> Result<(), ModelError> {
    if v < lo || v > hi {
        return Err(InputError::OutOfRange {
            name,
            value: v as f64,
            bound_kind: if v < lo { "at least" } else { "at most" },
            bound: if v < lo { lo as f64 } else { hi as f64 },
        }
        .into());
    }
    Ok(())
}

/// Fritsch–Carlson monotone cubic slopes dy/dx (Fritsch & Butland's harmonic mean inside).
fn pchip_slopes(x: &[f64], y: &[f64]) -> Vec<f64> {
    let n = x.len();
    let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
    let del: Vec<f64> = (0..n - 1).map(|i| (y[i + 1] - y[i]) / h[i]).collect();
    let mut m = vec![0.0; n];
    for i in 1..n - 1 {
        if del[i - 1] * del[i] > 0.0 {
            let w1 = 2.0 * h[i] + h[i - 1];
            let w2 = h[i] + 2.0 * h[i - 1];
            m[i] = (w1 + w2) / (w1 / del[i - 1] + w2 / del[i]);
        }
    }
    let end = |h0: f64, h1: f64, d0: f64, d1: f64| -> f64 {
        let mut e = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1);
        if e * d0 <= 0.0 {
            e = 0.0;
        } else if d0 * d1 <= 0.0 && e.abs() > 3.0 * d0.abs() {
            e = 3.0 * d0;
        }
        e
    };
    if n >= 3 {
        m[0] = end(h[0], h[1], del[0], del[1]);
        m[n - 1] = end(h[n - 2], h[n - 3], del[n - 2], del[n - 3]);
    } else {
        m[0] = del[0];
        m[n - 1] = del[0];
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::dipole::dipole_total_reflectance;

    fn albedos() -> Vec<f64> {
        let mut v = vec![
            0.0,
            1.0,
            1.0 - 1e-15,
            1.0 - 1e-9,
            0.999,
            0.5,
            0.5 + 1e-12,
            0.1,
            1e-6,
            1e-12,
        ];
        for i in 1..200 {
            v.push(i as f64 / 200.0);
        }
        v
    }

    #[test]
    fn dipole_round_trip_is_exact() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for eta in [0.7, 1.0, 1.3, 1.4, 2.0] {
                for a in albedos() {
                    let rd = dipole_total_reflectance(a, eta, b).unwrap();
                    let back = dipole_albedo(rd, eta, b).unwrap();
                    let err = if a == 0.0 {
                        back.abs()
                    } else {
                        ((back - a) / a).abs()
                    };
                    assert!(
                        err <= 1e-12,
                        "{b:?} eta {eta} α' {a}: back {back}, rel {err:e}"
                    );
                    // Going the other way too: R → α' → R.
                    let again = dipole_total_reflectance(back, eta, b).unwrap();
                    assert!((again - rd).abs() <= 1e-15 + 1e-13 * rd);
                }
            }
        }
    }

    #[test]
    fn dipole_totals_are_monotone_in_albedo() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let mut prev = -1.0;
            for i in 0..=2000 {
                let a = i as f64 / 2000.0;
                let r = dipole_total_reflectance(a, 1.4, b).unwrap();
                assert!(r > prev);
                prev = r;
            }
        }
    }

    #[test]
    fn slab_round_trip_and_transmittance() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(stp, d) in &[
                (4.0, 0.5),
                (2.0, 0.5),
                (0.5, 0.5),
                (50.0, 0.1),
                (1.0, f64::INFINITY),
            ] {
                let fwd = Forward::slab(stp, d, 1.4, b).unwrap();
                for a in albedos() {
                    let s = (3.0 * (1.0 - a)).sqrt();
                    let (r, t) = fwd.totals(s, a);
                    let inv = slab_transmittance_from_reflectance(r, stp, d, 1.4, b).unwrap();
                    let err = if a == 0.0 {
                        inv.albedo.abs()
                    } else {
                        ((inv.albedo - a) / a).abs()
                    };
                    assert!(
                        err <= 1e-12,
                        "{b:?} σ't {stp} d {d} α' {a}: {} rel {err:e}",
                        inv.albedo
                    );
                    assert!((inv.total_transmittance - t).abs() <= 1e-12 * t.max(1e-300) + 1e-15);
                }
            }
        }
        let e = slab_albedo(0.99, 2.0, 0.5, 1.4, Boundary::Classical).unwrap_err();
        assert!(
            matches!(e, ModelError::Input(InputError::Unattainable { .. })),
            "{e}"
        );
        assert!(slab_albedo(0.3, -2.0, 0.5, 1.4, Boundary::Classical).is_err());
        assert!(dipole_albedo(f64::NAN, 1.4, Boundary::Classical).is_err());
        assert!(dipole_albedo(1.5, 1.4, Boundary::Classical).is_err());
    }

    #[test]
    fn tabulated_inverse_reports_and_meets_its_error() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let t = InverseTable::dipole(1.4, b, 256).unwrap();
            let c = t.measured_error();
            assert!(c.points > 4000);
            assert!(c.max_abs_error < 1e-12, "{b:?}: {c:?}");
            assert!(c.max_rel_error < 1e-11, "{b:?}: {c:?}");
            assert!(c.max_abs_error_before_newton > c.max_abs_error);
            // Four times denser than at build time: still within the same bound.
            let c64 = t.check(64);
            assert!(
                c64.points > 16_000 && c64.max_abs_error < 1e-12,
                "{b:?}: {c64:?}"
            );
            // Independent spot checks against the exact inverse.
            for r in [1e-9, 0.01, 0.2, 0.5, 0.8, 0.99, 0.999_999] {
                let exact = dipole_albedo(r, 1.4, b).unwrap();
                let got = t.albedo(r).unwrap();
                assert!(
                    (got - exact).abs() <= 1e-12,
                    "{b:?} R {r}: {got} vs {exact}"
                );
            }
            let s = InverseTable::slab(3.0, 0.5, 1.4, b, 128).unwrap();
            let c = s.measured_error();
            assert!(c.max_abs_error < 1e-11, "{b:?} slab: {c:?}");
            let (_, hi) = s.range();
            assert!(s.albedo(hi * 1.01).is_err());
        }
        assert!(InverseTable::dipole(1.4, Boundary::Classical, 3).is_err());
    }
}
