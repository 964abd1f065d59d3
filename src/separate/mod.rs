//! Streaming direct/global separation (Nayar et al. 2006) with a projector black level, a
//! bias-corrected estimator, an N-phase sinusoid estimator, masks and QA maps.
//!
//! Frames are folded in one at a time with [`Separator::push`]; [`Separator::finish`] solves
//! every pixel. The math and its trade-offs are in `docs/separation.md`. Pure math: no I/O.
//!
//! Order of work inside a push: the dark frame is never subtracted per frame. Max, min and the
//! sinusoid sums are all linear in a per-pixel constant (max(f − d) = max(f) − d), so the dark
//! frame is subtracted once in `finish`, which keeps a frame's fold to a single read.

#[cfg(test)]
mod batch_tests;
mod error;
mod fit;
mod kernel;
mod settings;
mod solve;
#[cfg(test)]
mod testgen;
/// What `Separator::check_max_min_state` gathers over rows.
#[derive(Debug, Clone, Copy, Default)]
struct StateStats {
    modulated: bool,
    negative: usize,
    lowest: f32,
    /// The first absurd sample: (row, sample index from the row's start, value).
    absurd: Option<(usize, usize, f32)>,
}

impl StateStats {
    fn merge(a: Self, b: Self) -> Self {
        StateStats {
            modulated: a.modulated || b.modulated,
            negative: a.negative + b.negative,
            lowest: a.lowest.min(b.lowest),
            absurd: match (a.absurd, b.absurd) {
                (Some(x), Some(y)) => Some(if (x.0, x.1) <= (y.0, y.1) { x } else { y }),
                (x, y) => x.or(y),
            },
        }
    }
}

#[cfg(test)]
mod tests;

use std::f64::consts::TAU;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::image::{Image, Mask};

pub use error::SeparateError;
pub use fit::{CheckerShift, CoverageScale, FitStats};
pub use kernel::{fold_max_min, fold_max_min_batch};
pub use settings::{
    BlackLevel, ClassifySettings, EstimatorKind, FitSettings, NoiseModel, SeparationSettings,
};

use kernel::{all_finite, fold_checked_tiles, max_sample, rows_per_task, Spans};
use solve::{classify, sinusoid_solve, ClassifyParams, TwoByTwo};

/// Two frames' lit fractions closer than this are the same α (they are usually written as
/// decimal fractions in a pattern file).
const LIT_FRACTION_TOLERANCE: f64 = 1e-9;

/// Frames that [`Separator::push_owned`] buffers before folding them as one batch, until
/// [`Separator::set_batch_frames`] says otherwise. Six frames are where the batch fold's memory
/// traffic (k + 4 state passes per k frames) is within ~10% of a plain read of the frames.
pub const DEFAULT_BATCH_FRAMES: usize = 6;

/// Largest batch [`Separator::set_batch_frames`] accepts: beyond this the buffered frames cost
/// memory for no measurable gain.
pub const MAX_BATCH_FRAMES: usize = 64;

/// Frame-sized buffers a separator keeps for its next run (see [`Separator::recycle`]): a
/// max-min run with dark, white and black frames and a closure map uses eight (max and min,
/// which become L+ and L−, dark, white, black, direct, global, closure). More would only hold
/// memory, e.g. the N frames `classify` keeps.
pub const MAX_POOLED_BUFFERS: usize = 8;

/// Tolerance on sinusoid phase spacing, in radians.
const PHASE_TOLERANCE_RAD: f64 = 1e-6;

/// Estimated black levels in [−this, 0) are noise around b = 0 and are clamped to 0; lower
/// ones mean the frames are wrong.
const BLACK_LEVEL_NEGATIVE_SLACK: f64 = 0.01;

/// What a pushed frame shows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum FrameRole {
    /// A binary high-frequency pattern (checkerboard, stripes) with `lit_fraction` = α of
    /// Nayar's model, for `max-min` and `classify`.
    HighFrequency { lit_fraction: f64 },
    /// A shifted checkerboard (lit fraction ½) whose geometry is known: `fit` models each
    /// sample's partial coverage from it; the other binary estimators treat it as
    /// `HighFrequency { lit_fraction: 0.5 }`.
    Checker(CheckerShift),
    /// One of `phases` equally spaced sinusoid phases; the pattern is `½(1 + cos(φ − phase))`.
    Sinusoid { phase_rad: f64, phases: usize },
    /// Every projector pixel lit.
    White,
    /// Every projector pixel at its black level.
    Black,
}

impl FrameRole {
    /// α of a binary high-frequency frame (checkerboards: ½); `None` for the other roles.
    pub fn lit_fraction(&self) -> Option<f64> {
        match self {
            Self::HighFrequency { lit_fraction } => Some(*lit_fraction),
            Self::Checker(_) => Some(0.5),
            _ => None,
        }
    }

    fn describe(&self) -> String {
        match self {
            Self::HighFrequency { lit_fraction } => {
                format!("high-frequency (lit fraction {lit_fraction})")
            }
            Self::Checker(s) => format!(
                "checkerboard ({} px squares, offset {}, {})",
                s.square_px, s.offset_px[0], s.offset_px[1]
            ),
            Self::Sinusoid { phase_rad, phases } => {
                format!("sinusoid (phase {phase_rad} rad of {phases})")
            }
            Self::White => "white".to_string(),
            Self::Black => "black".to_string(),
        }
    }
}

/// Where the black level of a [`Separation`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum BlackLevelSource {
    /// From the settings.
    Given,
    /// Median of black/white over `samples` foreground pixel-channels; `clamped_from` holds the
    /// raw estimate when a slightly negative one was clamped to 0.
    FromWhiteBlack {
        samples: usize,
        clamped_from: Option<f64>,
    },
}

/// Per-pixel quality maps.
#[derive(Debug, Clone, PartialEq)]
pub struct QaMaps {
    /// `(L+ + L−)/((1+b)·W) − 1` per pixel and channel, when a white frame was pushed: it
    /// should be 0 everywhere and tests b, camera linearity and synchronisation at once.
    /// 0 on masked pixels.
    pub closure: Option<Image>,
    /// Pixels where any frame reached `saturation_dn` in any channel (before dark subtraction).
    pub saturation: Mask,
    /// Pixels whose white level is below the background threshold.
    pub background: Mask,
    /// The estimated lit level L+ (dark-subtracted); 0 on masked pixels.
    pub l_plus: Image,
    /// The estimated unlit level L− (dark-subtracted); 0 on masked pixels.
    pub l_minus: Image,
}

/// Counts and summary numbers of a separation (written to `separation.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeparationStats {
    /// The estimator that produced the maps.
    pub estimator: EstimatorKind,
    /// High-frequency or sinusoid frames folded in.
    pub pattern_frames: usize,
    /// Whether a white frame was pushed.
    pub white_frame: bool,
    /// Whether a black frame was pushed.
    pub black_frame: bool,
    /// Whether a dark frame was set.
    pub dark_frame: bool,
    /// α of the high-frequency frames (none for sinusoid).
    pub lit_fraction: Option<f64>,
    /// Pixels per frame (width × height).
    pub pixels: usize,
    /// Pixels neither background nor saturated: the ones solved.
    pub foreground_pixels: usize,
    /// Pixels masked as background.
    pub background_pixels: usize,
    /// Pixels masked as saturated.
    pub saturated_pixels: usize,
    /// Whether background was masked at all (it needs a white frame).
    pub background_masked: bool,
    /// Why something was not done (e.g. "no white frame: background not masked, no closure
    /// check").
    pub notes: Vec<String>,
    /// Median of |closure| over foreground pixel-channels.
    pub closure_median_abs: Option<f64>,
    /// 95th percentile of |closure| over foreground pixel-channels.
    pub closure_p95_abs: Option<f64>,
    /// Foreground pixel-channels that entered the closure statistics.
    pub closure_samples: usize,
    /// `classify`: fraction of foreground samples used in a class mean (the rest were
    /// ambiguous or rejected as partially lit / outliers).
    pub classify_used_fraction: Option<f64>,
    /// Bytes held for pattern frames (`classify` and `fit` keep N frames; the others none).
    pub frame_memory_bytes: usize,
    /// `fit`: the learned edge spread and how often the coverage model held.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitStats>,
}

/// The result of [`Separator::finish`].
#[derive(Debug, Clone, PartialEq)]
pub struct Separation {
    /// Direct (shallow) component, dark-subtracted, 0 on masked pixels.
    pub direct: Image,
    /// Global (deep) component, dark-subtracted, 0 on masked pixels.
    pub global: Image,
    /// The black level b used.
    pub black_level: f64,
    /// Whether b was given or measured.
    pub black_level_source: BlackLevelSource,
    /// The estimator used.
    pub estimator: EstimatorKind,
    /// Per-pixel quality maps and masks.
    pub qa: QaMaps,
    /// Counts and closure statistics.
    pub stats: SeparationStats,
}

/// Running state of the pattern frames.
#[derive(Debug)]
enum Accum {
    /// `max-min` and `classify` (which also keeps the frames).
    MaxMin {
        max: Vec<f32>,
        min: Vec<f32>,
        frames: Vec<Vec<f32>>,
        count: usize,
    },
    Sinusoid {
        sum: Vec<f64>,
        sum_cos: Vec<f64>,
        sum_sin: Vec<f64>,
        /// Σcos θ and Σsin θ over the frames, for the dark-frame term.
        phase_cos: f64,
        phase_sin: f64,
        phases_rad: Vec<f64>,
        phases: usize,
    },
}

/// A streaming direct/global separator for frames of one shape.
///
/// Push the white and black frames first when there are any: the background they reveal is then
/// skipped by every later fold. Memory: the max/min (or sinusoid sums) state, the white and
/// black frames, up to [`Separator::set_batch_frames`] frames buffered by
/// [`Separator::push_owned`], plus N frames for `classify`. For throughput hand frames over in
/// groups ([`Separator::push_batch`] or `push_owned`): see `docs/separation.md`.
#[derive(Debug)]
pub struct Separator {
    width: usize,
    height: usize,
    channels: usize,
    settings: SeparationSettings,
    dark: Option<Vec<f32>>,
    white: Option<(String, Vec<f32>)>,
    black: Option<(String, Vec<f32>)>,
    /// From the white frame, one flag per pixel.
    background: Option<Vec<bool>>,
    /// From white, black and sinusoid frames (max-min frames get it from the max in `finish`).
    saturated: Vec<bool>,
    spans: Spans,
    accum: Option<Accum>,
    /// α of the run and the label of the frame that set it.
    lit_fraction: Option<(f64, String)>,
    poisoned: Option<String>,
    /// Frames folded in (not counting `pending`).
    frames_pushed: usize,
    /// High-frequency frames given to `push_owned`, already validated, not yet folded.
    pending: Vec<(Image, FrameRole, String)>,
    /// How many frames `push_owned` buffers before folding them.
    batch_frames: usize,
    /// The checkerboard geometry of every kept frame (`fit`), in the order of the frames.
    checker_shifts: Vec<Option<CheckerShift>>,
    /// Frame-sized buffers from earlier runs ([`Separator::recycle`], [`Separator::reset`]),
    /// each `width × height × channels` long, contents stale: reusing them saves the first-touch
    /// page faults of fresh allocations (a third of a cold run's time, docs/bench.md).
    pool: Vec<Vec<f32>>,
}

impl Separator {
    /// A separator for `width`×`height` frames of `channels` channels; the settings are
    /// validated here.
    pub fn new(
        width: usize,
        height: usize,
        channels: usize,
        settings: SeparationSettings,
    ) -> Result<Self, SeparateError> {
        if width == 0 || height == 0 || channels == 0 {
            return Err(SeparateError::EmptyShape {
                width,
                height,
                channels,
            });
        }
        settings.validate()?;
        Ok(Self {
            width,
            height,
            channels,
            settings,
            dark: None,
            white: None,
            black: None,
            background: None,
            saturated: vec![false; width * height],
            spans: Spans::full(width, height),
            accum: None,
            lit_fraction: None,
            poisoned: None,
            frames_pushed: 0,
            pending: Vec::new(),
            batch_frames: DEFAULT_BATCH_FRAMES,
            checker_shifts: Vec::new(),
            pool: Vec::new(),
        })
    }

    /// Forgets every frame (dark, white, black, pattern frames, frames buffered by
    /// [`Self::push_owned`]) and a poisoned state: the separator is as [`Self::new`] made it,
    /// with the same shape, settings and batch size, but it keeps its frame-sized buffers (up
    /// to [`MAX_POOLED_BUFFERS`]) for the next run.
    pub fn reset(&mut self) {
        let pixels = self.width * self.height;
        let dark = self.dark.take();
        let white = self.white.take().map(|(_, v)| v);
        let black = self.black.take().map(|(_, v)| v);
        for v in dark.into_iter().chain(white).chain(black) {
            self.stash(v);
        }
        if let Some(Accum::MaxMin {
            max, min, frames, ..
        }) = self.accum.take()
        {
            for v in [max, min].into_iter().chain(frames) {
                self.stash(v);
            }
        }
        self.background = None;
        if self.saturated.len() == pixels {
            self.saturated.fill(false);
        } else {
            self.saturated = vec![false; pixels];
        }
        self.spans = Spans::full(self.width, self.height);
        self.lit_fraction = None;
        self.poisoned = None;
        self.frames_pushed = 0;
        self.pending.clear();
        self.checker_shifts.clear();
    }

    /// Hands back the frame-sized maps of a finished separation (direct, global, L+, L−,
    /// closure) so that later runs of this separator fill them instead of allocating fresh
    /// ones: with [`Self::finish_and_reset`], a long-lived caller (a daemon, one run per
    /// session) allocates nothing frame-sized after its first run. Maps of another shape, and
    /// any beyond [`MAX_POOLED_BUFFERS`], are dropped. Results are bit-identical either way.
    pub fn recycle(&mut self, done: Separation) {
        let qa = done.qa;
        let maps = [done.direct, done.global, qa.l_plus, qa.l_minus];
        for map in maps.into_iter().chain(qa.closure) {
            self.stash(map.into_vec());
        }
    }

    /// Frame-sized buffers held for the next run.
    pub fn pooled_buffers(&self) -> usize {
        self.pool.len()
    }

    fn sample_count(&self) -> usize {
        self.width * self.height * self.channels
    }

    fn stash(&mut self, v: Vec<f32>) {
        if v.len() == self.sample_count() && self.pool.len() < MAX_POOLED_BUFFERS {
            self.pool.push(v);
        }
    }

    /// A frame-sized buffer with arbitrary contents, for callers that write every sample.
    fn sample_buffer(&mut self) -> Vec<f32> {
        let n = self.sample_count();
        take_buffer(&mut self.pool, n)
    }

    /// A frame-sized buffer of zeros.
    fn zeroed_buffer(&mut self) -> Vec<f32> {
        let n = self.sample_count();
        match self.pool.pop() {
            Some(mut v) => {
                v.par_chunks_mut(1 << 18).for_each(|c| c.fill(0.0));
                v
            }
            None => crate::mem::zeroed_f32(n),
        }
    }

    /// The settings in use.
    pub fn settings(&self) -> &SeparationSettings {
        &self.settings
    }

    /// Frames folded in so far (all roles); frames buffered by [`Self::push_owned`] count once
    /// they are folded (see [`Self::pending_frames`]).
    pub fn frames_pushed(&self) -> usize {
        self.frames_pushed
    }

    /// Frames buffered by [`Self::push_owned`] and not yet folded.
    pub fn pending_frames(&self) -> usize {
        self.pending.len()
    }

    /// Sets how many frames [`Self::push_owned`] buffers before folding them as one batch
    /// (1 to [`MAX_BATCH_FRAMES`]; default [`DEFAULT_BATCH_FRAMES`]). Frames already buffered
    /// are folded first when they reach the new size.
    pub fn set_batch_frames(&mut self, frames: usize) -> Result<(), SeparateError> {
        if !(1..=MAX_BATCH_FRAMES).contains(&frames) {
            return Err(SeparateError::InvalidSetting {
                key: "batch_frames",
                value: frames.to_string(),
                reason: format!("must be between 1 and {MAX_BATCH_FRAMES}"),
            });
        }
        self.batch_frames = frames;
        if self.pending.len() >= frames {
            self.flush()?;
        }
        Ok(())
    }

    /// Pixels that later folds still visit (all of them until a white frame masks background).
    pub fn active_pixels(&self) -> usize {
        self.spans.active_pixels()
    }

    /// Sets the camera dark frame (projector off or lens capped), subtracted from every frame.
    /// It must come before the first frame.
    pub fn set_dark(&mut self, dark: &Image) -> Result<(), SeparateError> {
        let label = "dark";
        self.flush()?;
        self.check_usable()?;
        self.check_shape(dark, label)?;
        if self.dark.is_some() {
            return Err(SeparateError::DuplicateDark {
                label: label.to_string(),
            });
        }
        if self.frames_pushed > 0 {
            return Err(SeparateError::DarkAfterFrames {
                label: label.to_string(),
                frames: self.frames_pushed,
            });
        }
        self.check_finite(dark.data(), &Spans::full(self.width, self.height), label)?;
        let mut d = self.sample_buffer();
        copy_parallel(&mut d, dark.data());
        self.dark = Some(d);
        Ok(())
    }

    /// Folds one frame in. `label` (a file or frame name) is used in error messages. Frames
    /// buffered by [`Self::push_owned`] are folded first (and their error, if any, returned).
    ///
    /// Shape, role and α errors leave the separator unchanged. A NaN/∞ sample in a visited
    /// pixel of a pattern frame is found during the single-pass fold, after part of the frame
    /// was folded: the separator is then unusable (later calls return `Poisoned`).
    pub fn push(
        &mut self,
        frame: &Image,
        role: FrameRole,
        label: &str,
    ) -> Result<(), SeparateError> {
        self.flush()?;
        self.push_one(frame, role, label)
    }

    /// [`Self::push`] without flushing `pending` first.
    fn push_one(
        &mut self,
        frame: &Image,
        role: FrameRole,
        label: &str,
    ) -> Result<(), SeparateError> {
        self.check_usable()?;
        self.check_shape(frame, label)?;
        match role {
            FrameRole::White => self.push_white(frame, label)?,
            FrameRole::Black => self.push_black(frame, label)?,
            FrameRole::HighFrequency { .. } | FrameRole::Checker(_) => {
                return self.push_high_frequency_run(&[(frame, role, label)])
            }
            FrameRole::Sinusoid { phase_rad, phases } => {
                self.push_sinusoid(frame, role, phase_rad, phases, label)?
            }
        }
        self.frames_pushed += 1;
        tracing::debug!(label, role = %role.describe(), "frame folded");
        Ok(())
    }

    /// Pushes several frames, with the same result as calling [`Self::push`] on each in order
    /// (bit-identical outputs, the same errors naming the same frame), but runs of consecutive
    /// high-frequency frames are folded together, tile by tile, so the max/min state is read
    /// and written once per run instead of once per frame: k frames move k + 4 frame-sizes of
    /// memory instead of 5k. Memory beyond the state is only what the caller holds.
    ///
    /// On an error the frames before the failing one are folded in, as with single pushes: a
    /// shape, role or α error stops the batch there (that frame and later ones are not pushed);
    /// a NaN/∞ sample poisons the separator and names the first frame of the batch that has one.
    pub fn push_batch(
        &mut self,
        frames: &[(&Image, FrameRole, &str)],
    ) -> Result<(), SeparateError> {
        self.flush()?;
        let binary = self.settings.estimator.is_binary();
        let mut rest = frames;
        while let Some(&(frame, role, label)) = rest.first() {
            let run = if binary {
                rest.iter()
                    .take_while(|(_, r, _)| r.lit_fraction().is_some())
                    .count()
            } else {
                0
            };
            if run == 0 {
                self.push_one(frame, role, label)?;
                rest = &rest[1..];
            } else {
                self.push_high_frequency_run(&rest[..run])?;
                rest = &rest[run..];
            }
        }
        Ok(())
    }

    /// Like [`Self::push`], but takes the frame by value and, for high-frequency frames of the
    /// `max-min` and `classify` estimators, buffers it until [`Self::set_batch_frames`] frames
    /// (default [`DEFAULT_BATCH_FRAMES`]) are waiting, then folds them as one batch (see
    /// [`Self::push_batch`]). Memory is at most that many frames plus the state, whatever the
    /// number of frames. Every other call (`push`, `push_batch`, `set_dark`, `flush`, `finish`)
    /// folds the buffered frames first, so the order of frames is kept and the result is
    /// bit-identical to single pushes.
    ///
    /// Shape, role and α errors are returned by this call and leave the separator unchanged.
    /// A NaN/∞ sample is only found when the batch is folded — by a later `push_owned` or by
    /// whichever call folds the buffer — and that call returns the error naming the frame.
    pub fn push_owned(
        &mut self,
        frame: Image,
        role: FrameRole,
        label: &str,
    ) -> Result<(), SeparateError> {
        self.check_usable()?;
        if role.lit_fraction().is_none() {
            return self.push(&frame, role, label);
        }
        if !self.settings.estimator.is_binary() {
            return self.push(&frame, role, label);
        }
        self.check_shape(&frame, label)?;
        let first = self
            .lit_fraction
            .as_ref()
            .map(|(a, l)| (*a, l.as_str()))
            .or_else(|| match self.pending.first() {
                Some((_, r, l)) => r.lit_fraction().map(|a| (a, l.as_str())),
                None => None,
            });
        self.check_high_frequency(role, label, first)?;
        self.pending.push((frame, role, label.to_string()));
        if self.pending.len() >= self.batch_frames {
            self.flush()?;
        }
        Ok(())
    }

    /// Folds the frames buffered by [`Self::push_owned`] now (every other call does it too).
    pub fn flush(&mut self) -> Result<(), SeparateError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let pending = std::mem::take(&mut self.pending);
        let batch: Vec<(&Image, FrameRole, &str)> = pending
            .iter()
            .map(|(f, r, l)| (f, *r, l.as_str()))
            .collect();
        self.push_high_frequency_run(&batch)
    }

    fn check_usable(&self) -> Result<(), SeparateError> {
        match &self.poisoned {
            Some(label) => Err(SeparateError::Poisoned {
                label: label.clone(),
            }),
            None => Ok(()),
        }
    }

    /// What the running max and min say of the frames before anything is solved from them:
    /// enough frames, a pattern seen somewhere, no absurd sample; negative samples noted.
    fn check_max_min_state(
        &self,
        max: &[f32],
        min: &[f32],
        count: usize,
        estimator: EstimatorKind,
        notes: &mut Vec<String>,
    ) -> Result<(), SeparateError> {
        const NEED: usize = 2;
        if count < NEED {
            return Err(SeparateError::TooFewFrames {
                estimator,
                got: count,
                need: NEED,
            });
        }
        let c = self.channels;
        let limit = kernel::MAX_ABS_SAMPLE;
        // Parallel over rows like `check_finite`; the first absurd sample in raster order is the
        // one reported, whatever order the rows finish in.
        let stat = (0..self.height)
            .into_par_iter()
            .with_min_len(rows_per_task(self.row_len()))
            .map(|y| {
                let mut st = StateStats::default();
                for &(x0, x1) in self.spans.row(y) {
                    let r = (y * self.width + x0) * c..(y * self.width + x1) * c;
                    let (Some(mx), Some(mn)) = (max.get(r.clone()), min.get(r)) else {
                        continue;
                    };
                    for (i, (&a, &b)) in mx.iter().zip(mn).enumerate() {
                        st.modulated |= a > b;
                        if b < 0.0 {
                            st.negative += 1;
                            st.lowest = st.lowest.min(b);
                        }
                        let bad = if a.abs() > limit {
                            Some(a)
                        } else if b.abs() > limit {
                            Some(b)
                        } else {
                            None
                        };
                        if let Some(value) = bad {
                            st.absurd = Some((y, x0 * c + i, value));
                            return st;
                        }
                    }
                }
                st
            })
            .reduce(StateStats::default, StateStats::merge);
        if let Some((y, k, value)) = stat.absurd {
            return Err(SeparateError::AbsurdSample {
                value,
                limit,
                x: k / c,
                y,
                c: k % c,
            });
        }
        let (modulated, negative, lowest) = (stat.modulated, stat.negative, stat.lowest);
        if !modulated {
            return Err(SeparateError::NoModulation { frames: count });
        }
        if negative > 0 {
            let note = format!(
                "{negative} sample(s) of the high-frequency frames' minimum are below 0 \
                 (lowest {lowest}): check the dark frame and the black level"
            );
            tracing::warn!("{note}");
            notes.push(note);
        }
        Ok(())
    }

    fn check_shape(&self, frame: &Image, label: &str) -> Result<(), SeparateError> {
        let (w, h, c) = frame.shape();
        if (w, h, c) != (self.width, self.height, self.channels) {
            return Err(SeparateError::ShapeMismatch {
                label: label.to_string(),
                width: self.width,
                height: self.height,
                channels: self.channels,
                got_width: w,
                got_height: h,
                got_channels: c,
            });
        }
        Ok(())
    }

    fn row_len(&self) -> usize {
        self.width * self.channels
    }

    /// Checks the samples of the pixels in `spans` (parallel over rows).
    fn check_finite(&self, data: &[f32], spans: &Spans, label: &str) -> Result<(), SeparateError> {
        let row_len = self.row_len();
        let c = self.channels;
        let ok = data
            .par_chunks(row_len)
            .enumerate()
            .with_min_len(rows_per_task(row_len))
            .all(|(y, row)| {
                spans
                    .row(y)
                    .iter()
                    .all(|&(x0, x1)| row.get(x0 * c..x1 * c).map(all_finite).unwrap_or(true))
            });
        if ok {
            Ok(())
        } else {
            Err(self.locate_non_finite(data, spans, label))
        }
    }

    /// The first non-finite sample of `data` within `spans`, as an error (error path only).
    fn locate_non_finite(&self, data: &[f32], spans: &Spans, label: &str) -> SeparateError {
        let c = self.channels;
        for y in 0..self.height {
            for &(x0, x1) in spans.row(y) {
                for x in x0..x1 {
                    for ch in 0..c {
                        let i = (y * self.width + x) * c + ch;
                        if let Some(&v) = data.get(i) {
                            if !v.is_finite() || v.abs() > kernel::MAX_ABS_SAMPLE {
                                return SeparateError::NonFiniteSample {
                                    label: label.to_string(),
                                    value: v,
                                    x,
                                    y,
                                    c: ch,
                                };
                            }
                        }
                    }
                }
            }
        }
        // Unreachable when the caller saw a non-finite sample; keep a truthful message anyway.
        SeparateError::NonFiniteSample {
            label: label.to_string(),
            value: f32::NAN,
            x: 0,
            y: 0,
            c: 0,
        }
    }

    /// Marks pixels of `data` within the current spans that reach the saturation level.
    fn mark_saturated(&mut self, data: &[f32]) {
        let Some(sat_dn) = self.settings.saturation_dn else {
            return;
        };
        mark_saturated(
            &mut self.saturated,
            data,
            &self.spans,
            (self.width, self.channels),
            sat_dn,
        );
    }

    /// `data − dark`, in a buffer from the pool when there is one.
    fn dark_subtracted(&mut self, data: &[f32]) -> Vec<f32> {
        let mut out = self.sample_buffer();
        match &self.dark {
            Some(d) => out
                .par_chunks_mut(1 << 18)
                .zip(data.par_chunks(1 << 18).zip(d.par_chunks(1 << 18)))
                .for_each(|(o, (v, d))| {
                    for ((o, &v), &d) in o.iter_mut().zip(v).zip(d) {
                        *o = v - d;
                    }
                }),
            None => copy_parallel(&mut out, data),
        }
        out
    }

    fn push_white(&mut self, frame: &Image, label: &str) -> Result<(), SeparateError> {
        if let Some((first, _)) = &self.white {
            return Err(SeparateError::DuplicateFrame {
                label: label.to_string(),
                role: "white",
                first_label: first.clone(),
            });
        }
        self.check_finite(frame.data(), &Spans::full(self.width, self.height), label)?;
        let white = self.dark_subtracted(frame.data());
        let background = self.background_from_white(&white, label)?;
        self.mark_saturated(frame.data());
        self.spans = Spans::from_skip(self.width, self.height, &background);
        tracing::debug!(
            label,
            background = background.iter().filter(|b| **b).count(),
            "background masked from the white frame"
        );
        self.background = Some(background);
        self.white = Some((label.to_string(), white));
        Ok(())
    }

    /// Background = mean-over-channels white level below `threshold × percentile`.
    fn background_from_white(
        &self,
        white: &[f32],
        label: &str,
    ) -> Result<Vec<bool>, SeparateError> {
        let c = self.channels;
        let lum: Vec<f32> = white
            .chunks_exact(c)
            .map(|px| px.iter().sum::<f32>() / c as f32)
            .collect();
        let reference = percentile(&lum, self.settings.background_percentile);
        if reference.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return Err(SeparateError::NoForeground {
                white_label: label.to_string(),
            });
        }
        let threshold = (self.settings.background_threshold * f64::from(reference)) as f32;
        Ok(lum.iter().map(|&l| l < threshold).collect())
    }

    fn push_black(&mut self, frame: &Image, label: &str) -> Result<(), SeparateError> {
        if let Some((first, _)) = &self.black {
            return Err(SeparateError::DuplicateFrame {
                label: label.to_string(),
                role: "black",
                first_label: first.clone(),
            });
        }
        self.check_finite(frame.data(), &self.spans, label)?;
        self.mark_saturated(frame.data());
        let black = self.dark_subtracted(frame.data());
        self.black = Some((label.to_string(), black));
        Ok(())
    }

    fn role_mismatch(&self, role: FrameRole, label: &str) -> SeparateError {
        SeparateError::RoleMismatch {
            label: label.to_string(),
            role: role.describe(),
            estimator: self.settings.estimator,
        }
    }

    /// Checks a high-frequency frame's role and α; `first` is the α of the run and the label of
    /// the frame that set it, when one did.
    fn check_high_frequency(
        &self,
        role: FrameRole,
        label: &str,
        first: Option<(f64, &str)>,
    ) -> Result<f64, SeparateError> {
        let Some(alpha) = role.lit_fraction() else {
            return Err(self.role_mismatch(role, label));
        };
        if !self.settings.estimator.is_binary() {
            return Err(self.role_mismatch(role, label));
        }
        if !alpha.is_finite() || alpha <= 0.0 || alpha >= 1.0 {
            return Err(SeparateError::InvalidLitFraction {
                label: label.to_string(),
                value: alpha,
            });
        }
        match first {
            Some((a, first_label)) if (a - alpha).abs() > LIT_FRACTION_TOLERANCE => {
                Err(SeparateError::MixedLitFraction {
                    label: label.to_string(),
                    first_label: first_label.to_string(),
                    expected: a,
                    got: alpha,
                })
            }
            _ => Ok(alpha),
        }
    }

    /// Validates a run of high-frequency frames in order and folds the valid prefix as one
    /// batch; returns the first error (a NaN/∞ in the prefix before a later frame's
    /// validation error, as single pushes would).
    fn push_high_frequency_run(
        &mut self,
        batch: &[(&Image, FrameRole, &str)],
    ) -> Result<(), SeparateError> {
        self.check_usable()?;
        let mut first: Option<(f64, String)> = self.lit_fraction.clone();
        let mut valid = 0;
        let mut error = None;
        for &(frame, role, label) in batch {
            let checked = self.check_shape(frame, label).and_then(|()| {
                self.check_high_frequency(
                    role,
                    label,
                    first.as_ref().map(|(a, l)| (*a, l.as_str())),
                )
            });
            match checked {
                Ok(alpha) => {
                    first.get_or_insert_with(|| (alpha, label.to_string()));
                    valid += 1;
                }
                Err(e) => {
                    error = Some(e);
                    break;
                }
            }
        }
        if valid > 0 {
            if self.lit_fraction.is_none() {
                self.lit_fraction = first;
            }
            self.fold_high_frequency(&batch[..valid])?;
        }
        match error {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Folds validated high-frequency frames into the max/min state, tile by tile over the
    /// foreground spans, checking every visited sample for NaN/∞ in the same read.
    fn fold_high_frequency(
        &mut self,
        batch: &[(&Image, FrameRole, &str)],
    ) -> Result<(), SeparateError> {
        let Some(&first) = batch.first() else {
            return Ok(());
        };
        let estimator = self.settings.estimator;
        let n = self.sample_count();
        // The first fold writes every visited sample before reading it (see
        // `fold_checked_tiles`), so the state needs no fill pass: recycled buffers as they
        // are, or zeroed pages from the allocator. Samples outside the spans keep whatever
        // they held; they are background, never read, and `finish` writes 0 to them.
        let init = self.accum.is_none();
        if init {
            let (max, min) = (self.sample_buffer(), self.sample_buffer());
            self.accum = Some(Accum::MaxMin {
                max,
                min,
                frames: Vec::new(),
                count: 0,
            });
        }
        let Some(Accum::MaxMin {
            max,
            min,
            frames,
            count,
        }) = self.accum.as_mut()
        else {
            // Only max-min/classify reach here, and they only ever create MaxMin state.
            return Err(self.role_mismatch(first.1, first.2));
        };
        let (row_len, c) = (self.width * self.channels, self.channels);
        let rpt = rows_per_task(row_len);
        let spans = &self.spans;
        let data: Vec<&[f32]> = batch.iter().map(|(f, _, _)| f.data()).collect();
        let k = data.len();
        // One task per block of rows (~1 MiB of state): few, large tasks, so rayon's
        // scheduling costs nothing per pixel; the tile loop inside keeps the state in cache.
        let finite = max
            .par_chunks_mut(rpt * row_len)
            .zip(min.par_chunks_mut(rpt * row_len))
            .enumerate()
            .map(|(t, (mx, mn))| {
                let mut finite = vec![true; k];
                let mut span_frames: Vec<&[f32]> = Vec::with_capacity(k);
                for (r, (mxr, mnr)) in mx
                    .chunks_mut(row_len)
                    .zip(mn.chunks_mut(row_len))
                    .enumerate()
                {
                    let y = t * rpt + r;
                    let row0 = y * row_len;
                    for &(x0, x1) in spans.row(y) {
                        let (a, b) = (x0 * c, x1 * c);
                        let (Some(m1), Some(m2)) = (mxr.get_mut(a..b), mnr.get_mut(a..b)) else {
                            continue;
                        };
                        span_frames.clear();
                        span_frames.extend(
                            data.iter()
                                .map(|f| f.get(row0 + a..row0 + b).unwrap_or(&[])),
                        );
                        fold_checked_tiles(m1, m2, &span_frames, &mut finite, init);
                    }
                }
                finite
            })
            .reduce(
                || vec![true; k],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(x, y)| *x &= y);
                    a
                },
            );
        if let Some(bad) = finite.iter().position(|ok| !ok) {
            // Frames before `bad` were folded whole, as single pushes would have done.
            *count += bad;
            self.frames_pushed += bad;
            let (frame, _, label) = batch.get(bad).copied().unwrap_or(first);
            self.poisoned = Some(label.to_string());
            return Err(self.locate_non_finite(frame.data(), &self.spans, label));
        }
        *count += k;
        if estimator.keeps_frames() {
            for d in &data {
                let mut v = take_buffer(&mut self.pool, n);
                copy_parallel(&mut v, d);
                frames.push(v);
            }
            self.checker_shifts
                .extend(batch.iter().map(|(_, role, _)| match role {
                    FrameRole::Checker(s) => Some(*s),
                    _ => None,
                }));
        }
        self.frames_pushed += k;
        for (_, role, label) in batch {
            tracing::debug!(label, role = %role.describe(), "frame folded");
        }
        Ok(())
    }

    fn push_sinusoid(
        &mut self,
        frame: &Image,
        role: FrameRole,
        phase_rad: f64,
        phases: usize,
        label: &str,
    ) -> Result<(), SeparateError> {
        if self.settings.estimator != EstimatorKind::Sinusoid {
            return Err(self.role_mismatch(role, label));
        }
        if phases < 3 {
            return Err(SeparateError::BadPhases {
                reason: format!(
                    "frame `{label}` declares {phases} phases; the sinusoid estimator needs at \
                     least 3"
                ),
            });
        }
        if !phase_rad.is_finite() {
            return Err(SeparateError::BadPhases {
                reason: format!("frame `{label}` has a non-finite phase {phase_rad}"),
            });
        }
        let phase = phase_rad.rem_euclid(TAU);
        if let Some(Accum::Sinusoid {
            phases: p0,
            phases_rad,
            ..
        }) = &self.accum
        {
            if *p0 != phases {
                return Err(SeparateError::BadPhases {
                    reason: format!(
                        "frame `{label}` declares {phases} phases, earlier frames {p0}"
                    ),
                });
            }
            if phases_rad.len() >= phases {
                return Err(SeparateError::BadPhases {
                    reason: format!(
                        "frame `{label}` is sinusoid frame {} of a {phases}-phase run",
                        phases_rad.len() + 1
                    ),
                });
            }
            if let Some(dup) = phases_rad
                .iter()
                .find(|&&q| circular_distance(q, phase) < PHASE_TOLERANCE_RAD)
            {
                return Err(SeparateError::BadPhases {
                    reason: format!(
                        "frame `{label}` repeats phase {dup} rad (given as {phase_rad})"
                    ),
                });
            }
        }
        let n = self.width * self.height * self.channels;
        let accum = self.accum.get_or_insert_with(|| Accum::Sinusoid {
            sum: vec![0.0; n],
            sum_cos: vec![0.0; n],
            sum_sin: vec![0.0; n],
            phase_cos: 0.0,
            phase_sin: 0.0,
            phases_rad: Vec::new(),
            phases,
        });
        let Accum::Sinusoid {
            sum,
            sum_cos,
            sum_sin,
            phase_cos,
            phase_sin,
            phases_rad,
            ..
        } = accum
        else {
            return Err(self.role_mismatch(role, label));
        };
        let (cos_t, sin_t) = (phase.cos(), phase.sin());
        let (row_len, c) = (self.width * self.channels, self.channels);
        let rpt = rows_per_task(row_len);
        let spans = &self.spans;
        let data = frame.data();
        let ok = sum
            .par_chunks_mut(rpt * row_len)
            .zip(sum_cos.par_chunks_mut(rpt * row_len))
            .zip(sum_sin.par_chunks_mut(rpt * row_len))
            .enumerate()
            .map(|(t, ((s, sc), ss))| {
                let mut ok = true;
                let rows = s
                    .chunks_mut(row_len)
                    .zip(sc.chunks_mut(row_len))
                    .zip(ss.chunks_mut(row_len));
                for (r, ((sr, scr), ssr)) in rows.enumerate() {
                    let y = t * rpt + r;
                    let Some(fr) = data.get(y * row_len..(y + 1) * row_len) else {
                        continue;
                    };
                    for &(x0, x1) in spans.row(y) {
                        let (a, b) = (x0 * c, x1 * c);
                        let (Some(s1), Some(s2), Some(s3), Some(f)) = (
                            sr.get_mut(a..b),
                            scr.get_mut(a..b),
                            ssr.get_mut(a..b),
                            fr.get(a..b),
                        ) else {
                            continue;
                        };
                        if !all_finite(f) {
                            ok = false;
                            continue;
                        }
                        for (((s1, s2), s3), &v) in s1.iter_mut().zip(s2).zip(s3).zip(f) {
                            let v = f64::from(v);
                            *s1 += v;
                            *s2 += v * cos_t;
                            *s3 += v * sin_t;
                        }
                    }
                }
                ok
            })
            .reduce(|| true, |a, b| a && b);
        if !ok {
            self.poisoned = Some(label.to_string());
            return Err(self.locate_non_finite(data, &self.spans, label));
        }
        *phase_cos += cos_t;
        *phase_sin += sin_t;
        phases_rad.push(phase);
        self.mark_saturated(data);
        Ok(())
    }

    /// The black level and where it came from.
    fn black_level(
        &self,
        background: &[bool],
        saturated: &[bool],
    ) -> Result<(f64, BlackLevelSource), SeparateError> {
        match self.settings.black_level {
            BlackLevel::Given(b) => Ok((b, BlackLevelSource::Given)),
            BlackLevel::FromWhiteBlack => {
                let (wl, white) = self
                    .white
                    .as_ref()
                    .ok_or(SeparateError::MissingWhiteBlack { missing: "white" })?;
                let (bl, black) = self
                    .black
                    .as_ref()
                    .ok_or(SeparateError::MissingWhiteBlack { missing: "black" })?;
                let c = self.channels;
                let mut ratios: Vec<f64> = Vec::new();
                for (p, (wpx, kpx)) in white.chunks_exact(c).zip(black.chunks_exact(c)).enumerate()
                {
                    if background.get(p).copied().unwrap_or(true)
                        || saturated.get(p).copied().unwrap_or(true)
                    {
                        continue;
                    }
                    for (&w, &k) in wpx.iter().zip(kpx) {
                        if w > 0.0 {
                            ratios.push(f64::from(k) / f64::from(w));
                        }
                    }
                }
                if ratios.is_empty() {
                    return Err(SeparateError::NoForeground {
                        white_label: wl.clone(),
                    });
                }
                let samples = ratios.len();
                let mid = samples / 2;
                ratios.select_nth_unstable_by(mid, f64::total_cmp);
                let b = ratios[mid];
                if !b.is_finite() || !(-BLACK_LEVEL_NEGATIVE_SLACK..1.0).contains(&b) {
                    return Err(SeparateError::BlackLevelOutOfRange {
                        value: b,
                        white_label: wl.clone(),
                        black_label: bl.clone(),
                    });
                }
                if b < 0.0 {
                    tracing::warn!(b, "estimated black level slightly negative: clamped to 0");
                    return Ok((
                        0.0,
                        BlackLevelSource::FromWhiteBlack {
                            samples,
                            clamped_from: Some(b),
                        },
                    ));
                }
                Ok((
                    b,
                    BlackLevelSource::FromWhiteBlack {
                        samples,
                        clamped_from: None,
                    },
                ))
            }
        }
    }

    /// Solves every pixel and builds the outputs.
    pub fn finish(mut self) -> Result<Separation, SeparateError> {
        self.solve()
    }

    /// [`Self::finish`] for a long-lived separator (e.g. a daemon running one session after
    /// another): solves every pixel, then [`Self::reset`]s, whether or not the solve succeeded,
    /// keeping the frame-sized buffers. Hand the result to [`Self::recycle`] once done with it,
    /// and the next run allocates no frame-sized buffer and pays none of their first-touch page
    /// faults. The result is bit-identical to [`Self::finish`]'s.
    pub fn finish_and_reset(&mut self) -> Result<Separation, SeparateError> {
        let out = self.solve();
        self.reset();
        out
    }

    /// The work of `finish`: takes the state out of `self`; what the solve does not turn into
    /// outputs goes back to the pool.
    fn solve(&mut self) -> Result<Separation, SeparateError> {
        self.flush()?;
        self.check_usable()?;
        let estimator = self.settings.estimator;
        let Some(mut accum) = self.accum.take() else {
            return Err(SeparateError::NoHighFrequencyFrames { estimator });
        };
        let out = self.solve_state(&mut accum);
        // max-min moved its max/min into the outputs (the empty vectors left are not pooled);
        // classify leaves its frames, and an error before the solve all of the state.
        if let Accum::MaxMin {
            max, min, frames, ..
        } = accum
        {
            for v in [max, min].into_iter().chain(frames) {
                self.stash(v);
            }
        }
        out
    }

    fn solve_state(&mut self, accum: &mut Accum) -> Result<Separation, SeparateError> {
        let mut estimator = self.settings.estimator;
        if let Accum::Sinusoid {
            phases_rad, phases, ..
        } = &*accum
        {
            check_phase_set(phases_rad, *phases)?;
        }
        let (w, h, c) = (self.width, self.height, self.channels);
        let pixels = w * h;
        let mut notes = Vec::new();
        let background_masked = self.background.is_some();
        let background = match self.background.take() {
            Some(b) => b,
            None => {
                notes.push("no white frame: background not masked, no closure check".to_string());
                vec![false; pixels]
            }
        };
        let mut saturated = std::mem::take(&mut self.saturated);
        if let (Some(sat_dn), Accum::MaxMin { max, .. }) = (self.settings.saturation_dn, &*accum) {
            // The running max is of raw samples, so it answers "did any frame reach sat_dn";
            // the spans are exactly the pixels that are not background.
            mark_saturated(&mut saturated, max, &self.spans, (w, c), sat_dn);
        }
        if self.settings.saturation_dn.is_none() {
            notes.push("no saturation_dn: saturation not checked".to_string());
        }
        let (b, black_level_source) = self.black_level(&background, &saturated)?;
        if let Accum::MaxMin {
            max, min, count, ..
        } = &*accum
        {
            self.check_max_min_state(max, min, *count, estimator, &mut notes)?;
        }

        let alpha = self.lit_fraction.as_ref().map(|(a, _)| *a);
        let mut fitted = None;
        if let (EstimatorKind::Fit, Accum::MaxMin { frames, .. }) = (estimator, &*accum) {
            match fit::Grid::new(&self.checker_shifts) {
                Ok(grid) => {
                    let (maps, stats, fit_notes) =
                        self.solve_fit(frames, &grid, &background, &saturated, b)?;
                    notes.extend(fit_notes);
                    fitted = Some((maps, stats));
                }
                Err(why) => {
                    tracing::warn!("fit: {why}; separating by classify instead");
                    notes.push(format!("fit: {why}; separated by classify instead"));
                    estimator = EstimatorKind::Classify;
                }
            }
        }
        let fit_stats = fitted.as_ref().map(|(_, st)| st.clone());
        let mut maps = match (&mut *accum, alpha) {
            _ if fitted.is_some() => match fitted.take() {
                Some((maps, _)) => maps,
                None => return Err(SeparateError::NoHighFrequencyFrames { estimator }),
            },
            (Accum::MaxMin { max, min, .. }, Some(alpha)) if !estimator.keeps_frames() => {
                // Each sample is solved from its own max and min, so the state buffers become
                // the L+ and L− maps in place: two fewer frame-sized buffers and passes.
                let (l_plus, l_minus) = (std::mem::take(max), std::mem::take(min));
                let solver = TwoByTwo::new(alpha, b);
                self.solve_max_min(l_plus, l_minus, &background, &saturated, b, &solver)?
            }
            // max-min state exists only once a high-frequency frame (and so α) was folded.
            (Accum::MaxMin { .. }, None) => {
                return Err(SeparateError::NoHighFrequencyFrames { estimator })
            }
            (accum, _) => self.solve_generic(accum, &background, &saturated, b)?,
        };

        let count = |v: &[bool]| v.iter().filter(|x| **x).count();
        let background_pixels = count(&background);
        let saturated_pixels = count(&saturated);
        let foreground_pixels = background
            .iter()
            .zip(&saturated)
            .filter(|(bg, s)| !(**bg || **s))
            .count();
        let closure_samples = maps.closure_abs.len();
        let (closure_median_abs, closure_p95_abs) = match median_and_p95(&mut maps.closure_abs) {
            Some((m, p)) => (Some(f64::from(m)), Some(f64::from(p))),
            None => (None, None),
        };
        let (pattern_frames, frame_memory_bytes) = match &*accum {
            Accum::MaxMin { frames, count, .. } => (
                *count,
                frames
                    .iter()
                    .map(|f| f.len() * std::mem::size_of::<f32>())
                    .sum(),
            ),
            Accum::Sinusoid { phases_rad, .. } => (phases_rad.len(), 0),
        };
        let (used, offered) = (maps.used, maps.offered);
        let stats = SeparationStats {
            estimator,
            pattern_frames,
            white_frame: self.white.is_some(),
            black_frame: self.black.is_some(),
            dark_frame: self.dark.is_some(),
            lit_fraction: alpha,
            pixels,
            foreground_pixels,
            background_pixels,
            saturated_pixels,
            background_masked,
            notes,
            closure_median_abs,
            closure_p95_abs,
            closure_samples,
            classify_used_fraction: (estimator == EstimatorKind::Classify && offered > 0)
                .then(|| used as f64 / offered as f64),
            frame_memory_bytes,
            fit: fit_stats,
        };
        let img = |what: &'static str, v: Vec<f32>| {
            Image::from_vec(w, h, c, v).map_err(|source| SeparateError::Image { what, source })
        };
        let qa = QaMaps {
            closure: maps.closure.map(|v| img("closure", v)).transpose()?,
            saturation: Mask::from_vec(w, h, saturated).unwrap_or_else(|| Mask::new(w, h, false)),
            background: Mask::from_vec(w, h, background).unwrap_or_else(|| Mask::new(w, h, false)),
            l_plus: img("L+", maps.l_plus)?,
            l_minus: img("L-", maps.l_minus)?,
        };
        Ok(Separation {
            direct: img("direct", maps.direct)?,
            global: img("global", maps.global)?,
            black_level: b,
            black_level_source,
            estimator,
            qa,
            stats,
        })
    }

    /// max-min: one parallel pass over row blocks turns the raw max/min (`l_plus`, `l_minus`)
    /// into L+ and L− in place and writes direct, global and the closure map, so each output
    /// sample is written once and each state sample read once. Every sample of every map is
    /// written (0 on masked pixels), which is what lets the buffers come from the pool with
    /// stale contents, and fresh ones skip a fill.
    fn solve_max_min(
        &mut self,
        mut l_plus: Vec<f32>,
        mut l_minus: Vec<f32>,
        background: &[bool],
        saturated: &[bool],
        b: f64,
        solver: &TwoByTwo,
    ) -> Result<Maps, SeparateError> {
        let mut direct = self.sample_buffer();
        let mut global = self.sample_buffer();
        let mut closure = self.white.is_some().then(|| self.sample_buffer());
        let (w, c, n) = (self.width, self.channels, self.sample_count());
        let dark = self.dark.as_deref();
        let white = self.white.as_ref().map(|(_, v)| v.as_slice());
        let task_len = rows_per_task(w * c) * w * c;
        let mut closure_chunks: Vec<Option<&mut [f32]>> = match closure.as_mut() {
            Some(v) => v.chunks_mut(task_len).map(Some).collect(),
            None => (0..n.div_ceil(task_len)).map(|_| None).collect(),
        };
        let results: Vec<Result<Vec<f32>, SeparateError>> = direct
            .par_chunks_mut(task_len)
            .zip(global.par_chunks_mut(task_len))
            .zip(l_plus.par_chunks_mut(task_len))
            .zip(l_minus.par_chunks_mut(task_len))
            .zip(closure_chunks.par_iter_mut())
            .enumerate()
            .map(|(t, ((((dd, gg), lp), lm), cl))| {
                let start = t * task_len;
                let p0 = start / c;
                let px = dd.len() / c;
                let masked = |q: usize| {
                    background.get(p0 + q).copied().unwrap_or(true)
                        | saturated.get(p0 + q).copied().unwrap_or(true)
                };
                let mut closure_abs = Vec::new();
                let mut q = 0;
                // Runs of pixels with the same mask flag: unmasked runs go to the branch-free
                // solve, masked ones are zero-filled.
                while q < px {
                    let skip = masked(q);
                    let end = (q + 1..px).find(|&e| masked(e) != skip).unwrap_or(px);
                    let (a, z) = (q * c, end * c);
                    q = end;
                    if skip {
                        let maps = [&mut *dd, &mut *gg, &mut *lp, &mut *lm];
                        for map in maps.into_iter().chain(cl.as_deref_mut()) {
                            if let Some(v) = map.get_mut(a..z) {
                                v.fill(0.0);
                            }
                        }
                        continue;
                    }
                    let (Some(lpr), Some(lmr), Some(ddr), Some(ggr)) = (
                        lp.get_mut(a..z),
                        lm.get_mut(a..z),
                        dd.get_mut(a..z),
                        gg.get_mut(a..z),
                    ) else {
                        continue;
                    };
                    let dk = dark.and_then(|d| d.get(start + a..start + z));
                    // Closure first, while the slots still hold the raw max and min.
                    if let (Some(clr), Some(wh)) = (
                        cl.as_deref_mut().and_then(|v| v.get_mut(a..z)),
                        white.and_then(|wh| wh.get(start + a..start + z)),
                    ) {
                        closure_run(clr, lpr, lmr, wh, dk, b, &mut closure_abs);
                    }
                    if let Err((j, what, value)) = solve_max_min_run(solver, lpr, lmr, ddr, ggr, dk)
                    {
                        let (p, ch) = (p0 + (a + j) / c, (a + j) % c);
                        return Err(SeparateError::NonFiniteResult {
                            what,
                            value,
                            x: p % w,
                            y: p / w,
                            c: ch,
                        });
                    }
                }
                Ok(closure_abs)
            })
            .collect();
        drop(closure_chunks);
        let mut parts = Vec::with_capacity(results.len());
        for r in results {
            parts.push(r?);
        }
        let mut closure_abs = Vec::with_capacity(parts.iter().map(Vec::len).sum());
        for part in &parts {
            closure_abs.extend_from_slice(part);
        }
        Ok(Maps {
            direct,
            global,
            l_plus,
            l_minus,
            closure,
            closure_abs,
            used: 0,
            offered: 0,
        })
    }

    /// `classify` and `sinusoid`: every unmasked sample is solved from its own state (N
    /// samples or three sums), per row block in parallel; masked samples stay 0.
    fn solve_generic(
        &mut self,
        accum: &Accum,
        background: &[bool],
        saturated: &[bool],
        b: f64,
    ) -> Result<Maps, SeparateError> {
        let masked: Vec<bool> = background
            .iter()
            .zip(saturated)
            .map(|(bg, s)| *bg || *s)
            .collect();
        let solver = match (accum, &self.lit_fraction) {
            (Accum::MaxMin { .. }, Some((alpha, _))) => Some(TwoByTwo::new(*alpha, b)),
            _ => None,
        };
        let params = ClassifyParams {
            guard_fraction: self.settings.classify.guard_fraction,
            reject_sigma: self.settings.classify.reject_sigma,
            noise: self.settings.noise,
        };
        let mut direct = self.zeroed_buffer();
        let mut global = self.zeroed_buffer();
        let mut l_plus = self.zeroed_buffer();
        let mut l_minus = self.zeroed_buffer();
        let mut closure = self.white.is_some().then(|| self.zeroed_buffer());
        let (w, c, n) = (self.width, self.channels, self.sample_count());
        let white = self.white.as_ref().map(|(_, v)| v.as_slice());
        let dark = self.dark.as_deref();
        let task_len = rows_per_task(w * c) * w * c;

        // One task per block of rows; each returns its closure samples and classify counts.
        let mut closure_chunks: Vec<Option<&mut [f32]>> = match closure.as_mut() {
            Some(v) => v.chunks_mut(task_len).map(Some).collect(),
            None => (0..n.div_ceil(task_len)).map(|_| None).collect(),
        };
        let results: Vec<Result<TaskOut, SeparateError>> = direct
            .par_chunks_mut(task_len)
            .zip(global.par_chunks_mut(task_len))
            .zip(l_plus.par_chunks_mut(task_len))
            .zip(l_minus.par_chunks_mut(task_len))
            .zip(closure_chunks.par_iter_mut())
            .enumerate()
            .map(|(t, ((((d_out, g_out), p_out), m_out), cl_out))| {
                let mut out = TaskOut::default();
                let (mut lit, mut unlit, mut samples) = (Vec::new(), Vec::new(), Vec::new());
                let start = t * task_len;
                // Row, pixel, channel loops: indices by addition, no division per sample.
                let pixels_in_task = d_out.len().min(g_out.len()) / c;
                let p0 = start / c;
                for (q, &skip) in masked
                    .get(p0..p0 + pixels_in_task)
                    .unwrap_or(&[])
                    .iter()
                    .enumerate()
                {
                    if skip {
                        continue;
                    }
                    let p = p0 + q;
                    let (x, y) = (p % w, p / w);
                    for ch in 0..c {
                        let k = q * c + ch;
                        let i = start + k;
                        let (Some(dd), Some(gg)) = (d_out.get_mut(k), g_out.get_mut(k)) else {
                            continue;
                        };
                        let d = dark.and_then(|d| d.get(i)).map_or(0.0, |&v| f64::from(v));
                        let (lp, lm, ld, lg) = match accum {
                            Accum::MaxMin { frames, .. } => {
                                samples.clear();
                                samples.extend(
                                    frames
                                        .iter()
                                        .filter_map(|f| f.get(i))
                                        .map(|&v| (f64::from(v) - d) as f32),
                                );
                                let cl = classify(&samples, &params, &mut lit, &mut unlit);
                                out.used += cl.used;
                                out.offered += samples.len();
                                let (ld, lg) =
                                    solver.map_or((0.0, 0.0), |s| s.solve(cl.l_plus, cl.l_minus));
                                (cl.l_plus, cl.l_minus, ld, lg)
                            }
                            Accum::Sinusoid {
                                sum,
                                sum_cos,
                                sum_sin,
                                phase_cos,
                                phase_sin,
                                phases_rad,
                                ..
                            } => {
                                let nf = phases_rad.len() as f64;
                                let s = sum.get(i).copied().unwrap_or(0.0);
                                let sc = sum_cos.get(i).copied().unwrap_or(0.0);
                                let ss = sum_sin.get(i).copied().unwrap_or(0.0);
                                let offset = s / nf - d;
                                let re = 2.0 * (sc - d * phase_cos) / nf;
                                let im = 2.0 * (ss - d * phase_sin) / nf;
                                let amp = re.hypot(im);
                                let (ld, lg) = sinusoid_solve(offset, amp, b);
                                (offset + amp, offset - amp, ld, lg)
                            }
                        };
                        for (what, v) in [("direct", ld), ("global", lg), ("L+", lp), ("L-", lm)] {
                            if !v.is_finite() || v.abs() > f64::from(f32::MAX) {
                                return Err(SeparateError::NonFiniteResult {
                                    what,
                                    value: v,
                                    x,
                                    y,
                                    c: ch,
                                });
                            }
                        }
                        *dd = ld as f32;
                        *gg = lg as f32;
                        if let Some(v) = p_out.get_mut(k) {
                            *v = lp as f32;
                        }
                        if let Some(v) = m_out.get_mut(k) {
                            *v = lm as f32;
                        }
                        if let (Some(cl), Some(wv)) =
                            (cl_out.as_mut(), white.and_then(|wh| wh.get(i)))
                        {
                            let wv = f64::from(*wv);
                            if wv > 0.0 {
                                let e = (lp + lm) / ((1.0 + b) * wv) - 1.0;
                                if e.is_finite() {
                                    if let Some(slot) = cl.get_mut(k) {
                                        *slot = e as f32;
                                    }
                                    out.closure_abs.push(e.abs() as f32);
                                }
                            }
                        }
                    }
                }
                Ok(out)
            })
            .collect();
        drop(closure_chunks);
        let mut closure_abs = Vec::new();
        let (mut used, mut offered) = (0usize, 0usize);
        for r in results {
            let r = r?;
            closure_abs.extend(r.closure_abs);
            used += r.used;
            offered += r.offered;
        }
        Ok(Maps {
            direct,
            global,
            l_plus,
            l_minus,
            closure,
            closure_abs,
            used,
            offered,
        })
    }

    /// `fit`: every sample of a full checkerboard shift grid (`fit.rs`), with the closure map
    /// from the fitted levels.
    fn solve_fit(
        &self,
        frames: &[Vec<f32>],
        grid: &fit::Grid,
        background: &[bool],
        saturated: &[bool],
        b: f64,
    ) -> Result<(Maps, FitStats, Vec<String>), SeparateError> {
        let (w, c) = (self.width, self.channels);
        let masked: Vec<bool> = background
            .iter()
            .zip(saturated)
            .map(|(bg, s)| *bg || *s)
            .collect();
        let white = self.white.as_ref().map(|(_, v)| v.as_slice());
        let out = fit::fit(&fit::FitInput {
            width: w,
            height: self.height,
            channels: c,
            frames,
            grid,
            dark: self.dark.as_deref(),
            white,
            black: self.black.as_ref().map(|(_, v)| v.as_slice()),
            masked: &masked,
            black_level: b,
            noise: self.settings.noise,
            settings: &self.settings.fit,
        });
        for (i, (d, g)) in out.direct.iter().zip(&out.global).enumerate() {
            if !d.is_finite() || !g.is_finite() {
                let p = i / c;
                return Err(SeparateError::NonFiniteResult {
                    what: if d.is_finite() { "global" } else { "direct" },
                    value: f64::from(if d.is_finite() { *g } else { *d }),
                    x: p % w,
                    y: p / w,
                    c: i % c,
                });
            }
        }
        let mut closure_abs = Vec::new();
        // The fitted levels are already dark-subtracted: the max-min closure with no dark.
        let closure = white.map(|wh| {
            let mut cl = vec![0.0f32; out.direct.len()];
            for (p, slots) in cl.chunks_mut(c).enumerate() {
                if masked.get(p).copied().unwrap_or(true) {
                    continue;
                }
                let r = p * c..(p + 1) * c;
                if let (Some(lp), Some(lm), Some(wv)) = (
                    out.l_plus.get(r.clone()),
                    out.l_minus.get(r.clone()),
                    wh.get(r),
                ) {
                    closure_run(slots, lp, lm, wv, None, b, &mut closure_abs);
                }
            }
            cl
        });
        let maps = Maps {
            direct: out.direct,
            global: out.global,
            l_plus: out.l_plus,
            l_minus: out.l_minus,
            closure,
            closure_abs,
            used: 0,
            offered: 0,
        };
        Ok((maps, out.stats, out.notes))
    }
}

/// Solves a run of unmasked max-min samples: `lp`/`lm` hold the raw max and min on entry and
/// L+ and L− (dark-subtracted) on return; `direct`/`global` get the solution. The same f64
/// arithmetic as the generic path (bit-identical results), but with no branch per sample, so
/// the loop vectorises. On a non-finite or out-of-f32 result returns the first bad sample's
/// index in the run, which value it was (checked in the order direct, global, L+, L−) and the
/// value; the outputs are then partly written, and `finish` drops them.
///
/// Compiled for AVX2 where the CPU has it (x86_64, checked at run time), else as built: the
/// loop converts to f64 and divides, and twice the lanes per instruction halve its
/// instruction count. The same IEEE operations in the same order (no contraction into FMA),
/// so the outputs are bit-identical either way.
fn solve_max_min_run(
    solver: &TwoByTwo,
    lp: &mut [f32],
    lm: &mut [f32],
    direct: &mut [f32],
    global: &mut [f32],
    dark: Option<&[f32]>,
) -> Result<(), (usize, &'static str, f64)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the function's only requirement is that the CPU supports AVX2, which was
        // checked just above; its body is safe code.
        return unsafe { solve_max_min_run_avx2(solver, lp, lm, direct, global, dark) };
    }
    solve_max_min_run_portable(solver, lp, lm, direct, global, dark)
}

/// [`solve_max_min_run_portable`] with AVX2 code generation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn solve_max_min_run_avx2(
    solver: &TwoByTwo,
    lp: &mut [f32],
    lm: &mut [f32],
    direct: &mut [f32],
    global: &mut [f32],
    dark: Option<&[f32]>,
) -> Result<(), (usize, &'static str, f64)> {
    solve_max_min_run_portable(solver, lp, lm, direct, global, dark)
}

/// The body of [`solve_max_min_run`].
#[inline(always)]
fn solve_max_min_run_portable(
    solver: &TwoByTwo,
    lp: &mut [f32],
    lm: &mut [f32],
    direct: &mut [f32],
    global: &mut [f32],
    dark: Option<&[f32]>,
) -> Result<(), (usize, &'static str, f64)> {
    let lim = f64::from(f32::MAX);
    let d_at = |j: usize| dark.and_then(|d| d.get(j)).map_or(0.0, |&v| f64::from(v));
    let levels = |p: f32, m: f32, d: f64| {
        let (lpv, lmv) = (f64::from(p) - d, f64::from(m) - d);
        let (ld, lg) = solver.solve(lpv, lmv);
        (lpv, lmv, ld, lg)
    };
    // Pass 1 reads the raw max/min and writes only direct/global, so that on an error the raw
    // values are still there to name the bad sample exactly as the generic path does.
    let solve = |p: f32, m: f32, dd: &mut f32, gg: &mut f32, d: f64| {
        let (lpv, lmv, ld, lg) = levels(p, m, d);
        *dd = ld as f32;
        *gg = lg as f32;
        // `abs() <= lim` is false for NaN and ±∞; `&` keeps the loop free of branches.
        (ld.abs() <= lim) & (lg.abs() <= lim) & (lpv.abs() <= lim) & (lmv.abs() <= lim)
    };
    let pairs = lp
        .iter()
        .zip(lm.iter())
        .zip(direct.iter_mut().zip(global.iter_mut()));
    let ok = match dark {
        Some(dk) => pairs.zip(dk).fold(true, |ok, (((&p, &m), (dd, gg)), &d)| {
            ok & solve(p, m, dd, gg, f64::from(d))
        }),
        None => pairs.fold(true, |ok, ((&p, &m), (dd, gg))| {
            ok & solve(p, m, dd, gg, 0.0)
        }),
    };
    if !ok {
        for (j, (&p, &m)) in lp.iter().zip(lm.iter()).enumerate() {
            let (lpv, lmv, ld, lg) = levels(p, m, d_at(j));
            for (what, v) in [("direct", ld), ("global", lg), ("L+", lpv), ("L-", lmv)] {
                if !v.is_finite() || v.abs() > lim {
                    return Err((j, what, v));
                }
            }
        }
        return Err((0, "direct", f64::NAN));
    }
    // Pass 2: the slots become L+ and L− (the run is still in cache). Without a dark frame
    // they already are: f64::from(v) − 0 rounds back to v.
    if let Some(dk) = dark {
        for ((p, m), &d) in lp.iter_mut().zip(lm.iter_mut()).zip(dk) {
            let d = f64::from(d);
            *p = (f64::from(*p) - d) as f32;
            *m = (f64::from(*m) - d) as f32;
        }
    }
    Ok(())
}

/// Sets `saturated[p]` for the pixels within `spans` where a sample of `data` reaches `sat_dn`
/// (parallel over rows); `data` has `w` pixels of `c` channels per row.
fn mark_saturated(
    saturated: &mut [bool],
    data: &[f32],
    spans: &Spans,
    (w, c): (usize, usize),
    sat_dn: f32,
) {
    let row_len = w * c;
    saturated
        .par_chunks_mut(w)
        .zip(data.par_chunks(row_len))
        .enumerate()
        .with_min_len(rows_per_task(row_len))
        .for_each(|(y, (sat_row, row))| {
            for &(x0, x1) in spans.row(y) {
                let Some(run) = row.get(x0 * c..x1 * c) else {
                    continue;
                };
                // Most runs hold no saturated sample: one vectorised max decides that.
                if max_sample(run) < sat_dn {
                    continue;
                }
                for (px, s) in run.chunks_exact(c).zip(sat_row[x0..x1].iter_mut()) {
                    if px.iter().any(|&v| v >= sat_dn) {
                        *s = true;
                    }
                }
            }
        });
}

/// A buffer of `n` samples: one from `pool` (stale contents) or fresh zeroed pages.
fn take_buffer(pool: &mut Vec<Vec<f32>>, n: usize) -> Vec<f32> {
    match pool.pop() {
        Some(mut v) => {
            // Only same-length buffers are pooled; resize keeps that true if it ever is not.
            v.resize(n, 0.0);
            v
        }
        None => crate::mem::zeroed_f32(n),
    }
}

/// `dst.copy_from_slice(src)` over the common length, parallel for frame-sized copies.
fn copy_parallel(dst: &mut [f32], src: &[f32]) {
    dst.par_chunks_mut(1 << 18)
        .zip(src.par_chunks(1 << 18))
        .for_each(|(d, s)| {
            let k = d.len().min(s.len());
            d[..k].copy_from_slice(&s[..k]);
        });
}

/// The frame-sized outputs of a solve, and what the QA statistics need.
struct Maps {
    direct: Vec<f32>,
    global: Vec<f32>,
    l_plus: Vec<f32>,
    l_minus: Vec<f32>,
    closure: Option<Vec<f32>>,
    /// |closure| of every foreground sample where it is defined.
    closure_abs: Vec<f32>,
    used: usize,
    offered: usize,
}

/// The closure `(L+ + L−)/((1+b)·W) − 1` of a run of unmasked max-min samples, from the raw max
/// and min (`lp`, `lm`, dark not yet subtracted) with the f64 levels the solve computes; 0 where
/// it is undefined (W ≤ 0) or not finite. |closure| of each defined sample goes onto `abs`.
fn closure_run(
    out: &mut [f32],
    lp: &[f32],
    lm: &[f32],
    white: &[f32],
    dark: Option<&[f32]>,
    b: f64,
    abs: &mut Vec<f32>,
) {
    for (j, (((slot, &p), &m), &wv)) in out.iter_mut().zip(lp).zip(lm).zip(white).enumerate() {
        let d = dark.and_then(|d| d.get(j)).map_or(0.0, |&v| f64::from(v));
        let (lpv, lmv, wv) = (f64::from(p) - d, f64::from(m) - d, f64::from(wv));
        *slot = 0.0;
        if wv > 0.0 {
            let e = (lpv + lmv) / ((1.0 + b) * wv) - 1.0;
            if e.is_finite() {
                *slot = e as f32;
                abs.push(e.abs() as f32);
            }
        }
    }
}

/// Nearest-rank median and 95th percentile of `values` (reordered in place, NaN sorted last):
/// one selection each, the second on the part above the median, and no copy.
fn median_and_p95(values: &mut [f32]) -> Option<(f32, f32)> {
    let rank = |p: f64| ((p / 100.0) * values.len() as f64).ceil() as usize;
    let last = values.len().checked_sub(1)?;
    let (k50, k95) = (
        rank(50.0).clamp(1, last + 1) - 1,
        rank(95.0).clamp(1, last + 1) - 1,
    );
    let (_, &mut m, above) = values.select_nth_unstable_by(k50, f32::total_cmp);
    let p = match k95.checked_sub(k50 + 1) {
        // Everything above the median sorts after it, so the k95-th overall is this one.
        Some(j) => *above.select_nth_unstable_by(j, f32::total_cmp).1,
        None => m,
    };
    Some((m, p))
}

/// What one row block of `finish` reports back.
#[derive(Debug, Default)]
struct TaskOut {
    closure_abs: Vec<f32>,
    used: usize,
    offered: usize,
}

/// Nearest-rank percentile `p` (0–100] of `values` (NaN sorted last); 0 for an empty slice.
fn percentile(values: &[f32], p: f64) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    let k = rank.clamp(1, v.len()) - 1;
    let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    *x
}

/// Distance between two angles on the circle, in [0, π].
fn circular_distance(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    d.min(TAU - d)
}

/// The phases must be exactly `phases` values spaced 2π/phases apart (in any order).
fn check_phase_set(phases_rad: &[f64], phases: usize) -> Result<(), SeparateError> {
    if phases_rad.len() != phases {
        return Err(SeparateError::BadPhases {
            reason: format!(
                "{} of {phases} sinusoid phases were pushed",
                phases_rad.len()
            ),
        });
    }
    let mut sorted = phases_rad.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    let step = TAU / phases as f64;
    for (k, pair) in sorted.windows(2).enumerate() {
        let gap = pair[1] - pair[0];
        if (gap - step).abs() > PHASE_TOLERANCE_RAD {
            return Err(SeparateError::BadPhases {
                reason: format!(
                    "phases {} and {} rad (sorted positions {k} and {}) are {gap} rad apart; \
                     {phases} equally spaced phases are {step} rad apart",
                    pair[0],
                    pair[1],
                    k + 1
                ),
            });
        }
    }
    Ok(())
}
