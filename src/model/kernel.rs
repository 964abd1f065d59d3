//! Point-source kernels shared by the dipole and the multipole.
//!
//! A unit isotropic source at signed depth `z` below the observation plane (z > 0: inside the
//! medium, z < 0: an image above it), observed at radial distance r on the plane, ρ = √(r² + z²):
//! - flux (outward, −D∂φ/∂n per 4πD-normalised source): z(1 + σρ)e^{−σρ}/ρ³;
//! - fluence (per unit D): e^{−σρ}/ρ.
//!
//! Integrated along a line (y) at distance x: flux → 2z·(σa)K1(σa)/a², fluence → 2K0(σa),
//! a = √(x² + z²). Every exponent is negative.

use super::special::{bessel_k0, u_k1};

/// z(1 + σρ)e^{−σρ}/ρ³; 0 when z = 0 (a source on the plane contributes a delta at r = 0 only).
#[inline]
pub(crate) fn flux(z: f64, r: f64, sigma: f64) -> f64 {
    if z == 0.0 {
        return 0.0;
    }
    let rho2 = r * r + z * z;
    let rho = rho2.sqrt();
    let sr = sigma * rho;
    z * (1.0 + sr) * (-sr).exp() / (rho2 * rho)
}

/// e^{−σρ}/ρ (unbounded as ρ → 0).
#[cfg(test)]
#[inline]
pub(crate) fn fluence(z: f64, r: f64, sigma: f64) -> f64 {
    let rho = (r * r + z * z).sqrt();
    (-sigma * rho).exp() / rho
}

/// g(z1) − g(z2) for 0 <= |z1| <= |z2| without cancellation, g = fluence.
#[inline]
pub(crate) fn fluence_difference(z1: f64, z2: f64, r: f64, sigma: f64) -> f64 {
    let rho1 = (r * r + z1 * z1).sqrt();
    let rho2 = (r * r + z2 * z2).sqrt();
    if rho1 == 0.0 {
        return f64::INFINITY;
    }
    // ρ2 − ρ1 = (z2² − z1²)/(ρ1 + ρ2), exact in form; then
    // 1 − (ρ1/ρ2)e^{−σΔ} = −expm1(−σΔ − ln(ρ2/ρ1)).
    let delta = (z2 - z1) * (z2 + z1) / (rho1 + rho2);
    let log_ratio = (delta / rho1).ln_1p();
    (-sigma * rho1).exp() / rho1 * (-(-sigma * delta - log_ratio).exp_m1())
}

/// Line-integrated flux: 2z·q(σa)/a², q(u) = uK1(u); 0 when z = 0.
#[inline]
pub(crate) fn line_flux(z: f64, x: f64, sigma: f64) -> f64 {
    if z == 0.0 {
        return 0.0;
    }
    let a2 = x * x + z * z;
    2.0 * z * u_k1(sigma * a2.sqrt()) / a2
}

/// Line-integrated fluence difference 2[K0(σa1) − K0(σa2)] (→ 2 ln(a2/a1) as σ → 0).
#[inline]
pub(crate) fn line_fluence_difference(z1: f64, z2: f64, x: f64, sigma: f64) -> f64 {
    let a1 = (x * x + z1 * z1).sqrt();
    let a2 = (x * x + z2 * z2).sqrt();
    if a1 == 0.0 {
        return f64::INFINITY;
    }
    let delta = (z2 - z1) * (z2 + z1) / (a1 + a2);
    if sigma * a2 < 1e-8 {
        // K0(u) = −ln(u/2) − γ + O(u² ln u): the difference is ln(a2/a1) to O(u²).
        return 2.0 * (delta / a1).ln_1p();
    }
    let (u1, du) = (sigma * a1, sigma * delta);
    if du.abs() < 1e-2 * u1.min(1.0) {
        // Far from the line a2 − a1 ≈ (z2² − z1²)/2x is tiny and K0(u1) − K0(u2) cancels (at
        // x = 28 mm in skin-like media 9 of 16 digits), so it is taken as ∫K1 over [u1, u2] by
        // 3-point Gauss–Legendre: K1 is completely monotone and the step is below 1 % of
        // min(1, u1), so the rule's error (∝ du⁶·K1⁽⁶⁾/K1) is below 1e-15 relative at the
        // switch, where the plain difference has lost only two digits (≈ 1e-14): no jump.
        let k1 = crate::model::special::bessel_k1;
        let h = 0.5 * du;
        let c = u1 + h;
        let d = h * (0.6f64).sqrt();
        return 2.0 * h * (5.0 * k1(c - d) + 8.0 * k1(c) + 5.0 * k1(c + d)) / 9.0;
    }
    2.0 * (bessel_k0(u1) - bessel_k0(sigma * a2))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression (proptest `dipole_values_are_finite_positive_and_decreasing`): far from the
    /// line the K0 difference cancelled and the line profile was not monotone at 1e-12.
    #[test]
    fn line_fluence_difference_is_smooth_far_from_the_line() {
        let (z1, z2, s) = (2.4e-4, 1.1e-3, 4.45);
        let x = 28.08552967744481;
        let a = line_fluence_difference(z1, z2, x, s);
        let b = line_fluence_difference(z1, z2, x + 9.273888131832062e-9, s);
        assert!(b <= a * (1.0 + 1e-12), "{a:e} -> {b:e}");
        // Just below the switch (du = 1e-2) the plain difference has lost only two or three
        // digits: the two forms agree there, so the switch is seamless.
        for &(z1, z2, x, s) in &[
            (0.1f64, 0.6f64, 35.0f64, 0.7f64),
            (0.05, 0.3, 20.0, 2.0),
            (0.2, 0.9, 40.0, 0.5),
            // u1 ≈ 1 (red light about 7–10 mm out), where Simpson's rule was 1.4e-10 off.
            (0.1, 1.42, 10.0, 0.1),
            (0.1, 0.5, 5.0, 0.3),
        ] {
            let (a1, a2) = (x.hypot(z1), x.hypot(z2));
            let du = s * (a2 - a1);
            assert!(
                (1e-3..1e-2).contains(&du),
                "case not near the switch: du {du}"
            );
            let direct = 2.0 * (bessel_k0(s * a1) - bessel_k0(s * a2));
            let got = line_fluence_difference(z1, z2, x, s);
            assert!(
                ((got - direct) / direct).abs() < 1e-10,
                "{got:e} vs {direct:e}"
            );
        }
    }

    #[test]
    fn fluence_difference_matches_naive_where_naive_is_fine() {
        for &(z1, z2, r, s) in &[
            (0.5, 2.0, 0.3, 0.7),
            (0.1, 0.2, 5.0, 0.0),
            (1.0, 3.0, 0.0, 2.0),
        ] {
            let naive = fluence(z1, r, s) - fluence(z2, r, s);
            let stable = fluence_difference(z1, z2, r, s);
            assert!(((naive - stable) / naive).abs() < 1e-12, "{naive} {stable}");
        }
        // Far away the naive difference loses digits; the stable one keeps the leading term.
        let (z1, z2, r) = (1.0, 2.0, 1e6);
        let want = (z2 * z2 - z1 * z1) / (2.0 * r * r * r);
        assert!(((fluence_difference(z1, z2, r, 0.0) - want) / want).abs() < 1e-6);
    }

    #[test]
    fn line_kernels_integrate_the_point_kernels() {
        // ∫ flux(z, √(x²+y²)) dy over y, by the substitution y = sinh t (trapezoid, fast decay).
        let (z, x, s) = (0.7, 0.4, 1.3);
        let mut sum_f = 0.0;
        let mut sum_g = 0.0;
        let h = 1e-3;
        let mut t: f64 = -25.0;
        while t <= 25.0 {
            let y = t.sinh();
            let w = t.cosh() * h;
            let r = (x * x + y * y).sqrt();
            sum_f += w * flux(z, r, s);
            sum_g += w * fluence_difference(z, 2.0 * z, r, s);
            t += h;
        }
        assert!(((sum_f - line_flux(z, x, s)) / sum_f).abs() < 1e-10);
        let g = line_fluence_difference(z, 2.0 * z, x, s);
        assert!(((sum_g - g) / g).abs() < 1e-10, "{sum_g} {g}");
        // σ → 0 limit of the fluence difference.
        let lim = line_fluence_difference(z, 2.0 * z, x, 0.0);
        let near = line_fluence_difference(z, 2.0 * z, x, 1e-6);
        assert!(((lim - near) / lim).abs() < 1e-6);
    }
}
