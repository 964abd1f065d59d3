//! Errors of the fit layer, split by whose fault they are.
//!
//! Input errors are the caller's (a malformed profile, a parameter out of range) and name the
//! source and line or the parameter and value; model errors come from [`crate::model`]. A fit
//! that does not converge is not an error: it is a result that says why it stopped.

use thiserror::Error;

use crate::model::ModelError;

/// Everything that can go wrong in [`crate::fit`].
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FitError {
    /// A profile's text could not be read as a profile.
    #[error("{source_name}:{line}: {what}")]
    ProfileParse {
        /// Where the text came from (a file path, or `<stdin>`).
        source_name: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong, with the offending text.
        what: String,
    },
    /// A profile that parsed but cannot be fitted (too few samples, unsorted positions, …).
    #[error("profile {source_name}: {what}")]
    BadProfile { source_name: String, what: String },
    /// A fit parameter or setting is out of range.
    #[error("parameter `{name}` = {value}: {why}")]
    BadParameter {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    /// A setting given as text (a command-line value) could not be understood.
    #[error("setting `{name}` = `{text}`: {why}")]
    BadSetting {
        /// The setting's name.
        name: &'static str,
        /// The text as given.
        text: String,
        /// What is wrong and what is expected.
        why: String,
    },
    /// A region of the profile that a fit stage needs holds too few usable samples.
    #[error(
        "the {region} region of the profile has {found} usable samples ({rule}); the fit needs at least {needed}"
    )]
    TooFewSamples {
        /// Which region ("far", "near", "whole").
        region: &'static str,
        /// Usable (positive) samples found.
        found: usize,
        /// Samples needed.
        needed: usize,
        /// The rule that selected the region, in words.
        rule: String,
    },
    /// The Monte Carlo reference (used by the fit bench) rejected its configuration.
    #[error(transparent)]
    MonteCarlo(#[from] crate::model::mc::McError),
    /// A diffusion model rejected its input or failed numerically.
    #[error(transparent)]
    Model(#[from] ModelError),
}
