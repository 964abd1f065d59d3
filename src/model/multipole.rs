//! The multipole model of a slab (Donner & Jensen 2005), thickness d, with its own boundary on
//! each face: the top face has the medium's `eta` against what lies above, the bottom face a
//! `bottom_eta` against what lies below (equal to `eta` for a free slab; 1 for an index-matched
//! interface to a further tissue layer). Each face has its own extrapolation distance z_b,top,
//! z_b,bot (and its own exitance weights c_phi, c_flux).
//!
//! Images of the source at depth z_s with period P = 2(d + z_b,top + z_b,bot), i = −n…n:
//!   real    z_{r,i} = iP + z_s,          virtual z_{v,i} = iP − z_s − 2z_b,top
//! R(r) sums the dipole kernels of all of them on the top face; T(r) the same with depths
//! measured from the bottom face (z → d − z). i = 0 alone is the dipole.
//!
//! Hankel space and totals use the exact infinite sum, which is the Dirichlet Green's function of
//! the extrapolated slab [−z_b,top, d + z_b,bot]; written with negative exponents only (no
//! sinh/cosh), with L = d + z_b,top + z_b,bot, w_R = d + z_b,bot − z_s, w_T = z_s + z_b,top,
//! s = √(σtr² + k²):
//!   Ĵ_R = (α'/2)e^{−s z_s}(1 + e^{−2sz_b,top})·M(w_R),
//!   φ̂_R = (α'/2D)e^{−s z_s}(1 − e^{−2sz_b,top})/s·M(w_R),
//!   Ĵ_T = (α'/2)e^{−s(d−z_s)}(1 + e^{−2sz_b,bot})·M(w_T), φ̂_T likewise with z_b,bot,
//!   M(w) = (1 − e^{−2sw})/(1 − e^{−2sL}).
//! Every factor is positive, so R̂, T̂ > 0 and totals lie in [0, 1]; without absorption
//! R + T = (w_R + w_T)/L = 1 whatever the two faces.
//!
//! Number of pairs. The spatial sums are cut at the smallest n for which a rigorous bound on
//! the remaining terms, for every r, is at most `tolerance`·S with S the dipole peak R_dip(0) of the
//! same medium (see [`Slab::truncation_bound`] and `docs/models.md` for the bound).
//!
//! Thin slabs (l = 1/σ't > d). The real source would lie below the bottom face and the standard
//! model gives T < 0 (its total T jumps by −α' when l crosses d). Here the source depth is
//! z_s = min(l, d): identical to Donner & Jensen for l <= d, continuous in every parameter, and the
//! source stays inside the slab so that R̂, T̂ > 0 and R + T = 1 without absorption. For l > d the
//! source sits on the bottom face: part of T is then an on-axis delta (weight
//! [`SlabDiffusion::transmittance_on_axis`], included in totals, Hankel forms and layering, excluded from
//! T(r) and line profiles at r, x > 0), and with the partial-current boundary T(r) has an
//! integrable 1/r singularity at r = 0 (T(0) = +∞). Diffusion theory does not hold there; the
//! rule only keeps the model defined and continuous. [`Slab::is_thin`] reports the regime.
//!
//! The lone slab's results split a thin slab's light as the two-layer stacks split a thin
//! top's (`layer.rs`, `layered.rs`): only the share ρ = min(1, σ't·d) scatters and sees the
//! diffusion solution above, the rest passes unscattered. [`Slab`]'s values are therefore
//! R = ρ·R_diffusion (totals, Hankel forms, profiles) and T = ρ·T_diffusion + (1 − ρ), the
//! unscattered share an on-axis part of T (in T̂(k) for every k and in
//! [`Slab::transmittance_on_axis`], not in T(r) or line profiles at r, x > 0). A slab of no
//! thickness then reflects nothing and transmits everything, ρ = 1 at σ't·d = 1 keeps every value
//! continuous, and for σ't·d >= 1 nothing changes. A stack applies its own split to its top, so
//! it layers the unsplit solution, [`Slab::diffusion`].

use super::dipole::Dipole;
use super::error::{check_above, check_within, ModelError, NumericalError};
use super::fresnel::BoundaryTerms;
use super::hankel::HankelQuadrature;
use super::kernel;
use super::special::one_minus_exp_over;
use super::{Boundary, Medium};
use std::f64::consts::PI;

/// Default tolerance of [`Slab::new`].
pub const DEFAULT_TOLERANCE: f64 = 1e-6;
/// Most image pairs a slab may need.
pub const MAX_PAIRS: usize = 10_000_000;

/// Which face of the slab a quantity refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Face {
    Top,
    Bottom,
}

/// A validated slab with its image geometry and pair count precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct Slab {
    medium: Medium,
    terms: BoundaryTerms,
    terms_bottom: BoundaryTerms,
    thickness: f64,
    tolerance: f64,
    pairs: usize,
    bound: f64,
    albedo: f64,
    sigma_tr: f64,
    diffusion: f64,
    z_s: f64,
    z_b: f64,
    z_b_bottom: f64,
    period: f64,
    scale: f64,
    // ρ = min(1, σ't·d): the share of the light the slab scatters (module docs).
    interacting: f64,
}

/// The diffusion solution of a [`Slab`] without the thin-layer split: what a stack layers, since
/// the stacks split a thin top's light themselves (module docs). For σ't·d >= 1 its values are
/// the slab's.
#[derive(Debug, Clone, Copy)]
pub struct SlabDiffusion<'a>(&'a Slab);

impl Slab {
    /// A slab of `thickness_mm` (> 0, may be +∞) with [`DEFAULT_TOLERANCE`].
    pub fn new(medium: Medium, thickness_mm: f64, boundary: Boundary) -> Result<Self, ModelError> {
        Self::with_tolerance(medium, thickness_mm, boundary, DEFAULT_TOLERANCE)
    }

    /// A slab whose spatial profiles are truncated at `tolerance` ∈ [1e-15, 0.1] (relative to the
    /// dipole peak R_dip(0), for every r).
    pub fn with_tolerance(
        medium: Medium,
        thickness_mm: f64,
        boundary: Boundary,
        tolerance: f64,
    ) -> Result<Self, ModelError> {
        medium.validate()?;
        let terms = BoundaryTerms::new(boundary, medium.eta)?;
        Self::with_terms(medium, thickness_mm, terms, tolerance)
    }

    /// A slab whose bottom face has its own relative index `bottom_eta` = n_slab/n_below
    /// (same boundary variant as the top): 1.0 for an index-matched interface to a further
    /// layer. [`Slab::new`] is this with `bottom_eta` = `medium.eta`.
    pub fn with_bottom_eta(
        medium: Medium,
        thickness_mm: f64,
        boundary: Boundary,
        bottom_eta: f64,
        tolerance: f64,
    ) -> Result<Self, ModelError> {
        medium.validate()?;
        let terms = BoundaryTerms::new(boundary, medium.eta)?;
        let bottom_eta = check_within(
            "bottom_eta",
            bottom_eta,
            super::fresnel::ETA_MIN,
            super::fresnel::ETA_MAX,
        )?;
        let bottom = BoundaryTerms::new(boundary, bottom_eta)?;
        Self::build(medium, thickness_mm, terms, bottom, tolerance, true)
    }

    pub(crate) fn with_terms(
        medium: Medium,
        thickness_mm: f64,
        terms: BoundaryTerms,
        tolerance: f64,
    ) -> Result<Self, ModelError> {
        Self::build(medium, thickness_mm, terms, terms, tolerance, true)
    }

    /// The same slab seen from below: faces swapped (the source then enters through the old
    /// bottom face). Closed forms only; for layering light that comes back up into the slab.
    pub(crate) fn flipped_closed_form(&self) -> Result<Self, ModelError> {
        Self::build(
            self.medium,
            self.thickness,
            self.terms_bottom,
            self.terms,
            0.1,
            false,
        )
    }

    /// The slab's closed forms only (totals, Hankel): no pair search; spatial sums would use
    /// the dipole alone. For the inversions, which evaluate totals many times. The bottom face
    /// has its own terms (equal to `terms` for a slab in air, those of an interface for a slab
    /// on a further layer).
    pub(crate) fn closed_form_only(
        medium: Medium,
        thickness_mm: f64,
        terms: BoundaryTerms,
        terms_bottom: BoundaryTerms,
    ) -> Result<Self, ModelError> {
        Self::build(medium, thickness_mm, terms, terms_bottom, 0.1, false)
    }

    fn build(
        medium: Medium,
        thickness_mm: f64,
        terms: BoundaryTerms,
        terms_bottom: BoundaryTerms,
        tolerance: f64,
        count_pairs: bool,
    ) -> Result<Self, ModelError> {
        let d = check_above("thickness_mm", thickness_mm, 0.0, true)?;
        let tolerance = check_within("tolerance", tolerance, 1e-15, 0.1)?;
        let diffusion = medium.diffusion_mm();
        let z_b = 2.0 * terms.a * diffusion;
        let z_b_bottom = 2.0 * terms_bottom.a * diffusion;
        let l = medium.mean_free_path_mm();
        let z_s = l.min(d);
        let albedo = medium.albedo();
        let sigma_tr = medium.sigma_tr_per_mm();
        let mut slab = Slab {
            medium,
            terms,
            terms_bottom,
            thickness: d,
            tolerance,
            pairs: 0,
            bound: 0.0,
            albedo,
            sigma_tr,
            diffusion,
            z_s,
            z_b,
            z_b_bottom,
            period: 2.0 * (d + z_b + z_b_bottom),
            scale: 0.0,
            interacting: (medium.sigma_t_prime_per_mm() * d).min(1.0),
        };
        let zv = z_s + 2.0 * z_b;
        let s = sigma_tr;
        slab.scale = albedo / (4.0 * PI)
            * (terms.c_flux * (kernel::flux(z_s, 0.0, s) + kernel::flux(zv, 0.0, s))
                + terms.c_phi / diffusion * kernel::fluence_difference(z_s, zv, 0.0, s));
        if !count_pairs || d.is_infinite() || slab.scale == 0.0 {
            return Ok(slab);
        }
        let target = tolerance * slab.scale;
        if slab.tail_bound(0) <= target {
            slab.bound = slab.tail_bound(0);
            return Ok(slab);
        }
        // Exponential search, then bisection, on the monotone bound.
        let mut hi = 1usize;
        while slab.tail_bound(hi) > target {
            if hi >= MAX_PAIRS {
                return Err(NumericalError::TooManyImagePairs {
                    cap: MAX_PAIRS,
                    tolerance,
                    thickness_mm: d,
                    sigma_tr_per_mm: sigma_tr,
                }
                .into());
            }
            hi = (hi * 2).min(MAX_PAIRS);
        }
        let mut lo = hi / 2; // bound(lo) > target (or lo = 0, checked above)
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if slab.tail_bound(mid) > target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        slab.pairs = hi;
        slab.bound = slab.tail_bound(hi);
        Ok(slab)
    }

    /// Bound on |R_n(r) − R_∞(r)| and |T_n(r) − T_∞(r)| over all r for n pairs.
    ///
    /// Grouping the terms of i and −i, each group is a first difference of the flux kernel f
    /// (or a second difference of the fluence kernel g) across the offsets c1, c2 of the face;
    /// |∂f/∂z| and |∂²g/∂z²| are both at most B(ρ) = e^{−σρ}(3 + 3σρ + σ²ρ²)/ρ³, decreasing, and
    /// ρ >= iP − c_max. The sum over i > n is at most B(z1) + ∫_{z1}^∞ B/P with
    /// z1 = (n+1)P − c_max and ∫_{z1}^∞ B <= e^{−σz1}(2 + σz1)/z1².
    fn tail_bound(&self, n: usize) -> f64 {
        let mut worst: f64 = 0.0;
        for face in [Face::Top, Face::Bottom] {
            let (c1, c2) = self.offsets(face);
            let cmax = c1.abs().max(c2.abs());
            let z1 = (n as f64 + 1.0) * self.period - cmax;
            let s = self.sigma_tr;
            let sz = s * z1;
            let e = (-sz).exp();
            let b = e * (3.0 + 3.0 * sz + sz * sz) / (z1 * z1 * z1);
            let integral = e * (2.0 + sz) / (z1 * z1) / self.period;
            let sum = b + integral;
            let flux = self.albedo / (4.0 * PI) * 2.0 * (c1.abs() + c2.abs()) * sum;
            let fluence = self.albedo / (4.0 * PI * self.diffusion) * (c1 * c1 + c2 * c2) * sum;
            let t = self.face_terms(face);
            worst = worst.max(t.c_flux * flux + t.c_phi * fluence);
        }
        worst
    }

    /// The exitance weights of a face.
    fn face_terms(&self, face: Face) -> &BoundaryTerms {
        match face {
            Face::Top => &self.terms,
            Face::Bottom => &self.terms_bottom,
        }
    }

    /// The extrapolation distance of a face (mm).
    fn face_z_b(&self, face: Face) -> f64 {
        match face {
            Face::Top => self.z_b,
            Face::Bottom => self.z_b_bottom,
        }
    }

    /// Offsets (real, virtual) of the image lattice seen from a face, depths positive inwards.
    /// From the bottom the lattice is the same (z → d − z), so both virtual offsets carry
    /// z_b,top; the bottom's own z_b,bot enters through the period.
    fn offsets(&self, face: Face) -> (f64, f64) {
        match face {
            Face::Top => (self.z_s, -self.z_s - 2.0 * self.z_b),
            Face::Bottom => (
                self.thickness - self.z_s,
                self.thickness + self.z_s + 2.0 * self.z_b,
            ),
        }
    }

    /// The medium.
    pub fn medium(&self) -> &Medium {
        &self.medium
    }

    /// The boundary terms of the top face.
    pub fn boundary_terms(&self) -> &BoundaryTerms {
        &self.terms
    }

    /// The boundary terms of the bottom face (equal to the top's unless built with
    /// [`Slab::with_bottom_eta`]).
    pub fn bottom_boundary_terms(&self) -> &BoundaryTerms {
        &self.terms_bottom
    }

    /// Thickness d (mm).
    pub fn thickness_mm(&self) -> f64 {
        self.thickness
    }

    /// The requested tolerance.
    pub fn tolerance(&self) -> f64 {
        self.tolerance
    }

    /// Number of image pairs n used by the spatial profiles (i = −n…n).
    pub fn pairs(&self) -> usize {
        self.pairs
    }

    /// The certified bound on the truncation error of the diffusion solution's R(r) and T(r)
    /// (1/mm², absolute; the slab's own, ρ times those, are within ρ times it), at most
    /// `tolerance`·[`Slab::scale`].
    pub fn truncation_bound(&self) -> f64 {
        self.bound
    }

    /// The scale S = R_dip(0) the tolerance is relative to (1/mm²).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Reduced albedo α'.
    pub fn albedo(&self) -> f64 {
        self.albedo
    }

    /// σtr (1/mm).
    pub fn sigma_tr_per_mm(&self) -> f64 {
        self.sigma_tr
    }

    /// Depth of the real source, min(l, d) (mm).
    pub fn source_depth_mm(&self) -> f64 {
        self.z_s
    }

    /// Extrapolation distance z_b of the top face (mm).
    pub fn z_b_mm(&self) -> f64 {
        self.z_b
    }

    /// Extrapolation distance z_b of the bottom face (mm).
    pub fn z_b_bottom_mm(&self) -> f64 {
        self.z_b_bottom
    }

    /// Whether the slab is in the thin regime l > d, σ't·d < 1 (see the module docs): outside
    /// diffusion theory, its values those of the thin-layer split.
    pub fn is_thin(&self) -> bool {
        self.medium.mean_free_path_mm() > self.thickness
    }

    fn image_sum(&self, face: Face, r: f64, n: usize) -> f64 {
        if self.thickness.is_infinite() && face == Face::Bottom {
            return 0.0;
        }
        let (c1, c2) = self.offsets(face);
        let s = self.sigma_tr;
        let p = self.period;
        let terms = self.face_terms(face);
        let use_flux = terms.c_flux != 0.0;
        let use_phi = terms.c_phi != 0.0;
        let term = |z1: f64, z2: f64| -> (f64, f64) {
            let j = if use_flux {
                kernel::flux(z1, r, s) - kernel::flux(z2, r, s)
            } else {
                0.0
            };
            let g = if use_phi {
                kernel::fluence_difference(z1, z2, r, s)
            } else {
                0.0
            };
            (j, g)
        };
        let (mut j, mut g) = term(c1, c2);
        let (mut jt, mut gt) = (0.0, 0.0);
        if self.thickness.is_finite() {
            for i in 1..=n {
                let a = i as f64 * p;
                let (j1, g1) = term(a + c1, a + c2);
                let (j2, g2) = term(-a + c1, -a + c2);
                jt += j1 + j2;
                gt += g1 + g2;
            }
        }
        j += jt;
        g += gt;
        let mut out = 0.0;
        if use_flux {
            out += terms.c_flux * self.albedo / (4.0 * PI) * j;
        }
        if use_phi {
            out += terms.c_phi * self.albedo / (4.0 * PI * self.diffusion) * g;
        }
        out
    }

    /// M(w)-type factor of the closed form: everything but the leading e^{−s c}(…) dipole part.
    fn hankel_factor(&self, face: Face, s: f64) -> f64 {
        if self.thickness.is_infinite() {
            return match face {
                Face::Top => 1.0,
                Face::Bottom => 0.0,
            };
        }
        let l = self.thickness + self.z_b + self.z_b_bottom;
        let w = match face {
            Face::Top => self.thickness + self.z_b_bottom - self.z_s,
            Face::Bottom => self.z_s + self.z_b,
        };
        (w * one_minus_exp_over(2.0 * s * w)) / (l * one_minus_exp_over(2.0 * s * l))
    }

    /// The semi-infinite dipole part seen from a face (source depth c, image c + 2z_b of that
    /// face) in Hankel space, that face's boundary weights applied.
    fn hankel_leading(&self, face: Face, s: f64) -> f64 {
        let c = self.offsets(face).0;
        let e = (-c * s).exp();
        let z_b = self.face_z_b(face);
        let terms = self.face_terms(face);
        let x = 2.0 * z_b * s;
        let mut out = 0.0;
        if terms.c_flux != 0.0 {
            out += terms.c_flux * 0.5 * self.albedo * e * (1.0 + (-x).exp());
        }
        if terms.c_phi != 0.0 {
            out += terms.c_phi * 0.5 * self.albedo / self.diffusion
                * e
                * 2.0
                * z_b
                * one_minus_exp_over(x);
        }
        out
    }

    fn hankel_face(&self, face: Face, k: f64) -> f64 {
        if self.thickness.is_infinite() && face == Face::Bottom {
            return 0.0;
        }
        // √(σtr² + k²) without `hypot`: its overflow guard costs as much as the rest of the
        // evaluation, and σtr, k here are far from overflow (the fit evaluates this per k node).
        let s = (self.sigma_tr * self.sigma_tr + k * k).sqrt();
        self.hankel_leading(face, s) * self.hankel_factor(face, s)
    }

    /// Hankel part minus its leading dipole: leading·(M − 1), M − 1 written without cancellation.
    fn hankel_remainder(&self, face: Face, k: f64) -> f64 {
        if self.thickness.is_infinite() {
            return 0.0;
        }
        let s = self.sigma_tr.hypot(k);
        let l = self.thickness + self.z_b + self.z_b_bottom;
        let w_r = self.thickness + self.z_b_bottom - self.z_s;
        let w_t = self.z_s + self.z_b;
        // M_R − 1 = −e^{−2s w_R}(1 − e^{−2s w_T})/(1 − e^{−2sL}); M_T − 1 swaps w_R and w_T.
        let (w_exp, w_num) = match face {
            Face::Top => (w_r, w_t),
            Face::Bottom => (w_t, w_r),
        };
        let m1 = -(-2.0 * s * w_exp).exp() * (w_num * one_minus_exp_over(2.0 * s * w_num))
            / (l * one_minus_exp_over(2.0 * s * l));
        self.hankel_leading(face, s) * m1
    }

    /// Decay length (in k) of [`Self::hankel_remainder`]: the nearest image not in the leading
    /// dipole.
    fn remainder_decay_length(&self, face: Face) -> f64 {
        match face {
            Face::Top => 2.0 * self.thickness + 2.0 * self.z_b_bottom - self.z_s,
            Face::Bottom => self.thickness + self.z_s + 2.0 * self.z_b,
        }
    }

    fn leading_line(&self, face: Face, x: f64) -> f64 {
        let c = self.offsets(face).0;
        let zv = c + 2.0 * self.face_z_b(face);
        let s = self.sigma_tr;
        let terms = self.face_terms(face);
        let mut out = 0.0;
        if terms.c_flux != 0.0 {
            out += terms.c_flux * self.albedo / (4.0 * PI)
                * (kernel::line_flux(c, x, s) + kernel::line_flux(zv, x, s));
        }
        if terms.c_phi != 0.0 {
            out += terms.c_phi * self.albedo / (4.0 * PI * self.diffusion)
                * kernel::line_fluence_difference(c, zv, x, s);
        }
        out
    }

    fn line_face(&self, face: Face, x: f64, q: &HankelQuadrature) -> f64 {
        if self.thickness.is_infinite() && face == Face::Bottom {
            return 0.0;
        }
        let lead = self.leading_line(face, x);
        if self.thickness.is_infinite() {
            return lead;
        }
        let len = self.remainder_decay_length(face);
        lead + q.inverse_cosine(|k| self.hankel_remainder(face, k), len, x)
    }

    fn as_dipole_leading_r(&self, face: Face, r: f64) -> f64 {
        let c = self.offsets(face).0;
        let zv = c + 2.0 * self.face_z_b(face);
        let s = self.sigma_tr;
        let terms = self.face_terms(face);
        let mut out = 0.0;
        if terms.c_flux != 0.0 {
            out += terms.c_flux * self.albedo / (4.0 * PI)
                * (kernel::flux(c, r, s) + kernel::flux(zv, r, s));
        }
        if terms.c_phi != 0.0 {
            out += terms.c_phi * self.albedo / (4.0 * PI * self.diffusion)
                * kernel::fluence_difference(c, zv, r, s);
        }
        out
    }

    fn line_images(&self, face: Face, x: f64, n: usize) -> f64 {
        let (c1, c2) = self.offsets(face);
        let s = self.sigma_tr;
        let p = self.period;
        let nn = if self.thickness.is_finite() {
            n as i64
        } else {
            0
        };
        if self.thickness.is_infinite() && face == Face::Bottom {
            return 0.0;
        }
        let terms = self.face_terms(face);
        let mut j = 0.0;
        let mut g = 0.0;
        for i in -nn..=nn {
            let a = i as f64 * p;
            if terms.c_flux != 0.0 {
                j += kernel::line_flux(a + c1, x, s) - kernel::line_flux(a + c2, x, s);
            }
            if terms.c_phi != 0.0 {
                g += kernel::line_fluence_difference(a + c1, a + c2, x, s);
            }
        }
        terms.c_flux * self.albedo / (4.0 * PI) * j
            + terms.c_phi * self.albedo / (4.0 * PI * self.diffusion) * g
    }

    /// The semi-infinite dipole of the same medium and top boundary.
    pub fn as_dipole(&self) -> Dipole {
        Dipole::with_terms(self.medium, self.terms)
    }

    /// Decay length of T̂(k) in k (mm); 0 on the thin regime's on-axis source.
    pub(crate) fn transmittance_decay_length_mm(&self) -> f64 {
        self.thickness - self.z_s
    }

    /// ρ = min(1, σ't·d): the share of the light the slab scatters (module docs); 1 unless
    /// [`Slab::is_thin`].
    pub fn interacting_fraction(&self) -> f64 {
        self.interacting
    }

    /// The unsplit diffusion solution, which the two-layer stacks layer.
    pub fn diffusion(&self) -> SlabDiffusion<'_> {
        SlabDiffusion(self)
    }

    /// Scattered share of a reflectance-type value: ρ·v.
    fn scattered(&self, v: f64) -> f64 {
        self.interacting * v
    }

    /// A transmittance-type value with the unscattered share added on axis: ρ·v + (1 − ρ).
    fn passed(&self, v: f64) -> f64 {
        self.interacting * v + (1.0 - self.interacting)
    }

    /// Weight of the on-axis part of T: the unscattered share 1 − ρ plus ρ times the diffusion
    /// solution's delta, [`SlabDiffusion::transmittance_on_axis`].
    pub fn transmittance_on_axis(&self) -> f64 {
        self.passed(self.diffusion().transmittance_on_axis())
    }

    /// R(r) = ρ·[`SlabDiffusion::reflectance_r`] (1/mm²).
    pub fn reflectance_r(&self, r_mm: f64) -> f64 {
        self.scattered(self.diffusion().reflectance_r(r_mm))
    }

    /// T(r) = ρ·[`SlabDiffusion::transmittance_r`] (1/mm²), r > 0: excludes the on-axis part.
    pub fn transmittance_r(&self, r_mm: f64) -> f64 {
        self.scattered(self.diffusion().transmittance_r(r_mm))
    }

    /// ρ·[`SlabDiffusion::reflectance_r_with_pairs`] (for convergence checks).
    pub fn reflectance_r_with_pairs(&self, r_mm: f64, pairs: usize) -> f64 {
        self.scattered(self.diffusion().reflectance_r_with_pairs(r_mm, pairs))
    }

    /// ρ·[`SlabDiffusion::transmittance_r_with_pairs`].
    pub fn transmittance_r_with_pairs(&self, r_mm: f64, pairs: usize) -> f64 {
        self.scattered(self.diffusion().transmittance_r_with_pairs(r_mm, pairs))
    }

    /// R̂(k) = ρ·[`SlabDiffusion::hankel_reflectance`]; R̂(0) is the total reflectance.
    pub fn hankel_reflectance(&self, k_per_mm: f64) -> f64 {
        self.scattered(self.diffusion().hankel_reflectance(k_per_mm))
    }

    /// T̂(k) = ρ·[`SlabDiffusion::hankel_transmittance`] + (1 − ρ); T̂(0) is the total
    /// transmittance.
    pub fn hankel_transmittance(&self, k_per_mm: f64) -> f64 {
        self.passed(self.diffusion().hankel_transmittance(k_per_mm))
    }

    /// ρ·[`SlabDiffusion::hankel_reflectance_with_pairs`] (for convergence checks).
    pub fn hankel_reflectance_with_pairs(&self, k_per_mm: f64, pairs: usize) -> f64 {
        self.scattered(
            self.diffusion()
                .hankel_reflectance_with_pairs(k_per_mm, pairs),
        )
    }

    /// Total reflectance (closed form), in [0, 1]; 0 in the limit d → 0.
    pub fn total_reflectance(&self) -> f64 {
        self.hankel_reflectance(0.0).clamp(0.0, 1.0)
    }

    /// Total transmittance (closed form, diffuse and on-axis parts), in [0, 1]; 1 in the limit
    /// d → 0.
    pub fn total_transmittance(&self) -> f64 {
        self.hankel_transmittance(0.0).clamp(0.0, 1.0)
    }

    /// ρ·[`SlabDiffusion::reflectance_r_via_transform`]: the reference for the image sum.
    pub fn reflectance_r_via_transform(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        self.scattered(self.diffusion().reflectance_r_via_transform(r_mm, q))
    }

    /// ρ·[`SlabDiffusion::transmittance_r_via_transform`].
    pub fn transmittance_r_via_transform(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        self.scattered(self.diffusion().transmittance_r_via_transform(r_mm, q))
    }

    /// Line reflectance L_R(x) = ρ·[`SlabDiffusion::line_reflectance`] (1/mm).
    pub fn line_reflectance(&self, x_mm: f64) -> f64 {
        self.scattered(self.diffusion().line_reflectance(x_mm))
    }

    /// Line transmittance L_T(x) = ρ·[`SlabDiffusion::line_transmittance`] (1/mm), x > 0:
    /// excludes the on-axis part.
    pub fn line_transmittance(&self, x_mm: f64) -> f64 {
        self.scattered(self.diffusion().line_transmittance(x_mm))
    }

    /// ρ·[`SlabDiffusion::line_reflectance_with_pairs`] (for checks only).
    pub fn line_reflectance_with_pairs(&self, x_mm: f64, pairs: usize) -> f64 {
        self.scattered(self.diffusion().line_reflectance_with_pairs(x_mm, pairs))
    }

    /// ρ·[`SlabDiffusion::line_transmittance_with_pairs`] (for checks only).
    pub fn line_transmittance_with_pairs(&self, x_mm: f64, pairs: usize) -> f64 {
        self.scattered(self.diffusion().line_transmittance_with_pairs(x_mm, pairs))
    }
}

impl SlabDiffusion<'_> {
    /// The slab.
    pub fn slab(&self) -> &Slab {
        self.0
    }

    /// Weight of the on-axis delta in T (a source on the bottom face): nonzero only when thin.
    pub fn transmittance_on_axis(&self) -> f64 {
        if self.0.thickness.is_finite() && self.0.thickness - self.0.z_s == 0.0 {
            0.5 * self.0.albedo * self.0.terms_bottom.c_flux
        } else {
            0.0
        }
    }

    /// Reflectance profile R(r) (1/mm²), truncated at [`Slab::pairs`] pairs. Not clamped: within
    /// the truncation bound of the exact (positive) series.
    pub fn reflectance_r(&self, r_mm: f64) -> f64 {
        self.0.image_sum(Face::Top, r_mm.abs(), self.0.pairs)
    }

    /// Transmittance profile T(r) (1/mm²) at the bottom face, [`Slab::pairs`] pairs; excludes the
    /// on-axis delta of the thin regime.
    pub fn transmittance_r(&self, r_mm: f64) -> f64 {
        self.0.image_sum(Face::Bottom, r_mm.abs(), self.0.pairs)
    }

    /// R(r) with an explicit number of pairs (for convergence checks).
    pub fn reflectance_r_with_pairs(&self, r_mm: f64, pairs: usize) -> f64 {
        self.0.image_sum(Face::Top, r_mm.abs(), pairs)
    }

    /// T(r) with an explicit number of pairs.
    pub fn transmittance_r_with_pairs(&self, r_mm: f64, pairs: usize) -> f64 {
        self.0.image_sum(Face::Bottom, r_mm.abs(), pairs)
    }

    /// R̂(k) (exact infinite series); R̂(0) is the total reflectance.
    pub fn hankel_reflectance(&self, k_per_mm: f64) -> f64 {
        self.0.hankel_face(Face::Top, k_per_mm)
    }

    /// T̂(k) (exact, including the thin regime's on-axis part); T̂(0) is the total transmittance.
    pub fn hankel_transmittance(&self, k_per_mm: f64) -> f64 {
        self.0.hankel_face(Face::Bottom, k_per_mm)
    }

    /// R̂(k) summed over i = −n…n images in Hankel space (for convergence checks; the sum
    /// converges slowly for thin weakly absorbing slabs, which is why the totals use the
    /// closed form).
    pub fn hankel_reflectance_with_pairs(&self, k_per_mm: f64, pairs: usize) -> f64 {
        let s = self.0.sigma_tr.hypot(k_per_mm);
        let (c1, c2) = self.0.offsets(Face::Top);
        let p = if self.0.thickness.is_finite() {
            self.0.period
        } else {
            f64::INFINITY
        };
        let signed = |z: f64| -> f64 {
            if z >= 0.0 {
                (-z * s).exp()
            } else {
                -(z * s).exp()
            }
        };
        // (e^{−|z1|s} − e^{−|z2|s})/s without the 0/0 at s = 0.
        let fl_diff_over_s = |z1: f64, z2: f64| -> f64 {
            let (a, b) = (z1.abs(), z2.abs());
            if a <= b {
                (-a * s).exp() * (b - a) * one_minus_exp_over((b - a) * s)
            } else {
                -(-b * s).exp() * (a - b) * one_minus_exp_over((a - b) * s)
            }
        };
        let mut j = 0.0;
        let mut g = 0.0;
        let n = if p.is_finite() { pairs as i64 } else { 0 };
        for i in -n..=n {
            let a = i as f64 * p;
            j += signed(a + c1) - signed(a + c2);
            g += fl_diff_over_s(a + c1, a + c2);
        }
        let mut out = self.0.terms.c_flux * 0.5 * self.0.albedo * j;
        if self.0.terms.c_phi != 0.0 {
            out += self.0.terms.c_phi * 0.5 * self.0.albedo / self.0.diffusion * g;
        }
        out
    }

    /// Total reflectance (closed form), in [0, 1].
    pub fn total_reflectance(&self) -> f64 {
        self.hankel_reflectance(0.0).clamp(0.0, 1.0)
    }

    /// Total transmittance (closed form, diffuse part including the thin regime's on-axis
    /// part), in [0, 1].
    pub fn total_transmittance(&self) -> f64 {
        self.hankel_transmittance(0.0).clamp(0.0, 1.0)
    }

    /// R(r) from the exact (untruncated) series: the leading dipole in closed form plus the
    /// inverse Hankel transform of the remainder. Independent of the pair count; used as the
    /// reference for the image sum.
    pub fn reflectance_r_via_transform(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        let r = r_mm.abs();
        let lead = self.0.as_dipole_leading_r(Face::Top, r);
        if self.0.thickness.is_infinite() {
            return lead;
        }
        lead + q.inverse_2d(
            |k| self.0.hankel_remainder(Face::Top, k),
            self.0.remainder_decay_length(Face::Top),
            r,
        )
    }

    /// T(r) from the exact series (see [`SlabDiffusion::reflectance_r_via_transform`]).
    pub fn transmittance_r_via_transform(&self, r_mm: f64, q: &HankelQuadrature) -> f64 {
        if self.0.thickness.is_infinite() {
            return 0.0;
        }
        let r = r_mm.abs();
        let lead = self.0.as_dipole_leading_r(Face::Bottom, r);
        lead + q.inverse_2d(
            |k| self.0.hankel_remainder(Face::Bottom, k),
            self.0.remainder_decay_length(Face::Bottom),
            r,
        )
    }

    /// Line reflectance profile L_R(x) (1/mm): the leading dipole in closed form (K1, K0) plus
    /// the cosine transform of the exact remainder of the series (no truncation).
    pub fn line_reflectance(&self, x_mm: f64) -> f64 {
        self.0
            .line_face(Face::Top, x_mm.abs(), HankelQuadrature::standard())
    }

    /// Line transmittance profile L_T(x) (1/mm), same method; excludes the on-axis delta.
    pub fn line_transmittance(&self, x_mm: f64) -> f64 {
        self.0
            .line_face(Face::Bottom, x_mm.abs(), HankelQuadrature::standard())
    }

    /// Line reflectance from the image sum with `pairs` pairs (slowly convergent: the tail falls
    /// as 1/n for weak absorption; for checks only).
    pub fn line_reflectance_with_pairs(&self, x_mm: f64, pairs: usize) -> f64 {
        self.0.line_images(Face::Top, x_mm.abs(), pairs)
    }

    /// Line transmittance from the image sum with `pairs` pairs (for checks only).
    pub fn line_transmittance_with_pairs(&self, x_mm: f64, pairs: usize) -> f64 {
        self.0.line_images(Face::Bottom, x_mm.abs(), pairs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slab(sa: f64, ss: f64, eta: f64, d: f64, b: Boundary) -> Slab {
        Slab::new(Medium::new(sa, ss, eta).unwrap(), d, b).unwrap()
    }

    #[test]
    fn notes_pitfall_totals_with_truncated_pairs() {
        // d = 0.5 mm, σ's = 2, eta = 1.4, σa = 0.001: 0.887 / 0.466 / 0.413 / 0.405.
        let s = slab(0.001, 2.0, 1.4, 0.5, Boundary::Classical);
        let got: Vec<String> = [0, 5, 10, 50]
            .iter()
            .map(|&n| format!("{:.3}", s.hankel_reflectance_with_pairs(0.0, n)))
            .collect();
        assert_eq!(got, ["0.887", "0.466", "0.413", "0.405"]);
        // The closed form is the limit.
        let many = s.hankel_reflectance_with_pairs(0.0, 200_000);
        assert!(
            (many - s.total_reflectance()).abs() < 1e-6,
            "{many} {}",
            s.total_reflectance()
        );
        assert!(!s.is_thin());
    }

    #[test]
    fn truncated_hankel_sum_is_finite_without_absorption() {
        let s = slab(0.0, 2.0, 1.4, 0.5, Boundary::PartialCurrent);
        // At s = 0 each image term is ±1 and the truncated sum does not converge to the closed
        // form (the limits s → 0 and n → ∞ do not commute); it must still be a number.
        let v = s.hankel_reflectance_with_pairs(0.0, 10);
        assert!(v.is_finite(), "{v}");
        let near = s.hankel_reflectance_with_pairs(1e-300, 10);
        assert!((v - near).abs() < 1e-12, "{v} {near}");
    }

    #[test]
    fn closed_form_equals_long_image_sums_in_hankel_space() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let s = slab(0.3, 3.0, 1.4, 0.7, b);
            for k in [0.0, 0.5, 3.0, 20.0] {
                let a = s.hankel_reflectance(k);
                let c = s.hankel_reflectance_with_pairs(k, 2000);
                assert!(((a - c) / a).abs() < 1e-12, "{b:?} k {k}: {a} {c}");
            }
        }
    }

    #[test]
    fn thick_slab_reduces_to_the_dipole() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let m = Medium::new(0.05, 1.5, 1.4).unwrap();
            let d = Dipole::new(m, b).unwrap();
            let thick = Slab::new(m, 400.0, b).unwrap();
            let inf = Slab::new(m, f64::INFINITY, b).unwrap();
            for r in [0.0, 0.5, 3.0, 20.0] {
                let want = d.reflectance_r(r);
                assert!(
                    ((thick.reflectance_r(r) - want) / want).abs() < 1e-9,
                    "{b:?} r {r}"
                );
                assert_eq!(inf.reflectance_r(r), want);
                assert!(
                    ((inf.line_reflectance(r) - d.line_profile(r)) / d.line_profile(r)).abs()
                        < 1e-14
                );
            }
            assert!(
                ((thick.total_reflectance() - d.total_reflectance()) / d.total_reflectance()).abs()
                    < 1e-12
            );
            assert_eq!(inf.total_transmittance(), 0.0);
            assert!(thick.total_transmittance() < 1e-12);
        }
    }

    #[test]
    fn no_absorption_conserves_energy() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(ss, d, eta) in &[
                (2.0, 0.5, 1.4),
                (1.0, 0.1, 1.0),
                (10.0, 3.0, 1.3),
                (0.5, 0.2, 2.0),
            ] {
                let s = slab(0.0, ss, eta, d, b);
                let sum = s.total_reflectance() + s.total_transmittance();
                assert!((sum - 1.0).abs() < 1e-13, "{b:?} σ's {ss} d {d}: {sum}");
                let s = slab(1e-9, ss, eta, d, b);
                let sum = s.total_reflectance() + s.total_transmittance();
                assert!((sum - 1.0).abs() < 1e-6, "{b:?} σ's {ss} d {d}: {sum}");
            }
        }
    }

    #[test]
    fn pair_count_follows_the_tolerance_and_the_bound_holds() {
        let m = Medium::new(0.001, 2.0, 1.4).unwrap();
        let mut last = 0;
        for tol in [1e-2, 1e-4, 1e-6, 1e-8] {
            let s = Slab::with_tolerance(m, 0.5, Boundary::Classical, tol).unwrap();
            assert!(s.pairs() >= last);
            last = s.pairs();
            assert!(s.truncation_bound() <= tol * s.scale());
            for r in [0.0, 0.2, 1.0, 5.0] {
                let reference = s.reflectance_r_with_pairs(r, 20 * s.pairs() + 200);
                let err = (s.reflectance_r(r) - reference).abs();
                assert!(
                    err <= s.truncation_bound(),
                    "tol {tol} r {r}: {err} > {}",
                    s.truncation_bound()
                );
                let reference = s.transmittance_r_with_pairs(r, 20 * s.pairs() + 200);
                let err = (s.transmittance_r(r) - reference).abs();
                assert!(err <= s.truncation_bound(), "T tol {tol} r {r}");
            }
        }
        // Strong absorption needs few pairs.
        let s = Slab::new(
            Medium::new(5.0, 20.0, 1.4).unwrap(),
            1.0,
            Boundary::PartialCurrent,
        )
        .unwrap();
        assert!(s.pairs() <= 2, "{}", s.pairs());
    }

    #[test]
    fn spatial_profiles_integrate_to_the_closed_form_totals() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, d) in &[(0.1, 2.0, 0.5), (0.02, 5.0, 1.0), (1.0, 1.0, 0.3)] {
                // Pointwise truncation error is bounded; the mass of the far images is not (it
                // sits at r ≳ nP), so integrate a tightly truncated series.
                let s =
                    Slab::with_tolerance(Medium::new(sa, ss, 1.4).unwrap(), d, b, 1e-13).unwrap();
                let integrate = |f: &dyn Fn(f64) -> f64| -> f64 {
                    let h = 1.0 / 64.0;
                    let mut sum = 0.0;
                    let mut t: f64 = -6.0;
                    while t <= 6.0 {
                        let u = std::f64::consts::FRAC_PI_2 * t.sinh();
                        let r = 0.3 * u.exp();
                        sum += f(r) * 2.0 * PI * r * r * std::f64::consts::FRAC_PI_2 * t.cosh();
                        t += h;
                    }
                    sum * h
                };
                let rt = integrate(&|r| s.reflectance_r(r));
                let tt = integrate(&|r| s.transmittance_r(r));
                let tt = tt + s.transmittance_on_axis();
                let (rw, tw) = (s.total_reflectance(), s.total_transmittance());
                assert!(((rt - rw) / rw).abs() < 1e-6, "{b:?} R {rt} {rw}");
                assert!(((tt - tw) / tw).abs() < 1e-6, "{b:?} T {tt} {tw}");
            }
        }
    }

    #[test]
    fn line_profiles_by_transform_match_long_image_sums() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let s = slab(0.5, 3.0, 1.4, 0.6, b);
            for x in [0.0, 0.1, 0.5, 2.0, 8.0] {
                let floor = 1e-15 * s.line_reflectance(0.0);
                let t = s.line_reflectance(x);
                let i = s.line_reflectance_with_pairs(x, 400);
                assert!((t - i).abs() < 1e-9 * i + floor, "{b:?} R x {x}: {t} {i}");
                let t = s.line_transmittance(x);
                let i = s.line_transmittance_with_pairs(x, 400);
                assert!((t - i).abs() < 1e-9 * i + floor, "{b:?} T x {x}: {t} {i}");
            }
        }
    }

    #[test]
    fn image_sums_match_the_transformed_green_function() {
        // Independent routes to the same profile: tightly truncated images against the
        // closed-form leading dipole plus the inverse Hankel transform of the exact remainder.
        let q = HankelQuadrature::standard();
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, d) in &[
                (0.3, 4.0, 0.5),
                (0.001, 2.0, 0.5),
                (0.05, 20.0, 2.0),
                (0.01, 0.2, 0.5),
            ] {
                let s =
                    Slab::with_tolerance(Medium::new(sa, ss, 1.4).unwrap(), d, b, 1e-13).unwrap();
                for r in [0.01, 0.1, 0.5, 2.0, 10.0, 50.0] {
                    let e = (s.reflectance_r(r) - s.reflectance_r_via_transform(r, q)).abs()
                        / s.scale();
                    assert!(
                        e < 1e-12,
                        "{b:?} σa {sa} σ's {ss} d {d} r {r}: R err/S {e:e}"
                    );
                    let e = (s.transmittance_r(r) - s.transmittance_r_via_transform(r, q)).abs()
                        / s.scale();
                    assert!(
                        e < 1e-12,
                        "{b:?} σa {sa} σ's {ss} d {d} r {r}: T err/S {e:e}"
                    );
                }
            }
        }
    }

    #[test]
    fn thin_regime_is_continuous_and_non_negative() {
        // l crosses d = 0.5 mm at σ't = 2.
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let below = slab(0.01, 2.0 - 0.01 + 1e-9, 1.4, 0.5, b);
            let above = slab(0.01, 2.0 - 0.01 - 1e-9, 1.4, 0.5, b);
            assert!(!below.is_thin() && above.is_thin());
            assert!((below.total_reflectance() - above.total_reflectance()).abs() < 1e-8);
            assert!((below.total_transmittance() - above.total_transmittance()).abs() < 1e-8);
            let thin =
                Slab::with_tolerance(Medium::new(0.01, 0.2, 1.4).unwrap(), 0.5, b, 1e-14).unwrap();
            assert!(thin.is_thin());
            assert!(thin.transmittance_on_axis() > 0.0);
            for r in [1e-3, 0.01, 0.1, 1.0, 10.0] {
                assert!(
                    thin.transmittance_r(r) >= 0.0,
                    "{b:?} r {r}: {}",
                    thin.transmittance_r(r)
                );
                assert!(thin.reflectance_r(r) >= 0.0);
            }
            let (r, t) = (thin.total_reflectance(), thin.total_transmittance());
            assert!(r > 0.0 && t > 0.0 && r + t <= 1.0);
            // Delta plus the spatial part integrates to the total T.
            let h = 1.0 / 64.0;
            let mut sum = 0.0;
            let mut tt: f64 = -6.0;
            while tt <= 6.0 {
                let u = std::f64::consts::FRAC_PI_2 * tt.sinh();
                let rr = 0.5 * u.exp();
                sum += thin.transmittance_r(rr)
                    * 2.0
                    * PI
                    * rr
                    * rr
                    * std::f64::consts::FRAC_PI_2
                    * tt.cosh();
                tt += h;
            }
            let total = sum * h + thin.transmittance_on_axis();
            assert!(((total - t) / t).abs() < 1e-6, "{b:?}: {total} vs {t}");
        }
    }

    /// Regression: a slab of no thickness reflected α'·w_R/L (0.465 for σa 0.3, σ's 4 /mm,
    /// η 1.4 at d = 1e-9 mm) and transmitted the same; with the thin-layer split it reflects
    /// nothing and transmits everything, while its diffusion solution is left as it was.
    #[test]
    fn a_slab_of_no_thickness_reflects_nothing_and_transmits_everything() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for &(sa, ss, eta) in &[(0.3, 4.0, 1.4), (1e3, 1e-3, 2.0), (1e-6, 1e4, 1.0)] {
                let s = slab(sa, ss, eta, 1e-9, b);
                let what = format!("{b:?} σa {sa} σ's {ss} η {eta}");
                assert!(s.is_thin() && s.interacting_fraction() < 1e-4, "{what}");
                // R <= ρ and 1 − T <= ρ = σ't·d: below 1e-6 for σ't up to 1000 /mm.
                let rho = s.interacting_fraction();
                let (r, t) = (s.total_reflectance(), s.total_transmittance());
                assert!(r <= rho, "{what}: R {r}");
                assert!((t - 1.0).abs() <= rho, "{what}: T {t}");
                assert!((s.transmittance_on_axis() - 1.0).abs() <= rho, "{what}");
                for k in [0.0, 1.0, 100.0] {
                    assert!(s.hankel_reflectance(k) <= rho, "{what} k {k}");
                    assert!(
                        (s.hankel_transmittance(k) - 1.0).abs() <= rho,
                        "{what} k {k}"
                    );
                }
                let dif = s.diffusion();
                for x in [0.01, 0.1, 1.0] {
                    assert_eq!(s.line_reflectance(x), rho * dif.line_reflectance(x));
                    assert_eq!(s.reflectance_r(x), rho * dif.reflectance_r(x));
                    assert_eq!(s.transmittance_r(x), rho * dif.transmittance_r(x));
                }
            }
        }
        let s = slab(0.3, 4.0, 1.4, 1e-9, Boundary::Classical);
        assert!(s.total_reflectance() < 1e-6);
        assert!((s.total_transmittance() - 1.0).abs() < 1e-6);
        assert!((s.diffusion().total_reflectance() - 0.4651).abs() < 1e-4);
    }

    #[test]
    fn the_thin_split_is_continuous_at_one_transport_length_and_absent_beyond() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let m = Medium::new(0.3, 4.0, 1.4).unwrap();
            let l = m.mean_free_path_mm();
            let below = Slab::new(m, l * (1.0 - 1e-9), b).unwrap();
            let above = Slab::new(m, l * (1.0 + 1e-9), b).unwrap();
            assert!(below.is_thin() && !above.is_thin());
            assert_eq!(above.interacting_fraction(), 1.0);
            let close = |a: f64, c: f64| (a - c).abs() <= 1e-8 * a.abs().max(c.abs()) + 1e-12;
            assert!(close(below.total_reflectance(), above.total_reflectance()));
            assert!(close(
                below.total_transmittance(),
                above.total_transmittance()
            ));
            for k in [0.5, 5.0] {
                assert!(close(
                    below.hankel_reflectance(k),
                    above.hankel_reflectance(k)
                ));
                assert!(close(
                    below.hankel_transmittance(k),
                    above.hankel_transmittance(k)
                ));
            }
            for x in [0.05, 0.5, 2.0] {
                assert!(
                    close(below.line_reflectance(x), above.line_reflectance(x)),
                    "x {x}"
                );
            }
            // At and beyond ρ = 1 the slab is its diffusion solution to the bit.
            for d in [l, 2.0 * l, 0.5] {
                let s = Slab::new(m, d, b).unwrap();
                let dif = s.diffusion();
                assert_eq!(s.total_reflectance(), dif.total_reflectance());
                assert_eq!(s.total_transmittance(), dif.total_transmittance());
                assert_eq!(s.hankel_transmittance(3.0), dif.hankel_transmittance(3.0));
                assert_eq!(s.line_reflectance(0.3), dif.line_reflectance(0.3));
                assert_eq!(s.transmittance_on_axis(), dif.transmittance_on_axis());
            }
        }
    }

    /// A stack splits its own top: its direct part is the lone slab's reflectance (ρ applied
    /// once), and a thin top's diffusion totals are what the slab inversions of the stack use.
    #[test]
    fn a_stack_layers_the_diffusion_solution_and_its_direct_part_is_the_lone_slab() {
        use crate::model::inverse::{slab_albedo, slab_faces_from_reflectance};
        use crate::model::TwoLayer;
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            // α' = 1/2: far from where a thin slab's R1(α') turns over (inverse.rs).
            let top = Medium::new(2.0, 2.0, 1.4).unwrap();
            let bottom = Medium::new(0.03, 1.5, 1.4).unwrap();
            let d = 0.05;
            let tl = TwoLayer::index_matched(top, d, bottom, b).unwrap();
            let lone = Slab::with_bottom_eta(top, d, b, 1.0, DEFAULT_TOLERANCE).unwrap();
            let rho = lone.interacting_fraction();
            assert!((rho - 0.2).abs() < 1e-12);
            assert_eq!(tl.interacting_fraction(), rho);
            assert_eq!(tl.direct_reflectance(), lone.total_reflectance());
            assert_eq!(tl.direct_line_profile(0.2), lone.line_reflectance(0.2));
            let r1 = lone.diffusion().total_reflectance();
            let faces = slab_faces_from_reflectance(r1, 4.0, d, 1.4, 1.0, b).unwrap();
            assert!(
                (faces.albedo - top.albedo()).abs() < 1e-10,
                "{b:?} {faces:?}"
            );
            // The lone slab's inversion reads its own (split) reflectance.
            let free = Slab::new(top, d, b).unwrap();
            let back = slab_albedo(free.total_reflectance(), 4.0, d, 1.4, b).unwrap();
            assert!((back - top.albedo()).abs() < 1e-10, "{b:?} {back}");
        }
    }

    #[test]
    fn parameters_are_validated() {
        let m = Medium::new(0.1, 1.0, 1.4).unwrap();
        assert!(Slab::new(m, 0.0, Boundary::Classical).is_err());
        assert!(Slab::new(m, f64::NAN, Boundary::Classical).is_err());
        assert!(Slab::new(m, -1.0, Boundary::Classical).is_err());
        let e = Slab::with_tolerance(m, 1.0, Boundary::Classical, 0.0).unwrap_err();
        assert!(e.to_string().contains("tolerance"));
        let e = Slab::new(
            Medium {
                sigma_a_per_mm: -1.0,
                ..m
            },
            1.0,
            Boundary::Classical,
        )
        .unwrap_err();
        assert!(e.to_string().contains("`sigma_a_per_mm` = -1"), "{e}");
    }

    #[test]
    fn equal_faces_are_the_old_slab() {
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            let m = Medium::new(0.3, 4.0, 1.3).unwrap();
            let a = Slab::with_bottom_eta(m, 0.5, b, 1.3, 1e-8).unwrap();
            let c = Slab::with_tolerance(m, 0.5, b, 1e-8).unwrap();
            assert_eq!(a, c);
        }
        let m = Medium::new(0.3, 4.0, 1.3).unwrap();
        let e = Slab::with_bottom_eta(m, 0.5, Boundary::Classical, 3.0, 1e-6).unwrap_err();
        assert!(e.to_string().contains("`bottom_eta` = 3"), "{e}");
    }

    fn unequal(sa: f64, ss: f64, d: f64, bottom_eta: f64, b: Boundary, tol: f64) -> Slab {
        Slab::with_bottom_eta(Medium::new(sa, ss, 1.4).unwrap(), d, b, bottom_eta, tol).unwrap()
    }

    #[test]
    fn unequal_faces_conserve_energy_and_match_their_image_sums() {
        let q = HankelQuadrature::standard();
        for b in [Boundary::Classical, Boundary::PartialCurrent] {
            for bottom_eta in [1.0, 0.8, 1.6] {
                for &(ss, d) in &[(2.0, 0.5), (10.0, 3.0), (0.5, 0.2)] {
                    let s = unequal(0.0, ss, d, bottom_eta, b, 1e-6);
                    assert!(s.z_b_bottom_mm() != s.z_b_mm());
                    let sum = s.total_reflectance() + s.total_transmittance();
                    assert!(
                        (sum - 1.0).abs() < 1e-13,
                        "{b:?} {bottom_eta} {ss} {d}: {sum}"
                    );
                    let f = s.flipped_closed_form().unwrap();
                    let sum = f.total_reflectance() + f.total_transmittance();
                    assert!(
                        (sum - 1.0).abs() < 1e-13,
                        "flipped {b:?} {bottom_eta}: {sum}"
                    );
                }
                let s = unequal(0.3, 3.0, 0.7, bottom_eta, b, 1e-6);
                for k in [0.0, 0.5, 3.0, 20.0] {
                    let a = s.hankel_reflectance(k);
                    let c = s.hankel_reflectance_with_pairs(k, 2000);
                    assert!(
                        ((a - c) / a).abs() < 1e-12,
                        "{b:?} {bottom_eta} k {k}: {a} {c}"
                    );
                }
                for &(sa, ss, d) in &[(0.3, 4.0, 0.5), (0.001, 2.0, 0.5), (0.05, 20.0, 2.0)] {
                    let s = unequal(sa, ss, d, bottom_eta, b, 1e-13);
                    for r in [0.01, 0.1, 0.5, 2.0, 10.0] {
                        let e = (s.reflectance_r(r) - s.reflectance_r_via_transform(r, q)).abs()
                            / s.scale();
                        assert!(e < 1e-12, "{b:?} {bottom_eta} {sa} {ss} {d} r {r}: R {e:e}");
                        let e = (s.transmittance_r(r) - s.transmittance_r_via_transform(r, q))
                            .abs()
                            / s.scale();
                        assert!(e < 1e-12, "{b:?} {bottom_eta} {sa} {ss} {d} r {r}: T {e:e}");
                    }
                    for x in [0.0, 0.5, 2.0] {
                        let t = s.line_transmittance(x);
                        let i = s.line_transmittance_with_pairs(x, 400);
                        let floor = 1e-15 * s.line_reflectance(0.0);
                        assert!((t - i).abs() < 1e-8 * i + floor, "{b:?} line T x {x}");
                    }
                }
                // The certified truncation bound still holds with unequal faces.
                let s = unequal(0.001, 2.0, 0.5, bottom_eta, b, 1e-6);
                for r in [0.0, 0.2, 1.0, 5.0] {
                    let reference = s.transmittance_r_with_pairs(r, 20 * s.pairs() + 200);
                    let err = (s.transmittance_r(r) - reference).abs();
                    assert!(err <= s.truncation_bound(), "{b:?} T bound r {r}");
                    let reference = s.reflectance_r_with_pairs(r, 20 * s.pairs() + 200);
                    let err = (s.reflectance_r(r) - reference).abs();
                    assert!(err <= s.truncation_bound(), "{b:?} R bound r {r}");
                }
            }
        }
    }
}
