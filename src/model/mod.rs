//! Light-transport models of layered skin: analytic diffusion models and a Monte Carlo reference ([`mc`]).
pub mod mc;
