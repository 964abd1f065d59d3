//! Projector patterns: definitions, shipped sets and exact rasterisation at any resolution.
//!
//! Pure math: nothing here touches a device or writes a file (reading a set's TOML file in
//! [`PatternSet::from_file`] is the one exception). See `docs/patterns.md` for the TOML format.
//!
//! Conventions:
//! - Pixel `(x, y)` covers `[x, x+1) × [y, y+1)`; its centre is `(x + 0.5, y + 0.5)`. Every
//!   continuous coordinate (sinusoid phase, line position) has its origin at the raster's
//!   top-left corner.
//! - Binary frames are exactly 0 or 255. Sinusoids are defined in linear light and converted to
//!   drive values through the inverse of the set's [`GammaTable`]; [`Pattern::linear_value`]
//!   gives the light those quantised drive values actually produce.
//! - α ([`Pattern::lit_fraction`]) is exact over one period, not over a raster.
//! - A set's frames come in the order: pattern groups, then `white`, then `black`.

mod coverage;
mod error;
mod frame;
mod gamma;
mod set;
mod spec;

#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

pub use coverage::{AxisCoverage, CoverageReport};
pub use error::PatternError;
pub use frame::{Pattern, PatternKind, PatternRole, DARK, LIT};
pub use gamma::{GammaTable, DEFAULT_GAMMA, DRIVE_LEVELS};
pub use set::{parse_spec, PatternSet, DEFAULT_SET};
pub use spec::{
    CheckerSpec, FlatSpec, GroupSpec, LineSpec, PatternSetSpec, SinusoidSpec, StripesSpec,
    KNOWN_KINDS, MAX_SET_FRAMES,
};

/// Which way stripes, sinusoids and lines run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Orientation {
    /// Vertical stripes: the pattern varies along x and is constant down each column.
    Vertical,
    /// Horizontal stripes: the pattern varies along y.
    Horizontal,
}

/// An image axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Axis {
    X,
    Y,
}

impl Orientation {
    /// The axis the pattern varies along.
    pub fn varying_axis(self) -> Axis {
        match self {
            Orientation::Vertical => Axis::X,
            Orientation::Horizontal => Axis::Y,
        }
    }

    /// The coordinate the pattern varies along.
    pub(crate) fn pick(self, x: u32, y: u32) -> u32 {
        match self {
            Orientation::Vertical => x,
            Orientation::Horizontal => y,
        }
    }

    /// `[period, ∞]` or `[∞, period]`: the period along x and along y.
    pub(crate) fn along(self, period: f64) -> [f64; 2] {
        match self {
            Orientation::Vertical => [period, f64::INFINITY],
            Orientation::Horizontal => [f64::INFINITY, period],
        }
    }

    /// `v` / `h`, used in frame names.
    pub(crate) fn letter(self) -> char {
        match self {
            Orientation::Vertical => 'v',
            Orientation::Horizontal => 'h',
        }
    }

    /// `x` / `y`: the coordinate named in frame names.
    pub(crate) fn axis_letter(self) -> char {
        match self {
            Orientation::Vertical => 'x',
            Orientation::Horizontal => 'y',
        }
    }
}
