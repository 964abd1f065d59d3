//! Diffusion models of light transport in layered turbid media — pure math, f64, no I/O.
//!
//! Units: lengths in mm, coefficients in 1/mm, spatial profiles R(r), T(r) in 1/mm² with
//! ∫ R(r) 2πr dr = total R, line profiles in 1/mm with ∫ L(x) dx = total R, Hankel transforms
//! Ĥf(k) = 2π ∫ f(r) J0(kr) r dr (dimensionless, Ĥf(0) = total) with k in 1/mm.
//! `eta` is n_inside/n_outside (see [`fresnel`]).
//!
//! - [`fresnel`]: exact Fresnel reflectance, its angular moments, Fdr, the boundary terms.
//! - [`dipole`]: the semi-infinite dipole (Jensen et al. 2001) with a classical or a
//!   partial-current boundary ([`Boundary`]); profiles, totals, line profiles, Hankel forms.
//! - [`multipole`]: the slab of finite thickness (Donner & Jensen 2005) with a tolerance-driven
//!   number of image pairs and exact closed-form Hankel totals.
//! - [`layer`]: Kubelka–Munk layering of totals and, in Hankel space, of profiles; the two-layer
//!   model the fitter matches ([`layer::TwoLayer`]).
//! - [`layered`]: the exact two-layer diffusion solution in Hankel space (Kienle et al. 1998),
//!   [`layered::TwoLayerDiffusion`]: for identical layers it is the dipole.
//! - [`separation`]: the direct/global split an ideal max/min separation assigns to a kernel,
//!   per pattern (checker, stripes, sinusoid) and period.
//! - [`convolved`]: the line profile convolved with a measured line spread function, for many
//!   samples at the cost of one set of kernel evaluations.
//! - [`hankel`]: the inverse Hankel (2D) and cosine (line) transforms used by the layering.
//! - [`inverse`]: albedo from total reflectance (dipole and slab), T from R for a slab, and the
//!   tabulated inverse with a measured error bound for per-pixel use.
//! - [`stress`]: a dense sweep reporting the worst disagreement with high-precision references.
//! - [`special`]: Bessel functions and quadrature nodes, implemented here.
//! - [`mod@bench`]: timings for `skinrig bench models`.
//! - [`mc`]: the Monte Carlo reference for layered media (MCML-style), the ground truth that
//!   tells how far diffusion theory is from transport (`docs/mc.md`).
//!
//! Method notes, formulas, conventions and measured errors: `docs/models.md`.

pub mod bench;
pub mod convolved;
pub mod dipole;
pub mod error;
pub mod fresnel;
pub mod hankel;
pub mod invariants;
pub mod inverse;
pub mod layer;
pub mod layered;
pub mod mc;
pub mod multipole;
pub mod separation;
pub mod special;
pub mod stress;
pub mod transport;

mod kernel;

#[cfg(test)]
mod proptests;

pub use dipole::Dipole;
pub use error::{InputError, ModelError, NumericalError};
pub use fresnel::BoundaryTerms;
pub use layer::TwoLayer;
pub use layered::TwoLayerDiffusion;
pub use multipole::{Slab, SlabDiffusion};
pub use separation::{PatternKind, SampledGeometry, SeparationResponse};

use error::{check_at_least, InputError as IE};

/// How a diffusion model treats the refractive boundary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Boundary {
    /// Jensen et al. 2001: extrapolated boundary with A from the polynomial Fdr; the exitance is
    /// the outward flux alone, R = J. This is the seed method's dipole.
    #[default]
    Classical,
    /// Kienle & Patterson 1997: A from the exact Fresnel moments and exitance
    /// R = C_φ·φ + C_J·J (fluence and flux on the boundary).
    PartialCurrent,
}

/// Optical coefficients of one homogeneous layer, in 1/mm, and its relative refractive index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Medium {
    /// Absorption coefficient σa (1/mm), >= 0.
    pub sigma_a_per_mm: f64,
    /// Reduced scattering coefficient σ's = (1 − g)σs (1/mm), >= 0.
    pub sigma_s_prime_per_mm: f64,
    /// n_inside / n_outside.
    pub eta: f64,
}

impl Medium {
    /// A validated medium: both coefficients finite and non-negative, not both zero, and `eta`
    /// within [`fresnel::ETA_MIN`, `fresnel::ETA_MAX`].
    pub fn new(
        sigma_a_per_mm: f64,
        sigma_s_prime_per_mm: f64,
        eta: f64,
    ) -> Result<Self, ModelError> {
        let m = Medium {
            sigma_a_per_mm,
            sigma_s_prime_per_mm,
            eta,
        };
        m.validate()?;
        Ok(m)
    }

    /// The medium with reduced albedo `albedo` (α' in [0, 1]) and reduced extinction
    /// `sigma_t_prime_per_mm` (> 0).
    pub fn from_albedo(
        albedo: f64,
        sigma_t_prime_per_mm: f64,
        eta: f64,
    ) -> Result<Self, ModelError> {
        error::check_within("albedo", albedo, 0.0, 1.0)?;
        error::check_above("sigma_t_prime_per_mm", sigma_t_prime_per_mm, 0.0, false)?;
        Medium::new(
            (1.0 - albedo) * sigma_t_prime_per_mm,
            albedo * sigma_t_prime_per_mm,
            eta,
        )
    }

    /// Checks every field (see [`Medium::new`]).
    pub fn validate(&self) -> Result<(), ModelError> {
        check_at_least("sigma_a_per_mm", self.sigma_a_per_mm, 0.0)?;
        check_at_least("sigma_s_prime_per_mm", self.sigma_s_prime_per_mm, 0.0)?;
        let t = self.sigma_a_per_mm + self.sigma_s_prime_per_mm;
        if t.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) || !t.is_finite() {
            return Err(IE::OutOfRange {
                name: "sigma_a_per_mm + sigma_s_prime_per_mm",
                value: t,
                bound_kind: "greater than",
                bound: 0.0,
            }
            .into());
        }
        fresnel::validate_eta(self.eta)?;
        Ok(())
    }

    /// Reduced extinction σ't = σa + σ's (1/mm).
    pub fn sigma_t_prime_per_mm(&self) -> f64 {
        self.sigma_a_per_mm + self.sigma_s_prime_per_mm
    }

    /// Reduced albedo α' = σ's/σ't.
    pub fn albedo(&self) -> f64 {
        self.sigma_s_prime_per_mm / self.sigma_t_prime_per_mm()
    }

    /// Effective transport coefficient σtr = √(3σaσ't) (1/mm).
    pub fn sigma_tr_per_mm(&self) -> f64 {
        (3.0 * self.sigma_a_per_mm * self.sigma_t_prime_per_mm()).sqrt()
    }

    /// Diffusion coefficient D = 1/(3σ't) (mm).
    pub fn diffusion_mm(&self) -> f64 {
        1.0 / (3.0 * self.sigma_t_prime_per_mm())
    }

    /// Transport mean free path l = 1/σ't (mm): the depth of the dipole's real source.
    pub fn mean_free_path_mm(&self) -> f64 {
        1.0 / self.sigma_t_prime_per_mm()
    }
}
