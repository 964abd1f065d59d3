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
    /// A dedicated rayon pool could not be built.
    #[error("could not start a Monte Carlo thread pool of {threads} threads: {message}")]
    ThreadPool {
        /// Requested number of threads.
        threads: usize,
        /// The pool builder's message.
        message: String,
    },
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
