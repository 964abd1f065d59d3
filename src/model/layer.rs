//! Kubelka–Munk layering of totals and of profiles (pointwise in Hankel space).
//!
//! Totals, for a top layer with reflectance/transmittance R1, T1 seen from above and R1', T1'
//! seen from below, over a bottom layer R2, T2:
//!   R12 = R1 + T1·R2·T1'/(1 − R2·R1'),    T12 = T1·T2/(1 − R2·R1').
//! R1', T1' are those of the slab with its faces swapped (a source entering through its bottom
//! face); for a slab with equal faces R1' = R1 and T1' = T1.
//! Profiles: the same formula holds for every k of the Hankel transforms (convolutions become
//! products). The two-layer profile is R12(r) = R1(r) + I(r), with R1(r) from the slab's image sum
//! and I(r) the inverse Hankel transform of Î(k) = T̂1T̂1'R̂2/(1 − R̂1'R̂2), which decays in k like
//! e^{−(2(d − z_s) + l2)k}; the line profile likewise with the cosine transform.
//!
//! Thin tops. A top thinner than its transport mean free path (σ't1·d < 1) scatters only the
//! share ρ = σ't1·d of the light, as in the exact model (`layered.rs`): that share sees the
//! layered stack above, the rest reaches the bottom medium unscattered and leaves as the bottom
//! medium's own dipole against air, R̂12 = ρ·(R̂1 + Î_KM) + (1 − ρ)·R̂_dip,2 (direct part ρ·R̂1,
//! indirect the rest). The slab's thin rule alone (source clamped to its bottom face) left a
//! layer of no thickness reflecting α'·w_R/L and the stack's d → 0 limit off the bottom's own
//! reflectance (5.5× for a clear, index-matched top over a black bottom; `skinrig model
//! stress`); with the split d → 0 is the bottom's dipole, ρ = 1 at σ't1·d = 1 keeps every
//! quantity continuous, and for σ't1·d >= 1 nothing changes.
//!
//! Internal interface. Between two tissue layers the relevant index step is n1/n2, not the
//! skin/air one: [`TwoLayer::index_matched`] gives the slab's bottom face `eta` = η1/η2 and the
//! bottom dipole's top face η2/η1 (each `Medium::eta` is against air), so two layers of equal
//! index meet at η = 1 (partial-current: A = 1, c_phi = 1/4, c_flux = 1/2, no Fresnel
//! reflection; classical: A from the polynomial Fdr(1) = 0.0016, i.e. 1.003).
//! [`TwoLayer::new`] layers whatever it is given.

use super::dipole::Dipole;
use super::error::{check_within, InputError, ModelError};
use super::fresnel::BoundaryTerms;
use super::hankel::HankelQuadrature;
use super::multipole::Slab;
use super::{Boundary, Medium};

/// Totals of one layer for light arriving from above and from below.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerTotals {
    /// Reflectance for light incident from above.
    pub reflectance: f64,
    /// Transmittance for light incident from above.
    pub transmittance: f64,
    /// Reflectance for light incident from below (R').
    pub reflectance_from_below: f64,
    /// Transmittance for light incident from below (T').
    pub transmittance_from_below: f64,
}

impl LayerTotals {
    /// A layer that looks the same from both sides.
    pub fn symmetric(reflectance: f64, transmittance: f64) -> Self {
        LayerTotals {
            reflectance,
            transmittance,
            reflectance_from_below: reflectance,
            transmittance_from_below: transmittance,
        }
    }

    fn validate(&self, prefix: &'static str) -> Result<(), ModelError> {
        let names: [&'static str; 4] = match prefix {
            "top" => [
                "top.reflectance",
                "top.transmittance",
                "top.reflectance_from_below",
                "top.transmittance_from_below",
            ],
            _ => [
                "bottom.reflectance",
                "bottom.transmittance",
                "bottom.reflectance_from_below",
                "bottom.transmittance_from_below",
            ],
        };
        let vals = [
            self.reflectance,
            self.transmittance,
            self.reflectance_from_below,
            self.transmittance_from_below,
        ];
        for (n, v) in names.iter().zip(vals) {
            check_within(n, v, 0.0, 1.0)?;
        }
        Ok(())
    }
}

/// Kubelka–Munk combination of `top` over `bottom` (bottom seen from above):
/// returns (R12, T12). Fails if a value is outside [0, 1] or R2·R1' = 1 (no energy can leave).
pub fn combine_totals(top: &LayerTotals, bottom: &LayerTotals) -> Result<(f64, f64), ModelError> {
    top.validate("top")?;
    bottom.validate("bottom")?;
    let den = 1.0 - bottom.reflectance * top.reflectance_from_below;
    if den <= 0.0 {
        return Err(InputError::OutOfRange {
            name: "bottom.reflectance * top.reflectance_from_below",
            value: 1.0 - den,
            bound_kind: "less than",
            bound: 1.0,
        }
        .into());
    }
    let r = top.reflectance
        + top.transmittance * bottom.reflectance * top.transmittance_from_below / den;
    let t = top.transmittance * bottom.transmittance / den;
    Ok((r, t))
}

/// Pointwise layering in Hankel space (also valid at k = 0 for totals), symmetric top layer.
#[inline]
pub fn layer_hankel(r1: f64, t1: f64, r2: f64) -> f64 {
    r1 + t1 * t1 * r2 / (1.0 - r1 * r2)
}

/// The two-layer model the fitter matches: a multipole slab over a semi-infinite dipole.
#[derive(Debug, Clone)]
pub struct TwoLayer {
    top: Slab,
    // The top slab seen from below (closed forms only): R1', T1'.
    top_from_below: Slab,
    bottom: Dipole,
    // ρ = min(1, σ't1·d): the share of the light a thin top scatters (module docs).
    interacting: f64,
    // The bottom medium's own dipole against air, what the rest of the light sees: built only
    // for a thin top (ρ < 1), since the fit constructs a model per trial.
    bottom_alone: Option<Dipole>,
}

impl TwoLayer {
    /// Layers `top` (finite thickness) over `bottom` as given: the faces that meet keep the
    /// boundaries they were built with (see [`TwoLayer::index_matched`] for tissue on tissue).
    pub fn new(top: Slab, bottom: Dipole) -> Result<Self, ModelError> {
        if !top.thickness_mm().is_finite() {
            return Err(InputError::NotFinite {
                name: "top.thickness_mm",
                value: top.thickness_mm(),
            }
            .into());
        }
        let top_from_below = top.flipped_closed_form()?;
        let interacting = (top.medium().sigma_t_prime_per_mm() * top.thickness_mm()).min(1.0);
        let bottom_alone = if interacting < 1.0 {
            Some(Dipole::new(
                *bottom.medium(),
                top.boundary_terms().boundary,
            )?)
        } else {
            None
        };
        Ok(TwoLayer {
            top,
            top_from_below,
            bottom,
            interacting,
            bottom_alone,
        })
    }

    /// A slab of `top` over semi-infinite `bottom`, each `eta` against air: the top face sees
    /// air (η1), the interface between them the relative index η1/η2 from above and η2/η1 from
    /// below (index-matched, η = 1, when the two are equal), all with `boundary`.
    pub fn index_matched(
        top: Medium,
        thickness_mm: f64,
        bottom: Medium,
        boundary: Boundary,
    ) -> Result<Self, ModelError> {
        top.validate()?;
        bottom.validate()?;
        let slab = Slab::with_bottom_eta(
            top,
            thickness_mm,
            boundary,
            top.eta / bottom.eta,
            super::multipole::DEFAULT_TOLERANCE,
        )?;
        let terms = BoundaryTerms::new(boundary, bottom.eta / top.eta)?;
        Self::new(slab, Dipole::with_terms(bottom, terms))
    }

    /// The top slab. The stack layers its unsplit [`Slab::diffusion`] and splits a thin top's
    /// light itself ([`TwoLayer::interacting_fraction`]).
    pub fn top(&self) -> &Slab {
        &self.top
    }

    /// The bottom dipole.
    pub fn bottom(&self) -> &Dipole {
        &self.bottom
    }

    /// ρ: the share of the light the top scatters, min(1, σ't1·d) (module docs, thin tops).
    pub fn interacting_fraction(&self) -> f64 {
        self.interacting
    }

    /// R̂12(k) = ρ·(R̂1 + Î_KM) + (1 − ρ)·R̂_dip,2 (ρ = 1 unless the top is thin).
    pub fn hankel(&self, k_per_mm: f64) -> f64 {
        self.direct_hankel(k_per_mm) + self.indirect_hankel(k_per_mm)
    }

    /// The top layer's part of R̂12: ρ·R̂1(k).
    pub fn direct_hankel(&self, k_per_mm: f64) -> f64 {
        self.interacting * self.top.diffusion().hankel_reflectance(k_per_mm)
    }

    /// The light that passed the top layer: ρ·T̂1T̂1'R̂2/(1 − R̂1'R̂2) + (1 − ρ)·R̂_dip,2.
    pub fn indirect_hankel(&self, k_per_mm: f64) -> f64 {
        let t1 = self.top.diffusion().hankel_transmittance(k_per_mm);
        let r1b = self.top_from_below.diffusion().hankel_reflectance(k_per_mm);
        let t1b = self
            .top_from_below
            .diffusion()
            .hankel_transmittance(k_per_mm);
        let r2 = self.bottom.hankel(k_per_mm);
        let layered = t1 * t1b * r2 / (1.0 - r1b * r2);
        match &self.bottom_alone {
            Some(alone) => {
                self.interacting * layered + (1.0 - self.interacting) * alone.hankel(k_per_mm)
            }
            None => layered,
        }
    }

    /// ρ·R1: the top layer's total reflectance (the seed method's R_direct; R1 itself unless
    /// the top is thin).
    pub fn direct_reflectance(&self) -> f64 {
        self.direct_hankel(0.0).clamp(0.0, 1.0)
    }

    /// The top layer's part of the line profile, ρ·L1(x) (1/mm).
    pub fn direct_line_profile(&self, x_mm: f64) -> f64 {
        self.interacting * self.top.diffusion().line_reflectance(x_mm)
    }

    /// T1T1'R2/(1 − R2R1') (the seed method's R_indirect).
    pub fn indirect_reflectance(&self) -> f64 {
        self.indirect_hankel(0.0)
    }

    /// Total reflectance R12 = R1 + T1T1'R2/(1 − R2R1').
    pub fn total_reflectance(&self) -> f64 {
        self.hankel(0.0).clamp(0.0, 1.0)
    }

    fn indirect_decay_length(&self) -> f64 {
        2.0 * self.top.transmittance_decay_length_mm() + self.bottom.hankel_decay_length_mm()
    }

    /// The indirect part I(r) of the profile (1/mm²), by the inverse Hankel transform.
    pub fn indirect_profile_with(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        q.inverse_2d(
            |k| self.indirect_hankel(k),
            self.indirect_decay_length(),
            r_mm,
        )
    }

    /// Two-layer profile R12(r) (1/mm²) = ρ·R1(r) (image sum) + I(r) (transform).
    pub fn profile(&self, r_mm: f64) -> f64 {
        self.profile_with(r_mm, HankelQuadrature::standard())
    }

    /// R12(r) with a caller's quadrature (a different Ogata step).
    pub fn profile_with(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        self.interacting * self.top.diffusion().reflectance_r(r_mm)
            + self.indirect_profile_with(r_mm, q)
    }

    /// Two-layer line profile (1/mm) = ρ·L1(x) + (1/π)∫Î(k)cos(kx)dk.
    pub fn line_profile(&self, x_mm: f64) -> f64 {
        let q = HankelQuadrature::standard();
        self.direct_line_profile(x_mm)
            + q.inverse_cosine(
                |k| self.indirect_hankel(k),
                self.indirect_decay_length(),
                x_mm,
            )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn skin(b: Boundary) -> TwoLayer {
        // A 0.5 mm epidermis-like slab over a dermis-like dipole.
        let top = Slab::new(Medium::new(0.3, 4.0, 1.4).unwrap(), 0.5, b).unwrap();
        let bottom = Dipole::new(Medium::new(0.02, 1.5, 1.4).unwrap(), b).unwrap();
        TwoLayer::new(top, bottom).unwrap()
    }

    #[test]
    fn totals_follow_kubelka_munk() {
        let (r, t) = combine_totals(
            &LayerTotals::symmetric(0.3, 0.5),
            &LayerTotals::symmetric(0.6, 0.2),
        )
        .unwrap();
        assert!((r - (0.3 + 0.25 * 0.6 / (1.0 - 0.18))).abs() < 1e-15);
        assert!((t - 0.5 * 0.2 / 0.82).abs() < 1e-15);
        // Asymmetric top layer uses T1·T1' and R1'.
        let top = LayerTotals {
            reflectance: 0.3,
            transmittance: 0.5,
            reflectance_from_below: 0.1,
            transmittance_from_below: 0.4,
        };
        let (r, _) = combine_totals(&top, &LayerTotals::symmetric(0.6, 0.0)).unwrap();
        assert!((r - (0.3 + 0.5 * 0.6 * 0.4 / (1.0 - 0.06))).abs() < 1e-15);
        let e = combine_totals(&LayerTotals::symmetric(1.5, 0.0), &top).unwrap_err();
        assert!(e.to_string().contains("top.reflectance"), "{e}");
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let m = skin(b);
            let (r1, t1, r2) = (
                m.top().diffusion().total_reflectance(),
                m.top().diffusion().total_transmittance(),
                m.bottom().total_reflectance(),
            );
            let (r, _) = combine_totals(
                &LayerTotals::symmetric(r1, t1),
                &LayerTotals::symmetric(r2, 0.0),
            )
            .unwrap();
            assert!((m.total_reflectance() - r).abs() < 1e-15);
            assert!((m.direct_reflectance() + m.indirect_reflectance() - r).abs() < 1e-15);
        }
    }

    #[test]
    fn two_layer_profile_integrates_to_its_total_and_agrees_across_steps() {
        let fine = HankelQuadrature::new(0.001);
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let m = skin(b);
            for r in [0.05, 0.2, 1.0, 3.0, 10.0] {
                let a = m.profile(r);
                let c = m.profile_with(r, &fine);
                assert!(((a - c) / c).abs() < 1e-7, "{b:?} r {r}: {a} {c}");
                assert!(a > 0.0);
            }
            // Integrating the indirect profile recovers Î(0).
            let h = 1.0 / 32.0;
            let mut sum = 0.0;
            let mut t: f64 = -5.0;
            while t <= 4.0 {
                let u = std::f64::consts::FRAC_PI_2 * t.sinh();
                let r = 0.5 * u.exp();
                let w = r * std::f64::consts::FRAC_PI_2 * t.cosh();
                sum += m.indirect_profile_with(r, HankelQuadrature::standard())
                    * 2.0
                    * std::f64::consts::PI
                    * r
                    * w;
                t += h;
            }
            let want = m.indirect_reflectance();
            assert!(
                ((sum * h - want) / want).abs() < 1e-6,
                "{b:?}: {} {want}",
                sum * h
            );
        }
    }

    #[test]
    fn profile_decreases_and_line_profile_integrates_to_the_total() {
        let m = skin(Boundary::Classical);
        let mut prev = f64::INFINITY;
        for i in 0..40 {
            let r = 0.05 * 1.2f64.powi(i);
            let v = m.profile(r);
            assert!(v < prev, "not decreasing at r = {r}");
            prev = v;
        }
        let h = 1.0 / 32.0;
        let mut sum = 0.0;
        let mut t: f64 = -5.0;
        while t <= 4.0 {
            let u = std::f64::consts::FRAC_PI_2 * t.sinh();
            let x = 0.5 * u.exp();
            sum += 2.0 * m.line_profile(x) * x * std::f64::consts::FRAC_PI_2 * t.cosh();
            t += h;
        }
        let want = m.total_reflectance();
        assert!(((sum * h - want) / want).abs() < 1e-6, "{} {want}", sum * h);
    }

    #[test]
    fn identical_media_index_matched_is_close_to_the_dipole_in_total_only() {
        // Kubelka–Munk layering of diffusion profiles is not exact even for identical media:
        // light crossing the interface re-enters layer 2 as a pencil source at depth l2 and the
        // slab's extrapolated bottom face acts as a sink. With the matched interface the total
        // is within 3.5 % of the dipole (air-faced: up to +28 %), but the profile beyond 2 mm
        // stays 4…63 % low (see docs/models.md), so only the total is asserted here.
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, d) in &[
                (0.032, 0.74, 0.5),
                (0.3, 4.0, 0.5),
                (0.02, 1.5, 1.0),
                (0.1, 2.0, 0.2),
            ] {
                let m = Medium::new(sa, ss, 1.3).unwrap();
                let tl = TwoLayer::index_matched(m, d, m, b).unwrap();
                assert_eq!(tl.top().bottom_boundary_terms().eta, 1.0);
                assert_eq!(tl.bottom().boundary_terms().eta, 1.0);
                // The air-faced layering (`TwoLayer::new` of two `::new` layers) is +1…+28 %
                // off here, so this bound fails for it in six of the eight cases.
                let w = Dipole::new(m, b).unwrap().total_reflectance();
                let matched = (tl.total_reflectance() - w) / w;
                assert!(matched.abs() < 0.035, "{b:?} {sa} {ss} {d}: {matched}");
            }
        }
    }

    #[test]
    fn index_matched_interface_uses_the_relative_index() {
        let top = Medium::new(0.3, 4.0, 1.4).unwrap();
        let bottom = Medium::new(0.02, 1.5, 1.3).unwrap();
        let tl = TwoLayer::index_matched(top, 0.5, bottom, Boundary::PartialCurrent).unwrap();
        assert!((tl.top().bottom_boundary_terms().eta - 1.4 / 1.3).abs() < 1e-15);
        assert!((tl.bottom().boundary_terms().eta - 1.3 / 1.4).abs() < 1e-15);
        assert_eq!(tl.top().boundary_terms().eta, 1.4);
        // Equal faces: R1' = R1, T1' = T1, so Î is T̂1²R̂2/(1 − R̂1R̂2) as before.
        let m = skin(Boundary::PartialCurrent);
        for k in [0.0, 1.0, 10.0] {
            let (r1, t1, r2) = (
                m.top().diffusion().hankel_reflectance(k),
                m.top().diffusion().hankel_transmittance(k),
                m.bottom().hankel(k),
            );
            assert_eq!(m.hankel(k), r1 + t1 * t1 * r2 / (1.0 - r1 * r2));
        }
        // The indirect profile still integrates to Î(0) with unequal faces.
        let q = HankelQuadrature::standard();
        let h = 1.0 / 32.0;
        let mut sum = 0.0;
        let mut t: f64 = -5.0;
        while t <= 4.0 {
            let u = std::f64::consts::FRAC_PI_2 * t.sinh();
            let r = 0.5 * u.exp();
            let w = r * std::f64::consts::FRAC_PI_2 * t.cosh();
            sum += tl.indirect_profile_with(r, q) * 2.0 * std::f64::consts::PI * r * w;
            t += h;
        }
        let want = tl.indirect_reflectance();
        assert!(((sum * h - want) / want).abs() < 1e-6, "{} {want}", sum * h);
    }

    /// A vanishing top leaves the bottom medium's own dipole against air; the split into the
    /// top's share is continuous where the top stops being thin, and direct + indirect is the
    /// whole.
    #[test]
    fn a_vanishing_top_leaves_the_bottom_dipole_and_the_split_is_continuous() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for (top, bottom) in [
                (Medium::new(0.3, 4.0, 1.4), Medium::new(0.03, 1.5, 1.4)),
                (Medium::new(1e-6, 1e4, 1.0), Medium::new(1.0, 1.0, 1.0)),
                (Medium::new(0.01, 1.0, 1.4), Medium::new(0.5, 2.0, 1.3)),
            ] {
                let (top, bottom) = (top.unwrap(), bottom.unwrap());
                let alone = Dipole::new(bottom, b).unwrap();
                let l1 = top.mean_free_path_mm();
                let tl = TwoLayer::index_matched(top, 1e-9 * l1, bottom, b).unwrap();
                assert!(tl.interacting_fraction() < 1e-8);
                for k in [0.0, 0.3, 3.0, 30.0] {
                    let (got, want) = (tl.hankel(k), alone.hankel(k));
                    // The top's share ρ < 1e-8 keeps its own reflectance: ~ρ off, absolutely.
                    assert!(
                        (got - want).abs() <= 1e-8 * want + 2e-9,
                        "{b:?} {top:?} k {k}: {got} vs the bottom alone {want}"
                    );
                    let parts = tl.direct_hankel(k) + tl.indirect_hankel(k);
                    assert!((parts - got).abs() <= 1e-15 * got.max(1e-300));
                }
                // Off x = 0: the top's share is a spike of weight ρ·R1 and width ~d there,
                // whose height does not vanish with d (its weight does).
                for x in [0.05, 0.5, 2.0] {
                    let (got, want) = (tl.line_profile(x), alone.line_profile(x));
                    assert!(
                        (got - want).abs() <= 1e-6 * want,
                        "{b:?} x {x}: {got} vs {want}"
                    );
                }
                let below = TwoLayer::index_matched(top, l1 * (1.0 - 1e-10), bottom, b).unwrap();
                let above = TwoLayer::index_matched(top, l1 * (1.0 + 1e-10), bottom, b).unwrap();
                assert!(below.interacting_fraction() < 1.0);
                assert_eq!(above.interacting_fraction(), 1.0);
                for k in [0.0, 1.0, 10.0] {
                    let (x, y) = (below.hankel(k), above.hankel(k));
                    assert!((x - y).abs() <= 1e-6 * y, "{b:?} k {k}: {x} vs {y}");
                }
            }
        }
    }
}
