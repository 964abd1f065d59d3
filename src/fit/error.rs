//! Errors of the fit layer, split by whose fault they are.
//!
//! Input errors are the caller's (a malformed profile, a parameter out of range) and name the
//! source and line or the parameter and value; model errors come from [`crate::model`]. A fit
//! that does not converge is not an error: it is a result that says why it stopped.

use thiserror::Error;

use crate::model::ModelError;
use crate::num::Num;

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
    #[error("parameter `{name}` = {}: {why}", Num(*.value))]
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
    /// A measurement needs the white reference capture and none was given (caller's input).
    #[error("{what} needs a white reference capture (the [calibration] step); none was given")]
    NoWhiteReference { what: &'static str },
    /// An image that must match another in shape does not (caller's input).
    #[error("{what}: image is {got:?} (width, height, channels), {reference} is {expected:?}")]
    ImageShape {
        what: String,
        reference: String,
        expected: (usize, usize, usize),
        got: (usize, usize, usize),
    },
    /// The white reference cannot be divided by: too dark (or zero), saturated or not finite
    /// (caller's input: capture it again).
    #[error(
        "white reference: {count} unusable samples, the first at pixel ({x}, {y}) channel \
         {channel}: {why}"
    )]
    BadReference {
        count: usize,
        x: usize,
        y: usize,
        channel: usize,
        why: String,
    },
    /// The averaging region is empty or not inside the frame (caller's config).
    #[error(
        "profile region x {x0}..{x1}, y {y0}..{y1} (camera px, ends exclusive) in the \
         {width}x{height} frame: {why}"
    )]
    RegionOutsideFrame {
        x0: usize,
        y0: usize,
        x1: usize,
        y1: usize,
        width: usize,
        height: usize,
        why: &'static str,
    },
    /// A profile sample is saturated in every exposure of the bracket (caller's capture).
    #[error(
        "line profile, channel {channel}, x = {:.3} mm: saturated in every exposure of \
         the bracket (shortest {} µs); add a shorter exposure",
        Num(*.pos_mm),
        Num(*.shortest_exposure_us)
    )]
    SaturatedBracket {
        channel: usize,
        pos_mm: f64,
        shortest_exposure_us: f64,
    },
    /// The line could not be located in the region (caller's capture or region).
    #[error("line profile: {why}")]
    LineNotFound { why: String },
    /// A region's parameters for the per-pixel maps are out of range.
    #[error("region {region}: parameter `{name}` = {} {why}", Num(*.value))]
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
    /// The refinement's split constraint (the model's direct/global split at the pattern's
    /// period equal to the measured totals) found no albedos at a trial σ't.
    #[error(
        "split constraint at sigma_t1_prime_per_mm = {}, sigma_t2_prime_per_mm = {}: {why}",
        Num(*.sigma_t1),
        Num(*.sigma_t2)
    )]
    SplitConstraint {
        /// The trial σ't1 (1/mm).
        sigma_t1: f64,
        /// The trial σ't2 (1/mm).
        sigma_t2: f64,
        /// What failed.
        why: String,
    },
}
