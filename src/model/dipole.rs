//! The semi-infinite dipole (Jensen, Marschner, Levoy & Hanrahan 2001), with a classical or a
//! partial-current boundary (Kienle & Patterson 1997).
//!
//! Real source at depth z_r = l = 1/σ't, negative image at −z_v, z_v = z_r + 2z_b, z_b = 2AD.
//! With φ the fluence and J the outward flux on the surface:
//!   J(r) = α'/(4π) [z_r(1+σtr d_r)e^{−σtr d_r}/d_r³ + z_v(1+σtr d_v)e^{−σtr d_v}/d_v³]
//!   φ(r) = α'/(4πD) [e^{−σtr d_r}/d_r − e^{−σtr d_v}/d_v],  d = √(r² + z²)
//!   R(r) = c_flux·J + c_phi·φ   (classical: R = J).
//! Hankel space, s = √(σtr² + k²):
//!   Ĵ(k) = (α'/2) e^{−z_r s}(1 + e^{−2z_b s}),  φ̂(k) = (α'/(2D)) e^{−z_r s}(1 − e^{−2z_b s})/s.
//! Totals depend on α' alone; with s' = √(3(1 − α')):
//!   R = α' e^{−s'} [c_flux (1 + e^{−4As'/3})/2 + c_phi·2A·(1 − e^{−4As'/3})/(4As'/3)].

use super::error::ModelError;
use super::fresnel::BoundaryTerms;
use super::kernel;
use super::special::{one_minus_exp, one_minus_exp_over};
use super::{Boundary, Medium};
use std::f64::consts::PI;

/// A validated semi-infinite medium with its dipole quantities precomputed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dipole {
    medium: Medium,
    terms: BoundaryTerms,
    albedo: f64,
    sigma_tr: f64,
    diffusion: f64,
    z_r: f64,
    z_v: f64,
    z_b: f64,
}

impl Dipole {
    /// Validates `medium` and precomputes σtr, D, z_r, z_v and the boundary terms.
    pub fn new(medium: Medium, boundary: Boundary) -> Result<Self, ModelError> {
        medium.validate()?;
        let terms = BoundaryTerms::new(boundary, medium.eta)?;
        Ok(Self::with_terms(medium, terms))
    }

    /// Like [`Dipole::new`] with boundary terms computed once by the caller (their `eta` wins).
    pub(crate) fn with_terms(medium: Medium, terms: BoundaryTerms) -> Self {
        let diffusion = medium.diffusion_mm();
        let z_r = medium.mean_free_path_mm();
        let z_b = 2.0 * terms.a * diffusion;
        Dipole {
            medium,
            terms,
            albedo: medium.albedo(),
            sigma_tr: medium.sigma_tr_per_mm(),
            diffusion,
            z_r,
            z_v: z_r + 2.0 * z_b,
            z_b,
        }
    }

    /// The medium.
    pub fn medium(&self) -> &Medium {
        &self.medium
    }

    /// The boundary terms in use.
    pub fn boundary_terms(&self) -> &BoundaryTerms {
        &self.terms
    }

    /// Reduced albedo α'.
    pub fn albedo(&self) -> f64 {
        self.albedo
    }

    /// σtr (1/mm).
    pub fn sigma_tr_per_mm(&self) -> f64 {
        self.sigma_tr
    }

    /// Depth of the real source z_r (mm).
    pub fn z_r_mm(&self) -> f64 {
        self.z_r
    }

    /// Height of the image above the surface z_v (mm).
    pub fn z_v_mm(&self) -> f64 {
        self.z_v
    }

    /// Extrapolation distance z_b = 2AD (mm).
    pub fn z_b_mm(&self) -> f64 {
        self.z_b
    }

    /// Diffuse reflectance profile R(r) (1/mm²) at distance `r_mm` >= 0 from the entry point.
    /// Positive and non-increasing in r.
    pub fn reflectance_r(&self, r_mm: f64) -> f64 {
        let r = r_mm.abs();
        let s = self.sigma_tr;
        let mut out = 0.0;
        if self.terms.c_flux != 0.0 {
            let j = kernel::flux(self.z_r, r, s) + kernel::flux(self.z_v, r, s);
            out += self.terms.c_flux * self.albedo / (4.0 * PI) * j;
        }
        if self.terms.c_phi != 0.0 {
            let phi = kernel::fluence_difference(self.z_r, self.z_v, r, s);
            out += self.terms.c_phi * self.albedo / (4.0 * PI * self.diffusion) * phi;
        }
        out
    }

    /// Total diffuse reflectance ∫R(r)2πr dr (closed form, = [`Dipole::hankel`] at k = 0).
    pub fn total_reflectance(&self) -> f64 {
        // s' = σtr·l, not √(3(1 − α')): 1 − α' loses digits when σa ≪ σ's.
        total_reflectance_in_s(self.sigma_tr * self.z_r, self.albedo, &self.terms)
    }

    /// Line profile ∫R(√(x² + y²)) dy (1/mm) for a projected line at distance `x_mm`:
    /// each flux term becomes 2σtr·z·K1(σtr a)/a, each fluence pair 2[K0(σtr a_r) − K0(σtr a_v)],
    /// a = √(x² + z²).
    pub fn line_profile(&self, x_mm: f64) -> f64 {
        let x = x_mm.abs();
        let s = self.sigma_tr;
        let mut out = 0.0;
        if self.terms.c_flux != 0.0 {
            let j = kernel::line_flux(self.z_r, x, s) + kernel::line_flux(self.z_v, x, s);
            out += self.terms.c_flux * self.albedo / (4.0 * PI) * j;
        }
        if self.terms.c_phi != 0.0 {
            let phi = kernel::line_fluence_difference(self.z_r, self.z_v, x, s);
            out += self.terms.c_phi * self.albedo / (4.0 * PI * self.diffusion) * phi;
        }
        out
    }

    /// Hankel transform R̂(k) = 2π∫R(r)J0(kr)r dr at `k_per_mm` >= 0; R̂(0) is the total.
    pub fn hankel(&self, k_per_mm: f64) -> f64 {
        // Not `hypot` (slow; no overflow risk at these magnitudes), as in the slab.
        let s = (self.sigma_tr * self.sigma_tr + k_per_mm * k_per_mm).sqrt();
        let e_r = (-self.z_r * s).exp();
        let two_zb_s = 2.0 * self.z_b * s;
        let mut out = 0.0;
        if self.terms.c_flux != 0.0 {
            out += self.terms.c_flux * 0.5 * self.albedo * e_r * (1.0 + (-two_zb_s).exp());
        }
        if self.terms.c_phi != 0.0 {
            // (1 − e^{−2z_b s})/s = 2z_b·φ1(2z_b s): finite at s = 0.
            let phi = 0.5 * self.albedo / self.diffusion
                * e_r
                * 2.0
                * self.z_b
                * one_minus_exp_over(two_zb_s);
            out += self.terms.c_phi * phi;
        }
        out
    }

    /// The leading exponential decay length of [`Dipole::hankel`] in k (mm): z_r.
    pub(crate) fn hankel_decay_length_mm(&self) -> f64 {
        self.z_r
    }
}

/// Total diffuse reflectance of the dipole as a function of α' alone (see the module docs).
pub fn total_reflectance_from_terms(albedo: f64, terms: &BoundaryTerms) -> f64 {
    let sp = (3.0 * (1.0 - albedo)).max(0.0).sqrt();
    total_reflectance_in_s(sp, albedo, terms)
}

/// The same total, written in s' = √(3(1 − α')) with α' supplied consistently by the caller
/// (the inverse keeps whichever of the two is better conditioned as its unknown).
pub(crate) fn total_reflectance_in_s(sp: f64, albedo: f64, terms: &BoundaryTerms) -> f64 {
    let x = 4.0 * terms.a * sp / 3.0;
    let flux = 0.5 * (2.0 - one_minus_exp(x));
    let fluence = 2.0 * terms.a * one_minus_exp_over(x);
    albedo * (-sp).exp() * (terms.c_flux * flux + terms.c_phi * fluence)
}

/// Total diffuse reflectance of a semi-infinite medium with reduced albedo `albedo` ∈ [0, 1].
pub fn dipole_total_reflectance(
    albedo: f64,
    eta: f64,
    boundary: Boundary,
) -> Result<f64, ModelError> {
    super::error::check_within("albedo", albedo, 0.0, 1.0)?;
    let terms = BoundaryTerms::new(boundary, eta)?;
    Ok(total_reflectance_from_terms(albedo, &terms))
}

#[cfg(test)]
// Reference values are quoted to the digits of their 30-digit source.
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    fn skin1_red(boundary: Boundary) -> Dipole {
        Dipole::new(Medium::new(0.032, 0.74, 1.3).unwrap(), boundary).unwrap()
    }

    /// The table of the notes: (σ's RGB, σa RGB, Rd RGB, eta).
    type Row = ([f64; 3], [f64; 3], [&'static str; 3], f64);
    const PUBLISHED: &[Row] = &[
        (
            [0.74, 0.88, 1.01],
            [0.032, 0.17, 0.48],
            ["0.44", "0.23", "0.13"],
            1.3,
        ),
        (
            [1.09, 1.59, 1.79],
            [0.013, 0.070, 0.145],
            ["0.62", "0.43", "0.34"],
            1.3,
        ),
        (
            [2.19, 2.62, 3.00],
            [0.0021, 0.0041, 0.0071],
            ["0.83", "0.79", "0.75"],
            1.5,
        ),
        (
            [0.18, 0.07, 0.03],
            [0.061, 0.97, 1.45],
            ["0.16", "0.01", "0.00"],
            1.3,
        ),
        (
            [2.55, 3.21, 3.77],
            [0.0011, 0.0024, 0.014],
            ["0.91", "0.88", "0.76"],
            1.3,
        ),
    ];

    #[test]
    fn published_rd_table_is_reproduced_to_the_printed_digits() {
        for (ss, sa, rd, eta) in PUBLISHED {
            for c in 0..3 {
                let d = Dipole::new(
                    Medium::new(sa[c], ss[c], *eta).unwrap(),
                    Boundary::Classical,
                )
                .unwrap();
                let got = format!("{:.2}", d.total_reflectance());
                assert_eq!(got, rd[c], "σ's {} σa {} eta {eta}", ss[c], sa[c]);
            }
        }
    }

    #[test]
    fn closed_form_total_matches_jensen_formula() {
        let d = skin1_red(Boundary::Classical);
        let a = d.albedo();
        let big_a = d.boundary_terms().a;
        let sp = (3.0 * (1.0 - a)).sqrt();
        let jensen = 0.5 * a * (1.0 + (-4.0 / 3.0 * big_a * sp).exp()) * (-sp).exp();
        assert!(((d.total_reflectance() - jensen) / jensen).abs() < 1e-15);
        assert!(((d.hankel(0.0) - jensen) / jensen).abs() < 1e-15);
    }

    #[test]
    fn totals_are_one_without_absorption() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for eta in [0.7, 1.0, 1.4, 2.0] {
                let d = Dipole::new(Medium::new(0.0, 1.0, eta).unwrap(), b).unwrap();
                assert!(
                    (d.total_reflectance() - 1.0).abs() < 1e-14,
                    "{b:?} eta {eta}"
                );
            }
        }
    }

    fn integrate_profile(d: &Dipole) -> f64 {
        // ∫R(r)2πr dr with r = l·exp(π/2 sinh t) (exp-sinh rule).
        let l = d.z_r_mm();
        let h = 1.0 / 64.0;
        let mut sum = 0.0;
        let mut t: f64 = -6.0;
        while t <= 6.0 {
            let u = std::f64::consts::FRAC_PI_2 * t.sinh();
            let r = l * u.exp();
            let dr = r * std::f64::consts::FRAC_PI_2 * t.cosh();
            sum += d.reflectance_r(r) * 2.0 * PI * r * dr;
            t += h;
        }
        sum * h
    }

    #[test]
    fn profile_integrates_to_total_for_both_boundaries() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, eta) in &[
                (0.032, 0.74, 1.3),
                (0.5, 5.0, 1.4),
                (0.001, 2.0, 1.0),
                (2.0, 0.5, 0.8),
            ] {
                let d = Dipole::new(Medium::new(sa, ss, eta).unwrap(), b).unwrap();
                let num = integrate_profile(&d);
                let tot = d.total_reflectance();
                assert!(
                    ((num - tot) / tot).abs() < 1e-10,
                    "{b:?} {sa} {ss}: {num} vs {tot}"
                );
            }
        }
    }

    #[test]
    fn line_profile_integrates_the_point_profile() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let d = skin1_red(b);
            for x in [0.0, 0.3, 2.0, 10.0] {
                // ∫R(√(x²+y²))dy, y = sinh t.
                let h = 1e-3;
                let mut sum = 0.0;
                let mut t: f64 = -12.0;
                while t <= 12.0 {
                    let y = t.sinh();
                    sum += d.reflectance_r((x * x + y * y).sqrt()) * t.cosh() * h;
                    t += h;
                }
                let l = d.line_profile(x);
                assert!(((sum - l) / l).abs() < 1e-9, "{b:?} x {x}: {sum} vs {l}");
            }
        }
    }

    #[test]
    fn partial_current_profile_is_fluence_plus_flux() {
        let m = Medium::new(0.05, 1.2, 1.4).unwrap();
        let pc = Dipole::new(m, Boundary::PartialCurrent).unwrap();
        let t = *pc.boundary_terms();
        let r = 1.5;
        let (zr, zv, s, dd) = (pc.z_r, pc.z_v, pc.sigma_tr, pc.diffusion);
        let j = pc.albedo / (4.0 * PI) * (kernel::flux(zr, r, s) + kernel::flux(zv, r, s));
        let phi =
            pc.albedo / (4.0 * PI * dd) * (kernel::fluence(zr, r, s) - kernel::fluence(zv, r, s));
        let want = t.c_phi * phi + t.c_flux * j;
        assert!(((pc.reflectance_r(r) - want) / want).abs() < 1e-13);
        // Its extrapolation distance uses the exact moments: z_b = 2·A_exact·D.
        assert!((pc.z_b_mm() - 2.0 * 2.948_492_610_082_364_8 * dd).abs() < 1e-12);
    }

    #[test]
    fn profile_is_finite_at_extremes() {
        let d = Dipole::new(
            Medium::new(1e3, 1e4, 2.0).unwrap(),
            Boundary::PartialCurrent,
        )
        .unwrap();
        assert_eq!(d.reflectance_r(1e3), 0.0);
        assert!(d.reflectance_r(0.0).is_finite());
        let d = Dipole::new(
            Medium::new(0.0, 1e-3, 1.0).unwrap(),
            Boundary::PartialCurrent,
        )
        .unwrap();
        assert!(d.reflectance_r(0.0).is_finite() && d.reflectance_r(0.0) > 0.0);
        assert!(d.line_profile(0.0).is_finite());
        assert!(d.hankel(0.0).is_finite());
    }
}
