//! A pattern set: parsed, validated, expanded into frames; shipped sets.

use std::path::Path;

use serde::Deserialize;
use toml::de::{DeTable, DeValue, ValueDeserializer};
use toml::Spanned;

use super::coverage::{self, CoverageReport};
use super::error::PatternError;
use super::frame::{Pattern, PatternKind};
use super::gamma::GammaTable;
use super::spec::{GroupSpec, PatternSetSpec, KNOWN_KINDS};

/// Name of the set used when none is asked for.
pub const DEFAULT_SET: &str = "nayar-checker";

const SHIPPED_NAMES: &[&str] = &[
    "nayar-checker",
    "stripes-vertical",
    "stripes-horizontal",
    "sinusoid-3",
    "sinusoid-8",
    "profile-line",
    "profile-centre",
    "flat",
];

const SHIPPED: &[(&str, &str)] = &[
    (
        "nayar-checker",
        include_str!("../../patterns/nayar-checker.toml"),
    ),
    (
        "stripes-vertical",
        include_str!("../../patterns/stripes-vertical.toml"),
    ),
    (
        "stripes-horizontal",
        include_str!("../../patterns/stripes-horizontal.toml"),
    ),
    ("sinusoid-3", include_str!("../../patterns/sinusoid-3.toml")),
    ("sinusoid-8", include_str!("../../patterns/sinusoid-8.toml")),
    (
        "profile-line",
        include_str!("../../patterns/profile-line.toml"),
    ),
    (
        "profile-centre",
        include_str!("../../patterns/profile-centre.toml"),
    ),
    ("flat", include_str!("../../patterns/flat.toml")),
];

/// An ordered set of frames and the projector gamma they are rendered with.
///
/// Frame order: the pattern groups (high-frequency, sinusoid, line) in file order, then `white`,
/// then `black`. Within a checker group the x shift varies fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct PatternSet {
    pub name: String,
    pub description: String,
    pub patterns: Vec<Pattern>,
    pub gamma: GammaTable,
    spec: PatternSetSpec,
    origin: String,
}

impl PatternSet {
    /// Parses a set from TOML text; `origin` (a file name) labels every error.
    ///
    /// Errors carry the line and column of the offending value (see [`parse_spec`]).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, PatternError> {
        Self::from_spec(parse_spec(text, origin)?, origin)
    }

    /// Builds a set from its settings (validated here).
    pub fn from_spec(spec: PatternSetSpec, origin: &str) -> Result<Self, PatternError> {
        spec.validate_from(origin)?;
        let gamma = spec.gamma_table(origin)?;
        let patterns = spec
            .groups
            .iter()
            .enumerate()
            .flat_map(|(i, g)| g.frames(i))
            .collect();
        Ok(Self {
            name: spec.name.clone(),
            description: spec.description.clone(),
            patterns,
            gamma,
            spec,
            origin: origin.to_string(),
        })
    }

    /// Reads and parses a TOML file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, PatternError> {
        let path = path.as_ref();
        let text = crate::io::read_text_limited(path, "pattern set", crate::io::MAX_TEXT_BYTES)
            .map_err(|source| PatternError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// A set shipped with the tool (see [`PatternSet::shipped_names`]).
    pub fn shipped(name: &str) -> Result<Self, PatternError> {
        let text = Self::shipped_toml(name)?;
        Self::from_toml_str(text, &format!("patterns/{name}.toml"))
    }

    /// The TOML text of a shipped set, e.g. to write it out as a starting point.
    pub fn shipped_toml(name: &str) -> Result<&'static str, PatternError> {
        SHIPPED
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| *t)
            .ok_or_else(|| PatternError::UnknownShipped {
                name: name.to_string(),
                known: SHIPPED_NAMES,
            })
    }

    /// Names of the shipped sets; the first is the default.
    pub fn shipped_names() -> &'static [&'static str] {
        SHIPPED_NAMES
    }

    /// A shipped set by name, otherwise a TOML file at that path.
    ///
    /// A name that is neither shipped nor an existing file gives `UnknownShipped` (listing the
    /// shipped names) unless it looks like a path (ends in `.toml` or has a separator), which
    /// gives the read error for that path.
    pub fn resolve(name_or_path: &str) -> Result<Self, PatternError> {
        if SHIPPED_NAMES.contains(&name_or_path) {
            return Self::shipped(name_or_path);
        }
        let path = Path::new(name_or_path);
        let looks_like_path = name_or_path.ends_with(".toml")
            || name_or_path.contains('/')
            || name_or_path.contains(std::path::MAIN_SEPARATOR);
        if path.is_file() || looks_like_path {
            return Self::from_file(path);
        }
        Err(PatternError::UnknownShipped {
            name: name_or_path.to_string(),
            known: SHIPPED_NAMES,
        })
    }

    /// The settings the set was built from.
    pub fn spec(&self) -> &PatternSetSpec {
        &self.spec
    }

    /// Where the set came from (file name or `patterns/<name>.toml`).
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Coverage of every high-frequency group (checker, stripes, sinusoid), in group order.
    pub fn coverage(&self) -> Vec<CoverageReport> {
        self.spec
            .groups
            .iter()
            .enumerate()
            .filter_map(|(i, g)| {
                let frames = self.group_frames(i);
                // The spec was validated when the set was built, so offsets cannot collide.
                coverage::report(g, i, frames).ok().flatten()
            })
            .collect()
    }

    /// Nayar's condition for every high-frequency group and blur half-width `w` px (of the
    /// projector-to-camera point spread, in projector px): shift steps ≤ s − 2w with the shifts
    /// spanning the whole period; sinusoids above Nyquist with period > 4w. The error names the
    /// group, the step and the limit.
    pub fn check_coverage(&self, blur_half_width_px: f64) -> Result<(), PatternError> {
        let w = blur_half_width_px;
        if !(w.is_finite() && w >= 0.0) {
            return Err(PatternError::bad(
                &self.origin,
                "check_coverage",
                "blur_half_width_px",
                w,
                "must be a finite number ≥ 0",
            ));
        }
        for g in self.spec.groups.iter().enumerate() {
            if let Some(r) = coverage::report(g.1, g.0, self.group_frames(g.0))? {
                coverage::check(&self.name, &r, w)?;
            }
        }
        Ok(())
    }

    /// Index of the white frame.
    pub fn white_index(&self) -> Option<usize> {
        self.patterns
            .iter()
            .position(|p| matches!(p.kind, PatternKind::White))
    }

    /// Index of the black frame.
    pub fn black_index(&self) -> Option<usize> {
        self.patterns
            .iter()
            .position(|p| matches!(p.kind, PatternKind::Black))
    }

    /// Indices of the frames of group `group`.
    pub fn group_frames(&self, group: usize) -> Vec<usize> {
        self.patterns
            .iter()
            .enumerate()
            .filter(|(_, p)| p.group == group)
            .map(|(i, _)| i)
            .collect()
    }

    /// The frame called `name`.
    pub fn find(&self, name: &str) -> Option<(usize, &Pattern)> {
        self.patterns
            .iter()
            .enumerate()
            .find(|(_, p)| p.name == name)
    }

    /// The set as TOML (what [`PatternSet::from_toml_str`] reads back to an equal set).
    pub fn to_toml_string(&self) -> Result<String, PatternError> {
        toml::to_string(&self.spec).map_err(|e| {
            PatternError::bad(&self.origin, "set", "toml", e, "cannot serialise the set")
        })
    }

    /// The group specs, in file order.
    pub fn groups(&self) -> &[GroupSpec] {
        &self.spec.groups
    }
}

/// Parses the TOML form of a set without validating its values.
///
/// Each `[[group]]` is deserialised on its own, straight from the parsed document, once its
/// `kind` is known: serde's internally tagged enums buffer their input and would lose the
/// positions, so every error inside a group would point at the `[[group]]` header. This way an
/// error names the group and points at the bad value.
pub fn parse_spec(text: &str, origin: &str) -> Result<PatternSetSpec, PatternError> {
    let toml_err = |e: toml::de::Error| PatternError::from_toml(origin, text, &e);
    let root = DeTable::parse(text).map_err(toml_err)?;
    let root_span = root.span();
    let mut table = root.into_inner();
    let groups = table.remove("group");
    let mut spec =
        PatternSetSpec::deserialize(toml::de::Deserializer::from(Spanned::new(root_span, table)))
            .map_err(toml_err)?;
    let at = |span: std::ops::Range<usize>, message: String| {
        PatternError::toml_at(origin, text, span.start, &message)
    };
    let Some(groups) = groups else {
        return Ok(spec);
    };
    let groups_span = groups.span();
    let DeValue::Array(items) = groups.into_inner() else {
        return Err(at(
            groups_span,
            "`group` must be an array of tables, written [[group]]".to_string(),
        ));
    };
    for (i, item) in items.into_iter().enumerate() {
        let span = item.span();
        let DeValue::Table(mut fields) = item.into_inner() else {
            return Err(at(
                span,
                format!("group {i} must be a table, written [[group]]"),
            ));
        };
        let Some(kind) = fields.remove("kind") else {
            return Err(at(
                span,
                format!(
                    "group {i}: missing `kind`; known kinds: {}",
                    KNOWN_KINDS.join(", ")
                ),
            ));
        };
        let kind_span = kind.span();
        let kind_name = match kind.get_ref() {
            DeValue::String(k) => k.to_string(),
            other => {
                return Err(at(
                    kind_span,
                    format!(
                        "group {i}: `kind` must be a string, got a {}",
                        other.type_str()
                    ),
                ))
            }
        };
        let body = || ValueDeserializer::from(Spanned::new(span.clone(), DeValue::Table(fields)));
        let in_group = |e: toml::de::Error| {
            let mut err = PatternError::from_toml(origin, text, &e);
            if let PatternError::Toml { message, .. } = &mut err {
                *message = format!("group {i} ({kind_name}): {message}");
            }
            err
        };
        let group = match kind_name.as_str() {
            "checker" => GroupSpec::Checker(Deserialize::deserialize(body()).map_err(in_group)?),
            "stripes" => GroupSpec::Stripes(Deserialize::deserialize(body()).map_err(in_group)?),
            "sinusoid" => GroupSpec::Sinusoid(Deserialize::deserialize(body()).map_err(in_group)?),
            "white" => GroupSpec::White(Deserialize::deserialize(body()).map_err(in_group)?),
            "black" => GroupSpec::Black(Deserialize::deserialize(body()).map_err(in_group)?),
            "line" => GroupSpec::Line(Deserialize::deserialize(body()).map_err(in_group)?),
            _ => {
                let (line, _) = super::error::line_col_of(text, kind_span.start);
                return Err(PatternError::UnknownKind {
                    origin: origin.to_string(),
                    group: i,
                    line: Some(line),
                    kind: kind_name,
                    known: KNOWN_KINDS,
                });
            }
        };
        spec.groups.push(group);
    }
    Ok(spec)
}
