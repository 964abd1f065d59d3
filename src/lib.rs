//! skinrig — acquisition controller for projector–camera rigs that measure light scattering in skin.
//!
//! Layers (one folder each; the math layers `pattern`, `separate`, `sim` never touch a device,
//! a window or an async runtime):
//! - [`pattern`]: pattern definitions, shipped sets and exact rasterisation;
//! - [`separate`]: streaming direct/global separation estimators and QA maps;
//! - [`sim`]: the simulated scene, projector optics and camera sensor;
//! - [`model`]: diffusion models (Fresnel, dipole, multipole, Kubelka–Munk layering), inversions;
//! - [`fit`]: the two-layer fitter (profile, seed procedure, refinement, per-pixel maps);
//! - [`rig`]: device traits (`Projector`, `Camera`), backends and the capture loop;
//! - [`session`]: config, capture plan, session store, manifest;
//! - [`io`]: image readers and writers, atomic files;
//! - [`num`]: numbers in messages.

#[cfg(feature = "daemon")]
pub mod daemon;
pub mod fit;
pub mod image;
pub mod io;
mod mem;
pub mod model;
pub mod num;
pub mod pattern;
pub mod rig;
pub mod separate;
pub mod session;
pub mod sim;
