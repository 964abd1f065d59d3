//! One projector frame: its kind, its role for the separation, and its exact rasterisation.

use std::f64::consts::TAU;

use serde::Serialize;

use super::gamma::GammaTable;
use super::Orientation;
use crate::image::{Image, ImageError, Mask};

/// Drive value of a lit pixel in a binary pattern.
pub const LIT: u8 = 255;
/// Drive value of a dark pixel in a binary pattern.
pub const DARK: u8 = 0;

/// The geometry of one frame, in projector pixels.
///
/// Coordinates are continuous with the origin at the top-left corner of the raster: pixel
/// `(x, y)` covers `[x, x+1) × [y, y+1)` and has its centre at `(x + 0.5, y + 0.5)`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum PatternKind {
    /// Checkerboard of `square_px` squares shifted right/down by `offset_px`: pixel `(x, y)` is
    /// lit when `⌊(x − ox)/s⌋ + ⌊(y − oy)/s⌋` is even, so at offset 0 the top-left square is lit.
    /// Period `2·square_px` along both axes, α = ½.
    Checker { square_px: u32, offset_px: [u32; 2] },
    /// Binary stripes: lit where `(u − offset_px) mod period_px < width_px`, `u` = x for
    /// vertical stripes, y for horizontal. α = width/period.
    Stripes {
        orientation: Orientation,
        width_px: u32,
        period_px: u32,
        offset_px: u32,
    },
    /// Phase `k = phase_index` of an N-step sinusoid: linear intensity
    /// `0.5 + 0.5·cos(2π·u/period_px − 2π·k/N)` sampled at the pixel centre `u = x + 0.5`
    /// (vertical) or `u = y + 0.5` (horizontal); phase 0 is at the raster's left/top edge.
    Sinusoid {
        orientation: Orientation,
        period_px: f64,
        phase_index: usize,
        phases: usize,
    },
    /// Every pixel lit (α = 1).
    White,
    /// Every pixel dark (α = 0).
    Black,
    /// A thin line centred at `position_px` (a continuous coordinate along x for a vertical
    /// line, y for a horizontal one): a pixel is lit when its centre `c` satisfies
    /// `position − width/2 ≤ c < position + width/2`. The half-open rule lights exactly
    /// `width_px` pixels when the width is a whole number, wherever the centre falls.
    Line {
        orientation: Orientation,
        position_px: f64,
        width_px: f64,
    },
}

/// What a frame is for, as the separation and the capture plan see it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum PatternRole {
    /// A shifted binary pattern (checker or stripes) for max/min separation.
    HighFrequency,
    /// One phase of an N-step sinusoid; `phase_rad` = 2π·phase_index/phases.
    Sinusoid {
        phase_index: usize,
        phases: usize,
        phase_rad: f64,
    },
    /// All lit: the self-check frame `W`.
    White,
    /// All dark: the projector black frame.
    Black,
    /// A thin line for scattering profiles.
    Line,
}

/// One frame of a pattern set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pattern {
    /// Stable name, usable as a file name (`checker-s8-x3-y0`, `white`, …).
    pub name: String,
    pub kind: PatternKind,
    /// Index of the `[[group]]` in the set's file that produced this frame.
    pub group: usize,
}

impl Pattern {
    /// The frame's role.
    pub fn role(&self) -> PatternRole {
        match &self.kind {
            PatternKind::Checker { .. } | PatternKind::Stripes { .. } => PatternRole::HighFrequency,
            PatternKind::Sinusoid {
                phase_index,
                phases,
                ..
            } => PatternRole::Sinusoid {
                phase_index: *phase_index,
                phases: *phases,
                phase_rad: phase_rad(*phase_index, *phases),
            },
            PatternKind::White => PatternRole::White,
            PatternKind::Black => PatternRole::Black,
            PatternKind::Line { .. } => PatternRole::Line,
        }
    }

    /// The lit fraction α over one full period (not over a raster, which may cut a period).
    ///
    /// Binary patterns: the exact fraction of lit pixels in a period (checker ½, stripes
    /// width/period). Sinusoid: the mean of the ideal linear intensity over a period, ½.
    /// White 1, black 0. A line has no period and lights a vanishing part of an unbounded
    /// screen: 0 here; use [`Pattern::raster_lit_fraction`] for a given raster.
    pub fn lit_fraction(&self) -> f64 {
        match &self.kind {
            PatternKind::Checker { .. } => 0.5,
            PatternKind::Stripes {
                width_px,
                period_px,
                ..
            } => {
                if *period_px == 0 {
                    0.0
                } else {
                    f64::from(*width_px) / f64::from(*period_px)
                }
            }
            PatternKind::Sinusoid { .. } => 0.5,
            PatternKind::White => 1.0,
            PatternKind::Black | PatternKind::Line { .. } => 0.0,
        }
    }

    /// Mean produced linear intensity over a `width × height` raster; for binary patterns the
    /// exact fraction of lit pixels (counted, not estimated). 0 for an empty raster.
    pub fn raster_lit_fraction(&self, width: u32, height: u32, gamma: &GammaTable) -> f64 {
        let n = u64::from(width) * u64::from(height);
        if n == 0 {
            return 0.0;
        }
        match self.profile(width, height, gamma) {
            Profile::Const(d) => gamma.linear_for_drive(d),
            Profile::Cols(cols) => {
                mean_linear(&cols, gamma) // each column repeats over every row
            }
            Profile::Rows(rows) => mean_linear(&rows, gamma),
            Profile::Checker { cols, rows } => {
                let cx1 = cols.iter().filter(|&&p| p).count() as u64;
                let cy1 = rows.iter().filter(|&&p| p).count() as u64;
                let (cx0, cy0) = (u64::from(width) - cx1, u64::from(height) - cy1);
                // Lit where the column and row parities agree.
                (cx0 * cy0 + cx1 * cy1) as f64 / n as f64
            }
        }
    }

    /// The period `[along x, along y]` in projector pixels; `f64::INFINITY` along an axis the
    /// pattern does not vary on; `None` for flat frames and lines.
    pub fn period_px(&self) -> Option<[f64; 2]> {
        match &self.kind {
            PatternKind::Checker { square_px, .. } => {
                let p = 2.0 * f64::from(*square_px);
                Some([p, p])
            }
            PatternKind::Stripes {
                orientation,
                period_px,
                ..
            } => Some(orientation.along(f64::from(*period_px))),
            PatternKind::Sinusoid {
                orientation,
                period_px,
                ..
            } => Some(orientation.along(*period_px)),
            PatternKind::White | PatternKind::Black | PatternKind::Line { .. } => None,
        }
    }

    /// Ideal linear intensity (before quantisation) at pixel `(x, y)`, 0..1.
    pub fn ideal_linear(&self, x: u32, y: u32) -> f64 {
        match &self.kind {
            PatternKind::Sinusoid {
                orientation,
                period_px,
                phase_index,
                phases,
            } => {
                let u = f64::from(orientation.pick(x, y)) + 0.5;
                sinusoid(u, *period_px, *phase_index, *phases)
            }
            _ => {
                if self.binary_lit(x, y) {
                    1.0
                } else {
                    0.0
                }
            }
        }
    }

    /// The 8-bit drive value at pixel `(x, y)`; binary frames give exactly 0 or 255.
    pub fn drive_value(&self, x: u32, y: u32, gamma: &GammaTable) -> u8 {
        match &self.kind {
            PatternKind::Sinusoid { .. } => gamma.drive_for_linear(self.ideal_linear(x, y)),
            _ => {
                if self.binary_lit(x, y) {
                    LIT
                } else {
                    DARK
                }
            }
        }
    }

    /// The relative linear light the projector actually produces at `(x, y)`: the gamma table
    /// applied to the quantised drive value. This, not the ideal cosine, is what a simulator or
    /// an N-step estimator should use.
    pub fn linear_value(&self, x: u32, y: u32, gamma: &GammaTable) -> f32 {
        gamma.linear_for_drive(self.drive_value(x, y, gamma)) as f32
    }

    /// Drive values of a `width × height` raster, row-major, one byte per pixel.
    pub fn render_u8(&self, width: u32, height: u32, gamma: &GammaTable) -> Vec<u8> {
        let (w, h) = (width as usize, height as usize);
        match self.profile(width, height, gamma) {
            Profile::Const(d) => vec![d; w * h],
            Profile::Cols(cols) => {
                let mut out = Vec::with_capacity(w * h);
                for _ in 0..h {
                    out.extend_from_slice(&cols);
                }
                out
            }
            Profile::Rows(rows) => {
                let mut out = Vec::with_capacity(w * h);
                for &d in &rows {
                    out.extend(std::iter::repeat_n(d, w));
                }
                out
            }
            Profile::Checker { cols, rows } => {
                let even: Vec<u8> = cols.iter().map(|&c| if c { DARK } else { LIT }).collect();
                let odd: Vec<u8> = cols.iter().map(|&c| if c { LIT } else { DARK }).collect();
                let mut out = Vec::with_capacity(w * h);
                for &r in &rows {
                    out.extend_from_slice(if r { &odd } else { &even });
                }
                out
            }
        }
    }

    /// Produced linear light of a `width × height` raster, row-major (see
    /// [`Pattern::linear_value`]).
    pub fn render_linear(&self, width: u32, height: u32, gamma: &GammaTable) -> Vec<f32> {
        let mut lut = [0f32; 256];
        for (d, v) in lut.iter_mut().enumerate() {
            *v = gamma.linear_for_drive(d as u8) as f32;
        }
        self.render_u8(width, height, gamma)
            .into_iter()
            .map(|d| lut[d as usize])
            .collect()
    }

    /// The produced linear light as a one-channel [`Image`] (what a simulated projector emits).
    pub fn render_image(
        &self,
        width: u32,
        height: u32,
        gamma: &GammaTable,
    ) -> Result<Image, ImageError> {
        Image::from_vec(
            width as usize,
            height as usize,
            1,
            self.render_linear(width, height, gamma),
        )
    }

    /// Which pixels are driven at 255: for binary frames exactly the lit pixels (a sinusoid
    /// reaches 255 only at its crests).
    pub fn lit_mask(&self, width: u32, height: u32, gamma: &GammaTable) -> Mask {
        let data = self
            .render_u8(width, height, gamma)
            .into_iter()
            .map(|d| d == LIT)
            .collect();
        Mask::from_vec(width as usize, height as usize, data)
            .unwrap_or_else(|| Mask::new(width as usize, height as usize, false))
    }

    /// Whether a binary frame lights `(x, y)`; false for sinusoids.
    fn binary_lit(&self, x: u32, y: u32) -> bool {
        match &self.kind {
            PatternKind::Checker {
                square_px,
                offset_px,
            } => {
                checker_parity(x, offset_px[0], *square_px)
                    == checker_parity(y, offset_px[1], *square_px)
            }
            PatternKind::Stripes {
                orientation,
                width_px,
                period_px,
                offset_px,
            } => stripe_lit(orientation.pick(x, y), *offset_px, *width_px, *period_px),
            PatternKind::Line {
                orientation,
                position_px,
                width_px,
            } => line_lit(orientation.pick(x, y), *position_px, *width_px),
            PatternKind::White => true,
            PatternKind::Black | PatternKind::Sinusoid { .. } => false,
        }
    }

    /// Every frame is constant, a function of x only, of y only, or (checker) of the parities
    /// of x and y: rendering evaluates the 1-D profile once and repeats it.
    fn profile(&self, width: u32, height: u32, gamma: &GammaTable) -> Profile {
        let cols_of = |f: &dyn Fn(u32) -> u8| (0..width).map(f).collect::<Vec<u8>>();
        let rows_of = |f: &dyn Fn(u32) -> u8| (0..height).map(f).collect::<Vec<u8>>();
        let along = |o: Orientation, f: &dyn Fn(u32) -> u8| match o {
            Orientation::Vertical => Profile::Cols(cols_of(f)),
            Orientation::Horizontal => Profile::Rows(rows_of(f)),
        };
        match &self.kind {
            PatternKind::White => Profile::Const(LIT),
            PatternKind::Black => Profile::Const(DARK),
            PatternKind::Checker {
                square_px,
                offset_px,
            } => Profile::Checker {
                cols: (0..width)
                    .map(|x| checker_parity(x, offset_px[0], *square_px))
                    .collect(),
                rows: (0..height)
                    .map(|y| checker_parity(y, offset_px[1], *square_px))
                    .collect(),
            },
            PatternKind::Stripes {
                orientation,
                width_px,
                period_px,
                offset_px,
            } => along(*orientation, &|u| {
                if stripe_lit(u, *offset_px, *width_px, *period_px) {
                    LIT
                } else {
                    DARK
                }
            }),
            PatternKind::Line {
                orientation,
                position_px,
                width_px,
            } => along(*orientation, &|u| {
                if line_lit(u, *position_px, *width_px) {
                    LIT
                } else {
                    DARK
                }
            }),
            PatternKind::Sinusoid {
                orientation,
                period_px,
                phase_index,
                phases,
            } => along(*orientation, &|u| {
                gamma.drive_for_linear(sinusoid(
                    f64::from(u) + 0.5,
                    *period_px,
                    *phase_index,
                    *phases,
                ))
            }),
        }
    }
}

enum Profile {
    Const(u8),
    Cols(Vec<u8>),
    Rows(Vec<u8>),
    /// Parity (true = odd square index) of each column and row.
    Checker {
        cols: Vec<bool>,
        rows: Vec<bool>,
    },
}

fn mean_linear(drives: &[u8], gamma: &GammaTable) -> f64 {
    if drives.is_empty() {
        return 0.0;
    }
    // Binary profiles sum exact 0s and 1s: the mean is the exact lit count over the length.
    drives
        .iter()
        .map(|&d| gamma.linear_for_drive(d))
        .sum::<f64>()
        / drives.len() as f64
}

/// 2π·k/N.
pub(crate) fn phase_rad(phase_index: usize, phases: usize) -> f64 {
    if phases == 0 {
        0.0
    } else {
        TAU * phase_index as f64 / phases as f64
    }
}

fn sinusoid(u: f64, period_px: f64, phase_index: usize, phases: usize) -> f64 {
    0.5 + 0.5 * (TAU * u / period_px - phase_rad(phase_index, phases)).cos()
}

/// Parity of the checker square index along one axis: `⌊(u − offset)/s⌋` odd.
fn checker_parity(u: u32, offset: u32, square_px: u32) -> bool {
    if square_px == 0 {
        return false;
    }
    (i64::from(u) - i64::from(offset))
        .div_euclid(i64::from(square_px))
        .rem_euclid(2)
        == 1
}

fn stripe_lit(u: u32, offset: u32, width_px: u32, period_px: u32) -> bool {
    if period_px == 0 {
        return false;
    }
    (i64::from(u) - i64::from(offset)).rem_euclid(i64::from(period_px)) < i64::from(width_px)
}

fn line_lit(u: u32, position_px: f64, width_px: f64) -> bool {
    let c = f64::from(u) + 0.5;
    let half = 0.5 * width_px;
    position_px - half <= c && c < position_px + half
}
