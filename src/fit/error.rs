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
    /// A region's parameters for the per-pixel maps are out of range.
    #[error("region {region}: parameter `{name}` = {value} {why}")]
    BadRegion {
        /// The region index.
        region: usize,
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        why: &'static str,
    },
    /// An input plane of the per-pixel maps does not have width × height samples.
    #[error("plane `{name}` has {len} samples, expected {width} x {height}")]
    PlaneSize {
        /// The plane (`r_direct`, `r_indirect`, `skip`, `regions`).
        name: &'static str,
        /// Its length.
        len: usize,
        /// The maps' width.
        width: usize,
        /// The maps' height.
        height: usize,
    },
    /// A diffusion model rejected its input or failed numerically.
    #[error(transparent)]
    Model(#[from] ModelError),
}
