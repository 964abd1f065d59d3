//! What an ideal max/min (Nayar) separation calls "direct" and "global" for translation-invariant
//! transport with a radial kernel K, given by its Hankel transform K̂(k) (`docs/models.md`,
//! "The separation response").
//!
//! With the pattern p ∈ {0, 1} of fill 1/2 written as p = (1 + s)/2 (s = ±1), the radiance at a
//! point is (K̂(0) + (K∗s)(x))/2; over a full shift grid the maximum minus the minimum is
//! D = max(K∗s) (for a kernel that is positive and decreasing in r the maximum is at the centre of
//! a lit cell, the minimum, −D, at the centre of a dark one), and G = 2·min = K̂(0) − D. The
//! square wave of period P centred on a lit cell is s1(x) = (4/π)Σ_{m odd} σ_m cos(2πmx/P)/m,
//! σ_m = (−1)^((m−1)/2), and ∫K(x, y)cos(ωx)cos(νy) = K̂(√(ω² + ν²)), so
//! - sinusoid (p = (1 + cos 2πx/P)/2): D = K̂(2π/P);
//! - stripes (s = s1(x)): D = (4/π) Σ_{m odd ≥ 1} σ_m K̂(2πm/P)/m;
//! - checker (s = s1(x)s1(y), squares P/2): D = (16/π²) Σ_{m,n odd ≥ 1} σ_mσ_n K̂(2π√(m²+n²)/P)/(mn).
//!
//! Limits: a delta kernel (K̂ ≡ c) gives D = c (Σσ_m/m = π/4); P → ∞ gives D → K̂(0); P → 0 gives
//! D → K̂(∞) = 0 for a kernel without a local part.
//!
//! The series are alternating with terms that shrink only like 1/m while 2πm/P is small against
//! the kernel's width (a wide period), so they are summed with the Cohen–Rodriguez Villegas–Zagier
//! acceleration (Algorithm 1, 2000) of [`CVZ_TERMS`] terms, nested for the checker (inner sum
//! over m for each n, outer over n). For a totally monotone term sequence its relative error is
//! below 2/5.83^n (≈ 1e-18 for n = 24); the diffusion kernels' sequences are smooth but not
//! provably totally monotone, so the error is also *estimated*, as the difference to the same
//! sum with [`CVZ_CHECK_TERMS`] terms, and reported in [`Split::error_estimate`]. Where the terms
//! fall below 1e-17 of the first within the budget, the plain partial sum is used instead (its
//! error is below the first omitted term by Leibniz's rule).

use super::error::{check_above, ModelError};
use std::f64::consts::PI;

/// Terms of the accelerated alternating sums.
pub const CVZ_TERMS: usize = 24;

/// Terms of the cross-check that gives [`Split::error_estimate`].
pub const CVZ_CHECK_TERMS: usize = 16;

/// The projected pattern of the separation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PatternKind {
    /// Binary checkerboard of period P (squares P/2), fill 1/2.
    Checker,
    /// Binary stripes of period P (bars P/2), fill 1/2.
    Stripes,
    /// A sinusoid of period P, (1 + cos 2πx/P)/2.
    Sinusoid,
}

impl PatternKind {
    /// "checker", "stripes" or "sinusoid".
    pub fn name(self) -> &'static str {
        match self {
            PatternKind::Checker => "checker",
            PatternKind::Stripes => "stripes",
            PatternKind::Sinusoid => "sinusoid",
        }
    }
}

/// An ideal max/min separation with one pattern at one period on the subject.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeparationResponse {
    kind: PatternKind,
    period_mm: f64,
}

/// The split a separation assigns to a kernel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Split {
    /// The part called direct, D.
    pub direct: f64,
    /// The part called global, K̂(0) − D.
    pub global: f64,
    /// |D(n terms) − D(fewer terms)| of the accelerated sums (0 for the sinusoid and for plain
    /// partial sums whose first omitted term is below 1e-17 of the first).
    pub error_estimate: f64,
}

/// Weights c_k of the CVZ Algorithm 1: Σ_{k≥0}(−1)^k a_k ≈ Σ_{k<n} c_k a_k (signs included).
fn cvz_weights(n: usize) -> Vec<f64> {
    let nf = n as f64;
    let mut d = (3.0 + 8f64.sqrt()).powf(nf);
    d = 0.5 * (d + 1.0 / d);
    let mut b = -1.0;
    let mut c = -d;
    let mut w = Vec::with_capacity(n);
    for k in 0..n {
        let kf = k as f64;
        c = b - c;
        w.push(c / d);
        b = (kf + nf) * (kf - nf) * b / ((kf + 0.5) * (kf + 1.0));
    }
    w
}

fn weights(n: usize) -> &'static [f64] {
    use std::sync::OnceLock;
    static W: OnceLock<(Vec<f64>, Vec<f64>)> = OnceLock::new();
    let (a, b) = W.get_or_init(|| (cvz_weights(CVZ_TERMS), cvz_weights(CVZ_CHECK_TERMS)));
    if n == CVZ_TERMS {
        a
    } else {
        b
    }
}

/// Σ_{k≥0} (−1)^k a_k: (accelerated value, error estimate).
fn alternating(a: impl Fn(usize) -> f64) -> (f64, f64) {
    let terms: Vec<f64> = (0..CVZ_TERMS).map(&a).collect();
    let first = terms[0].abs();
    // Rapidly decaying terms: the partial sum is exact to the first omitted term.
    if let Some(stop) = terms.iter().position(|t| t.abs() <= 1e-17 * first) {
        let s = terms[..stop]
            .iter()
            .enumerate()
            .map(|(k, t)| if k % 2 == 0 { *t } else { -*t })
            .sum();
        return (s, terms[stop].abs());
    }
    let full: f64 = weights(CVZ_TERMS)
        .iter()
        .zip(&terms)
        .map(|(w, t)| w * t)
        .sum();
    let check: f64 = weights(CVZ_CHECK_TERMS)
        .iter()
        .zip(&terms)
        .map(|(w, t)| w * t)
        .sum();
    (full, (full - check).abs())
}

impl SeparationResponse {
    /// A pattern of `period_mm` (> 0, finite) on the subject.
    pub fn new(kind: PatternKind, period_mm: f64) -> Result<Self, ModelError> {
        let period_mm = check_above("period_mm", period_mm, 0.0, false)?;
        Ok(Self { kind, period_mm })
    }

    /// The pattern.
    pub fn kind(&self) -> PatternKind {
        self.kind
    }

    /// The period on the subject, mm.
    pub fn period_mm(&self) -> f64 {
        self.period_mm
    }

    /// The pattern's fundamental angular frequency 2π/P (1/mm).
    pub fn fundamental_per_mm(&self) -> f64 {
        2.0 * PI / self.period_mm
    }

    /// The direct part D of a kernel given by its Hankel transform `kernel_hat` (k in 1/mm),
    /// with the error estimate of the series (see the module notes).
    pub fn direct(&self, kernel_hat: impl Fn(f64) -> f64) -> (f64, f64) {
        let w = self.fundamental_per_mm();
        match self.kind {
            PatternKind::Sinusoid => (kernel_hat(w), 0.0),
            PatternKind::Stripes => {
                let (s, e) = alternating(|j| {
                    let m = (2 * j + 1) as f64;
                    kernel_hat(w * m) / m
                });
                (4.0 / PI * s, 4.0 / PI * e)
            }
            PatternKind::Checker => {
                // Inner errors accumulate into the outer sum with weights |c_k|/n ≤ 1.
                let inner_err = std::cell::Cell::new(0.0f64);
                let (s, e) = alternating(|jn| {
                    let n = (2 * jn + 1) as f64;
                    let (si, ei) = alternating(|jm| {
                        let m = (2 * jm + 1) as f64;
                        kernel_hat(w * m.hypot(n)) / m
                    });
                    inner_err.set(inner_err.get() + ei / n);
                    si / n
                });
                let c = 16.0 / (PI * PI);
                (c * s, c * (e + inner_err.get()))
            }
        }
    }

    /// Direct and global parts of a kernel: D and K̂(0) − D.
    pub fn split(&self, kernel_hat: impl Fn(f64) -> f64) -> Split {
        let (direct, error_estimate) = self.direct(&kernel_hat);
        Split {
            direct,
            global: kernel_hat(0.0) - direct,
            error_estimate,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn gaussian_hat(sigma_mm: f64) -> impl Fn(f64) -> f64 {
        move |k| (-0.5 * (k * sigma_mm).powi(2)).exp()
    }

    /// Brute force: the rasterised pattern convolved with the Gaussian kernel K(r) =
    /// e^{−r²/2σ²}/(2πσ²) (separable), max minus min over a shift grid of the cell.
    fn brute_force(kind: PatternKind, period: f64, sigma: f64) -> f64 {
        // The separable Gaussian makes the 2D convolution a product of 1D ones. Midpoint rule
        // with dx = P/8000 on a window of whole periods covering ±8σ: every jump of the square
        // wave (at odd multiples of P/4, shifted by multiples of P/32) falls on a cell edge, so
        // the rule is exact for the steps and O(dx²) for the Gaussian.
        let g1 = |x: f64| (-0.5 * (x / sigma).powi(2)).exp() / (sigma * (2.0 * PI).sqrt());
        let s1 = |u: f64| {
            // u in quarter periods, an odd number of half cells from a jump.
            if (u.rem_euclid(4.0) - 2.0).abs() > 1.0 {
                1.0
            } else {
                -1.0
            }
        };
        let periods = (8.0 * sigma / period).ceil() + 1.0;
        let per_quarter = 2000usize;
        let dx = period / (4 * per_quarter) as f64;
        let n = (2.0 * periods * 4.0) as usize * per_quarter;
        let conv = |shift_quarters: f64| -> f64 {
            (0..n)
                .map(|i| {
                    let x = -periods * period + (i as f64 + 0.5) * dx;
                    g1(x) * s1(shift_quarters - x / (0.25 * period)) * dx
                })
                .sum()
        };
        // Shift grid (even, so both cell centres are on it): the extremes are searched, not
        // assumed at the centres.
        let shifts = 32;
        let vals: Vec<f64> = (0..shifts)
            .map(|i| conv(4.0 * i as f64 / shifts as f64))
            .collect();
        let (mx, mn) = vals
            .iter()
            .fold((f64::MIN, f64::MAX), |(a, b), &v| (a.max(v), b.min(v)));
        let d1 = 0.5 * (mx - mn);
        match kind {
            PatternKind::Stripes => d1,
            PatternKind::Checker => d1 * d1,
            PatternKind::Sinusoid => unreachable!(),
        }
    }

    #[test]
    fn gaussian_kernel_matches_a_rasterised_pattern() {
        for &(period, sigma) in &[(1.0, 0.1), (1.0, 0.3), (2.0, 0.2), (4.0, 0.1), (0.5, 0.2)] {
            for kind in [PatternKind::Stripes, PatternKind::Checker] {
                let r = SeparationResponse::new(kind, period).unwrap();
                let sp = r.split(gaussian_hat(sigma));
                let want = brute_force(kind, period, sigma);
                assert!(
                    (sp.direct - want).abs() < 2e-6,
                    "{kind:?} P {period} σ {sigma}: {} vs {want}",
                    sp.direct
                );
                assert!((sp.direct + sp.global - 1.0).abs() < 1e-15);
                assert!(sp.error_estimate < 1e-6, "{:e}", sp.error_estimate);
            }
        }
        // Sinusoid: closed form.
        let r = SeparationResponse::new(PatternKind::Sinusoid, 2.0).unwrap();
        let w: f64 = PI;
        assert_eq!(
            r.direct(gaussian_hat(0.2)).0,
            (-0.5 * (w * 0.2).powi(2)).exp()
        );
    }

    #[test]
    fn limits_delta_kernel_wide_and_fine_period() {
        for kind in [
            PatternKind::Checker,
            PatternKind::Stripes,
            PatternKind::Sinusoid,
        ] {
            // A delta kernel (K̂ ≡ 0.4) is all direct, at any period.
            for p in [0.01, 1.0, 100.0] {
                let r = SeparationResponse::new(kind, p).unwrap();
                let (d, e) = r.direct(|_| 0.4);
                assert!((d - 0.4).abs() < 1e-12, "{kind:?} P {p}: {d}");
                assert!(e < 1e-12);
            }
            // P ≫ width: D → K̂(0); P ≪ width: D → 0.
            let wide = SeparationResponse::new(kind, 1e4).unwrap();
            let (d, _) = wide.direct(gaussian_hat(0.2));
            assert!((d - 1.0).abs() < 1e-6, "{kind:?}: {d}");
            let fine = SeparationResponse::new(kind, 0.01).unwrap();
            let (d, _) = fine.direct(gaussian_hat(0.2));
            assert!(d.abs() < 1e-12, "{kind:?}: {d}");
        }
    }

    #[test]
    fn diffusion_like_kernel_agrees_with_a_long_plain_sum() {
        // K̂(k) = e^{−z√(k² + μ²)}·e^{zμ}: the dipole-like decay in k, wide relative to P.
        let (z, mu) = (0.05, 0.3);
        let f = |k: f64| (-z * (k.hypot(mu) - mu)).exp();
        for p in [0.5, 2.0, 10.0] {
            let w = 2.0 * PI / p;
            // Plain partial sum of the stripes series out to k·z = 60 (first omitted term e^{−60}).
            let mmax = (60.0 / (z * w)) as usize | 1;
            let mut plain = 0.0;
            let mut m = 1;
            while m <= mmax + 2 {
                let sgn = if (m / 2) % 2 == 0 { 1.0 } else { -1.0 };
                plain += sgn * f(w * m as f64) / m as f64;
                m += 2;
            }
            let r = SeparationResponse::new(PatternKind::Stripes, p).unwrap();
            let (d, e) = r.direct(f);
            assert!(((d - 4.0 / PI * plain) / d).abs() < 1e-4, "P {p}: {d}");
            assert!(e < 1e-6, "P {p}: estimate {e:e}");
        }
    }

    #[test]
    fn bad_period_is_refused() {
        for p in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = SeparationResponse::new(PatternKind::Checker, p).unwrap_err();
            assert!(e.to_string().contains("period_mm"), "{e}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

        /// For a positive, decreasing kernel the direct part lies in [0, K̂(0)] and grows with
        /// the period; the checker sees less direct light than stripes of the same period.
        #[test]
        fn direct_is_bounded_and_monotone_in_period(sigma in 0.01f64..2.0, p in 0.05f64..20.0) {
            let f = gaussian_hat(sigma);
            let s = SeparationResponse::new(PatternKind::Stripes, p).unwrap().direct(&f).0;
            let s2 = SeparationResponse::new(PatternKind::Stripes, 1.5 * p).unwrap().direct(&f).0;
            let c = SeparationResponse::new(PatternKind::Checker, p).unwrap().direct(&f).0;
            prop_assert!((-1e-9..=1.0 + 1e-9).contains(&s), "{}", s);
            prop_assert!((-1e-9..=1.0 + 1e-9).contains(&c), "{}", c);
            prop_assert!(s2 >= s - 1e-9);
            prop_assert!(c <= s + 1e-9);
        }
    }
}
