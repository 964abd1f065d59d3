//! The exact steady-state solution of the two-layer diffusion equation in Hankel space
//! (Kienle et al. 1998; general-index interface as in Liemert & Kienle 2010): a top layer of
//! thickness l over a semi-infinite layer, one isotropic point source, solved for every k.
//!
//! Unlike [`super::layer::TwoLayer`] (Kubelka–Munk layering of a slab's and a dipole's
//! reflectance and transmittance) this is one boundary-value problem: for two identical media it
//! is the dipole of that medium, exactly.
//!
//! Geometry and conditions, z downwards, surface at z = 0, interface at z = l. With
//! αi = √(σtr,i² + k²) (σtr,i² = σa,i/Di) the 2D Fourier transform of the fluence obeys
//!   φ1'' − α1²φ1 = −(P/D1)δ(z − z0) in −z_b < z < l,   φ2'' − α2²φ2 = 0 in z > l
//! (or the source in layer 2), with
//! - the extrapolated boundary of the top medium: φ1(−z_b) = 0, z_b = 2A·D1, A and the exitance
//!   weights from the top layer's η against air (the same [`BoundaryTerms`] as [`Dipole`]);
//! - at the interface: φ1/n1² = φ2/n2² and D1φ1' = D2φ2' (q = (n1/n2)² = (η1/η2)², each
//!   `Medium::eta` being against air);
//! - φ2 → 0 as z → ∞.
//!
//! Exitance R̂(k) = c_phi·φ1(0, k) + c_flux·D1∂zφ1(0, k), as for [`Dipole`].
//!
//! Source (the dipole's convention): at reduced optical depth 1, weight P. For l >= 1/σ't1 that
//! is z0 = 1/σ't1 in layer 1 with P = α'1 (Kienle's case); for a thinner top layer
//! z0 = l + (1 − lσ't1)/σ't2 in layer 2, so that l → 0 moves the source to the bottom medium's
//! dipole depth. A top that thin scatters only the share ρ = lσ't1 of the light (as for the
//! Kubelka–Munk slab, `multipole.rs`): that share is the source above, with P = α'1 (its first
//! interaction is in the top), and R̂ = ρ·R̂_problem + (1 − ρ)·R̂_dip,2, the second term the
//! bottom medium's own dipole against air for the light the top lets through. z0, P and R̂ are
//! continuous in l (ρ = 1 at l = 1/σ't1), and l → 0 is the bottom's dipole exactly. Without the
//! split a vanishing top still set the boundary (its z_b and the strip above the interface stay
//! medium 1's): l → 0 gave 0.524 against the bottom alone's 0.487. Diffusion does not hold in a
//! layer thinner than a mean free path; this keeps the limit and the continuity right.
//!
//! Solution, source in layer 1 (β = D2α2/q, w = l − z0 >= 0, L = l + z_b):
//!   R̂(k) = R̂_dip,1(k)·M(k),
//!   M = [D1α1 cosh(α1(l − z0)) + β sinh(α1(l − z0))] / [D1α1 cosh(α1L) + β sinh(α1L)]·e^{α1(z0+z_b)}
//! where R̂_dip,1 is the top medium's dipole (its source and image): for identical media
//! β = D1α1 and M = 1. Written with negative exponents only (E(x) = (1 − e^{−x})/x):
//!   M − 1 = (D1α1 − β)·2(z0 + z_b)E(2α1(z0 + z_b))·e^{−2α1w} / [D1(1 + e^{−2α1L}) + 2βL·E(2α1L)].
//! Source in layer 2 (v0 = z0 − l > 0):
//!   den = 2D2α2L·E(2α1L) + qD1(1 + e^{−2α1L}),   p = qP·e^{−α2v0 − α1l}/den,
//!   φ1(0) = p·2z_b·E(2α1z_b),   J(0) = p·D1(1 + e^{−2α1z_b}).
//! Every factor is positive or a plain difference of two positive coefficients; nothing
//! overflows for any α1l, and σa = 0 (α = 0 at k = 0) is finite through E.
//!
//! Profiles: with the source in layer 1, R(r) = R_dip,1(r) (closed form) + the inverse Hankel
//! transform of R̂_dip,1·(M − 1), which decays in k like e^{−(2l − z0)k}; with the source in
//! layer 2 the whole R̂ is transformed (decay e^{−z0k}). Lines likewise with the cosine
//! transform.

use super::dipole::Dipole;
use super::error::{check_above, ModelError};
use super::fresnel::BoundaryTerms;
use super::hankel::HankelQuadrature;
use super::special::{one_minus_exp, one_minus_exp_over};
use super::{Boundary, Medium};

/// Where the point source lies (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Source {
    /// In layer 1 at z0 = 1/σ't1 (l >= z0), weight α'1: R̂ = R̂_dip,1·M.
    Top,
    /// In layer 2 at z0 = l + (1 − lσ't1)/σ't2, weight α'1, for the fraction ρ = lσ't1 of
    /// the light first scattered in the top; the rest reaches layer 2 through a top too thin to
    /// scatter it (module docs).
    Bottom {
        depth_mm: f64,
        weight: f64,
        interacting: f64,
    },
}

/// Exact two-layer diffusion: a top layer of `thickness_mm` over a semi-infinite layer, one
/// boundary-value problem solved in Hankel space (Kienle et al. 1998).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoLayerDiffusion {
    top: Medium,
    bottom: Medium,
    thickness_mm: f64,
    terms: BoundaryTerms,
    // The top medium's dipole with the top face's terms: R̂ = R̂_dip,1·M when the source is in
    // layer 1.
    top_dipole: Dipole,
    // The bottom medium's own dipole against air: what a vanishing top layer leaves.
    bottom_dipole: Dipole,
    source: Source,
    d1: f64,
    d2: f64,
    sigma_tr1: f64,
    sigma_tr2: f64,
    z_b: f64,
    // (n1/n2)²: the fluence ratio across the interface.
    q: f64,
}

impl TwoLayerDiffusion {
    /// `top` (`thickness_mm` > 0; +∞ gives the top medium's dipole) over semi-infinite `bottom`,
    /// each `eta` against air. The top face uses `boundary` at η1; the interface condition uses
    /// the index ratio η1/η2 (index-matched, q = 1, when the two are equal).
    pub fn new(
        top: Medium,
        thickness_mm: f64,
        bottom: Medium,
        boundary: Boundary,
    ) -> Result<Self, ModelError> {
        top.validate()?;
        bottom.validate()?;
        let l = check_above("thickness_mm", thickness_mm, 0.0, true)?;
        let terms = BoundaryTerms::new(boundary, top.eta)?;
        let top_dipole = Dipole::with_terms(top, terms);
        let st1 = top.sigma_t_prime_per_mm();
        let optical = l * st1;
        let source = if optical >= 1.0 {
            Source::Top
        } else {
            // 1 − lσ't1 > 0 here; the bottom's mean free path carries the rest of the unit
            // optical depth.
            Source::Bottom {
                depth_mm: l + (1.0 - optical) / bottom.sigma_t_prime_per_mm(),
                weight: top.albedo(),
                interacting: optical,
            }
        };
        let d1 = top.diffusion_mm();
        let ratio = top.eta / bottom.eta;
        let bottom_dipole = Dipole::with_terms(bottom, BoundaryTerms::new(boundary, bottom.eta)?);
        Ok(TwoLayerDiffusion {
            top,
            bottom,
            thickness_mm: l,
            terms,
            top_dipole,
            bottom_dipole,
            source,
            d1,
            d2: bottom.diffusion_mm(),
            sigma_tr1: top.sigma_tr_per_mm(),
            sigma_tr2: bottom.sigma_tr_per_mm(),
            z_b: 2.0 * terms.a * d1,
            q: ratio * ratio,
        })
    }

    /// The top medium.
    pub fn top(&self) -> &Medium {
        &self.top
    }

    /// The bottom (semi-infinite) medium.
    pub fn bottom(&self) -> &Medium {
        &self.bottom
    }

    /// Thickness of the top layer (mm).
    pub fn thickness_mm(&self) -> f64 {
        self.thickness_mm
    }

    /// The top face's boundary terms (A, c_phi, c_flux at the top medium's η).
    pub fn boundary_terms(&self) -> &BoundaryTerms {
        &self.terms
    }

    /// Extrapolation distance of the top face, z_b = 2A·D1 (mm).
    pub fn z_b_mm(&self) -> f64 {
        self.z_b
    }

    /// Depth of the point source z0 (mm): 1/σ't1 in layer 1, or deeper in layer 2 when the top
    /// layer is thinner than that (see the module docs).
    pub fn source_depth_mm(&self) -> f64 {
        match self.source {
            Source::Top => self.top_dipole.z_r_mm(),
            Source::Bottom { depth_mm, .. } => depth_mm,
        }
    }

    /// Whether the source lies in the top layer (l >= 1/σ't1).
    pub fn source_in_top(&self) -> bool {
        self.source == Source::Top
    }

    /// The top medium's dipole with the top face's terms (the l → ∞ limit).
    pub fn top_dipole(&self) -> &Dipole {
        &self.top_dipole
    }

    /// M(k) − 1 with the source in layer 1 (module docs): negative exponents only.
    fn m_minus_one(&self, k: f64) -> f64 {
        let l = self.thickness_mm;
        if l.is_infinite() {
            return 0.0;
        }
        let a = self.sigma_tr1.hypot(k);
        let beta = self.d2 * self.sigma_tr2.hypot(k) / self.q;
        let z0 = self.top_dipole.z_r_mm();
        let w = l - z0;
        let big_l = l + self.z_b;
        let c = z0 + self.z_b;
        let den = self.d1 * (2.0 - one_minus_exp(2.0 * a * big_l))
            + 2.0 * beta * big_l * one_minus_exp_over(2.0 * a * big_l);
        (self.d1 * a - beta) * 2.0 * c * one_minus_exp_over(2.0 * a * c) * (-2.0 * a * w).exp()
            / den
    }

    /// R̂(k) with the source in layer 2 (module docs).
    fn hankel_bottom_source(&self, k: f64, depth_mm: f64, weight: f64) -> f64 {
        let l = self.thickness_mm;
        let a = self.sigma_tr1.hypot(k);
        let a2 = self.sigma_tr2.hypot(k);
        let big_l = l + self.z_b;
        let den = 2.0 * self.d2 * a2 * big_l * one_minus_exp_over(2.0 * a * big_l)
            + self.q * self.d1 * (2.0 - one_minus_exp(2.0 * a * big_l));
        let p = self.q * weight * (-a2 * (depth_mm - l) - a * l).exp() / den;
        let mut out = 0.0;
        if self.terms.c_flux != 0.0 {
            out += self.terms.c_flux * p * self.d1 * (2.0 - one_minus_exp(2.0 * a * self.z_b));
        }
        if self.terms.c_phi != 0.0 {
            out += self.terms.c_phi * p * 2.0 * self.z_b * one_minus_exp_over(2.0 * a * self.z_b);
        }
        out
    }

    /// Hankel transform R̂(k) = 2π∫R(r)J0(kr)r dr at `k_per_mm` >= 0; R̂(0) is the total.
    pub fn hankel(&self, k_per_mm: f64) -> f64 {
        let k = k_per_mm.abs();
        match self.source {
            Source::Top => self.top_dipole.hankel(k) * (1.0 + self.m_minus_one(k)),
            Source::Bottom {
                depth_mm,
                weight,
                interacting,
            } => {
                interacting * self.hankel_bottom_source(k, depth_mm, weight)
                    + (1.0 - interacting) * self.bottom_dipole.hankel(k)
            }
        }
    }

    /// The boundary-value problem's own R̂(k) (without the thin top's unscattered share).
    #[cfg(test)]
    fn problem_hankel(&self, k: f64) -> f64 {
        match self.source {
            Source::Top => self.hankel(k),
            Source::Bottom {
                depth_mm, weight, ..
            } => self.hankel_bottom_source(k, depth_mm, weight),
        }
    }

    /// R̂(k) − R̂_dip,1(k) with the source in layer 1: what the bottom layer changes.
    fn remainder_hankel(&self, k: f64) -> f64 {
        self.top_dipole.hankel(k) * self.m_minus_one(k)
    }

    /// Total diffuse reflectance ∫R(r)2πr dr = R̂(0), in [0, 1].
    pub fn total_reflectance(&self) -> f64 {
        self.hankel(0.0).clamp(0.0, 1.0)
    }

    /// Decay length (mm) of what is transformed: the remainder e^{−(2l − z0)k} (source in layer
    /// 1) or the whole R̂, e^{−z0k} (source in layer 2).
    fn transformed_decay_length(&self) -> f64 {
        match self.source {
            Source::Top => 2.0 * self.thickness_mm - self.top_dipole.z_r_mm(),
            Source::Bottom { depth_mm, .. } => depth_mm,
        }
    }

    /// Profile R(r) (1/mm²) at `r_mm` from the entry point, with the standard quadrature.
    pub fn profile(&self, r_mm: f64) -> f64 {
        self.profile_with(r_mm, HankelQuadrature::standard())
    }

    /// R(r) with a caller's quadrature (a different Ogata step).
    pub fn profile_with(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        let ell = self.transformed_decay_length();
        match self.source {
            Source::Top if self.thickness_mm.is_infinite() => self.top_dipole.reflectance_r(r_mm),
            Source::Top => {
                self.top_dipole.reflectance_r(r_mm)
                    + q.inverse_2d(|k| self.remainder_hankel(k), ell, r_mm)
            }
            Source::Bottom {
                depth_mm,
                weight,
                interacting,
            } => {
                let scattered = q.inverse_2d(
                    |k| self.hankel_bottom_source(k, depth_mm, weight),
                    ell,
                    r_mm,
                );
                interacting * scattered
                    + (1.0 - interacting) * self.bottom_dipole.reflectance_r(r_mm)
            }
        }
    }

    /// Line profile L(x) = ∫R(√(x² + y²))dy (1/mm) for a projected line at `x_mm`.
    pub fn line_profile(&self, x_mm: f64) -> f64 {
        let q = HankelQuadrature::standard();
        let ell = self.transformed_decay_length();
        match self.source {
            Source::Top if self.thickness_mm.is_infinite() => self.top_dipole.line_profile(x_mm),
            Source::Top => {
                self.top_dipole.line_profile(x_mm)
                    + q.inverse_cosine(|k| self.remainder_hankel(k), ell, x_mm)
            }
            Source::Bottom {
                depth_mm,
                weight,
                interacting,
            } => {
                let scattered = q.inverse_cosine(
                    |k| self.hankel_bottom_source(k, depth_mm, weight),
                    ell,
                    x_mm,
                );
                interacting * scattered
                    + (1.0 - interacting) * self.bottom_dipole.line_profile(x_mm)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::error::InputError;
    use proptest::prelude::*;

    const BOUNDARIES: [Boundary; 2] = [Boundary::Classical, Boundary::PartialCurrent];

    fn radii() -> impl Iterator<Item = f64> {
        // 0.05 … 20 mm, log-spaced.
        (0..=60).map(|i| 0.05 * 400f64.powf(i as f64 / 60.0))
    }

    /// Relative difference, measured against `scale` where `want` has fallen below it.
    fn rel(got: f64, want: f64, scale: f64) -> f64 {
        (got - want).abs() / want.abs().max(scale)
    }

    #[test]
    fn identical_media_are_the_dipole() {
        let q = HankelQuadrature::standard();
        for b in BOUNDARIES {
            for &(sa, ss, eta) in &[
                (0.032, 0.74, 1.3),
                (0.48, 1.01, 1.3),
                (0.02, 1.5, 1.4),
                (0.3, 4.0, 1.0),
            ] {
                let m = Medium::new(sa, ss, eta).unwrap();
                let dip = Dipole::new(m, b).unwrap();
                // 0.05 mm puts the source in layer 2, the others in layer 1.
                for l in [0.05, 0.5, 2.0, 5.0] {
                    let tl = TwoLayerDiffusion::new(m, l, m, b).unwrap();
                    assert_eq!(tl.source_in_top(), l * m.sigma_t_prime_per_mm() >= 1.0);
                    let (t, w) = (tl.total_reflectance(), dip.total_reflectance());
                    assert!(rel(t, w, 0.0) < 1e-12, "{b:?} {sa} {ss} l {l}: {t} vs {w}");
                    for k in [0.0, 0.01, 0.3, 1.0, 10.0, 100.0] {
                        let (h, hw) = (tl.hankel(k), dip.hankel(k));
                        assert!(rel(h, hw, 1e-300) < 1e-12, "{b:?} l {l} k {k}: {h} vs {hw}");
                    }
                    let peak = dip.reflectance_r(0.0);
                    for r in radii() {
                        let want = dip.reflectance_r(r);
                        let got = tl.profile(r);
                        // The whole R̂ through the quadrature, whichever layer holds the source:
                        // the profile does not lean on the remainder vanishing.
                        let full = q.inverse_2d(|k| tl.hankel(k), tl.source_depth_mm(), r);
                        assert!(
                            rel(got, want, 1e-9 * peak) < 1e-6,
                            "{b:?} {sa} {ss} l {l} r {r}: {got} vs {want}"
                        );
                        assert!(
                            rel(full, want, 1e-9 * peak) < 1e-6,
                            "{b:?} {sa} {ss} l {l} r {r}: transform {full} vs {want}"
                        );
                    }
                    for x in [0.05, 0.5, 3.0, 10.0] {
                        let (got, want) = (tl.line_profile(x), dip.line_profile(x));
                        assert!(rel(got, want, 1e-9) < 1e-6, "{b:?} l {l} x {x}");
                    }
                }
            }
        }
    }

    fn epi_over_dermis(b: Boundary, l: f64) -> (Medium, Medium, TwoLayerDiffusion) {
        let top = Medium::new(0.3, 4.0, 1.3).unwrap();
        let bottom = Medium::new(0.032, 0.74, 1.3).unwrap();
        (
            top,
            bottom,
            TwoLayerDiffusion::new(top, l, bottom, b).unwrap(),
        )
    }

    #[test]
    fn thick_top_layer_is_the_top_dipole() {
        for b in BOUNDARIES {
            let (top, _, inf) = epi_over_dermis(b, f64::INFINITY);
            let dip = Dipole::new(top, b).unwrap();
            assert!(rel(inf.total_reflectance(), dip.total_reflectance(), 0.0) < 1e-15);
            // Layer 2 is felt through e^{−2σtr1(l − z0)}: 40 mm is 90 decay lengths of M − 1.
            let (_, _, tl) = epi_over_dermis(b, 40.0);
            assert!(rel(tl.total_reflectance(), dip.total_reflectance(), 0.0) < 1e-12);
            let peak = dip.reflectance_r(0.0);
            for r in radii() {
                let (got, want) = (tl.profile(r), dip.reflectance_r(r));
                assert!(
                    rel(got, want, 1e-12 * peak) < 1e-9,
                    "{b:?} r {r}: {got} {want}"
                );
            }
            // And it converges: the gap shrinks with l.
            let gap = |l: f64| {
                let (_, _, t) = epi_over_dermis(b, l);
                (t.total_reflectance() - dip.total_reflectance()).abs()
            };
            assert!(gap(2.0) < gap(1.0) && gap(4.0) < 1e-2 * gap(1.0));
        }
    }

    /// The l → 0 limit written independently: the bottom half-space with its source at
    /// 1/σ't2, whose surface sees the top medium's extrapolated strip as the impedance
    /// φ(0)/J(0) = Z1 = tanh(α1z_b)/(D1α1), the fluence scaled by q across the interface:
    /// J = P·e^{−α2z0}/(1 + D2α2Z1/q), φ = Z1·J.
    fn thin_limit(top: Medium, bottom: Medium, b: Boundary, k: f64) -> f64 {
        let t = BoundaryTerms::new(b, top.eta).unwrap();
        let (d1, d2) = (top.diffusion_mm(), bottom.diffusion_mm());
        let zb = 2.0 * t.a * d1;
        let a1 = top.sigma_tr_per_mm().hypot(k);
        let a2 = bottom.sigma_tr_per_mm().hypot(k);
        let z1 = if a1 > 0.0 {
            (a1 * zb).tanh() / (d1 * a1)
        } else {
            zb / d1
        };
        let q = (top.eta / bottom.eta).powi(2);
        let j =
            top.albedo() * (-a2 / bottom.sigma_t_prime_per_mm()).exp() / (1.0 + d2 * a2 * z1 / q);
        t.c_flux * j + t.c_phi * z1 * j
    }

    #[test]
    fn vanishing_top_layer_leaves_the_bottom_dipole() {
        // Kienle's problem keeps the top medium's extrapolated strip (z_b = 2A·D1 above the
        // surface) however thin the layer: checked against that limit written independently.
        // What the model returns weighs it by the scattered share ρ = lσ't1, so l → 0 is the
        // bottom medium's own dipole against air.
        for b in BOUNDARIES {
            for (top, bottom) in [
                (Medium::new(0.3, 4.0, 1.3), Medium::new(0.032, 0.74, 1.3)),
                (Medium::new(0.001, 1.0, 1.4), Medium::new(0.5, 2.0, 1.3)),
                (Medium::new(0.0, 0.5, 1.0), Medium::new(0.02, 1.5, 1.5)),
            ] {
                let (top, bottom) = (top.unwrap(), bottom.unwrap());
                let alone = Dipole::new(bottom, b).unwrap();
                // Layer 1 is still felt through e^{−α1l}: α1l = 1e-10 at k = 100.
                let tl = TwoLayerDiffusion::new(top, 1e-12, bottom, b).unwrap();
                assert!(!tl.source_in_top());
                assert!((tl.source_depth_mm() - bottom.mean_free_path_mm()).abs() < 1e-9);
                for k in [0.0, 0.1, 1.0, 10.0, 100.0] {
                    let (got, want) = (tl.problem_hankel(k), thin_limit(top, bottom, b, k));
                    assert!(
                        rel(got, want, 1e-300) < 1e-8,
                        "{b:?} {top:?} k {k}: {got} {want}"
                    );
                    let (got, want) = (tl.hankel(k), alone.hankel(k));
                    assert!(
                        rel(got, want, 1e-300) < 1e-9,
                        "{b:?} {top:?} k {k}: {got} vs the bottom alone {want}"
                    );
                }
                for x in [0.0, 0.5, 2.0] {
                    let (got, want) = (tl.line_profile(x), alone.line_profile(x));
                    assert!(rel(got, want, 1e-300) < 1e-6, "{b:?} x {x}: {got} {want}");
                }
                // Convergence in l, to the bottom alone.
                let gap = |l: f64| {
                    let t = TwoLayerDiffusion::new(top, l, bottom, b).unwrap();
                    (t.hankel(0.0) - alone.total_reflectance()).abs()
                };
                assert!(gap(1e-4) < gap(1e-3) && gap(1e-3) < gap(1e-2));
            }
            // Continuous where the source crosses into the top (ρ = 1 at l = 1/σ't1), media of
            // different albedos too (the source's weight is α'1 on both sides).
            let top = Medium::from_albedo(0.93, 4.0, 1.4).unwrap();
            let bottom = Medium::from_albedo(0.99, 1.5, 1.4).unwrap();
            let l1 = top.mean_free_path_mm();
            let below = TwoLayerDiffusion::new(top, l1 * (1.0 - 1e-9), bottom, b).unwrap();
            let above = TwoLayerDiffusion::new(top, l1 * (1.0 + 1e-9), bottom, b).unwrap();
            assert!(!below.source_in_top() && above.source_in_top());
            for k in [0.0, 1.0, 10.0] {
                let (x, y) = (below.hankel(k), above.hankel(k));
                assert!(rel(x, y, 1e-300) < 1e-6, "{b:?} k {k}: {x} {y}");
            }
        }
    }

    /// Solves a 4×4 system by Gaussian elimination with partial pivoting.
    fn solve4(mut m: [[f64; 5]; 4]) -> [f64; 4] {
        for c in 0..4 {
            let p = (c..4)
                .max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))
                .unwrap();
            m.swap(c, p);
            let pivot = m[c];
            for row in m.iter_mut().skip(c + 1) {
                let f = row[c] / pivot[c];
                for (x, y) in row.iter_mut().zip(pivot).skip(c) {
                    *x -= f * y;
                }
            }
        }
        let mut x = [0.0; 4];
        for r in (0..4).rev() {
            let s: f64 = (r + 1..4).map(|k| m[r][k] * x[k]).sum();
            x[r] = (m[r][4] - s) / m[r][r];
        }
        x
    }

    /// R̂(k) from the boundary-value problem itself, piecewise sinh/cosh/exp with four unknown
    /// amplitudes and the four matching conditions solved numerically (no closed form shared
    /// with the code under test; moderate α·l only, the textbook form overflows otherwise).
    fn hankel_by_matching(tl: &TwoLayerDiffusion, k: f64) -> f64 {
        let (top, bottom) = (tl.top(), tl.bottom());
        let (d1, d2) = (top.diffusion_mm(), bottom.diffusion_mm());
        let a = top.sigma_tr_per_mm().hypot(k);
        let a2 = bottom.sigma_tr_per_mm().hypot(k);
        let t = tl.boundary_terms();
        let zb = 2.0 * t.a * d1;
        let l = tl.thickness_mm();
        let q = (top.eta / bottom.eta).powi(2);
        let z0 = tl.source_depth_mm();
        let (sh, ch) = (f64::sinh, f64::cosh);
        let c1 = if tl.source_in_top() {
            // φ = C1 sinh(a(z + zb)) above z0; C2 cosh(a(z − l)) + C3 sinh(a(z − l)) up to l;
            // C4 e^{−α2(z − l)} below.
            let p = top.albedo();
            solve4([
                [
                    sh(a * (z0 + zb)),
                    -ch(a * (z0 - l)),
                    -sh(a * (z0 - l)),
                    0.0,
                    0.0,
                ],
                [
                    -d1 * a * ch(a * (z0 + zb)),
                    d1 * a * sh(a * (z0 - l)),
                    d1 * a * ch(a * (z0 - l)),
                    0.0,
                    -p,
                ],
                [0.0, 1.0, 0.0, -q, 0.0],
                [0.0, 0.0, d1 * a, d2 * a2, 0.0],
            ])[0]
        } else {
            // φ1 = C1 sinh(a(z + zb)); φ2 = C2 cosh(α2(z − l)) + C3 sinh(α2(z − l)) up to z0,
            // C4 e^{−α2(z − z0)} below.
            let p = top.albedo();
            let v0 = z0 - l;
            solve4([
                [sh(a * (l + zb)), -q, 0.0, 0.0, 0.0],
                [d1 * a * ch(a * (l + zb)), 0.0, -d2 * a2, 0.0, 0.0],
                [0.0, ch(a2 * v0), sh(a2 * v0), -1.0, 0.0],
                [
                    0.0,
                    -d2 * a2 * sh(a2 * v0),
                    -d2 * a2 * ch(a2 * v0),
                    -d2 * a2,
                    -p,
                ],
            ])[0]
        };
        t.c_phi * c1 * sh(a * zb) + t.c_flux * d1 * c1 * a * ch(a * zb)
    }

    #[test]
    fn hankel_form_solves_the_boundary_value_problem() {
        for b in BOUNDARIES {
            for (top, l, bottom) in [
                (
                    Medium::new(0.3, 4.0, 1.3),
                    0.5,
                    Medium::new(0.032, 0.74, 1.3),
                ),
                (
                    Medium::new(0.3, 4.0, 1.3),
                    0.5,
                    Medium::new(0.48, 1.01, 1.3),
                ),
                (Medium::new(0.01, 1.0, 1.4), 2.0, Medium::new(0.2, 3.0, 1.3)),
                (
                    Medium::new(0.5, 2.0, 1.4),
                    1.0,
                    Medium::new(0.001, 0.5, 1.5),
                ),
                // Source in layer 2.
                (Medium::new(0.1, 1.0, 1.4), 0.3, Medium::new(0.02, 2.0, 1.3)),
                (
                    Medium::new(0.3, 4.0, 1.3),
                    0.1,
                    Medium::new(0.032, 0.74, 1.0),
                ),
            ] {
                let (top, bottom) = (top.unwrap(), bottom.unwrap());
                let tl = TwoLayerDiffusion::new(top, l, bottom, b).unwrap();
                for k in [0.0, 0.05, 0.5, 2.0, 10.0, 40.0] {
                    let (got, want) = (tl.problem_hankel(k), hankel_by_matching(&tl, k));
                    assert!(
                        rel(got, want, 1e-300) < 1e-10,
                        "{b:?} {top:?} l {l} k {k}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn source_regimes_meet_at_one_mean_free_path() {
        // The weight is α'1 on both sides and ρ = 1 there, so both formulas must agree at
        // l = 1/σ't1 (w = 0 in layer 1, v0 = 0 in layer 2), whatever the bottom's albedo.
        for b in BOUNDARIES {
            let top = Medium::from_albedo(0.9, 4.0, 1.4).unwrap();
            let bottom = Medium::from_albedo(0.98, 1.0, 1.3).unwrap();
            let l0 = 1.0 / top.sigma_t_prime_per_mm();
            let above = TwoLayerDiffusion::new(top, l0 * (1.0 + 1e-12), bottom, b).unwrap();
            let below = TwoLayerDiffusion::new(top, l0 * (1.0 - 1e-12), bottom, b).unwrap();
            assert!(above.source_in_top() && !below.source_in_top());
            for k in [0.0, 0.1, 1.0, 10.0, 200.0] {
                let (x, y) = (above.hankel(k), below.hankel(k));
                assert!(rel(x, y, 1e-300) < 1e-9, "{b:?} k {k}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn profile_integrates_to_its_total() {
        for b in BOUNDARIES {
            for l in [0.1, 0.5, 2.0] {
                let (_, _, tl) = epi_over_dermis(b, l);
                // ∫R 2πr dr with r = 0.3·exp(π/2 sinh t).
                let h = 1.0 / 32.0;
                let mut sum = 0.0;
                let mut t: f64 = -5.0;
                while t <= 4.0 {
                    let u = std::f64::consts::FRAC_PI_2 * t.sinh();
                    let r = 0.3 * u.exp();
                    let dr = r * std::f64::consts::FRAC_PI_2 * t.cosh();
                    sum += tl.profile(r) * 2.0 * std::f64::consts::PI * r * dr;
                    t += h;
                }
                let want = tl.total_reflectance();
                assert!(
                    rel(sum * h, want, 0.0) < 1e-6,
                    "{b:?} l {l}: {} {want}",
                    sum * h
                );
            }
        }
    }

    #[test]
    fn profile_agrees_across_quadrature_steps() {
        let fine = HankelQuadrature::new(0.0005);
        for b in BOUNDARIES {
            for l in [0.1, 0.5] {
                let (_, _, tl) = epi_over_dermis(b, l);
                for r in [0.05, 0.3, 1.0, 3.0, 7.0, 15.0] {
                    let (a, c) = (tl.profile(r), tl.profile_with(r, &fine));
                    assert!(rel(a, c, 0.0) < 1e-7, "{b:?} l {l} r {r}: {a} {c}");
                    assert!(a > 0.0);
                }
            }
        }
    }

    #[test]
    fn index_step_enters_as_the_fluence_ratio() {
        // Same medium, different η below: only q = (η1/η2)² changes, and β = D2α2/q says a
        // denser bottom (q < 1) draws more light out of layer 1.
        let b = Boundary::PartialCurrent;
        let m = Medium::new(0.02, 1.5, 1.4).unwrap();
        let same = TwoLayerDiffusion::new(m, 1.0, m, b).unwrap();
        let denser = TwoLayerDiffusion::new(m, 1.0, Medium { eta: 1.6, ..m }, b).unwrap();
        let rarer = TwoLayerDiffusion::new(m, 1.0, Medium { eta: 1.2, ..m }, b).unwrap();
        assert!((denser.q - (1.4f64 / 1.6).powi(2)).abs() < 1e-15);
        assert!(denser.total_reflectance() < same.total_reflectance());
        assert!(rarer.total_reflectance() > same.total_reflectance());
    }

    #[test]
    fn bad_input_is_a_typed_error() {
        let m = Medium::new(0.02, 1.5, 1.4).unwrap();
        let b = Boundary::Classical;
        for (l, name) in [(0.0, "thickness_mm"), (-1.0, "thickness_mm")] {
            match TwoLayerDiffusion::new(m, l, m, b) {
                Err(ModelError::Input(InputError::OutOfRange { name: n, .. })) => {
                    assert_eq!(n, name)
                }
                other => panic!("{l}: {other:?}"),
            }
        }
        assert!(matches!(
            TwoLayerDiffusion::new(m, f64::NAN, m, b),
            Err(ModelError::Input(InputError::NotFinite {
                name: "thickness_mm",
                ..
            }))
        ));
        let bad = Medium {
            sigma_a_per_mm: -0.1,
            ..m
        };
        let e = TwoLayerDiffusion::new(m, 1.0, bad, b).unwrap_err();
        assert!(e.to_string().contains("sigma_a_per_mm"), "{e}");
        let e = TwoLayerDiffusion::new(Medium { eta: 3.0, ..m }, 1.0, m, b).unwrap_err();
        assert!(e.to_string().contains("eta"), "{e}");
    }

    fn log_uniform(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
        (lo.ln()..hi.ln()).prop_map(f64::exp)
    }

    fn skin_like() -> impl Strategy<Value = Medium> {
        (log_uniform(1e-4, 2.0), log_uniform(0.3, 10.0), 1.0..=1.5f64).prop_map(|(a, s, eta)| {
            Medium {
                sigma_a_per_mm: a,
                sigma_s_prime_per_mm: s,
                eta,
            }
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        #[test]
        fn values_are_finite_and_totals_bounded(
            top in skin_like(), bottom in skin_like(), l in log_uniform(0.01, 5.0),
            pc in any::<bool>(), k in log_uniform(1e-4, 1e3), r in log_uniform(0.01, 20.0)
        ) {
            let b = if pc { Boundary::PartialCurrent } else { Boundary::Classical };
            let tl = TwoLayerDiffusion::new(top, l, bottom, b).unwrap();
            let raw = tl.hankel(0.0);
            prop_assert!(raw.is_finite() && (0.0..=1.0).contains(&raw), "total {}", raw);
            // The exitance never exceeds the flux through the surface, nor that the source's
            // weight (diffusion conserves energy).
            let weight = if tl.source_in_top() {
                top.albedo()
            } else {
                top.albedo().max(bottom.albedo())
            };
            prop_assert!(raw <= weight * (1.0 + 1e-12), "total {} > weight {}", raw, weight);
            // R̂(k) <= R̂(0) is not asserted: R(r) itself may go negative (module docs).
            let h = tl.hankel(k);
            prop_assert!(h.is_finite() && h >= 0.0, "R̂({}) = {}", k, h);
            let p = tl.profile(r);
            prop_assert!(p.is_finite(), "R({}) = {}", r, p);
            let x = tl.line_profile(r);
            prop_assert!(x.is_finite(), "L({}) = {}", r, x);
        }
    }
}
