//! Errors of the pattern layer.

use std::path::PathBuf;

use thiserror::Error;

/// Every way loading, validating or checking a pattern set can fail.
///
/// `origin` is the file name (or `shipped:<name>`) the set came from, so that a message read in a
/// log says which file to fix.
#[derive(Debug, Error)]
pub enum PatternError {
    /// The TOML text does not parse, or does not match the expected structure.
    #[error(
        "{origin}{}: {message}{}",
        line_col(*line, *column),
        excerpt.as_ref().map(|t| format!(" (at `{t}`)")).unwrap_or_default()
    )]
    Toml {
        origin: String,
        /// 1-based line of the offending text, when the TOML parser reports a position.
        line: Option<usize>,
        /// 1-based column (in characters) of the offending text.
        column: Option<usize>,
        message: String,
        /// The offending line of the file, trimmed (and shortened when long).
        excerpt: Option<String>,
    },

    /// A `[[group]]` names a pattern kind this version does not know.
    #[error(
        "{origin}{}: group {group}: unknown pattern kind `{kind}`; known kinds: {}",
        line_col(*line, None),
        known.join(", ")
    )]
    UnknownKind {
        origin: String,
        group: usize,
        line: Option<usize>,
        kind: String,
        known: &'static [&'static str],
    },

    /// A value parses but makes no sense (zero square, width ≥ period, fewer than 3 phases, …).
    #[error("{origin}: {location}: `{key}` = {value}: {reason}")]
    BadValue {
        origin: String,
        /// `group 2 (stripes)`, `gamma_levels`, `set`, … — where in the file.
        location: String,
        key: String,
        value: String,
        reason: String,
    },

    /// `shipped(name)` with a name that is not shipped.
    #[error("unknown shipped pattern set `{name}`; shipped sets: {}", known.join(", "))]
    UnknownShipped {
        name: String,
        known: &'static [&'static str],
    },

    /// A high-frequency group does not light every scene point fully in one frame and leave it
    /// fully dark in another, for the blur half-width asked for.
    #[error("pattern set `{set}`: group {group} ({kind}): {detail}")]
    Coverage {
        set: String,
        group: usize,
        kind: &'static str,
        /// Largest step between consecutive shifts (including the wrap-around), in projector px.
        step_px: f64,
        /// The largest step the blur allows.
        limit_px: f64,
        detail: String,
    },

    /// A pattern-set file could not be read.
    #[error("pattern set {source}")]
    Io {
        path: PathBuf,
        source: crate::io::IoLayerError,
    },
}

fn line_col(line: Option<usize>, column: Option<usize>) -> String {
    match (line, column) {
        (Some(l), Some(c)) => format!(":{l}:{c}"),
        (Some(l), None) => format!(":{l}"),
        _ => String::new(),
    }
}

/// 1-based (line, column) of a byte offset in `text`; the column counts characters.
pub(crate) fn line_col_of(text: &str, byte: usize) -> (usize, usize) {
    let byte = byte.min(text.len());
    // Step back to a char boundary so that slicing cannot fail on a multi-byte character.
    let mut end = byte;
    while end > 0 && !text.is_char_boundary(end) {
        end -= 1;
    }
    let before = &text[..end];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let column = before[line_start..].chars().count() + 1;
    (line, column)
}

/// The trimmed text of 1-based `line`, at most 60 characters.
fn excerpt_of(text: &str, line: usize) -> Option<String> {
    let l = text.lines().nth(line.checked_sub(1)?)?.trim();
    if l.is_empty() {
        return None;
    }
    let mut out: String = l.chars().take(60).collect();
    if l.chars().count() > 60 {
        out.push('…');
    }
    Some(out)
}

impl PatternError {
    pub(crate) fn from_toml(origin: &str, text: &str, err: &toml::de::Error) -> Self {
        match err.span() {
            Some(span) => Self::toml_at(origin, text, span.start, err.message().trim_end()),
            None => PatternError::Toml {
                origin: origin.to_string(),
                line: None,
                column: None,
                message: err.message().trim_end().to_string(),
                excerpt: None,
            },
        }
    }

    /// A TOML error at byte offset `at` of `text`.
    pub(crate) fn toml_at(origin: &str, text: &str, at: usize, message: &str) -> Self {
        let (line, column) = line_col_of(text, at);
        PatternError::Toml {
            origin: origin.to_string(),
            line: Some(line),
            column: Some(column),
            message: message.to_string(),
            excerpt: excerpt_of(text, line),
        }
    }

    pub(crate) fn bad(
        origin: &str,
        location: impl Into<String>,
        key: impl Into<String>,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        PatternError::BadValue {
            origin: origin.to_string(),
            location: location.into(),
            key: key.into(),
            value: crate::num::short(value.to_string()),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_col_counts_lines_and_chars() {
        let text = "a = 1\nbé = 2\nc";
        assert_eq!(line_col_of(text, 0), (1, 1));
        assert_eq!(line_col_of(text, 6), (2, 1));
        // 'é' is two bytes: the byte after it is column 3.
        assert_eq!(line_col_of(text, 9), (2, 3));
        // Inside the multi-byte char: falls back to its start.
        assert_eq!(line_col_of(text, 8), (2, 2));
        assert_eq!(line_col_of(text, 1000), (3, 2));
    }
}
