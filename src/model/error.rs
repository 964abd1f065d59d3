//! Errors of the model layer, split by whose fault they are.
//!
//! [`InputError`] is the caller's: a coefficient that is negative or not finite, a refractive-index
//! ratio outside the supported range, an inverted range, a total that no medium of the given kind
//! can produce. [`NumericalError`] is this layer's: a root search or a series that did not meet its
//! guarantee. Both name the parameter (or quantity) and the value concerned.

use thiserror::Error;

use crate::num::Num;

/// Everything that can go wrong in [`crate::model`].
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ModelError {
    /// The caller passed a value the models do not accept.
    #[error(transparent)]
    Input(#[from] InputError),
    /// A numerical method could not meet its accuracy guarantee.
    #[error(transparent)]
    Numerical(#[from] NumericalError),
}

/// A parameter the caller passed is out of range.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum InputError {
    /// A parameter is NaN or infinite where a finite value is required.
    #[error("parameter `{name}` = {value} must be finite")]
    NotFinite { name: &'static str, value: f64 },
    /// A parameter is below its allowed minimum (for example a negative coefficient).
    #[error("parameter `{name}` = {} must be {bound_kind} {}", Num(*.value), Num(*.bound))]
    OutOfRange {
        name: &'static str,
        value: f64,
        /// "at least", "greater than", "at most" or "less than".
        bound_kind: &'static str,
        bound: f64,
    },
    /// A range whose lower end is not below its upper end.
    #[error(
        "range `{name}` = [{}, {}] is empty or inverted: the lower end must be below the upper",
        Num(*.lo),
        Num(*.hi)
    )]
    InvertedRange {
        name: &'static str,
        lo: f64,
        hi: f64,
    },
    /// A parameter that breaks a rule of its own (said in `why`).
    #[error("parameter `{name}` = {}: {why}", Num(*.value))]
    Rejected {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    /// A requested total (reflectance or transmittance) that the model cannot produce with any
    /// albedo in [0, 1] for the given fixed parameters.
    #[error(
        "`{name}` = {} is not attainable: with the given fixed parameters the model spans \
         [{}, {}]",
        Num(*.value),
        Num(*.min),
        Num(*.max)
    )]
    Unattainable {
        name: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    /// A requested total that the model produces with two albedos (its total is not monotone
    /// in α' over [`min`, `max`]), so the inversion has no unique answer.
    #[error(
        "`{name}` = {} is ambiguous: with the given fixed parameters the model reaches \
         every total in ({}, {}] with two albedos",
        Num(*.value),
        Num(*.min),
        Num(*.max)
    )]
    Ambiguous {
        name: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
}

/// A numerical method failed to deliver what it promises.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum NumericalError {
    /// The image series needs more pairs than the cap to meet the requested tolerance.
    #[error(
        "the multipole needs more than {cap} image pairs to reach tolerance {} \
         (thickness_mm = {}, sigma_tr_per_mm = {}); loosen the tolerance",
        Num(*.tolerance),
        Num(*.thickness_mm),
        Num(*.sigma_tr_per_mm)
    )]
    TooManyImagePairs {
        cap: usize,
        tolerance: f64,
        thickness_mm: f64,
        sigma_tr_per_mm: f64,
    },
    /// A bracketed root search did not converge.
    #[error(
        "root search for `{what}` did not converge after {iterations} iterations (target {})",
        Num(*.target)
    )]
    NoConvergence {
        what: &'static str,
        iterations: usize,
        target: f64,
    },
    /// A tabulated inverse could not meet its tolerance within its knot cap.
    #[error(
        "the `{what}` table has error {error:e} > tolerance {tolerance:e} at {intervals} knot \
         intervals (the cap); loosen the tolerance"
    )]
    TableTolerance {
        what: &'static str,
        intervals: usize,
        error: f64,
        tolerance: f64,
    },
    /// A computed value came out NaN or infinite although its inputs were valid.
    #[error("`{what}` evaluated to {value} for valid inputs")]
    NonFinite { what: &'static str, value: f64 },
}

/// Checks that `value` is finite and at least `min`.
pub(crate) fn check_at_least(name: &'static str, value: f64, min: f64) -> Result<f64, ModelError> {
    if !value.is_finite() {
        return Err(InputError::NotFinite { name, value }.into());
    }
    if value < min {
        return Err(InputError::OutOfRange {
            name,
            value,
            bound_kind: "at least",
            bound: min,
        }
        .into());
    }
    Ok(value)
}

/// Checks that `value` is finite (or +infinity when `allow_inf`) and strictly above `min`.
pub(crate) fn check_above(
    name: &'static str,
    value: f64,
    min: f64,
    allow_inf: bool,
) -> Result<f64, ModelError> {
    if value.is_nan() || (value.is_infinite() && !(allow_inf && value > 0.0)) {
        return Err(InputError::NotFinite { name, value }.into());
    }
    if value <= min {
        return Err(InputError::OutOfRange {
            name,
            value,
            bound_kind: "greater than",
            bound: min,
        }
        .into());
    }
    Ok(value)
}

/// Checks that `value` is finite and lies in `[lo, hi]`.
pub(crate) fn check_within(
    name: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
) -> Result<f64, ModelError> {
    check_at_least(name, value, lo)?;
    if value > hi {
        return Err(InputError::OutOfRange {
            name,
            value,
            bound_kind: "at most",
            bound: hi,
        }
        .into());
    }
    Ok(value)
}

/// Checks that `[lo, hi]` is a finite, non-empty range.
pub(crate) fn check_range(name: &'static str, lo: f64, hi: f64) -> Result<(), ModelError> {
    if !lo.is_finite() {
        return Err(InputError::NotFinite { name, value: lo }.into());
    }
    if !hi.is_finite() {
        return Err(InputError::NotFinite { name, value: hi }.into());
    }
    if lo >= hi {
        return Err(InputError::InvertedRange { name, lo, hi }.into());
    }
    Ok(())
}
