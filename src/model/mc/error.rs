//! Errors of the Monte Carlo reference.

use thiserror::Error;

/// Everything that can stop a Monte Carlo run.
///
/// [`McError::Config`] is the caller's fault (a setting out of range) and names the field by its
/// path in [`super::McConfig`] (`layers[1].sigma_a_per_mm`, `radial_grid.max_mm`, …);
/// [`McError::ThreadPool`] is the environment's (the operating system refused the threads).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum McError {
    /// A configuration value is out of range or inconsistent with another.
    #[error("invalid Monte Carlo setting `{field}` = {value}: {reason}")]
    Config {
        /// Path of the offending field, e.g. `layers[0].g`.
        field: String,
        /// The offending value, as written by `Debug`.
        value: String,
        /// What the value must satisfy.
        reason: String,
    },
    /// The run would take more transport steps than its budget (`max_steps`), by the
    /// estimate of a pilot run: the caller's settings ask for more work than allowed.
    #[error(
        "the Monte Carlo run would take about {estimated_steps:.3e} transport steps \
         ({steps_per_photon:.3e} per photon{}), over its budget max_steps = {max_steps:.3e}: \
         use fewer photons, a g further from 1 (the profiles depend on σ's), or raise \
         max_steps",
        secs_hint(.estimated_s)
    )]
    Budget {
        estimated_steps: f64,
        steps_per_photon: f64,
        estimated_s: f64,
        max_steps: f64,
    },
    /// A dedicated rayon pool could not be built.
    #[error("could not start a Monte Carlo thread pool of {threads} threads: {message}")]
    ThreadPool {
        /// Requested number of threads.
        threads: usize,
        /// The pool builder's message.
        message: String,
    },
}

/// ", about N s" for a known time estimate.
fn secs_hint(s: &f64) -> String {
    if s.is_finite() {
        format!(", about {:.0} s", crate::num::Num(*s))
    } else {
        String::new()
    }
}

impl McError {
    /// A [`McError::Config`] for `field` = `value`.
    pub(crate) fn config(
        field: impl Into<String>,
        value: impl std::fmt::Debug,
        reason: impl Into<String>,
    ) -> Self {
        McError::Config {
            field: field.into(),
            value: format!("{value:?}"),
            reason: reason.into(),
        }
    }
}
