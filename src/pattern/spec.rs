//! The TOML form of a pattern set: settings structs, validation, and expansion into frames.

use serde::{Deserialize, Serialize};

use super::error::PatternError;
use super::frame::{Pattern, PatternKind};
use super::gamma::GammaTable;
use super::Orientation;

/// Pattern kinds accepted in `[[group]]` tables, as written in `kind = "…"`.
pub const KNOWN_KINDS: &[&str] = &["checker", "stripes", "sinusoid", "white", "black", "line"];

/// Most frames one set may expand to: every frame is captured (and rasterised) once per
/// session, and 4096 frames are minutes of capture at camera rates, far above any published
/// separation set; a count from a typo or a corrupt file is refused before anything is built
/// for it.
pub const MAX_SET_FRAMES: u64 = 4096;

/// A whole pattern-set file.
///
/// ```toml
/// name = "nayar-checker"
/// description = "…"
/// gamma = 2.2                 # or gamma_levels = [256 numbers]; default 2.2
/// [[group]]
/// kind = "checker"
/// square_px = 8
/// shifts = [5, 5]
/// [[group]]
/// kind = "white"
/// [[group]]
/// kind = "black"
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatternSetSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Power-law exponent of the projector; exclusive with `gamma_levels`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma: Option<f64>,
    /// 256 measured linear output levels, one per drive value; exclusive with `gamma`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma_levels: Option<Vec<f64>>,
    /// The frame groups, in projection order.
    #[serde(rename = "group", default)]
    pub groups: Vec<GroupSpec>,
}

impl Default for PatternSetSpec {
    /// The default set, `nayar-checker`: 5×5 shifted checkerboards of 8 px squares, white, black.
    fn default() -> Self {
        Self {
            name: "nayar-checker".to_string(),
            description:
                "Nayar et al. 2006: 5x5 shifts of an 8 px checkerboard, then white and black"
                    .to_string(),
            gamma: None,
            gamma_levels: None,
            groups: vec![
                GroupSpec::Checker(CheckerSpec::default()),
                GroupSpec::White(FlatSpec {}),
                GroupSpec::Black(FlatSpec {}),
            ],
        }
    }
}

/// One `[[group]]`: a kind and its parameters; it expands into one or more frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum GroupSpec {
    Checker(CheckerSpec),
    Stripes(StripesSpec),
    Sinusoid(SinusoidSpec),
    White(FlatSpec),
    Black(FlatSpec),
    Line(LineSpec),
}

/// Shifted checkerboards: `shifts[0] × shifts[1]` frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckerSpec {
    /// Side of one square, projector px; the period is twice this.
    pub square_px: u32,
    /// Number of shifts along x and y.
    #[serde(deserialize_with = "pair")]
    pub shifts: [u32; 2],
    /// Explicit shift steps along x and y; default: `2·square_px / shifts`, each offset
    /// rounded to whole pixels.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "optional_pair"
    )]
    pub step_px: Option<[u32; 2]>,
}

/// An `[x, y]` pair, exactly two numbers: serde's fixed-size arrays ignore extra elements in
/// TOML, so `shifts = [5, 5, 5]` would pass as `[5, 5]`.
fn pair<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[u32; 2], D::Error> {
    let v: Vec<u32> = Deserialize::deserialize(d)?;
    match v.as_slice() {
        [x, y] => Ok([*x, *y]),
        _ => Err(serde::de::Error::invalid_length(
            v.len(),
            &"an array of length 2, [x, y]",
        )),
    }
}

fn optional_pair<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<[u32; 2]>, D::Error> {
    pair(d).map(Some)
}

impl Default for CheckerSpec {
    fn default() -> Self {
        Self {
            square_px: 8,
            shifts: [5, 5],
            step_px: None,
        }
    }
}

/// Shifted binary stripes (lines): `shifts` frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StripesSpec {
    /// `vertical`: stripes vary along x; `horizontal`: along y.
    pub orientation: Orientation,
    /// Lit width per period, projector px.
    pub width_px: u32,
    pub period_px: u32,
    pub shifts: u32,
    /// Explicit step; default `period_px / shifts`, offsets rounded to whole pixels.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_px: Option<u32>,
}

impl Default for StripesSpec {
    fn default() -> Self {
        Self {
            orientation: Orientation::Vertical,
            width_px: 8,
            period_px: 16,
            shifts: 8,
            step_px: None,
        }
    }
}

/// N-step sinusoid: `phases` frames with phases 2πk/N.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SinusoidSpec {
    pub orientation: Orientation,
    pub period_px: f64,
    /// N ≥ 3.
    pub phases: usize,
}

impl Default for SinusoidSpec {
    fn default() -> Self {
        Self {
            orientation: Orientation::Vertical,
            period_px: 16.0,
            phases: 3,
        }
    }
}

/// A flat frame (`white` or `black`) takes no parameters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlatSpec {}

/// Thin lines for scattering profiles: one frame per position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineSpec {
    pub orientation: Orientation,
    pub width_px: f64,
    /// A single centre (continuous coordinate, may be fractional); exclusive with
    /// `positions_px`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_px: Option<f64>,
    /// Several centres, one frame each.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub positions_px: Option<Vec<f64>>,
}

impl Default for LineSpec {
    fn default() -> Self {
        Self {
            orientation: Orientation::Vertical,
            width_px: 2.0,
            position_px: None,
            positions_px: Some(vec![128.0, 256.0, 384.0]),
        }
    }
}

macro_rules! group_validate {
    ($($spec:ident => $variant:ident),*) => {$(
        impl $spec {
            /// Checks the values (the same checks as in a `[[group]]` of a set file).
            pub fn validate(&self) -> Result<(), PatternError> {
                let group = GroupSpec::$variant(self.clone());
                group.validate_at("settings", group.kind_name())
            }
        }
    )*};
}

group_validate!(CheckerSpec => Checker, StripesSpec => Stripes, SinusoidSpec => Sinusoid,
    LineSpec => Line);

impl FlatSpec {
    /// A flat frame has nothing to check.
    pub fn validate(&self) -> Result<(), PatternError> {
        Ok(())
    }
}

/// Shift offsets along one axis, whole pixels in `0..period`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct AxisOffsets {
    pub period_px: u32,
    pub offsets_px: Vec<u32>,
    /// The ideal step (period/shifts, or the explicit step).
    pub ideal_step_px: f64,
    /// True when an offset had to be rounded to a whole pixel.
    pub rounded: bool,
}

impl GroupSpec {
    /// The `kind` string as written in TOML.
    pub fn kind_name(&self) -> &'static str {
        match self {
            GroupSpec::Checker(_) => "checker",
            GroupSpec::Stripes(_) => "stripes",
            GroupSpec::Sinusoid(_) => "sinusoid",
            GroupSpec::White(_) => "white",
            GroupSpec::Black(_) => "black",
            GroupSpec::Line(_) => "line",
        }
    }

    /// Checks the group's values; `index` and `origin` only label the error.
    pub fn validate(&self, origin: &str, index: usize) -> Result<(), PatternError> {
        self.validate_at(origin, &format!("group {index} ({})", self.kind_name()))
    }

    /// [`GroupSpec::validate`] with the location written out (`group 2 (stripes)`).
    fn validate_at(&self, origin: &str, at: &str) -> Result<(), PatternError> {
        let bad = |key: &str, value: &dyn std::fmt::Display, reason: &str| {
            PatternError::bad(origin, at, key, value, reason)
        };
        let count = self.frame_count();
        if count > MAX_SET_FRAMES {
            let key = match self {
                GroupSpec::Sinusoid(_) => "phases",
                GroupSpec::Line(_) => "positions_px",
                _ => "shifts",
            };
            return Err(bad(
                key,
                &format!("({count} frames)"),
                &format!("a set makes at most {MAX_SET_FRAMES} frames"),
            ));
        }
        match self {
            GroupSpec::Checker(c) => {
                if c.square_px == 0 {
                    return Err(bad("square_px", &0, "the square must be at least 1 px"));
                }
                let period = u64::from(c.square_px) * 2;
                if period > u64::from(u32::MAX) {
                    return Err(bad("square_px", &c.square_px, "square too large"));
                }
                for (axis, &n) in ["x", "y"].iter().zip(&c.shifts) {
                    if n == 0 {
                        return Err(bad(
                            "shifts",
                            &format!("{:?}", c.shifts),
                            &format!("the number of shifts along {axis} must be at least 1"),
                        ));
                    }
                }
                if let Some(step) = c.step_px {
                    if step.iter().zip(&c.shifts).any(|(&st, &n)| st == 0 && n > 1) {
                        return Err(bad(
                            "step_px",
                            &format!("{step:?}"),
                            "a step must be ≥ 1 px along every axis with more than one shift",
                        ));
                    }
                }
                for a in 0..2 {
                    self.offsets_at(origin, at, a)?;
                }
            }
            GroupSpec::Stripes(s) => {
                if s.period_px == 0 {
                    return Err(bad("period_px", &0, "the period must be at least 1 px"));
                }
                if s.width_px == 0 {
                    return Err(bad("width_px", &0, "the lit width must be at least 1 px"));
                }
                if s.width_px >= s.period_px {
                    return Err(bad(
                        "width_px",
                        &s.width_px,
                        &format!(
                            "the lit width must be less than period_px = {} (no dark part left)",
                            s.period_px
                        ),
                    ));
                }
                if s.shifts == 0 {
                    return Err(bad("shifts", &0, "at least 1 shift"));
                }
                if s.step_px == Some(0) && s.shifts > 1 {
                    return Err(bad("step_px", &0, "the step must be ≥ 1 px"));
                }
                self.offsets_at(origin, at, 0)?;
            }
            GroupSpec::Sinusoid(s) => {
                if !(s.period_px.is_finite() && s.period_px > 0.0) {
                    return Err(bad(
                        "period_px",
                        &s.period_px,
                        "must be a finite number > 0",
                    ));
                }
                if s.phases < 3 {
                    return Err(bad(
                        "phases",
                        &s.phases,
                        "an N-step sinusoid needs N ≥ 3 phases to recover offset, amplitude and phase",
                    ));
                }
            }
            GroupSpec::White(_) | GroupSpec::Black(_) => {}
            GroupSpec::Line(l) => {
                if !(l.width_px.is_finite() && l.width_px > 0.0) {
                    return Err(bad("width_px", &l.width_px, "must be a finite number > 0"));
                }
                let positions = match (&l.position_px, &l.positions_px) {
                    (Some(_), Some(_)) => {
                        return Err(bad(
                            "position_px",
                            &"(with positions_px)",
                            "give either position_px or positions_px, not both",
                        ))
                    }
                    (None, None) => {
                        return Err(bad(
                            "positions_px",
                            &"(missing)",
                            "give position_px = X or positions_px = [X, …]",
                        ))
                    }
                    (Some(p), None) => std::slice::from_ref(p),
                    (None, Some(ps)) => ps.as_slice(),
                };
                if positions.is_empty() {
                    return Err(bad("positions_px", &"[]", "list at least one position"));
                }
                for (i, p) in positions.iter().enumerate() {
                    if !(p.is_finite() && *p >= 0.0) {
                        return Err(bad(
                            "positions_px",
                            &format!("{p} (entry {i})"),
                            "positions must be finite and ≥ 0",
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Offsets along one shifted axis (`a` = 0 for the first, 1 for the checker's y), with
    /// errors for repeated offsets. `None` for groups that are not shifted.
    pub(crate) fn axis_offsets_checked(
        &self,
        origin: &str,
        index: usize,
        a: usize,
    ) -> Result<Option<AxisOffsets>, PatternError> {
        self.offsets_at(origin, &format!("group {index} ({})", self.kind_name()), a)
    }

    fn offsets_at(
        &self,
        origin: &str,
        at: &str,
        a: usize,
    ) -> Result<Option<AxisOffsets>, PatternError> {
        let (period, n, step, key) = match self {
            GroupSpec::Checker(c) => (
                c.square_px.saturating_mul(2),
                c.shifts.get(a).copied().unwrap_or(1),
                c.step_px.and_then(|s| s.get(a).copied()),
                "shifts",
            ),
            GroupSpec::Stripes(s) if a == 0 => (s.period_px, s.shifts, s.step_px, "shifts"),
            _ => return Ok(None),
        };
        let offsets = shift_offsets(period, n, step);
        let mut sorted = offsets.offsets_px.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            let axis = if matches!(self, GroupSpec::Checker(_)) {
                ["x", "y"].get(a).copied().unwrap_or("x")
            } else {
                "the stripes' axis"
            };
            return Err(PatternError::bad(
                origin,
                at,
                if step.is_some() { "step_px" } else { key },
                format!("{n} shifts"),
                format!(
                    "two shifts along {axis} land on the same offset {} px (mod the {period} px \
                     period): fewer shifts or another step",
                    w[0]
                ),
            ));
        }
        Ok(Some(offsets))
    }

    /// How many frames `GroupSpec::frames` makes, without making them.
    pub fn frame_count(&self) -> u64 {
        match self {
            GroupSpec::Checker(c) => u64::from(c.shifts[0].max(1)) * u64::from(c.shifts[1].max(1)),
            GroupSpec::Stripes(s) => u64::from(s.shifts.max(1)),
            GroupSpec::Sinusoid(s) => s.phases as u64,
            GroupSpec::White(_) | GroupSpec::Black(_) => 1,
            GroupSpec::Line(l) => match (&l.position_px, &l.positions_px) {
                (Some(_), _) => 1,
                (None, Some(ps)) => ps.len() as u64,
                (None, None) => 0,
            },
        }
    }

    /// Expands the group into frames (call [`GroupSpec::validate`] first).
    pub(crate) fn frames(&self, index: usize) -> Vec<Pattern> {
        let frame = |name: String, kind: PatternKind| Pattern {
            name,
            kind,
            group: index,
        };
        match self {
            GroupSpec::Checker(c) => {
                let period = c.square_px.saturating_mul(2);
                let xs = shift_offsets(period, c.shifts[0], c.step_px.map(|s| s[0]));
                let ys = shift_offsets(period, c.shifts[1], c.step_px.map(|s| s[1]));
                let mut out = Vec::new();
                // y outer, x inner: frames sweep along x first, like reading order.
                for &oy in &ys.offsets_px {
                    for &ox in &xs.offsets_px {
                        out.push(frame(
                            format!("checker-s{}-x{ox}-y{oy}", c.square_px),
                            PatternKind::Checker {
                                square_px: c.square_px,
                                offset_px: [ox, oy],
                            },
                        ));
                    }
                }
                out
            }
            GroupSpec::Stripes(s) => {
                let o = shift_offsets(s.period_px, s.shifts, s.step_px);
                o.offsets_px
                    .iter()
                    .map(|&off| {
                        frame(
                            format!(
                                "stripes-{}-w{}-p{}-{}{off}",
                                s.orientation.letter(),
                                s.width_px,
                                s.period_px,
                                s.orientation.axis_letter()
                            ),
                            PatternKind::Stripes {
                                orientation: s.orientation,
                                width_px: s.width_px,
                                period_px: s.period_px,
                                offset_px: off,
                            },
                        )
                    })
                    .collect()
            }
            GroupSpec::Sinusoid(s) => (0..s.phases)
                .map(|k| {
                    frame(
                        format!(
                            "sinusoid-{}-p{}-n{}-k{k}",
                            s.orientation.letter(),
                            s.period_px,
                            s.phases
                        ),
                        PatternKind::Sinusoid {
                            orientation: s.orientation,
                            period_px: s.period_px,
                            phase_index: k,
                            phases: s.phases,
                        },
                    )
                })
                .collect(),
            GroupSpec::White(_) => vec![frame("white".to_string(), PatternKind::White)],
            GroupSpec::Black(_) => vec![frame("black".to_string(), PatternKind::Black)],
            GroupSpec::Line(l) => {
                let positions: Vec<f64> = match (&l.position_px, &l.positions_px) {
                    (Some(p), _) => vec![*p],
                    (None, Some(ps)) => ps.clone(),
                    (None, None) => Vec::new(),
                };
                positions
                    .into_iter()
                    // + 0.0 turns −0 into +0, so the name never reads `x-0`.
                    .map(|p| p + 0.0)
                    .map(|p| {
                        frame(
                            format!(
                                "line-{}-w{}-{}{p}",
                                l.orientation.letter(),
                                l.width_px,
                                l.orientation.axis_letter()
                            ),
                            PatternKind::Line {
                                orientation: l.orientation,
                                position_px: p,
                                width_px: l.width_px,
                            },
                        )
                    })
                    .collect()
            }
        }
    }
}

/// Offsets `k·step` (explicit step) or `round(k·period/n)` for `k < n`, all mod `period`.
///
/// Rounding is half-up in integer arithmetic, so it is exact and platform independent.
pub(crate) fn shift_offsets(period_px: u32, shifts: u32, step_px: Option<u32>) -> AxisOffsets {
    let p = u64::from(period_px.max(1));
    let n = u64::from(shifts.max(1));
    match step_px {
        Some(step) => AxisOffsets {
            period_px,
            offsets_px: (0..n)
                .map(|k| u32::try_from((k * u64::from(step)) % p).unwrap_or(0))
                .collect(),
            ideal_step_px: f64::from(step),
            rounded: false,
        },
        None => AxisOffsets {
            period_px,
            offsets_px: (0..n)
                .map(|k| u32::try_from(((2 * k * p + n) / (2 * n)) % p).unwrap_or(0))
                .collect(),
            ideal_step_px: p as f64 / n as f64,
            rounded: p % n != 0,
        },
    }
}

impl PatternSetSpec {
    /// Checks every value, the group order and that frame names are unique.
    pub fn validate(&self) -> Result<(), PatternError> {
        self.validate_from("pattern set")
    }

    /// [`PatternSetSpec::validate`] with `origin` (a file name) in the errors.
    pub fn validate_from(&self, origin: &str) -> Result<(), PatternError> {
        self.gamma_table(origin)?;
        if self.name.trim().is_empty() {
            return Err(PatternError::bad(
                origin,
                "set",
                "name",
                "\"\"",
                "the set needs a name",
            ));
        }
        if self.groups.is_empty() {
            return Err(PatternError::bad(
                origin,
                "set",
                "group",
                "(none)",
                "the set has no [[group]]",
            ));
        }
        // Order: pattern groups, then white, then black, so that every consumer finds the
        // calibration frames at the end and a set reads the same in every file.
        let rank = |g: &GroupSpec| match g {
            GroupSpec::White(_) => 1,
            GroupSpec::Black(_) => 2,
            _ => 0,
        };
        let mut seen_rank = 0;
        for (i, g) in self.groups.iter().enumerate() {
            g.validate(origin, i)?;
            let r = rank(g);
            if r < seen_rank || (r > 0 && r == seen_rank) {
                return Err(PatternError::bad(
                    origin,
                    format!("group {i} ({})", g.kind_name()),
                    "kind",
                    g.kind_name(),
                    "groups must come in the order: pattern groups, then one white, then one black",
                ));
            }
            seen_rank = r;
        }
        let total: u64 = self.groups.iter().map(GroupSpec::frame_count).sum();
        if total > MAX_SET_FRAMES {
            return Err(PatternError::bad(
                origin,
                "set",
                "group",
                format!("({total} frames)"),
                format!("a set makes at most {MAX_SET_FRAMES} frames"),
            ));
        }
        let mut names: std::collections::HashMap<String, usize> = Default::default();
        for (i, g) in self.groups.iter().enumerate() {
            for f in g.frames(i) {
                if let Some(other) = names.get(&f.name) {
                    return Err(PatternError::bad(
                        origin,
                        format!("group {i} ({})", g.kind_name()),
                        "name",
                        &f.name,
                        format!("frame name already produced by group {other}: frames are saved by name"),
                    ));
                }
                names.insert(f.name, i);
            }
        }
        Ok(())
    }

    /// The set's gamma table (default power 2.2).
    pub fn gamma_table(&self, origin: &str) -> Result<GammaTable, PatternError> {
        let relabel = |e: PatternError| match e {
            PatternError::BadValue {
                location,
                key,
                value,
                reason,
                ..
            } => PatternError::BadValue {
                origin: origin.to_string(),
                location,
                key,
                value,
                reason,
            },
            other => other,
        };
        match (&self.gamma, &self.gamma_levels) {
            (Some(_), Some(_)) => Err(PatternError::bad(
                origin,
                "gamma",
                "gamma",
                "(with gamma_levels)",
                "give either gamma or gamma_levels, not both",
            )),
            (Some(g), None) => GammaTable::power(*g).map_err(relabel),
            (None, Some(levels)) => GammaTable::from_levels(levels).map_err(relabel),
            (None, None) => Ok(GammaTable::default()),
        }
    }
}
