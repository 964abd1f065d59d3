//! A measured scattering profile and its CSV form.
//!
//! A **line** profile is the exitance across a thin projected line, `x_mm,L` with L in 1/mm for
//! unit incident power per mm of line (∫ L dx = total diffuse reflectance); a **point** profile
//! is the radial exitance around a pencil beam, `r_mm,R_per_mm2` (∫ R 2πr dr = total). An
//! optional third column `stderr` is the one-sigma uncertainty of each value, in its unit.
//!
//! The CSV is what `skinrig session` writes as `profile.csv` and what `skinrig fit --profile`
//! reads, so profiles measured elsewhere or simulated by the Monte Carlo can be fitted:
//!
//! ```text
//! # comments and blank lines are ignored
//! x_mm,L,stderr
//! -4.95,1.2e-4,3e-6
//! ...
//! ```
//!
//! The header names the geometry; positions must be finite and strictly increasing (a line
//! profile may span both sides of the line, x < 0 and x > 0; a point profile has r ≥ 0). Values
//! may be zero or negative (a background-subtracted far tail is noisy); the fitter decides what
//! to do with them. Stderr, when given, must be positive and finite.

use std::fmt::Write as _;

use super::error::FitError;
use crate::num::Num;

/// How the profile was excited.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Geometry {
    /// Across an infinitely long thin line: `x_mm,L` (1/mm).
    #[default]
    Line,
    /// Around a pencil beam: `r_mm,R_per_mm2` (1/mm²).
    Point,
}

impl Geometry {
    /// The CSV header's position and value column names.
    pub fn columns(self) -> (&'static str, &'static str) {
        match self {
            Self::Line => ("x_mm", "L"),
            Self::Point => ("r_mm", "R_per_mm2"),
        }
    }

    /// "line" or "point".
    pub fn name(self) -> &'static str {
        match self {
            Self::Line => "line",
            Self::Point => "point",
        }
    }
}

/// One sample of a profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileSample {
    /// x (line, signed distance from the line centre) or r (point), in mm.
    pub pos_mm: f64,
    /// L in 1/mm (line) or R in 1/mm² (point).
    pub value: f64,
    /// One-sigma uncertainty of `value`, same unit; `None` when the source gave none.
    pub stderr: Option<f64>,
}

/// A validated measured profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    geometry: Geometry,
    samples: Vec<ProfileSample>,
}

/// The fewest samples a profile must have to be worth fitting (a far and a near region, each
/// with more samples than the two parameters fitted there).
pub const MIN_SAMPLES: usize = 6;

impl Profile {
    /// Validates and wraps samples; `source_name` names them in errors.
    pub fn new(
        geometry: Geometry,
        samples: Vec<ProfileSample>,
        source_name: &str,
    ) -> Result<Self, FitError> {
        let bad = |what: String| FitError::BadProfile {
            source_name: source_name.to_string(),
            what,
        };
        if samples.len() < MIN_SAMPLES {
            return Err(bad(format!(
                "{} samples; a fit needs at least {MIN_SAMPLES}",
                samples.len()
            )));
        }
        let (pos_name, value_name) = geometry.columns();
        for (i, s) in samples.iter().enumerate() {
            if !s.pos_mm.is_finite() || !s.value.is_finite() {
                return Err(bad(format!(
                    "sample {i}: {pos_name} = {}, {value_name} = {} must be finite",
                    Num(s.pos_mm),
                    Num(s.value)
                )));
            }
            if geometry == Geometry::Point && s.pos_mm < 0.0 {
                return Err(bad(format!(
                    "sample {i}: r_mm = {} is negative (a point profile is radial)",
                    Num(s.pos_mm)
                )));
            }
            if let Some(e) = s.stderr {
                if !(e.is_finite() && e > 0.0) {
                    return Err(bad(format!(
                        "sample {i} at {pos_name} = {}: stderr = {} must be positive and finite",
                        Num(s.pos_mm),
                        Num(e)
                    )));
                }
            }
            if let Some(prev) = i.checked_sub(1).and_then(|j| samples.get(j)) {
                if s.pos_mm <= prev.pos_mm {
                    return Err(bad(format!(
                        "sample {i}: {pos_name} = {} does not increase (previous {})",
                        Num(s.pos_mm),
                        Num(prev.pos_mm)
                    )));
                }
            }
        }
        let with_err = samples.iter().filter(|s| s.stderr.is_some()).count();
        if with_err != 0 && with_err != samples.len() {
            return Err(bad(format!(
                "{with_err} of {} samples have a stderr: give it for all or none",
                samples.len()
            )));
        }
        Ok(Self { geometry, samples })
    }

    /// Line or point.
    pub fn geometry(&self) -> Geometry {
        self.geometry
    }

    /// The samples, positions strictly increasing.
    pub fn samples(&self) -> &[ProfileSample] {
        &self.samples
    }

    /// Whether every sample carries an uncertainty.
    pub fn has_stderr(&self) -> bool {
        self.samples.iter().all(|s| s.stderr.is_some())
    }

    /// Parses the CSV form (see the module docs); `source_name` names the text in errors.
    pub fn parse_csv(text: &str, source_name: &str) -> Result<Self, FitError> {
        let err = |line: usize, what: String| FitError::ProfileParse {
            source_name: source_name.to_string(),
            line,
            what,
        };
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let Some((hline, header)) = lines.next() else {
            return Err(err(
                1,
                "empty: expected a header `x_mm,L[,stderr]` or `r_mm,R_per_mm2[,stderr]`".into(),
            ));
        };
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        let geometry = match cols.first().copied() {
            Some("x_mm") => Geometry::Line,
            Some("r_mm") => Geometry::Point,
            _ => {
                return Err(err(
                    hline,
                    format!(
                        "header `{header}`: the first column must be x_mm (line) or r_mm (point)"
                    ),
                ))
            }
        };
        let (_, value_name) = geometry.columns();
        // `skinrig model profile --geometry line` names its column `L_per_mm`: the same thing.
        let is_value = |v: &str| v == value_name || (geometry == Geometry::Line && v == "L_per_mm");
        let with_stderr = match cols.as_slice() {
            [_, v] if is_value(v) => false,
            [_, v, e] if is_value(v) && *e == "stderr" => true,
            _ => {
                let (p, v) = geometry.columns();
                return Err(err(
                    hline,
                    format!("header `{header}`: expected `{p},{v}` or `{p},{v},stderr`"),
                ));
            }
        };
        let width = if with_stderr { 3 } else { 2 };
        let mut samples = Vec::new();
        for (n, l) in lines {
            let fields: Vec<&str> = l.split(',').map(str::trim).collect();
            if fields.len() != width {
                return Err(err(
                    n,
                    format!("`{l}`: {} fields, the header has {width}", fields.len()),
                ));
            }
            let mut nums = [0.0f64; 3];
            for (k, (f, slot)) in fields.iter().zip(nums.iter_mut()).enumerate() {
                *slot = f
                    .parse::<f64>()
                    .map_err(|_| err(n, format!("field {} `{f}` is not a number", k + 1)))?;
            }
            samples.push(ProfileSample {
                pos_mm: nums[0],
                value: nums[1],
                stderr: with_stderr.then_some(nums[2]),
            });
        }
        Self::new(geometry, samples, source_name)
    }

    /// The CSV form, parseable by [`Self::parse_csv`] to the same profile (values written with
    /// the shortest form that reads back to the same f64).
    pub fn to_csv(&self) -> String {
        let (p, v) = self.geometry.columns();
        let mut out = String::new();
        let with_err = self.has_stderr();
        let _ = if with_err {
            writeln!(out, "{p},{v},stderr")
        } else {
            writeln!(out, "{p},{v}")
        };
        for s in &self.samples {
            let _ = match s.stderr {
                Some(e) if with_err => writeln!(out, "{:e},{:e},{:e}", s.pos_mm, s.value, e),
                _ => writeln!(out, "{:e},{:e}", s.pos_mm, s.value),
            };
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize) -> Profile {
        let samples = (0..n)
            .map(|i| ProfileSample {
                pos_mm: -2.0 + 0.5 * i as f64,
                value: (-(i as f64)).exp() * 0.3,
                stderr: Some(1e-3 + i as f64 * 1e-5),
            })
            .collect();
        Profile::new(Geometry::Line, samples, "test").unwrap()
    }

    #[test]
    fn csv_round_trips_exactly() {
        let p = line(9);
        let q = Profile::parse_csv(&p.to_csv(), "roundtrip").unwrap();
        assert_eq!(p, q);
    }

    #[test]
    fn point_profile_without_stderr_parses() {
        let text = "# from the MC\n\nr_mm,R_per_mm2\n0,1\n0.1,0.5\n0.2,0.25\n0.3,0.1\n0.4,0.05\n0.5,0.02\n";
        let p = Profile::parse_csv(text, "mc.csv").unwrap();
        assert_eq!(p.geometry(), Geometry::Point);
        let model_csv = "x_mm,L_per_mm\n0,1\n1,0.5\n2,0.25\n3,0.1\n4,0.05\n5,0.02\n";
        let q = Profile::parse_csv(model_csv, "model.csv").unwrap();
        assert_eq!(q.geometry(), Geometry::Line);
        assert_eq!(p.samples().len(), 6);
        assert!(!p.has_stderr());
    }

    #[test]
    fn bad_text_names_the_line_and_the_field() {
        let cases = [
            ("", "empty"),
            ("y_mm,L\n", "first column"),
            ("x_mm,R_per_mm2\n", "expected `x_mm,L`"),
            ("x_mm,L\n0,1\n1,oops\n", "`oops` is not a number"),
            ("x_mm,L\n0,1,2\n", "3 fields"),
        ];
        for (text, needle) in cases {
            let e = Profile::parse_csv(text, "p.csv").unwrap_err().to_string();
            assert!(e.starts_with("p.csv:"), "{e}");
            assert!(e.contains(needle), "{text:?}: {e}");
        }
        let e = Profile::parse_csv("x_mm,L\n\n0,1\n1,oops\n", "p.csv")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("p.csv:4:"), "{e}");
    }

    #[test]
    fn invalid_samples_are_refused() {
        let good = line(8).samples().to_vec();
        let mut unsorted = good.clone();
        unsorted.swap(2, 3);
        let mut nan = good.clone();
        nan[4].value = f64::NAN;
        let mut zero_err = good.clone();
        zero_err[1].stderr = Some(0.0);
        let mut mixed = good.clone();
        mixed[5].stderr = None;
        for (samples, needle) in [
            (unsorted, "does not increase"),
            (nan, "must be finite"),
            (zero_err, "positive and finite"),
            (mixed, "all or none"),
            (good[..3].to_vec(), "at least"),
        ] {
            let e = Profile::new(Geometry::Line, samples, "t")
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{e}");
        }
        let negative_r = vec![
            ProfileSample {
                pos_mm: -0.1,
                value: 1.0,
                stderr: None
            };
            1
        ]
        .into_iter()
        .chain((0..6).map(|i| ProfileSample {
            pos_mm: i as f64,
            value: 1.0,
            stderr: None,
        }))
        .collect();
        let e = Profile::new(Geometry::Point, negative_r, "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("negative"), "{e}");
    }
}
