//! Errors of the separation layer.

use thiserror::Error;

use super::settings::EstimatorKind;
use crate::num::Num;

/// Everything that can go wrong while configuring a [`super::Separator`], pushing frames into it
/// or finishing it. Messages name the frame (its label), the setting or the pixel concerned.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SeparateError {
    /// A settings value is out of range.
    #[error("invalid separation setting `{key}` = {value}: {reason}")]
    InvalidSetting {
        key: &'static str,
        value: String,
        reason: String,
    },
    /// `Separator::new` was given a zero dimension.
    #[error("separator dimensions must be non-zero (got {width}x{height}x{channels})")]
    EmptyShape {
        width: usize,
        height: usize,
        channels: usize,
    },
    /// A frame (or the dark frame) does not have the separator's shape.
    #[error(
        "frame `{label}` is {got_width}x{got_height}x{got_channels} (WxHxC), \
         but the separator expects {width}x{height}x{channels}"
    )]
    ShapeMismatch {
        label: String,
        width: usize,
        height: usize,
        channels: usize,
        got_width: usize,
        got_height: usize,
        got_channels: usize,
    },
    /// `finish` without any high-frequency (or sinusoid) frame.
    #[error(
        "no high-frequency frames were pushed: the `{estimator}` estimator needs at least one"
    )]
    NoHighFrequencyFrames { estimator: EstimatorKind },
    /// A high-frequency frame's lit fraction differs from the run's.
    #[error(
        "frame `{label}` has lit fraction {}, but the earlier high-frequency frames of this \
         run (first: `{first_label}`) have {}; one run must share one lit fraction",
        Num(*.got),
        Num(*.expected)
    )]
    MixedLitFraction {
        label: String,
        first_label: String,
        expected: f64,
        got: f64,
    },
    /// A lit fraction outside (0, 1).
    #[error("frame `{label}`: lit fraction {} must lie strictly between 0 and 1", Num(*.value))]
    InvalidLitFraction { label: String, value: f64 },
    /// `BlackLevel::FromWhiteBlack` without the frames it needs.
    #[error(
        "black level `from-white-black` needs a white and a black frame, but no {missing} \
         frame was pushed (push it, or give the black level)"
    )]
    MissingWhiteBlack { missing: &'static str },
    /// The estimated black level is unusable.
    #[error(
        "black level estimated from white `{white_label}` and black `{black_label}` is {}, \
         outside [0, 1): check the frames' roles and the dark frame, and that the capture's settle \
         latency covers the projector's input lag (a frame showing the previous pattern does this)",
        Num(*.value)
    )]
    BlackLevelOutOfRange {
        value: f64,
        white_label: String,
        black_label: String,
    },
    /// No foreground pixel to estimate the black level from.
    #[error(
        "cannot estimate the black level: no pixel of white frame `{white_label}` is above the \
         background threshold"
    )]
    NoForeground { white_label: String },
    /// A NaN, infinite or absurdly large sample.
    #[error(
        "frame `{label}` has an unusable sample ({}) at pixel ({x}, {y}) channel {c}: \
         samples must be finite and within ±1e12",
        Num(f64::from(*.value))
    )]
    NonFiniteSample {
        label: String,
        value: f32,
        x: usize,
        y: usize,
        c: usize,
    },
    /// A frame's role does not fit the configured estimator.
    #[error("frame `{label}` has role {role}, which the `{estimator}` estimator cannot use")]
    RoleMismatch {
        label: String,
        role: String,
        estimator: EstimatorKind,
    },
    /// A second white or black frame.
    #[error("frame `{label}` is a second {role} frame (the first was `{first_label}`)")]
    DuplicateFrame {
        label: String,
        role: &'static str,
        first_label: String,
    },
    /// Sinusoid phases that are inconsistent, repeated or not equally spaced.
    #[error("sinusoid phases: {reason}")]
    BadPhases { reason: String },
    /// The dark frame came after frames it would have had to be subtracted from.
    #[error(
        "dark frame `{label}` must be set before the first frame ({frames} frame(s) already pushed)"
    )]
    DarkAfterFrames { label: String, frames: usize },
    /// A second dark frame.
    #[error("dark frame `{label}`: a dark frame is already set")]
    DuplicateDark { label: String },
    /// A result that is NaN or infinite (never returned as an image).
    #[error("non-finite {what} ({}) at pixel ({x}, {y}) channel {c}", Num(*.value))]
    NonFiniteResult {
        what: &'static str,
        value: f64,
        x: usize,
        y: usize,
        c: usize,
    },
    /// An earlier `push` failed half-way through folding a frame, so the running state is no
    /// longer trustworthy.
    #[error(
        "the separator is unusable: frame `{label}` was rejected after it had been partly \
         folded in; start a new separator"
    )]
    Poisoned { label: String },
    /// Fewer high-frequency frames than the estimator can separate from.
    #[error(
        "{got} high-frequency frame(s) given, but the `{estimator}` estimator needs at least \
         {need}: every pixel must be seen lit and unlit (a pattern and its complement, or the \
         set's shifts)"
    )]
    TooFewFrames {
        estimator: EstimatorKind,
        got: usize,
        need: usize,
    },
    /// The high-frequency frames are equal at every pixel: no pattern reached the camera.
    #[error(
        "the {frames} high-frequency frames are equal at every foreground pixel, so direct would \
         be 0 everywhere: the same frame given {frames} times, or a projector that showed no \
         pattern"
    )]
    NoModulation { frames: usize },
    /// A sample too large to be a measurement (a corrupt file): sums of frames would overflow.
    #[error(
        "a high-frequency frame has a sample of {value:e} at pixel ({x}, {y}) channel {c}, \
         beyond ±{limit:e}: no camera count or radiance is that large (a corrupt frame?)"
    )]
    AbsurdSample {
        value: f32,
        limit: f32,
        x: usize,
        y: usize,
        c: usize,
    },
    /// An estimator name that `FromStr` does not know.
    #[error("unknown estimator `{name}`; valid names: {valid}")]
    UnknownEstimator { name: String, valid: String },
    /// Building an output image failed (a zero dimension; not reachable from a valid separator).
    #[error("could not build the {what} image: {source}")]
    Image {
        what: &'static str,
        #[source]
        source: crate::image::ImageError,
    },
}
