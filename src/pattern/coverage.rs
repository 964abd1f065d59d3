//! Does a group of shifted patterns light every scene point fully in one frame and leave it fully
//! dark in another? (Nayar et al. 2006: shift steps ≤ s − 2w, shifts spanning the whole period.)

use std::fmt;

use serde::Serialize;

use super::error::PatternError;
use super::spec::{AxisOffsets, GroupSpec};
use super::Axis;
use crate::num::Num;

/// Coverage of one shifted axis of a binary group.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxisCoverage {
    pub axis: Axis,
    /// Period along this axis (2·square for a checker), px.
    pub period_px: u32,
    /// Offsets of the frames along this axis, in generation order, whole px in `0..period`.
    pub offsets_px: Vec<u32>,
    /// The step asked for (period/shifts or the explicit step), before rounding.
    pub ideal_step_px: f64,
    /// Whether offsets were rounded to whole pixels (period not divisible by the shift count).
    pub rounded: bool,
    /// Largest gap between consecutive offsets around the period circle, wrap-around included.
    pub max_step_px: u32,
    /// The wrap-around gap: from the largest offset back to the smallest plus one period.
    pub wrap_gap_px: u32,
    /// Length of the lit run along this axis within one period (square, or stripe width).
    pub lit_run_px: u32,
    /// Length of the dark run along this axis within one period.
    pub dark_run_px: u32,
    /// `max_step_px ≤ min(lit_run, dark_run)`: with no blur, every point along this axis falls
    /// inside a lit run in one frame and inside a dark run in another.
    pub covers_period: bool,
}

impl AxisCoverage {
    fn new(axis: Axis, o: AxisOffsets, lit_run_px: u32, dark_run_px: u32) -> Self {
        let mut sorted = o.offsets_px.clone();
        sorted.sort_unstable();
        sorted.dedup();
        let (max_step_px, wrap_gap_px) = circular_gaps(&sorted, o.period_px);
        Self {
            axis,
            period_px: o.period_px,
            offsets_px: o.offsets_px,
            ideal_step_px: o.ideal_step_px,
            rounded: o.rounded,
            max_step_px,
            wrap_gap_px,
            lit_run_px,
            dark_run_px,
            covers_period: max_step_px <= lit_run_px.min(dark_run_px),
        }
    }

    /// The largest step a blur of half-width `w` px allows: `min(lit, dark) − 2w`.
    pub fn step_limit_px(&self, blur_half_width_px: f64) -> f64 {
        f64::from(self.lit_run_px.min(self.dark_run_px)) - 2.0 * blur_half_width_px
    }
}

/// (largest gap, wrap-around gap) of sorted distinct offsets on a circle of `period`.
fn circular_gaps(sorted: &[u32], period: u32) -> (u32, u32) {
    let (Some(&first), Some(&last)) = (sorted.first(), sorted.last()) else {
        return (period, period);
    };
    let wrap = period - last + first;
    let interior = sorted.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0);
    (interior.max(wrap), wrap)
}

/// Coverage of one high-frequency group (checker, stripes or sinusoid).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoverageReport {
    /// Index of the `[[group]]` in the set.
    pub group: usize,
    /// `checker`, `stripes` or `sinusoid`.
    pub kind: &'static str,
    /// Indices of the group's frames in the set.
    pub frames: Vec<usize>,
    /// α of each frame over one period.
    pub lit_fraction: f64,
    /// Period `[along x, along y]`, px (`inf` along an axis the pattern does not vary on).
    pub period_px: [f64; 2],
    /// Shifted axes of a binary group (checker: x and y; stripes: one); empty for sinusoids.
    pub axes: Vec<AxisCoverage>,
    /// Some shift offset was rounded to a whole pixel.
    pub rounded_offsets: bool,
    /// Binary groups: every projector pixel is lit in at least one frame and dark in at least
    /// one (pixel-exact, no blur). `None` for sinusoids.
    pub every_pixel_lit_and_dark: Option<bool>,
    /// Sinusoids: number of phases.
    pub phases: Option<usize>,
    /// Sinusoids: period above 2 px, the sampling limit of the projector's pixel grid.
    pub nyquist_ok: Option<bool>,
    /// Binary: every axis covers its period (Nayar's criterion with no blur). Sinusoid: the
    /// phases are N ≥ 3 equal steps over 2π and the period is above Nyquist.
    pub covers_period: bool,
}

impl fmt::Display for CoverageReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "group {} ({}): {} frames, alpha {}, ",
            self.group,
            self.kind,
            self.frames.len(),
            Num(self.lit_fraction)
        )?;
        for a in &self.axes {
            write!(
                f,
                "{:?}: period {} px, offsets {:?}, max step {} px (ideal {:.3}{}), covers: {}; ",
                a.axis,
                a.period_px,
                a.offsets_px,
                a.max_step_px,
                Num(a.ideal_step_px),
                if a.rounded { ", rounded" } else { "" },
                a.covers_period
            )?;
        }
        if let (Some(n), Some(ok)) = (self.phases, self.nyquist_ok) {
            write!(f, "{n} phases, period above Nyquist: {ok}; ")?;
        }
        if let Some(every) = self.every_pixel_lit_and_dark {
            write!(f, "every pixel lit and dark: {every}; ")?;
        }
        write!(f, "covers period: {}", self.covers_period)
    }
}

/// Builds the report of group `index` whose frames are `frames`; `None` for groups that are
/// not high-frequency (flat frames, lines).
pub(crate) fn report(
    spec: &GroupSpec,
    index: usize,
    frames: Vec<usize>,
) -> Result<Option<CoverageReport>, PatternError> {
    let offsets = |a| spec.axis_offsets_checked("coverage", index, a);
    let r = match spec {
        GroupSpec::Checker(c) => {
            let s = c.square_px;
            let mut axes = Vec::new();
            for (a, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
                if let Some(o) = offsets(a)? {
                    axes.push(AxisCoverage::new(axis, o, s, s));
                }
            }
            // Along an axis whose offsets leave a gap > s, some pixels see only one square
            // parity; a pixel never lit (or never dark) needs such pixels on both axes.
            let every = axes.iter().any(|a| a.max_step_px <= s);
            let p = 2.0 * f64::from(s);
            CoverageReport {
                group: index,
                kind: spec.kind_name(),
                frames,
                lit_fraction: 0.5,
                period_px: [p, p],
                rounded_offsets: axes.iter().any(|a| a.rounded),
                covers_period: axes.iter().all(|a| a.covers_period),
                axes,
                every_pixel_lit_and_dark: Some(every),
                phases: None,
                nyquist_ok: None,
            }
        }
        GroupSpec::Stripes(st) => {
            let mut axes = Vec::new();
            if let Some(o) = offsets(0)? {
                axes.push(AxisCoverage::new(
                    st.orientation.varying_axis(),
                    o,
                    st.width_px,
                    st.period_px.saturating_sub(st.width_px),
                ));
            }
            // A pixel is lit by an offset within the `width` offsets ending at it and dark by one
            // within the other `period − width`: both exist for every pixel iff no gap exceeds
            // either run, which is exactly `covers_period`.
            let covers = axes.iter().all(|a| a.covers_period);
            CoverageReport {
                group: index,
                kind: spec.kind_name(),
                frames,
                lit_fraction: if st.period_px == 0 {
                    0.0
                } else {
                    f64::from(st.width_px) / f64::from(st.period_px)
                },
                period_px: st.orientation.along(f64::from(st.period_px)),
                rounded_offsets: axes.iter().any(|a| a.rounded),
                covers_period: covers,
                axes,
                every_pixel_lit_and_dark: Some(covers),
                phases: None,
                nyquist_ok: None,
            }
        }
        GroupSpec::Sinusoid(s) => {
            let nyquist = s.period_px > 2.0;
            CoverageReport {
                group: index,
                kind: spec.kind_name(),
                frames,
                lit_fraction: 0.5,
                period_px: s.orientation.along(s.period_px),
                axes: Vec::new(),
                rounded_offsets: false,
                every_pixel_lit_and_dark: None,
                phases: Some(s.phases),
                nyquist_ok: Some(nyquist),
                covers_period: nyquist && s.phases >= 3,
            }
        }
        GroupSpec::White(_) | GroupSpec::Black(_) | GroupSpec::Line(_) => return Ok(None),
    };
    Ok(Some(r))
}

/// Nayar's condition for one report and blur half-width `w` (validated by the caller).
pub(crate) fn check(set: &str, r: &CoverageReport, w: f64) -> Result<(), PatternError> {
    let fail = |step_px: f64, limit_px: f64, detail: String| PatternError::Coverage {
        set: set.to_string(),
        group: r.group,
        kind: r.kind,
        step_px,
        limit_px,
        detail,
    };
    for a in &r.axes {
        let run = a.lit_run_px.min(a.dark_run_px);
        let limit = a.step_limit_px(w);
        let step = f64::from(a.max_step_px);
        let what = if r.kind == "checker" {
            "square s"
        } else {
            "shorter run s = min(width, period − width)"
        };
        if limit <= 0.0 {
            return Err(fail(
                step,
                limit,
                format!(
                    "blur half-width {} px leaves no fully lit or fully dark point: {what} = \
                     {} px, limit s − 2w = {} px",
                    Num(w),
                    run,
                    Num(limit)
                ),
            ));
        }
        if step > limit {
            let mut sorted = a.offsets_px.clone();
            sorted.sort_unstable();
            let interior = sorted.windows(2).map(|w| w[1] - w[0]).max().unwrap_or(0);
            let detail = if a.wrap_gap_px > interior && a.offsets_px.len() > 1 {
                let span =
                    sorted.last().copied().unwrap_or(0) - sorted.first().copied().unwrap_or(0);
                format!(
                    "shifts along {:?} (offsets {:?} px) span only {span} of the {} px period: the \
                     gap from the last shift back to the first is {} px, above the limit \
                     s − 2w = {} px ({what} = {} px, blur half-width {} px)",
                    a.axis,
                    a.offsets_px,
                    a.period_px,
                    a.wrap_gap_px,
                    Num(limit),
                    run,
                    Num(w)
                )
            } else if a.offsets_px.len() == 1 {
                format!(
                    "a single shift along {:?} cannot cover the {} px period (limit s − 2w = \
                     {} px, {what} = {} px, blur half-width {} px)",
                    a.axis,
                    a.period_px,
                    Num(limit),
                    run,
                    Num(w)
                )
            } else {
                format!(
                    "shift step {} px along {:?} (offsets {:?} px) exceeds the limit s − 2w = \
                     {} px ({what} = {} px, blur half-width {} px): use more shifts",
                    a.max_step_px,
                    a.axis,
                    a.offsets_px,
                    Num(limit),
                    run,
                    Num(w)
                )
            };
            return Err(fail(step, limit, detail));
        }
    }
    if let (Some(false), [px, py]) = (r.nyquist_ok, r.period_px) {
        let p = px.min(py);
        return Err(fail(
            p,
            2.0,
            format!(
                "sinusoid period {} px is not above 2 px (Nyquist of the projector grid)",
                Num(p)
            ),
        ));
    }
    if r.kind == "sinusoid" {
        let p = r.period_px[0].min(r.period_px[1]);
        // The analogue of s − 2w > 0 with s = half a period: a blur as wide as half a period
        // leaves almost no modulation.
        if p <= 4.0 * w {
            return Err(fail(
                p,
                4.0 * w,
                format!(
                    "sinusoid period {} px must exceed 4w = {} px for blur half-width {} px",
                    Num(p),
                    Num(4.0 * w),
                    Num(w)
                ),
            ));
        }
    }
    Ok(())
}
