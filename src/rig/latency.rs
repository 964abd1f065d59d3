//! Display-to-capture latency: how long after [`super::Presented::presented_ns`] the camera
//! first sees a newly shown pattern. `[capture] settle_ms` must cover it.
//!
//! # Method
//!
//! The projector is given two full-size rasters, black and white. Their levels are measured on
//! long-settled frames (each shown for `2 × max_lag_ms` before the first of `level_frames`
//! exposures), as the mean over `region_px` (default: the whole frame, every channel). The
//! contrast `white − black` must clear both `min_contrast_dn` and ten times the frame-to-frame
//! scatter of the level means, else the camera does not see the projector and we stop
//! ([`LatencyError::NoContrast`]) rather than bisect noise.
//!
//! Each trial is a bisection on the trigger offset `d` after `presented_ns`. One probe: show
//! black, wait `max_lag_ms` (so black is visible whatever the lag, up to the bound), show white
//! (presented at `p`), sleep until `p + d`, trigger, receive the frame of that trigger (stale
//! buffers are drained, a drop or a mismatched frame repeats the whole probe), and classify it
//! by its mean's fraction between the black and white levels: `≥ 0.5` means "sees white". The
//! first probe, at `d = max_lag_ms`, must see white, else the delay is beyond the search bound
//! ([`LatencyError::ExceedsMaxLag`]); the second, at `d = 0`, brackets from below. The bracket is
//! then halved until it is at most `resolution_ms` wide.
//!
//! The bracket is kept in measured offsets `exposure_start_ns − p`, not in trigger times: real
//! cameras start exposing some time after the trigger (and a real clock oversleeps), so the
//! frame's own `exposure_start_ns` is the evidence. The observed trigger latency is subtracted
//! from the next probe's sleep so that the measured offset lands near the bisection's target.
//!
//! # Why the 50 % criterion
//!
//! Let `V` be the time the white pattern becomes visible and `s`, `e` a probe's exposure start
//! and length. A camera that samples the scene at mid-exposure (the simulator) sees white iff
//! `s + e/2 ≥ V`. An integrating camera collects white for `s + e − V` of its `e`, so its
//! fraction is `(s + e − V)/e`, which is `≥ 0.5` iff `s + e/2 ≥ V` as well. At the bisection's
//! boundary `s_b` both therefore give `V = s_b + e/2`, and the delay is
//!
//! `delay = V − p = (s_b − p) + e/2`,
//!
//! with `s_b − p` taken as the middle of the final bracket (error at most half its width). A
//! display faster than the shortest measurable offset (white already seen on the `d = 0` probe)
//! gives `delay ≤ (s₀ − p) + e/2`; the trial reports that bound and is marked `at_floor` (use a
//! shorter `exposure_us` to measure lower).
//!
//! # Recommendation
//!
//! The capture loop triggers at `presented_ns + settle_ms`, and every frame's whole exposure
//! must see the new pattern, so `settle_ms ≥ delay` (the delay is already the time the pattern
//! becomes visible after present). The report recommends the largest trial delay plus
//! `margin_ms`, rounded up to 0.1 ms.
//!
//! Between trials nothing changes but the phase: each trial starts after a seeded pseudo-random
//! wait of up to one refresh period, so that the trials sample different alignments of the
//! clock against the display's refresh.

use serde::{Deserialize, Serialize};
use thiserror::Error;
use tracing::{debug, warn};

use super::capture::{shoot, FrameFaults, Shot};
use super::clock::ms_to_ns;
use super::projector::PatternRaster;
use super::{CameraSettings, DeviceError, Frame, Rig};
use crate::num::Num;

/// Index of the black raster in the uploaded list.
const BLACK: usize = 0;
/// Index of the white raster in the uploaded list.
const WHITE: usize = 1;
/// The refresh period assumed for the phase jitter when the projector reports no refresh rate.
const FALLBACK_REFRESH_HZ: f64 = 60.0;
/// The contrast must exceed this many times the frame-to-frame scatter of the level means, so
/// that one probe's noise cannot flip its classification.
const CONTRAST_OVER_NOISE: f64 = 10.0;

/// Settings of the latency calibration: the `[latency]` table of a session config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LatencySettings {
    /// Independent bisections; the recommendation covers the slowest.
    pub trials: u32,
    /// Width of the final bracket, ms (the delay is its middle: error ≤ half of this).
    pub resolution_ms: f64,
    /// Search upper bound of the trigger offset after present, ms.
    pub max_lag_ms: f64,
    /// Added to the largest trial delay in `recommended_settle_ms`, ms.
    pub margin_ms: f64,
    /// Exposure of every calibration frame, µs. Short: a trial can measure delays down to
    /// half of it only.
    pub exposure_us: f64,
    /// Rectangle of camera pixels `[x0, y0, x1, y1]` (ends exclusive) to average; `None` = the
    /// whole frame.
    pub region_px: Option<[usize; 4]>,
    /// Settled frames averaged for each of the black and white levels.
    pub level_frames: u32,
    /// Smallest white − black contrast accepted, DN.
    pub min_contrast_dn: f64,
    /// How long to wait for a frame after a trigger, beyond the exposure, ms.
    pub receive_timeout_ms: f64,
    /// Extra attempts per frame after a dropped or mismatched frame.
    pub max_retries: u32,
    /// Seed of the per-trial phase wait (`vary_phase`).
    pub seed: u64,
    /// Start each trial after a seeded wait of up to one refresh period.
    pub vary_phase: bool,
}

impl Default for LatencySettings {
    fn default() -> Self {
        Self {
            trials: 7,
            resolution_ms: 0.5,
            max_lag_ms: 500.0,
            margin_ms: 10.0,
            exposure_us: 1000.0,
            region_px: None,
            level_frames: 3,
            min_contrast_dn: 4.0,
            receive_timeout_ms: 500.0,
            max_retries: 3,
            seed: 1,
            vary_phase: true,
        }
    }
}

fn setting(key: &str, value: impl std::fmt::Display, reason: impl Into<String>) -> LatencyError {
    LatencyError::Setting {
        key: key.to_string(),
        value: crate::num::short(value.to_string()),
        reason: reason.into(),
    }
}

fn check_ms(key: &str, v: f64, lo: f64, lo_inclusive: bool, hi: f64) -> Result<(), LatencyError> {
    let above = if lo_inclusive { v >= lo } else { v > lo };
    if !v.is_finite() || !above || v > hi {
        let open = if lo_inclusive { "[" } else { "(" };
        return Err(setting(
            key,
            v,
            format!("must be finite and in {open}{lo}, {hi}]"),
        ));
    }
    Ok(())
}

impl LatencySettings {
    /// Checks every field; the error names the key (`latency.<key>`) and its value.
    pub fn validate(&self) -> Result<(), LatencyError> {
        if !(1..=1000).contains(&self.trials) {
            return Err(setting("trials", self.trials, "must be in 1..=1000"));
        }
        check_ms("max_lag_ms", self.max_lag_ms, 0.0, false, 10_000.0)?;
        check_ms(
            "resolution_ms",
            self.resolution_ms,
            0.0,
            false,
            self.max_lag_ms,
        )?;
        if self.resolution_ms < 1e-3 {
            return Err(setting(
                "resolution_ms",
                self.resolution_ms,
                "must be ≥ 0.001 ms (1 µs)",
            ));
        }
        check_ms("margin_ms", self.margin_ms, 0.0, true, 10_000.0)?;
        check_ms("exposure_us", self.exposure_us, 0.0, false, 1e7)?;
        check_ms(
            "receive_timeout_ms",
            self.receive_timeout_ms,
            0.0,
            false,
            60_000.0,
        )?;
        check_ms("min_contrast_dn", self.min_contrast_dn, 0.0, false, 1e9)?;
        if !(1..=100).contains(&self.level_frames) {
            return Err(setting(
                "level_frames",
                self.level_frames,
                "must be in 1..=100",
            ));
        }
        if self.max_retries > 100 {
            return Err(setting("max_retries", self.max_retries, "must be ≤ 100"));
        }
        if let Some([x0, y0, x1, y1]) = self.region_px {
            if x0 >= x1 || y0 >= y1 {
                return Err(setting(
                    "region_px",
                    format!("[{x0}, {y0}, {x1}, {y1}]"),
                    "is empty: needs x0 < x1 and y0 < y1",
                ));
            }
        }
        Ok(())
    }

    /// The most probes one trial may take: two per halving of the search range (offsets can
    /// land off target), plus the two bracketing probes.
    fn max_probes(&self) -> u32 {
        let range_ms = self.max_lag_ms + self.exposure_us / 1e3;
        let halvings = (range_ms / self.resolution_ms).log2().ceil().max(1.0);
        2 * halvings as u32 + 4
    }
}

/// Why the calibration failed.
#[derive(Debug, Error)]
pub enum LatencyError {
    /// A setting is out of range (the user's input).
    #[error("latency.{key} = {value}: {reason}")]
    Setting {
        /// The key under `[latency]`.
        key: String,
        /// The value given.
        value: String,
        /// What it must be.
        reason: String,
    },
    /// A device failed (the device's fault).
    #[error("{what}: {source}")]
    Device {
        /// The step that failed (levels, or which trial and probe).
        what: String,
        #[source]
        source: DeviceError,
    },
    /// Every attempt at a frame was dropped or mismatched (the device's fault).
    #[error("{what}: no matching frame after {attempts} attempts ({history})")]
    NoFrame {
        what: String,
        attempts: u32,
        history: String,
    },
    /// The white level is not clearly above the black level: the camera does not see the
    /// projector (the rig's setup, not a measurement).
    #[error(
        "no contrast: the white level {:.2} DN is not clearly above the black level \
         {:.2} DN (contrast {:.2} DN, needs > {:.2} DN) in {region}; \
         the camera does not see the projector: point it at the projected area, open the lens or \
         lengthen latency.exposure_us (or the display lags more than 2 × latency.max_lag_ms)",
        Num(*.white_dn),
        Num(*.black_dn),
        Num(*.contrast_dn),
        Num(*.required_dn)
    )]
    NoContrast {
        black_dn: f64,
        white_dn: f64,
        contrast_dn: f64,
        required_dn: f64,
        region: String,
    },
    /// Even the last probe of the search range saw black.
    #[error(
        "trial {trial}: the display-to-capture delay exceeds latency.max_lag_ms = {} ms: \
         an exposure starting {:.2} ms after present still saw black (fraction \
         {:.2} of the way to white); raise max_lag_ms",
        Num(*.max_lag_ms),
        Num(*.offset_ms),
        Num(*.fraction)
    )]
    ExceedsMaxLag {
        trial: u32,
        max_lag_ms: f64,
        offset_ms: f64,
        fraction: f64,
    },
}

/// One probe of a bisection: a frame exposed some time after white was presented.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyProbe {
    /// The offset the bisection aimed for, ms after present.
    pub target_ms: f64,
    /// The frame's exposure start − present, ms (what the bisection uses).
    pub offset_ms: f64,
    /// Exposure start − trigger time, ms.
    pub trigger_latency_ms: f64,
    /// The frame's mean as a fraction of the way from the black to the white level.
    pub fraction: f64,
    /// `fraction ≥ 0.5`.
    pub sees_white: bool,
}

/// One trial: one bisection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyTrial {
    /// 0-based.
    pub index: u32,
    /// The time the new pattern became visible after present, ms.
    pub delay_ms: f64,
    /// Width of the final bracket of exposure offsets, ms (0 when `at_floor`).
    pub bracket_ms: f64,
    /// The display was faster than the shortest measurable offset: `delay_ms` is an upper
    /// bound (white seen by the first exposure after present).
    pub at_floor: bool,
    /// The bracket reached `resolution_ms` (false: the probe budget ran out first, typically
    /// from timing jitter larger than the resolution).
    pub converged: bool,
    /// Phase wait before the trial, ms.
    pub phase_ms: f64,
    /// Probes repeated after a dropped, stale or mismatched frame.
    pub retries: u32,
    /// Every probe, in order.
    pub probes: Vec<LatencyProbe>,
}

/// What the calibration measured and what it recommends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyReport {
    /// The projector's name ([`super::ProjectorInfo::name`]).
    pub projector: String,
    /// The camera's name ([`super::CameraInfo::name`]).
    pub camera: String,
    /// The refresh rate the projector reports, if any (it sets the phase range).
    pub refresh_hz: Option<f64>,
    /// The settings the run used.
    pub settings: LatencySettings,
    /// The exposure the camera accepted, µs.
    pub exposure_us: f64,
    /// Mean of the settled black frames over the region, DN.
    pub black_level_dn: f64,
    /// Mean of the settled white frames over the region, DN.
    pub white_level_dn: f64,
    /// Largest standard deviation of the level frames' means (black or white), DN.
    pub level_noise_dn: f64,
    pub trials: Vec<LatencyTrial>,
    /// Median of the trial delays, ms.
    pub median_ms: f64,
    /// Smallest trial delay, ms.
    pub min_ms: f64,
    /// Largest trial delay, ms.
    pub max_ms: f64,
    /// Median absolute deviation of the trial delays from their median, ms.
    pub mad_ms: f64,
    /// Largest trial delay + `margin_ms`, rounded up to 0.1 ms: `[capture] settle_ms`.
    pub recommended_settle_ms: f64,
}

impl LatencyReport {
    /// The config lines to paste into a session config.
    pub fn toml_snippet(&self) -> String {
        format!("[capture]\nsettle_ms = {:.1}\n", self.recommended_settle_ms)
    }
}

/// splitmix64: a seeded phase needs no more than this (and no dependency on the simulator).
fn splitmix(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

fn median(sorted: &[f64]) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

fn ns_diff_ms(a: u64, b: u64) -> f64 {
    (a as i128 - b as i128) as f64 / 1e6
}

struct Run<'a> {
    rig: &'a mut Rig,
    s: &'a LatencySettings,
    timeout_ns: u64,
    /// Mean of black and white, once measured.
    levels: Option<(f64, f64)>,
}

impl Run<'_> {
    fn device(what: &str) -> impl FnOnce(DeviceError) -> LatencyError + '_ {
        move |source| LatencyError::Device {
            what: what.to_string(),
            source,
        }
    }

    fn show(&mut self, index: usize, what: &str) -> Result<u64, LatencyError> {
        Ok(self
            .rig
            .projector
            .show(index)
            .map_err(Self::device(what))?
            .presented_ns)
    }

    /// Fires once and receives that exposure's frame, draining stale and repeated ones.
    fn shoot(&mut self, what: &str) -> Result<Shot, LatencyError> {
        let rig = &mut *self.rig;
        let now = rig.clock.now_ns();
        let mut faults = FrameFaults::default();
        let mut history = Vec::new();
        let shot = shoot(
            rig.camera.as_mut(),
            rig.trigger.as_mut(),
            rig.clock.as_ref(),
            &mut rig.frames,
            now,
            self.timeout_ns,
            0,
            &mut faults,
            &mut history,
        )
        .map_err(Self::device(what))?;
        if !history.is_empty() {
            debug!(what, history = history.join("; "), "frames drained");
        }
        Ok(shot)
    }

    fn region_mean(&self, frame: &Frame) -> Result<f64, LatencyError> {
        let img = &frame.image;
        let (w, h, c) = img.shape();
        let [x0, y0, x1, y1] = self.s.region_px.unwrap_or([0, 0, w, h]);
        if x1 > w || y1 > h {
            return Err(setting(
                "region_px",
                format!("[{x0}, {y0}, {x1}, {y1}]"),
                format!("reaches outside the {w}x{h} camera frame"),
            ));
        }
        let data = img.data();
        let mut sum = 0.0f64;
        for y in y0..y1 {
            let row = &data[(y * w + x0) * c..(y * w + x1) * c];
            sum += row.iter().map(|&v| v as f64).sum::<f64>();
        }
        Ok(sum / ((x1 - x0) * (y1 - y0) * c) as f64)
    }

    fn region_label(&self) -> String {
        match self.s.region_px {
            Some([x0, y0, x1, y1]) => format!("region_px [{x0}, {y0}, {x1}, {y1}]"),
            None => "the whole frame".into(),
        }
    }

    /// Shows `index`, lets it settle for twice the search bound and averages `level_frames`
    /// frames. Returns (mean, standard deviation of the frame means).
    fn level(&mut self, index: usize, what: &str) -> Result<(f64, f64), LatencyError> {
        let p = self.show(index, what)?;
        self.rig
            .clock
            .sleep_until_ns(p.saturating_add(2 * ms_to_ns(self.s.max_lag_ms)));
        let mut means = Vec::new();
        // Misses since the last good frame: `max_retries` applies to each frame.
        let mut history = Vec::new();
        while means.len() < self.s.level_frames as usize {
            match self.shoot(what)? {
                Shot::Frame { frame, .. } => {
                    means.push(self.region_mean(&frame)?);
                    history.clear();
                }
                Shot::Missed(why) => {
                    warn!(what, reason = %why, "retrying level frame");
                    history.push(why);
                    if history.len() > self.s.max_retries as usize {
                        return Err(LatencyError::NoFrame {
                            what: format!("{what} frame {}", means.len()),
                            attempts: self.s.max_retries + 1,
                            history: history.join("; "),
                        });
                    }
                }
            }
        }
        let n = means.len() as f64;
        let mean = means.iter().sum::<f64>() / n;
        let sd = if means.len() > 1 {
            (means.iter().map(|m| (m - mean) * (m - mean)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        Ok((mean, sd))
    }

    /// One probe: black for `max_lag_ms`, white at `p`, exposure aimed at `p + target`.
    /// Repeats the whole cycle after a dropped or mismatched frame.
    fn probe(
        &mut self,
        trial: u32,
        target_ns: u64,
        trigger_latency_ns: &mut u64,
        retries: &mut u32,
    ) -> Result<LatencyProbe, LatencyError> {
        let (black, white) = self.levels.unwrap_or((0.0, 1.0));
        let what = format!("trial {trial} probe at {:.3} ms", target_ns as f64 / 1e6);
        let max_lag_ns = ms_to_ns(self.s.max_lag_ms);
        let mut history = Vec::new();
        for _ in 0..=self.s.max_retries {
            let pb = self.show(BLACK, &what)?;
            self.rig.clock.sleep_until_ns(pb.saturating_add(max_lag_ns));
            let p = self.show(WHITE, &what)?;
            self.rig
                .clock
                .sleep_until_ns(p.saturating_add(target_ns.saturating_sub(*trigger_latency_ns)));
            match self.shoot(&what)? {
                Shot::Frame {
                    frame,
                    triggered_ns,
                    ..
                } => {
                    let latency_ns = frame.exposure_start_ns.saturating_sub(triggered_ns);
                    *trigger_latency_ns = latency_ns;
                    let fraction = (self.region_mean(&frame)? - black) / (white - black);
                    return Ok(LatencyProbe {
                        target_ms: target_ns as f64 / 1e6,
                        offset_ms: ns_diff_ms(frame.exposure_start_ns, p),
                        trigger_latency_ms: latency_ns as f64 / 1e6,
                        fraction,
                        sees_white: fraction >= 0.5,
                    });
                }
                Shot::Missed(why) => {
                    warn!(what, reason = %why, "repeating probe");
                    *retries += 1;
                    history.push(why);
                }
            }
        }
        Err(LatencyError::NoFrame {
            what,
            attempts: self.s.max_retries + 1,
            history: history.join("; "),
        })
    }

    fn trial(
        &mut self,
        index: u32,
        phase_ms: f64,
        exposure_ms: f64,
    ) -> Result<LatencyTrial, LatencyError> {
        let s = self.s;
        self.rig.clock.sleep_ns(ms_to_ns(phase_ms));
        let mut probes = Vec::new();
        let mut retries = 0;
        let mut trigger_latency_ns = 0;
        let first = self.probe(
            index,
            ms_to_ns(s.max_lag_ms),
            &mut trigger_latency_ns,
            &mut retries,
        )?;
        if !first.sees_white {
            return Err(LatencyError::ExceedsMaxLag {
                trial: index,
                max_lag_ms: s.max_lag_ms,
                offset_ms: first.offset_ms,
                fraction: first.fraction,
            });
        }
        let mut hi = first.offset_ms;
        probes.push(first);
        let floor = self.probe(index, 0, &mut trigger_latency_ns, &mut retries)?;
        let floor_white = floor.sees_white;
        let mut lo = floor.offset_ms;
        probes.push(floor);
        if floor_white {
            return Ok(LatencyTrial {
                index,
                delay_ms: lo + exposure_ms / 2.0,
                bracket_ms: 0.0,
                at_floor: true,
                converged: true,
                phase_ms,
                retries,
                probes,
            });
        }
        while hi - lo > s.resolution_ms && (probes.len() as u32) < s.max_probes() {
            let target_ms = 0.5 * (lo + hi);
            let p = self.probe(
                index,
                ms_to_ns(target_ms),
                &mut trigger_latency_ns,
                &mut retries,
            )?;
            // An offset outside the bracket (timing jitter) carries no new information.
            if p.sees_white && p.offset_ms < hi {
                hi = p.offset_ms.max(lo);
            } else if !p.sees_white && p.offset_ms > lo {
                lo = p.offset_ms.min(hi);
            }
            probes.push(p);
        }
        Ok(LatencyTrial {
            index,
            delay_ms: 0.5 * (lo + hi) + exposure_ms / 2.0,
            bracket_ms: hi - lo,
            at_floor: false,
            converged: hi - lo <= s.resolution_ms,
            phase_ms,
            retries,
            probes,
        })
    }
}

/// Measures the display-to-capture delay (see the module documentation for the method).
/// `on_trial` is called after each trial (for a progress display).
pub fn measure_latency(
    rig: &mut Rig,
    settings: &LatencySettings,
    on_trial: &mut dyn FnMut(&LatencyTrial),
) -> Result<LatencyReport, LatencyError> {
    settings.validate()?;
    let pinfo = rig.projector.info();
    let cinfo = rig.camera.info();
    let size = pinfo.width as usize * pinfo.height as usize;
    let raster = |name: &str, v: u8| PatternRaster {
        name: name.into(),
        width: pinfo.width,
        height: pinfo.height,
        data: vec![v; size],
    };
    rig.projector
        .upload(&[raster("black", 0), raster("white", 255)])
        .map_err(Run::device("uploading black and white"))?;
    let accepted = rig
        .camera
        .configure(&CameraSettings {
            exposure_us: settings.exposure_us,
            ..CameraSettings::default()
        })
        .map_err(Run::device("configuring the camera"))?;
    let mut run = Run {
        rig,
        s: settings,
        timeout_ns: ms_to_ns(settings.receive_timeout_ms)
            .saturating_add(ms_to_ns(accepted.exposure_us / 1e3)),
        levels: None,
    };
    let (black, black_sd) = run.level(BLACK, "black level")?;
    let (white, white_sd) = run.level(WHITE, "white level")?;
    let noise = black_sd.max(white_sd);
    let contrast = white - black;
    let required = settings.min_contrast_dn.max(CONTRAST_OVER_NOISE * noise);
    let clear = contrast.is_finite() && contrast > required;
    if !clear {
        return Err(LatencyError::NoContrast {
            black_dn: black,
            white_dn: white,
            contrast_dn: contrast,
            required_dn: required,
            region: run.region_label(),
        });
    }
    run.levels = Some((black, white));
    let refresh_hz = pinfo.refresh_hz.filter(|r| r.is_finite() && *r > 0.0);
    let period_ms = 1e3 / refresh_hz.unwrap_or(FALLBACK_REFRESH_HZ);
    let mut rng = settings.seed;
    let mut trials = Vec::new();
    for i in 0..settings.trials {
        let phase_ms = if settings.vary_phase {
            splitmix(&mut rng) * period_ms
        } else {
            0.0
        };
        let t = run.trial(i, phase_ms, accepted.exposure_us / 1e3)?;
        on_trial(&t);
        trials.push(t);
    }
    let mut delays: Vec<f64> = trials.iter().map(|t| t.delay_ms).collect();
    delays.sort_by(f64::total_cmp);
    let med = median(&delays);
    let mut dev: Vec<f64> = delays.iter().map(|d| (d - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    let min_ms = delays.first().copied().unwrap_or(f64::NAN);
    let max_ms = delays.last().copied().unwrap_or(f64::NAN);
    // Rounded up so the printed value is never below the measured need.
    let recommended = ((max_ms + settings.margin_ms) * 10.0 - 1e-9).ceil() / 10.0;
    Ok(LatencyReport {
        projector: pinfo.name,
        camera: cinfo.name,
        refresh_hz,
        settings: settings.clone(),
        exposure_us: accepted.exposure_us,
        black_level_dn: black,
        white_level_dn: white,
        level_noise_dn: noise,
        median_ms: med,
        min_ms,
        max_ms,
        mad_ms: median(&dev),
        recommended_settle_ms: recommended.max(0.0),
        trials,
    })
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use proptest::prelude::*;

    use super::*;
    use crate::image::Image;
    use crate::rig::camera::sim::SimWorld;
    use crate::rig::camera::{AcceptedCameraSettings, CameraInfo};
    use crate::rig::clock::VirtualClock;
    use crate::rig::projector::{Presented, ProjectorInfo};
    use crate::rig::{Camera, Clock, Projector};
    use crate::sim::SimRig;

    // The sim's own small rig (160x120 projector, 128x96 camera): cheap frames.
    use crate::sim::tests::small_config as small_sim;

    fn quick(trials: u32) -> LatencySettings {
        LatencySettings {
            trials,
            exposure_us: 200.0,
            ..LatencySettings::default()
        }
    }

    fn on_sim(
        rig: &Arc<SimRig>,
        lag_ms: f64,
        s: &LatencySettings,
    ) -> Result<LatencyReport, LatencyError> {
        let world = SimWorld::from_rig(rig.clone(), lag_ms);
        let mut rig = crate::rig::camera::sim::open_rig_in(world, &Default::default()).unwrap();
        measure_latency(&mut rig, s, &mut |_| {})
    }

    #[test]
    fn recovers_the_simulated_input_lag_within_the_resolution() {
        let rig = Arc::new(SimRig::new(&small_sim()).unwrap());
        let s = quick(3);
        for lag_ms in [0.0, 16.7, 37.3, 100.0, 250.0] {
            let r = on_sim(&rig, lag_ms, &s).unwrap();
            assert_eq!(r.trials.len(), 3);
            for t in &r.trials {
                let err = t.delay_ms - lag_ms;
                if t.at_floor {
                    // Only a lag below half the exposure may hit the floor, and the bound holds.
                    assert!(lag_ms <= s.exposure_us / 2e3, "lag {lag_ms}: {t:?}");
                    assert!(
                        err >= -1e-9 && err <= s.resolution_ms,
                        "lag {lag_ms}: {t:?}"
                    );
                } else {
                    assert!(t.converged, "lag {lag_ms}: {t:?}");
                    assert!(
                        err.abs() <= s.resolution_ms / 2.0 + 1e-9,
                        "lag {lag_ms}: {t:?}"
                    );
                }
            }
            assert!((r.median_ms - lag_ms).abs() <= s.resolution_ms, "{r:?}");
            assert!(r.white_level_dn > r.black_level_dn + 10.0, "{r:?}");
            assert!(r.recommended_settle_ms >= r.max_ms + s.margin_ms - 1e-9);
            assert!(r.recommended_settle_ms < r.max_ms + s.margin_ms + 0.1 + 1e-9);
        }
    }

    #[test]
    fn survives_dropped_and_stale_frames() {
        let mut cfg = small_sim();
        cfg.faults.drop_probability = 0.15;
        cfg.faults.stale_probability = 0.1;
        let rig = Arc::new(SimRig::new(&cfg).unwrap());
        let s = LatencySettings {
            max_retries: 6,
            ..quick(3)
        };
        let r = on_sim(&rig, 37.3, &s).unwrap();
        let retries: u32 = r.trials.iter().map(|t| t.retries).sum();
        assert!(
            retries > 0,
            "the fault plan should have hit some probe: {r:?}"
        );
        for t in &r.trials {
            assert!(
                (t.delay_ms - 37.3).abs() <= s.resolution_ms / 2.0 + 1e-9,
                "{t:?}"
            );
        }
    }

    #[test]
    fn a_lag_beyond_max_lag_is_reported_as_such() {
        let rig = Arc::new(SimRig::new(&small_sim()).unwrap());
        let s = LatencySettings {
            max_lag_ms: 100.0,
            ..quick(2)
        };
        let e = on_sim(&rig, 150.0, &s).unwrap_err();
        assert!(
            matches!(e, LatencyError::ExceedsMaxLag { trial: 0, .. }),
            "{e}"
        );
        assert!(e.to_string().contains("latency.max_lag_ms = 100"), "{e}");
    }

    #[test]
    fn every_trial_is_recorded_with_its_probes_and_phase() {
        let rig = Arc::new(SimRig::new(&small_sim()).unwrap());
        let s = quick(4);
        let world = SimWorld::from_rig(rig, 37.3);
        let mut rig = crate::rig::camera::sim::open_rig_in(world, &Default::default()).unwrap();
        let mut seen = Vec::new();
        let r = measure_latency(&mut rig, &s, &mut |t| seen.push(t.index)).unwrap();
        assert_eq!(seen, vec![0, 1, 2, 3]);
        let phases: Vec<f64> = r.trials.iter().map(|t| t.phase_ms).collect();
        assert!(
            phases.iter().all(|p| (0.0..1e3 / 60.0).contains(p)),
            "{phases:?}"
        );
        assert!(phases.windows(2).any(|w| w[0] != w[1]), "{phases:?}");
        for t in &r.trials {
            // The first probe is the search bound, the second the floor, then the bisection.
            assert!(t.probes[0].sees_white && !t.probes[1].sees_white, "{t:?}");
            assert!(t.probes.len() <= s.max_probes() as usize);
        }
        assert!(r.mad_ms <= r.max_ms - r.min_ms + 1e-12);
        assert!(r.toml_snippet().starts_with("[capture]\nsettle_ms = "));
    }

    /// What a fake camera sees: (visible from, drive level) of everything shown.
    type Timeline = Arc<Mutex<Vec<(u64, u8)>>>;

    /// A display with a chosen refresh rate and input lag, in virtual time.
    struct FakeDisplay {
        clock: Arc<VirtualClock>,
        refresh_hz: Option<f64>,
        lag_ns: u64,
        levels: Vec<u8>,
        timeline: Timeline,
    }

    impl Projector for FakeDisplay {
        fn info(&self) -> ProjectorInfo {
            ProjectorInfo {
                name: "fake display".into(),
                width: 4,
                height: 2,
                refresh_hz: self.refresh_hz,
                origin_px: None,
            }
        }
        fn upload(&mut self, patterns: &[PatternRaster]) -> Result<(), DeviceError> {
            self.levels = patterns.iter().map(|p| p.data[0]).collect();
            Ok(())
        }
        fn show(&mut self, index: usize) -> Result<Presented, DeviceError> {
            let submitted_ns = self.clock.now_ns();
            let presented_ns = match self.refresh_hz {
                Some(hz) => {
                    let period = (1e9 / hz).round() as u64;
                    submitted_ns.div_ceil(period) * period
                }
                None => submitted_ns + 1_000_000,
            };
            self.clock.advance_to(presented_ns);
            self.timeline
                .lock()
                .unwrap()
                .push((presented_ns + self.lag_ns, self.levels[index]));
            Ok(Presented {
                index,
                submitted_ns,
                presented_ns,
            })
        }
    }

    /// How a fake camera turns the scene into a value.
    #[derive(Debug, Clone, Copy)]
    enum Sampling {
        /// The scene at mid-exposure (like the simulator).
        MidPoint,
        /// The scene integrated over the exposure (a global-shutter sensor).
        Integrating,
        /// Sees nothing: a constant (pointed away from the projector).
        Blind,
        /// Never delivers a frame.
        Dead,
    }

    struct FakeCamera {
        clock: Arc<VirtualClock>,
        timeline: Timeline,
        sampling: Sampling,
        trigger_latency_ns: u64,
        exposure_us: f64,
        next_id: u64,
        queue: Vec<(u64, Frame)>,
    }

    impl FakeCamera {
        fn level_at(&self, t: u64) -> f64 {
            let tl = self.timeline.lock().unwrap();
            tl.iter()
                .rev()
                .find(|(v, _)| *v <= t)
                .map_or(0.0, |(_, l)| *l as f64)
        }
        /// 100 DN black offset + 3 DN per drive level.
        fn value(&self, start: u64, exposure_ns: u64) -> f64 {
            let level = match self.sampling {
                Sampling::Blind | Sampling::Dead => return 100.0,
                Sampling::MidPoint => self.level_at(start + exposure_ns / 2),
                Sampling::Integrating => {
                    let tl = self.timeline.lock().unwrap().clone();
                    let end = start + exposure_ns;
                    let mut cuts: Vec<u64> = tl
                        .iter()
                        .map(|(v, _)| *v)
                        .filter(|v| *v > start && *v < end)
                        .collect();
                    cuts.insert(0, start);
                    cuts.push(end);
                    cuts.windows(2)
                        .map(|w| self.level_at(w[0]) * (w[1] - w[0]) as f64)
                        .sum::<f64>()
                        / exposure_ns as f64
                }
            };
            100.0 + 3.0 * level
        }
    }

    impl Camera for FakeCamera {
        fn info(&self) -> CameraInfo {
            CameraInfo {
                name: "fake camera".into(),
                width: 2,
                height: 2,
                channels: 1,
                bit_depth: 12,
            }
        }
        fn configure(&mut self, s: &CameraSettings) -> Result<AcceptedCameraSettings, DeviceError> {
            self.exposure_us = s.exposure_us;
            Ok(AcceptedCameraSettings::new(s.exposure_us, 0.0))
        }
        fn set_trigger_mode(&mut self, _: &crate::rig::TriggerMode) -> Result<(), DeviceError> {
            Ok(())
        }
        fn software_trigger(&mut self) -> Result<(), DeviceError> {
            let id = self.next_id;
            self.next_id += 1;
            let start = self.clock.now_ns() + self.trigger_latency_ns;
            let e = (self.exposure_us * 1e3).round() as u64;
            let v = self.value(start, e) as f32;
            if matches!(self.sampling, Sampling::Dead) {
                return Ok(());
            }
            self.queue.push((
                start + e + 1_000_000,
                Frame {
                    sequence: id,
                    exposure_start_ns: start,
                    exposure_us: self.exposure_us,
                    timestamp: crate::rig::TimestampKind::StartOfExposure,
                    image: Image::filled(2, 2, 1, v).unwrap(),
                },
            ));
            Ok(())
        }
        fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
            if self.queue.is_empty() {
                self.clock.sleep_ns(timeout_ns);
                return Err(DeviceError::Timeout {
                    device: "fake".into(),
                    what: "a frame".into(),
                    waited_ms: timeout_ns as f64 / 1e6,
                });
            }
            let (ready, f) = self.queue.remove(0);
            self.clock.advance_to(ready);
            Ok(f)
        }
    }

    fn on_fake(
        lag_ms: f64,
        refresh_hz: Option<f64>,
        sampling: Sampling,
        trigger_latency_ms: f64,
        s: &LatencySettings,
    ) -> Result<LatencyReport, LatencyError> {
        let clock = Arc::new(VirtualClock::new());
        let timeline = Timeline::default();
        let display = FakeDisplay {
            clock: clock.clone(),
            refresh_hz,
            lag_ns: ms_to_ns(lag_ms),
            levels: Vec::new(),
            timeline: timeline.clone(),
        };
        let camera = FakeCamera {
            clock: clock.clone(),
            timeline,
            sampling,
            trigger_latency_ns: ms_to_ns(trigger_latency_ms),
            exposure_us: 0.0,
            next_id: 1,
            queue: Vec::new(),
        };
        let mut rig = Rig::new(
            Box::new(display),
            Box::new(camera),
            Box::new(crate::rig::trigger::SoftwareTrigger::default()),
            clock,
        )
        .unwrap();
        measure_latency(&mut rig, s, &mut |_| {})
    }

    /// The measured delay is the truth within half the resolution, or (at the floor) an upper
    /// bound no further above it than half the exposure plus the trigger latency.
    fn check_delay(t: &LatencyTrial, lag_ms: f64, s: &LatencySettings, latency_ms: f64) {
        let err = t.delay_ms - lag_ms;
        if t.at_floor {
            let floor = s.exposure_us / 2e3 + latency_ms;
            assert!(lag_ms <= floor + 1e-6, "lag {lag_ms}: {t:?}");
            assert!(err >= -1e-6 && err <= floor + 1e-6, "lag {lag_ms}: {t:?}");
        } else {
            assert!(t.converged, "lag {lag_ms}: {t:?}");
            assert!(
                err.abs() <= s.resolution_ms / 2.0 + 1e-6,
                "lag {lag_ms}: {t:?}"
            );
        }
    }

    #[test]
    fn recovers_the_lag_at_several_refresh_rates_for_both_camera_kinds() {
        let s = LatencySettings {
            exposure_us: 4000.0,
            ..quick(3)
        };
        for refresh in [None, Some(24.0), Some(60.0), Some(144.0)] {
            for sampling in [Sampling::MidPoint, Sampling::Integrating] {
                for lag_ms in [0.0, 16.7, 37.3, 100.0, 250.0] {
                    let r = on_fake(lag_ms, refresh, sampling, 0.0, &s).unwrap();
                    for t in &r.trials {
                        check_delay(t, lag_ms, &s, 0.0);
                    }
                    assert_eq!(r.refresh_hz, refresh);
                }
            }
        }
    }

    #[test]
    fn uses_the_exposure_start_not_the_trigger_time() {
        // A camera that starts exposing 7 ms after its trigger: a trigger-time bisection would
        // report 7 ms too little.
        let s = quick(3);
        let r = on_fake(37.3, Some(60.0), Sampling::Integrating, 7.0, &s).unwrap();
        for t in &r.trials {
            check_delay(t, 37.3, &s, 7.0);
            assert!((t.probes[1].trigger_latency_ms - 7.0).abs() < 1e-9, "{t:?}");
        }
    }

    #[test]
    fn a_camera_that_sees_nothing_gives_the_no_contrast_error() {
        let e = on_fake(20.0, Some(60.0), Sampling::Blind, 0.0, &quick(3)).unwrap_err();
        assert!(matches!(e, LatencyError::NoContrast { .. }), "{e}");
        let msg = e.to_string();
        assert!(msg.contains("does not see the projector"), "{msg}");
        assert!(msg.contains("the whole frame"), "{msg}");
    }

    #[test]
    fn a_camera_that_never_delivers_fails_naming_the_step_and_the_attempts() {
        let e = on_fake(20.0, Some(60.0), Sampling::Dead, 0.0, &quick(3)).unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(e, LatencyError::NoFrame { attempts: 4, .. }),
            "{msg}"
        );
        assert!(msg.contains("black level frame 0"), "{msg}");
        assert_eq!(msg.matches("dropped").count(), 4, "{msg}");
    }

    #[test]
    fn a_region_outside_the_frame_is_a_setting_error() {
        let s = LatencySettings {
            region_px: Some([0, 0, 3, 2]),
            ..quick(1)
        };
        let e = on_fake(20.0, Some(60.0), Sampling::MidPoint, 0.0, &s).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("latency.region_px") && msg.contains("2x2"),
            "{msg}"
        );
    }

    #[test]
    fn bad_settings_name_their_key() {
        let cases: Vec<(LatencySettings, &str)> = vec![
            (
                LatencySettings {
                    trials: 0,
                    ..Default::default()
                },
                "latency.trials = 0",
            ),
            (
                LatencySettings {
                    resolution_ms: 0.0,
                    ..Default::default()
                },
                "latency.resolution_ms = 0",
            ),
            (
                LatencySettings {
                    resolution_ms: 600.0,
                    ..Default::default()
                },
                "latency.resolution_ms = 600",
            ),
            (
                LatencySettings {
                    max_lag_ms: f64::NAN,
                    ..Default::default()
                },
                "latency.max_lag_ms = NaN",
            ),
            (
                LatencySettings {
                    margin_ms: -1.0,
                    ..Default::default()
                },
                "latency.margin_ms = -1",
            ),
            (
                LatencySettings {
                    exposure_us: 0.0,
                    ..Default::default()
                },
                "latency.exposure_us = 0",
            ),
            (
                LatencySettings {
                    region_px: Some([5, 0, 5, 9]),
                    ..Default::default()
                },
                "latency.region_px",
            ),
        ];
        for (s, needle) in cases {
            let e = s.validate().unwrap_err().to_string();
            assert!(e.contains(needle), "{e} lacks {needle}");
        }
        assert!(LatencySettings::default().validate().is_ok());
    }

    #[test]
    fn the_session_config_reads_and_validates_a_latency_table() {
        use crate::session::SessionConfig;
        let cfg = SessionConfig::from_toml_str(
            "[latency]\ntrials = 3\nresolution_ms = 0.25\nregion_px = [1, 2, 30, 40]\n",
            "test",
        )
        .unwrap();
        assert_eq!(cfg.latency.trials, 3);
        assert_eq!(cfg.latency.resolution_ms, 0.25);
        assert_eq!(cfg.latency.region_px, Some([1, 2, 30, 40]));
        assert_eq!(cfg.latency.max_lag_ms, 500.0);
        let e = SessionConfig::from_toml_str("[latency]\nmax_lag_ms = -5\n", "test")
            .unwrap_err()
            .to_string();
        assert!(e.contains("latency.max_lag_ms") && e.contains("-5"), "{e}");
        let e = SessionConfig::from_toml_str("[latency]\ntrails = 3\n", "test")
            .unwrap_err()
            .to_string();
        assert!(e.contains("trails"), "{e}");
    }

    #[test]
    fn median_and_mad_of_known_values() {
        assert_eq!(median(&[1.0, 2.0, 10.0]), 2.0);
        assert_eq!(median(&[1.0, 2.0, 4.0, 10.0]), 3.0);
        let mut rng = 7;
        let u: Vec<f64> = (0..1000).map(|_| splitmix(&mut rng)).collect();
        assert!(u.iter().all(|x| (0.0..1.0).contains(x)));
        let mean = u.iter().sum::<f64>() / 1000.0;
        assert!((mean - 0.5).abs() < 0.05, "{mean}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]
        #[test]
        fn any_lag_within_the_bound_is_recovered(
            lag_ms in 0.0f64..480.0,
            refresh in prop_oneof![Just(None), (20.0f64..240.0).prop_map(Some)],
            integrating in any::<bool>(),
            latency_ms in 0.0f64..5.0,
            exposure_us in 50.0f64..8000.0,
        ) {
            let s = LatencySettings { exposure_us, ..quick(2) };
            let sampling = if integrating { Sampling::Integrating } else { Sampling::MidPoint };
            let r = on_fake(lag_ms, refresh, sampling, latency_ms, &s).unwrap();
            for t in &r.trials {
                check_delay(t, lag_ms, &s, latency_ms);
            }
        }
    }
}
