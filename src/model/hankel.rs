//! Inverse Hankel (radial 2D Fourier) and cosine (line) transforms of smooth, decaying functions.
//!
//! Conventions: F(k) = 2π∫f(r)J0(kr) r dr, so that
//!   f(r) = (1/2π) ∫₀^∞ F(k) J0(kr) k dk,           (profile from its Hankel transform)
//!   L(x) = (1/π)  ∫₀^∞ F(k) cos(kx) dk,            (line profile: the 1D Fourier transform on
//!                                                     the k-axis of the same F).
//!
//! Method (profiles). For r at least 3 decay lengths (the caller states a length ℓ such that
//! F(k) ≲ e^{−ℓk}), Ogata's (2005) double-exponential quadrature on the zeros of J0: with
//! ψ(t) = t·tanh(π/2·sinh t),
//!   ∫₀^∞ g(x)J0(x)dx ≈ π Σ_k [Y0(j_k)/J1(j_k)] g(x_k) J0(x_k) ψ'(h j_k/π),  x_k = (π/h)ψ(h j_k/π),
//! applied to g(x) = F(x/r)·x/(2πr²). Nodes, weights and J0(x_k) do not depend on r and are built
//! once; J0(x_k) near the zeros comes from a Taylor series in the exactly computed offset
//! x_k − j_k. Closer to the origin the oscillation is mild and an exp-sinh rule in k
//! (k = e^{(π/2)sinh t}/ℓ, step 1/64) integrates F(k)J0(kr)k directly.
//!
//! Method (lines). Ooura & Mori's (1991) double-exponential formula for Fourier integrals,
//! k = (π/(x·h))·φ(t), φ(t) = t/(1 − e^{−6 sinh t}), t = (j − 1/2)h, h = 1/40: the nodes approach
//! the zeros of cos(kx) double-exponentially (Ogata's rule with ν = −1/2 is not used: its
//! integrand has a √x branch point at 0 and converges only algebraically). Below half a decay
//! length the exp-sinh rule is used.
//!
//! Measured error (tests, transforming a dipole whose R(r) is known in closed form, r from
//! 0.05 to 50 mm): relative error below 1e-7 wherever R(r) exceeds 1e-10·R(0), and an absolute
//! error floor of about 1e-16·R(0) (double-precision cancellation of the oscillatory sum) where
//! the profile has decayed further. See `docs/models.md`.

use super::special::{bessel_j0, bessel_j0_j1_y0, bessel_j0_zero};
use std::f64::consts::{FRAC_PI_2, PI};
use std::sync::OnceLock;

/// Ogata step of [`HankelQuadrature::standard`].
pub const STANDARD_STEP: f64 = 0.0025;

/// Below this many decay lengths the direct exp-sinh rule is used instead of Ogata's: the direct
/// rule (step 1/64) is accurate to 1e-14 of the peak up to 3ℓ, while Ogata's loses accuracy near
/// the origin when F varies on a scale below its first node (small r/ℓ, or small σtr·r).
const DIRECT_BELOW: f64 = 3.0;

/// Below this many decay lengths the line transform uses the direct rule.
const DIRECT_BELOW_COSINE: f64 = 0.5;

/// Step of the direct exp-sinh rule.
const DIRECT_STEP: f64 = 1.0 / 64.0;

/// Step of the Ooura–Mori cosine rule.
const COSINE_STEP: f64 = 0.025;

/// Half-width of the Ooura–Mori t range.
const COSINE_T: f64 = 4.0;

/// F is taken as negligible beyond k·ℓ = this (e^{−50} ≈ 2e-22 of its peak).
const DECAY_CUTOFF: f64 = 50.0;

/// Precomputed nodes for the inverse transforms.
#[derive(Debug, Clone)]
pub struct HankelQuadrature {
    step: f64,
    /// (x_k, c_k) with f(r) ≈ Σ c_k F(x_k/r)/r².
    j0_nodes: Vec<(f64, f64)>,
    /// (u_k, c_k) with L(x) ≈ Σ c_k F(u_k/x)/x (Ooura–Mori nodes).
    cos_nodes: Vec<(f64, f64)>,
    /// (k·ℓ multiplier, weight) of the exp-sinh rule on [0, ∞).
    direct_nodes: Vec<(f64, f64)>,
    /// First direct node with k·ℓ >= 1e-8.
    direct_start_2d: usize,
}

/// ψ(t) − t, ψ'(t) for ψ(t) = t·tanh(π/2·sinh t), both without overflow or cancellation.
fn psi_offset_and_derivative(t: f64) -> (f64, f64) {
    let u = FRAC_PI_2 * t.sinh();
    let e = (-2.0 * u).exp();
    let tanh = (1.0 - e) / (1.0 + e);
    let offset = -2.0 * t * e / (1.0 + e);
    let sech2 = 4.0 * e / ((1.0 + e) * (1.0 + e));
    let dpsi = tanh + t * FRAC_PI_2 * t.cosh() * sech2;
    (offset, dpsi)
}

impl HankelQuadrature {
    /// Builds the node sets for Ogata step `step` (clamped to [1e-4, 0.05]); smaller is more
    /// accurate and costs about 3.4/step evaluations of F per sample at large r.
    pub fn new(step: f64) -> Self {
        let h = if step.is_finite() {
            step.clamp(1e-4, 0.05)
        } else {
            STANDARD_STEP
        };
        let n = (3.4 / h).ceil() as usize;
        let mut j0_nodes = Vec::with_capacity(n);
        for k in 1..=n {
            let j = bessel_j0_zero(k);
            let (_, j1, y0) = bessel_j0_j1_y0(j);
            let xi = j / PI;
            let t = h * xi;
            let (off, dpsi) = psi_offset_and_derivative(t);
            let delta = PI / h * off;
            let x = j + delta;
            let j0x = if delta.abs() < 1e-4 {
                // J0 around its zero: J1(j)[−δ + δ²/(2j) + δ³(1 − 2/j²)/6].
                j1 * (-delta
                    + delta * delta / (2.0 * j)
                    + delta.powi(3) * (1.0 - 2.0 / (j * j)) / 6.0)
            } else {
                bessel_j0(x)
            };
            let c = (y0 / j1) * j0x * dpsi * x * 0.5;
            if c != 0.0 && c.is_finite() {
                j0_nodes.push((x, c));
            }
        }
        // Ooura–Mori (1991) for cosine integrals: k = (π/(x·hc))·φ(t), φ(t) = t/(1 − e^{−6 sinh t}),
        // t_j = (j − 1/2)hc, so that for large t the nodes approach the zeros of cos.
        let hc = COSINE_STEP;
        let mut cos_nodes = Vec::new();
        let jmin = (-COSINE_T / hc).floor() as i64;
        let jmax = (COSINE_T / hc).ceil() as i64;
        for j in jmin..=jmax {
            let t = (j as f64 - 0.5) * hc;
            let sh = t.sinh();
            let e = (-6.0 * sh).exp();
            let den = -(-6.0 * sh).exp_m1();
            let phi = t / den;
            let dphi = (den - t * 6.0 * t.cosh() * e) / (den * den);
            let u = PI / hc * phi;
            let cos_u = if t > 1.0 {
                // cos(π(j − 1/2) + δ) = (−1)^j sin δ with δ = (π/hc)(φ − t) = (π/hc)·t·e/den.
                let delta = PI / hc * t * e / den;
                let sign = if j.rem_euclid(2) == 0 { 1.0 } else { -1.0 };
                sign * delta.sin()
            } else {
                u.cos()
            };
            let c = cos_u * dphi;
            if c != 0.0 && c.is_finite() && u.is_finite() {
                cos_nodes.push((u, c));
            }
        }
        let hd = DIRECT_STEP;
        let mut direct_nodes = Vec::new();
        let mut t: f64 = -4.5;
        while t <= 4.5 + 1e-12 {
            let k = (FRAC_PI_2 * t.sinh()).exp();
            let w = hd * k * FRAC_PI_2 * t.cosh();
            if k <= DECAY_CUTOFF {
                direct_nodes.push((k, w));
            }
            t += hd;
        }
        let direct_start_2d = direct_nodes
            .iter()
            .position(|&(m, _)| m >= 1e-8)
            .unwrap_or(0);
        HankelQuadrature {
            step: h,
            j0_nodes,
            cos_nodes,
            direct_nodes,
            direct_start_2d,
        }
    }

    /// The shared instance with [`STANDARD_STEP`].
    pub fn standard() -> &'static HankelQuadrature {
        static Q: OnceLock<HankelQuadrature> = OnceLock::new();
        Q.get_or_init(|| HankelQuadrature::new(STANDARD_STEP))
    }

    /// The Ogata step in use.
    pub fn step(&self) -> f64 {
        self.step
    }

    /// f(r) = (1/2π)∫F(k)J0(kr)k dk for `r_mm` >= 0, given `decay_length_mm` ℓ > 0 with
    /// F(k) ≲ F(0)e^{−ℓk}.
    pub fn inverse_2d(&self, f: impl Fn(f64) -> f64, decay_length_mm: f64, r_mm: f64) -> f64 {
        let l = decay_length_mm;
        let r = r_mm.abs();
        if r < DIRECT_BELOW * l {
            // The integrand vanishes like k² at the origin: nodes below k·ℓ = 1e-8 add < 1e-16.
            let mut sum = 0.0;
            for &(m, w) in &self.direct_nodes[self.direct_start_2d..] {
                let k = m / l;
                sum += w * f(k) * k * bessel_j0(k * r);
            }
            return sum / (2.0 * PI * l);
        }
        let kmax_r = DECAY_CUTOFF / l * r;
        let mut sum = 0.0;
        for &(x, c) in &self.j0_nodes {
            if x > kmax_r {
                break;
            }
            sum += c * f(x / r);
        }
        sum / (r * r)
    }

    /// L(x) = (1/π)∫F(k)cos(kx)dk for `x_mm`, with the same decay-length contract.
    pub fn inverse_cosine(&self, f: impl Fn(f64) -> f64, decay_length_mm: f64, x_mm: f64) -> f64 {
        let l = decay_length_mm;
        let x = x_mm.abs();
        if x < DIRECT_BELOW_COSINE * l {
            let mut sum = 0.0;
            for &(m, w) in &self.direct_nodes {
                let k = m / l;
                sum += w * f(k) * (k * x).cos();
            }
            return sum / (PI * l);
        }
        let kmax_x = DECAY_CUTOFF / l * x;
        let mut sum = 0.0;
        for &(u, c) in &self.cos_nodes {
            if u > kmax_x {
                break;
            }
            sum += c * f(u / x);
        }
        sum / x
    }

    /// Number of Ogata nodes (the worst-case cost of one sample, in evaluations of F).
    pub fn max_evaluations(&self) -> usize {
        self.j0_nodes
            .len()
            .max(self.cos_nodes.len())
            .max(self.direct_nodes.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Boundary, Dipole, Medium};

    fn worst_profile_error(d: &Dipole, q: &HankelQuadrature) -> (f64, f64, f64) {
        let r0 = d.reflectance_r(0.0);
        let mut worst_rel: f64 = 0.0;
        let mut worst_abs: f64 = 0.0;
        let mut at = 0.0;
        let n = 120;
        for i in 0..=n {
            let r = 0.05 * 1000f64.powf(i as f64 / n as f64);
            let exact = d.reflectance_r(r);
            let got = q.inverse_2d(|k| d.hankel(k), d.z_r_mm(), r);
            let abs = (got - exact).abs() / r0;
            if exact <= 1e-9 * r0 {
                worst_abs = worst_abs.max(abs);
            } else {
                let rel = (got - exact).abs() / exact;
                if rel > worst_rel {
                    worst_rel = rel;
                    at = r;
                }
            }
        }
        (worst_rel, at, worst_abs)
    }

    #[test]
    fn dipole_profile_is_recovered_from_its_hankel_transform() {
        let q = HankelQuadrature::standard();
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, eta) in &[
                (0.032, 0.74, 1.3),
                (0.0021, 2.19, 1.5),
                (0.01, 10.0, 1.4),
                (1e-6, 1.0, 1.4),
                (0.5, 5.0, 1.4),
                (0.001, 0.5, 1.0),
            ] {
                let d = Dipole::new(Medium::new(sa, ss, eta).unwrap(), b).unwrap();
                let (rel, at, abs) = worst_profile_error(&d, q);
                assert!(
                    rel < 1e-6,
                    "{b:?} σa {sa} σ's {ss}: rel {rel:e} at r = {at}"
                );
                assert!(
                    abs < 1e-14,
                    "{b:?} σa {sa} σ's {ss}: abs/R(0) {abs:e} in the floor"
                );
            }
        }
    }

    #[test]
    fn dipole_line_profile_is_recovered_from_its_hankel_transform() {
        let q = HankelQuadrature::standard();
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, eta) in &[(0.032, 0.74, 1.3), (0.01, 10.0, 1.4), (1e-5, 1.0, 1.4)] {
                let d = Dipole::new(Medium::new(sa, ss, eta).unwrap(), b).unwrap();
                let l0 = d.line_profile(0.0);
                for i in 0..=60 {
                    let x = 0.05 * 1000f64.powf(i as f64 / 60.0);
                    let exact = d.line_profile(x);
                    let got = q.inverse_cosine(|k| d.hankel(k), d.z_r_mm(), x);
                    assert!((got - exact).abs() < 1e-12 * l0, "{b:?} {sa} {ss} x {x}");
                    if exact > 1e-9 * l0 {
                        let rel = ((got - exact) / exact).abs();
                        assert!(rel < 1e-6, "{b:?} σa {sa} σ's {ss} x {x}: rel {rel:e}");
                    }
                }
            }
        }
    }

    #[test]
    fn known_pairs() {
        // F(k) = e^{−ak} ↔ f(r) = a/(2π(r²+a²)^{3/2}), L(x) = a/(π(x²+a²)).
        let q = HankelQuadrature::standard();
        let a = 0.3;
        for r in [0.0, 0.1, 0.44, 0.46, 1.0, 10.0, 100.0] {
            let f = q.inverse_2d(|k| (-a * k).exp(), a, r);
            let want = a / (2.0 * PI * (r * r + a * a).powf(1.5));
            assert!(((f - want) / want).abs() < 1e-9, "r {r}: {f} vs {want}");
            let l = q.inverse_cosine(|k| (-a * k).exp(), a, r);
            let want = a / (PI * (r * r + a * a));
            assert!(((l - want) / want).abs() < 1e-9, "x {r}: {l} vs {want}");
        }
    }
}
