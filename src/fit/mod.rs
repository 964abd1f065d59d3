//! The two-layer fitter — pure math, f64, no I/O: from separated reflectances and a measured
//! scattering profile to the parameters of a two-layer skin model (`docs/fit.md`).
//!
//! - [`profile`]: the measured profile (line or point geometry, per-sample uncertainty) and its
//!   CSV form (`profile.csv`, the format `skinrig fit --profile` reads).
//! - [`error`]: the layer's errors, split by whose fault they are.
//! - [`lm`], [`seed`], [`refine`], [`report`], [`mod@bench`]: a small Levenberg–Marquardt solver;
//!   the seed procedure, step by step; the joint two-layer refinement; `fit.json` and `fit.svg`;
//!   the recovery benchmarks of `skinrig bench fit`.
//! - [`measure`]: albedo calibration against a white reference and the line profile measured
//!   from an exposure bracket of line frames (HDR).
//! - [`maps`]: per-pixel maps (R1, T1, R2, α', σa, σ's of both layers) from R_direct and
//!   R_indirect images and per-region length scales, by tabulated inversions.

pub mod bench;
pub mod error;
pub mod lm;
pub mod maps;
pub mod measure;
pub mod profile;
pub mod refine;
pub mod report;
pub mod seed;
pub mod transport;

pub use error::FitError;
pub use profile::{Geometry, Profile, ProfileSample};
