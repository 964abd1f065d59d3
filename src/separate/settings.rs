//! Settings of the separation: which estimator, the projector black level, masks, noise model.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::error::SeparateError;

/// How L+ and L− (the lit and unlit levels of each pixel) are estimated from the frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EstimatorKind {
    /// Per-pixel maximum and minimum over the high-frequency frames (Nayar et al. 2006).
    /// Streaming, one read of each frame, memory independent of the frame count; biased upward
    /// (max) and downward (min) by about k(n)·σ on noisy frames.
    MaxMin,
    /// Two-pass classification: every sample of a pixel is classed lit / unlit / ambiguous from
    /// the max–min midpoint and a guard band, outliers (partially lit samples) are rejected
    /// around a robust class centre, and each class is averaged. Removes the order-statistic
    /// bias and averages the noise down; keeps the high-frequency frames in memory
    /// (N × frame).
    Classify,
    /// N-phase sinusoid (N ≥ 3, equally spaced): offset and amplitude by the DFT.
    Sinusoid,
    /// Shifted checkerboards on a full shift grid: every sample enters a per-pixel weighted
    /// least squares against a blind rank-1 model of its partial coverage, with the white and
    /// black frames, and (by default) a guided-filter prior on the smooth global component.
    /// Uses all samples, partially lit ones included; keeps the frames in memory (N × frame).
    /// Frames without checker geometry fall back to `classify` (recorded in the notes).
    Fit,
}

impl EstimatorKind {
    /// Every estimator, in the order they are listed in messages.
    pub const ALL: [EstimatorKind; 4] = [Self::Fit, Self::MaxMin, Self::Classify, Self::Sinusoid];

    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::MaxMin => "max-min",
            Self::Classify => "classify",
            Self::Sinusoid => "sinusoid",
            Self::Fit => "fit",
        }
    }

    /// Whether this estimator takes sinusoid frames (else shifted binary patterns).
    pub fn needs_sinusoids(self) -> bool {
        !self.is_binary()
    }

    /// Whether this estimator takes binary high-frequency frames (max/min state).
    pub fn is_binary(self) -> bool {
        matches!(self, Self::MaxMin | Self::Classify | Self::Fit)
    }

    /// Whether this estimator keeps every high-frequency frame in memory.
    pub fn keeps_frames(self) -> bool {
        matches!(self, Self::Classify | Self::Fit)
    }
}

impl fmt::Display for EstimatorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EstimatorKind {
    type Err = SeparateError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        Self::ALL
            .iter()
            .copied()
            .find(|k| k.name().eq_ignore_ascii_case(t))
            .ok_or_else(|| SeparateError::UnknownEstimator {
                name: s.to_string(),
                valid: Self::ALL.map(|k| k.name()).join(", "),
            })
    }
}

/// Where the projector black level b (unlit / lit output ratio) comes from.
///
/// The default is `FromWhiteBlack`: the session captures white and black before the patterns,
/// and a measured b beats a guessed one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum BlackLevel {
    /// A known b in [0, 1).
    Given(f64),
    /// Estimated as the median over foreground samples of black / white (both dark-subtracted).
    #[default]
    FromWhiteBlack,
}

/// Camera noise in digital numbers: σ²(DN) = gain · DN + read².
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseModel {
    /// DN per photo-electron (the shot-noise slope of the variance).
    pub gain_dn_per_electron: f64,
    /// Read noise standard deviation in DN.
    pub read_noise_dn: f64,
}

impl Default for NoiseModel {
    fn default() -> Self {
        Self {
            gain_dn_per_electron: 1.0,
            read_noise_dn: 0.0,
        }
    }
}

impl NoiseModel {
    /// Standard deviation (DN) of a sample whose dark-subtracted mean is `dn`.
    pub fn sigma_dn(&self, dn: f64) -> f64 {
        (self.gain_dn_per_electron * dn.max(0.0) + self.read_noise_dn * self.read_noise_dn).sqrt()
    }

    /// Checks that both parameters are finite and non-negative, and not both zero.
    pub fn validate(&self) -> Result<(), SeparateError> {
        let g = self.gain_dn_per_electron;
        if !g.is_finite() || g < 0.0 {
            return Err(invalid(
                "noise.gain_dn_per_electron",
                g,
                "must be finite and >= 0",
            ));
        }
        let r = self.read_noise_dn;
        if !r.is_finite() || r < 0.0 {
            return Err(invalid("noise.read_noise_dn", r, "must be finite and >= 0"));
        }
        if g == 0.0 && r == 0.0 {
            return Err(invalid(
                "noise",
                "gain 0, read 0",
                "a noise model with zero noise would reject every sample that is not exactly \
                 at the class centre; leave `noise` out instead",
            ));
        }
        Ok(())
    }
}

/// Tuning of the `fit` estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitSettings {
    /// Radius in camera pixels of the guided filter that smooths the global component before D
    /// is refitted; 0 keeps the per-pixel estimate. Keep it well below the global kernel's
    /// width on the subject (millimetres) in pixels.
    pub global_smoothing_px: usize,
    /// Regularisation ε of that guided filter, relative to the squared mean white level: the
    /// local slope of global against white is shrunk where the white level varies less than
    /// about √ε of its mean.
    pub smoothing_eps: f64,
    /// A sample is on a plateau (fully lit or unlit along that axis) where the learned edge
    /// spread function reaches this fraction of its plateau; those samples set the scale of
    /// the pixel's coverage.
    pub plateau_level: f64,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            global_smoothing_px: 4,
            smoothing_eps: 1e-5,
            plateau_level: 0.99,
        }
    }
}

impl FitSettings {
    /// Checks the radius and the plateau level.
    pub fn validate(&self) -> Result<(), SeparateError> {
        if self.global_smoothing_px > 64 {
            return Err(invalid(
                "fit.global_smoothing_px",
                self.global_smoothing_px,
                "must be at most 64 (camera pixels)",
            ));
        }
        let e = self.smoothing_eps;
        if !e.is_finite() || e <= 0.0 || e > 1.0 {
            return Err(invalid("fit.smoothing_eps", e, "must be in (0, 1]"));
        }
        let l = self.plateau_level;
        if !l.is_finite() || !(0.5..1.0).contains(&l) {
            return Err(invalid("fit.plateau_level", l, "must be in [0.5, 1)"));
        }
        Ok(())
    }
}

/// Tuning of the `classify` estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassifySettings {
    /// Half-width of the ambiguous band around the max–min midpoint, as a fraction of the
    /// max–min range: samples within `midpoint ± guard_fraction · (max − min)` are rejected as
    /// partially lit. In [0, 0.5).
    pub guard_fraction: f64,
    /// Samples farther than `reject_sigma` noise standard deviations from their class centre
    /// (a one-sided median) are rejected too: this drops the partially lit samples the guard
    /// band keeps. > 0.
    pub reject_sigma: f64,
}

impl Default for ClassifySettings {
    fn default() -> Self {
        Self {
            guard_fraction: 0.25,
            reject_sigma: 2.0,
        }
    }
}

impl ClassifySettings {
    /// Checks the ranges documented on the fields.
    pub fn validate(&self) -> Result<(), SeparateError> {
        let g = self.guard_fraction;
        if !g.is_finite() || !(0.0..0.5).contains(&g) {
            return Err(invalid("classify.guard_fraction", g, "must be in [0, 0.5)"));
        }
        let r = self.reject_sigma;
        if !r.is_finite() || r <= 0.0 {
            return Err(invalid(
                "classify.reject_sigma",
                r,
                "must be finite and > 0",
            ));
        }
        Ok(())
    }
}

/// Everything the separation needs besides the frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SeparationSettings {
    /// The estimator; `classify` by default (the bias-corrected one).
    pub estimator: EstimatorKind,
    /// The projector black level b, given or measured.
    pub black_level: BlackLevel,
    /// A pixel is background when its white-frame level (mean over channels) is below this
    /// fraction of the white frame's `background_percentile`. In [0, 1).
    pub background_threshold: f64,
    /// The percentile (0–100] of the white frame the threshold is relative to; a high
    /// percentile rather than the maximum so that a few hot pixels do not move it.
    pub background_percentile: f64,
    /// Raw level (DN, before dark subtraction) at or above which a sample counts as saturated.
    pub saturation_dn: Option<f32>,
    /// Camera noise model; `classify` uses it for its outlier threshold when given (otherwise
    /// it estimates the noise per pixel from the samples).
    pub noise: Option<NoiseModel>,
    /// Tuning of the `classify` estimator.
    pub classify: ClassifySettings,
    /// Tuning of the `fit` estimator.
    pub fit: FitSettings,
}

impl Default for SeparationSettings {
    fn default() -> Self {
        Self {
            estimator: EstimatorKind::Fit,
            black_level: BlackLevel::default(),
            background_threshold: 0.05,
            background_percentile: 99.0,
            saturation_dn: None,
            noise: None,
            classify: ClassifySettings::default(),
            fit: FitSettings::default(),
        }
    }
}

impl SeparationSettings {
    /// Checks every value; the error names the key and the bad value.
    pub fn validate(&self) -> Result<(), SeparateError> {
        if let BlackLevel::Given(b) = self.black_level {
            if !b.is_finite() || !(0.0..1.0).contains(&b) {
                return Err(invalid("black_level.given", b, "must be in [0, 1)"));
            }
        }
        let t = self.background_threshold;
        if !t.is_finite() || !(0.0..1.0).contains(&t) {
            return Err(invalid("background_threshold", t, "must be in [0, 1)"));
        }
        let p = self.background_percentile;
        if !p.is_finite() || p <= 0.0 || p > 100.0 {
            return Err(invalid("background_percentile", p, "must be in (0, 100]"));
        }
        if let Some(s) = self.saturation_dn {
            if !s.is_finite() || s <= 0.0 {
                return Err(invalid("saturation_dn", s, "must be finite and > 0"));
            }
        }
        if let Some(n) = &self.noise {
            n.validate()?;
        }
        self.classify.validate()?;
        self.fit.validate()
    }
}

fn invalid(key: &'static str, value: impl fmt::Display, reason: &str) -> SeparateError {
    SeparateError::InvalidSetting {
        key,
        value: crate::num::short(value.to_string()),
        reason: reason.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimator_names_round_trip() {
        for k in EstimatorKind::ALL {
            assert_eq!(k.name().parse::<EstimatorKind>().unwrap(), k);
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{}\"", k.name()));
            assert_eq!(serde_json::from_str::<EstimatorKind>(&json).unwrap(), k);
        }
        assert_eq!(
            " Max-Min ".parse::<EstimatorKind>().unwrap(),
            EstimatorKind::MaxMin
        );
    }

    #[test]
    fn unknown_estimator_lists_valid_names() {
        let err = "maxmin".parse::<EstimatorKind>().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("`maxmin`"), "{msg}");
        for k in EstimatorKind::ALL {
            assert!(msg.contains(k.name()), "{msg}");
        }
    }

    #[test]
    fn defaults_validate_and_serde_round_trip() {
        let s = SeparationSettings::default();
        s.validate().unwrap();
        assert_eq!(s.estimator, EstimatorKind::Fit);
        let text = toml::to_string(&s).unwrap();
        let back: SeparationSettings = toml::from_str(&text).unwrap();
        assert_eq!(back, s);
        let given: SeparationSettings =
            toml::from_str("estimator = \"max-min\"\nblack_level = { given = 0.02 }\n").unwrap();
        assert_eq!(given.black_level, BlackLevel::Given(0.02));
        assert_eq!(given.estimator, EstimatorKind::MaxMin);
        assert!(toml::from_str::<SeparationSettings>("estimater = \"max-min\"").is_err());
    }

    #[test]
    fn validate_names_the_bad_key() {
        let cases: Vec<(SeparationSettings, &str)> = vec![
            (
                SeparationSettings {
                    black_level: BlackLevel::Given(1.0),
                    ..Default::default()
                },
                "black_level.given",
            ),
            (
                SeparationSettings {
                    background_threshold: -0.1,
                    ..Default::default()
                },
                "background_threshold",
            ),
            (
                SeparationSettings {
                    background_percentile: 0.0,
                    ..Default::default()
                },
                "background_percentile",
            ),
            (
                SeparationSettings {
                    saturation_dn: Some(f32::NAN),
                    ..Default::default()
                },
                "saturation_dn",
            ),
            (
                SeparationSettings {
                    noise: Some(NoiseModel {
                        gain_dn_per_electron: -1.0,
                        read_noise_dn: 1.0,
                    }),
                    ..Default::default()
                },
                "noise.gain_dn_per_electron",
            ),
            (
                SeparationSettings {
                    classify: ClassifySettings {
                        guard_fraction: 0.5,
                        ..Default::default()
                    },
                    ..Default::default()
                },
                "classify.guard_fraction",
            ),
        ];
        for (s, key) in cases {
            match s.validate() {
                Err(SeparateError::InvalidSetting { key: k, .. }) => assert_eq!(k, key),
                other => panic!("{key}: expected InvalidSetting, got {other:?}"),
            }
        }
    }

    #[test]
    fn noise_sigma_follows_model() {
        let n = NoiseModel {
            gain_dn_per_electron: 2.0,
            read_noise_dn: 3.0,
        };
        assert!((n.sigma_dn(8.0) - 5.0).abs() < 1e-12);
        assert!((n.sigma_dn(-4.0) - 3.0).abs() < 1e-12);
    }
}
