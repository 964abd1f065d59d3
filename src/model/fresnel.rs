//! Fresnel reflectance at a smooth boundary and the boundary terms of the diffusion models.
//!
//! Convention: `eta` = n_inside / n_outside, the index of the scattering medium over the index
//! of what lies outside it (skin in air: about 1.4). Light is taken to travel *inside* the medium
//! towards the boundary, so for eta > 1 there is total internal reflection beyond the critical
//! angle asin(1/eta). Fdr is the resulting hemispherical (diffuse) reflectance of the boundary seen
//! from inside.
//!
//! - [`fdr_polynomial`]: Egan–Hilgeman's fit for eta >= 1 (Fdr(1.3) = 0.4448, Fdr(1.4) = 0.5295, the
//!   values the classical dipole of Jensen et al. 2001 uses) and, for eta < 1, the fit
//!   −0.4399 + 0.7099/eta − 0.3319/eta² + 0.0636/eta³ (Groenhuis et al. 1983). The fits are not
//!   exact: at eta = 1 they give 0.0016 and 0.0017 instead of 0.
//! - [`fdr_exact`] = 2·∫₀¹ R(μ) μ dμ, integrated numerically from the exact unpolarised Fresnel
//!   reflectance [`fresnel_reflectance`] (Gauss–Legendre after a change of variable that removes
//!   the square-root behaviour at the critical angle; error below 1e-14).
//! - [`fresnel_moment`] gives ∫₀¹ R(μ) μⁿ dμ; the partial-current boundary uses
//!   C1 = ∫R μ dμ and C2 = ∫R μ² dμ (Aronson 1995; Kienle & Patterson 1997).

use super::error::{check_within, ModelError};
use super::special::gauss_legendre;
use super::Boundary;
use std::sync::OnceLock;

/// Smallest accepted `eta`.
pub const ETA_MIN: f64 = 0.5;
/// Largest accepted `eta`.
pub const ETA_MAX: f64 = 2.5;

/// Checks `eta` against [`ETA_MIN`, `ETA_MAX`].
pub fn validate_eta(eta: f64) -> Result<f64, ModelError> {
    check_within("eta", eta, ETA_MIN, ETA_MAX)
}

/// Unpolarised Fresnel reflectance for light travelling in a medium of index n_i towards one of
/// index n_t, with `eta` = n_i/n_t and `cos_theta_i` the cosine of the angle of incidence (in
/// [0, 1]). Returns 1 under total internal reflection.
pub fn fresnel_reflectance(cos_theta_i: f64, eta: f64) -> f64 {
    let ci = cos_theta_i.clamp(0.0, 1.0);
    let sin_t2 = eta * eta * (1.0 - ci * ci);
    if sin_t2 >= 1.0 {
        return 1.0;
    }
    let ct = (1.0 - sin_t2).sqrt();
    fresnel_from_cosines(ci, ct, eta)
}

#[inline]
fn fresnel_from_cosines(ci: f64, ct: f64, eta: f64) -> f64 {
    let rs = (eta * ci - ct) / (eta * ci + ct);
    let rp = (ci - eta * ct) / (ci + eta * ct);
    0.5 * (rs * rs + rp * rp)
}

fn gl64() -> &'static [(f64, f64)] {
    static NODES: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    NODES.get_or_init(|| gauss_legendre(64))
}

/// Angular moment ∫₀¹ R(μ, eta) μⁿ dμ of the Fresnel reflectance seen from inside the medium
/// (μ = cos θ inside). `eta` must be validated by the caller (any value in (0, ∞) works).
pub fn fresnel_moment(n: i32, eta: f64) -> f64 {
    let nodes = gl64();
    if eta == 1.0 {
        return 0.0;
    }
    if eta > 1.0 {
        // Beyond the critical angle (μ < μc) R = 1 exactly.
        let mu_c = (1.0 - 1.0 / (eta * eta)).sqrt();
        let tir = mu_c.powi(n + 1) / (n as f64 + 1.0);
        // Below it, integrate over ct = cos θ_transmitted ∈ [0, 1]: μ(ct) is smooth there
        // (μ >= μc > 0), while as a function of μ the integrand has a √ edge at μc.
        // dμ = ct/(eta² μ) dct.
        let mut sum = 0.0;
        for &(x, w) in nodes {
            let ct = 0.5 * (x + 1.0);
            let mu = (1.0 - (1.0 - ct * ct) / (eta * eta)).sqrt();
            let r = fresnel_from_cosines(mu, ct, eta);
            sum += w * r * mu.powi(n - 1) * ct / (eta * eta);
        }
        tir + 0.5 * sum
    } else {
        // No total reflection; ct(μ) = sqrt(1 − eta²(1 − μ²)) >= sqrt(1 − eta²) > 0 is smooth.
        let mut sum = 0.0;
        for &(x, w) in nodes {
            let mu = 0.5 * (x + 1.0);
            let ct = (1.0 - eta * eta * (1.0 - mu * mu)).sqrt();
            sum += w * fresnel_from_cosines(mu, ct, eta) * mu.powi(n);
        }
        0.5 * sum
    }
}

/// Diffuse Fresnel reflectance from the polynomial fits (see the module docs for which fit).
pub fn fdr_polynomial(eta: f64) -> f64 {
    if eta >= 1.0 {
        -1.440 / (eta * eta) + 0.710 / eta + 0.668 + 0.0636 * eta
    } else {
        -0.4399 + 0.7099 / eta - 0.3319 / (eta * eta) + 0.0636 / (eta * eta * eta)
    }
}

/// Exact diffuse Fresnel reflectance 2·∫₀¹ R(μ) μ dμ.
pub fn fdr_exact(eta: f64) -> f64 {
    2.0 * fresnel_moment(1, eta)
}

/// The boundary quantities a diffusion model needs, for one boundary variant and one `eta`.
///
/// Exitance is written R = `c_phi`·φ + `c_flux`·J, with φ the fluence and J the outward flux
/// (−D ∂φ/∂n) on the boundary, and the extrapolated boundary sits z_b = 2·`a`·D outside it.
/// - [`Boundary::Classical`] (Jensen et al. 2001): `a` = (1 + Fdr)/(1 − Fdr) with the polynomial
///   Fdr, `c_phi` = 0, `c_flux` = 1.
/// - [`Boundary::PartialCurrent`] (Kienle & Patterson 1997): with C1, C2 the Fresnel moments,
///   `a` = (1 + 3C2)/(1 − 2C1), `c_phi` = (1 − 2C1)/4, `c_flux` = (1 − 3C2)/2 (0.118 and 0.306 at
///   eta = 1.4). With this `a`, 2·a·c_phi + c_flux = 1, so both variants conserve energy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundaryTerms {
    /// Which variant these terms belong to.
    pub boundary: Boundary,
    /// Relative index n_inside/n_outside.
    pub eta: f64,
    /// Diffuse reflectance of the boundary used to build `a` (polynomial or exact).
    pub fdr: f64,
    /// Boundary mismatch factor A.
    pub a: f64,
    /// Weight of the fluence in the exitance.
    pub c_phi: f64,
    /// Weight of the outward flux in the exitance.
    pub c_flux: f64,
}

impl BoundaryTerms {
    /// Computes the terms for `boundary` at `eta` (validated against [`ETA_MIN`, `ETA_MAX`]).
    pub fn new(boundary: Boundary, eta: f64) -> Result<Self, ModelError> {
        let eta = validate_eta(eta)?;
        Ok(match boundary {
            Boundary::Classical => {
                let fdr = fdr_polynomial(eta);
                BoundaryTerms {
                    boundary,
                    eta,
                    fdr,
                    a: (1.0 + fdr) / (1.0 - fdr),
                    c_phi: 0.0,
                    c_flux: 1.0,
                }
            }
            Boundary::PartialCurrent => {
                let c1 = fresnel_moment(1, eta);
                let c2 = fresnel_moment(2, eta);
                BoundaryTerms {
                    boundary,
                    eta,
                    fdr: 2.0 * c1,
                    a: (1.0 + 3.0 * c2) / (1.0 - 2.0 * c1),
                    c_phi: 0.25 * (1.0 - 2.0 * c1),
                    c_flux: 0.5 * (1.0 - 3.0 * c2),
                }
            }
        })
    }
}

#[cfg(test)]
// Reference values are quoted to the digits of their 30-digit source.
#[allow(clippy::excessive_precision)]
mod tests {
    use super::*;

    #[test]
    fn polynomial_fdr_matches_the_notes() {
        assert_eq!(format!("{:.4}", fdr_polynomial(1.3)), "0.4448");
        assert_eq!(format!("{:.4}", fdr_polynomial(1.4)), "0.5295");
        // eta < 1 branch (Groenhuis) is close to the exact integral.
        assert!((fdr_polynomial(0.7) - fdr_exact(0.7)).abs() < 2e-3);
        assert!(fdr_polynomial(1.0).abs() < 2e-3);
        assert!(fdr_polynomial(0.999_999).abs() < 2e-3);
    }

    #[test]
    fn exact_moments_match_references() {
        // 30-digit references (mpmath quad of the same integrals).
        let cases = [
            (1.3, 0.444_456_701_276_902_8, 0.300_266_959_367_914_25),
            (1.4, 0.528_985_482_437_220_9, 0.388_782_824_275_364_5),
            (1.5, 0.596_345_759_707_711_6, 0.464_430_522_079_690_9),
            (0.7, 0.081_148_133_970_888_72, 0.053_015_149_048_369_86),
            (2.0, 0.790_149_159_267_401_5, 0.704_870_055_988_165_3),
        ];
        for (eta, two_c1, three_c2) in cases {
            assert!(
                (fdr_exact(eta) - two_c1).abs() < 1e-14,
                "eta {eta}: {}",
                fdr_exact(eta)
            );
            assert!(
                (3.0 * fresnel_moment(2, eta) - three_c2).abs() < 1e-14,
                "eta {eta}"
            );
        }
        assert_eq!(fdr_exact(1.0), 0.0);
    }

    #[test]
    fn partial_current_terms_match_kienle_patterson() {
        let t = BoundaryTerms::new(Boundary::PartialCurrent, 1.4).unwrap();
        assert_eq!(format!("{:.3}", t.c_phi), "0.118");
        assert_eq!(format!("{:.3}", t.c_flux), "0.306");
        assert!((t.a - 2.948_492_610_082_364_8).abs() < 1e-13);
        for eta in [0.6, 1.0, 1.33, 1.4, 2.0] {
            let t = BoundaryTerms::new(Boundary::PartialCurrent, eta).unwrap();
            assert!((2.0 * t.a * t.c_phi + t.c_flux - 1.0).abs() < 1e-14);
        }
        let m = BoundaryTerms::new(Boundary::PartialCurrent, 1.0).unwrap();
        assert_eq!((m.a, m.c_phi, m.c_flux), (1.0, 0.25, 0.5));
    }

    #[test]
    fn fresnel_reflectance_limits() {
        // Normal incidence: ((eta−1)/(eta+1))².
        for eta in [0.7, 1.4, 2.0] {
            let want = ((eta - 1.0) / (eta + 1.0)) * ((eta - 1.0) / (eta + 1.0));
            assert!((fresnel_reflectance(1.0, eta) - want).abs() < 1e-15);
        }
        assert_eq!(fresnel_reflectance(0.1, 1.4), 1.0);
        assert!((fresnel_reflectance(0.0, 0.7) - 1.0).abs() < 1e-12);
        assert!(fresnel_reflectance(0.3, 1.0) < 1e-30);
        // Zeroth moment equals a direct, fine midpoint sum.
        let n = 200_000;
        let direct: f64 = (0..n)
            .map(|i| fresnel_reflectance((i as f64 + 0.5) / n as f64, 1.4))
            .sum::<f64>()
            / n as f64;
        assert!((direct - fresnel_moment(0, 1.4)).abs() < 1e-8);
    }

    #[test]
    fn eta_is_validated() {
        assert!(BoundaryTerms::new(Boundary::Classical, 0.4).is_err());
        assert!(BoundaryTerms::new(Boundary::Classical, f64::NAN).is_err());
        let e = BoundaryTerms::new(Boundary::PartialCurrent, 3.0).unwrap_err();
        assert!(e.to_string().contains("eta"), "{e}");
    }
}
