//! Measuring what the fit needs, pure math on images (docs/fit.md, "Measuring the profile"):
//!
//! - **albedo calibration** ([`WhiteReference`]): a white diffuse target of known reflectance
//!   ρ_ref captured with the same rig turns radiance into reflectance per pixel and channel,
//!   `R = (L − dark)/(W − dark)·ρ_ref·(t_W/t_L)` (W the target's frame, t exposure times);
//! - **the line profile** ([`measure_line_profile`]): the exitance across a projected thin line,
//!   black-frame subtracted, flat-fielded and normalised by the white reference to L(x) in 1/mm
//!   for unit incident power per mm of line, averaged along the line over a rectangle of camera
//!   pixels, with per-sample uncertainty from the spread along the line, and merged over an
//!   exposure bracket into one HDR profile.
//!
//! Every frame is linear camera DN with the black offset included (as the camera delivers it).

use serde::{Deserialize, Serialize};

use super::error::FitError;
use super::profile::{Geometry, Profile, ProfileSample};
use crate::image::{Image, Mask};

/// A rectangle of camera pixels `x0..x1` × `y0..y1` (ends exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PixelRect {
    /// First column.
    pub x0: usize,
    /// First row.
    pub y0: usize,
    /// One past the last column.
    pub x1: usize,
    /// One past the last row.
    pub y1: usize,
}

impl PixelRect {
    /// From `[x0, y0, x1, y1]`.
    pub fn from_array(a: [usize; 4]) -> Self {
        Self {
            x0: a[0],
            y0: a[1],
            x1: a[2],
            y1: a[3],
        }
    }

    /// Fails unless the rectangle is non-empty and inside a `width`×`height` frame.
    pub fn check(&self, width: usize, height: usize) -> Result<(), FitError> {
        let err = |why| FitError::RegionOutsideFrame {
            x0: self.x0,
            y0: self.y0,
            x1: self.x1,
            y1: self.y1,
            width,
            height,
            why,
        };
        if self.x0 >= self.x1 || self.y0 >= self.y1 {
            return Err(err("it is empty (needs x0 < x1 and y0 < y1)"));
        }
        if self.x1 > width || self.y1 > height {
            return Err(err("it reaches outside the frame"));
        }
        Ok(())
    }
}

fn shape_check(
    what: &str,
    img: &Image,
    reference: &str,
    want: (usize, usize, usize),
) -> Result<(), FitError> {
    if img.shape() != want {
        return Err(FitError::ImageShape {
            what: what.to_string(),
            reference: reference.to_string(),
            expected: want,
            got: img.shape(),
        });
    }
    Ok(())
}

fn check_positive(name: &'static str, v: f64) -> Result<(), FitError> {
    if !(v.is_finite() && v > 0.0) {
        return Err(FitError::BadParameter {
            name,
            value: v,
            why: "must be positive and finite",
        });
    }
    Ok(())
}

/// What makes a white-reference sample usable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceLimits {
    /// Smallest usable response `W − dark` (and contrast `W − B`), DN.
    pub min_response_dn: f64,
    /// Saturation level of the raw white frame, DN (`None`: not checked).
    pub full_scale_dn: Option<f64>,
}

impl Default for ReferenceLimits {
    fn default() -> Self {
        Self {
            min_response_dn: 1.0,
            full_scale_dn: None,
        }
    }
}

/// The white diffuse reference target as the rig saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct WhiteReference {
    shape: (usize, usize, usize),
    /// `W − dark` per sample, DN: the response to full emission.
    response: Vec<f64>,
    /// `W − B` per sample (B: the target under the projector's black frame), DN: the response to
    /// the projector's on/off contrast, what a line frame minus a black frame holds.
    contrast: Option<Vec<f64>>,
    reflectance: f64,
    exposure_us: f64,
}

impl WhiteReference {
    /// From the target's white frame `white`, optionally its black frame `black`, and the camera
    /// dark frame `dark` (all raw DN, same exposure `exposure_us`), for a target of diffuse
    /// reflectance `reflectance` in (0, 1]. Every sample must respond with more than
    /// `limits.min_response_dn` and stay below saturation.
    pub fn new(
        white: &Image,
        black: Option<&Image>,
        dark: &Image,
        reflectance: f64,
        exposure_us: f64,
        limits: &ReferenceLimits,
    ) -> Result<Self, FitError> {
        if !(reflectance.is_finite() && reflectance > 0.0 && reflectance <= 1.0) {
            return Err(FitError::BadParameter {
                name: "reflectance",
                value: reflectance,
                why: "the white reference's reflectance must be in (0, 1]",
            });
        }
        check_positive("exposure_us", exposure_us)?;
        let shape = white.shape();
        shape_check("dark frame", dark, "the white reference", shape)?;
        if let Some(b) = black {
            shape_check(
                "white reference black frame",
                b,
                "the white reference",
                shape,
            )?;
        }
        let (w, _, c) = shape;
        let mut bad: Option<(usize, usize, usize, String)> = None;
        let mut count = 0usize;
        let mut note = |i: usize, why: String| {
            count += 1;
            if bad.is_none() {
                let p = i / c;
                bad = Some((p % w, p / w, i % c, why));
            }
        };
        let wd = white.data();
        let response: Vec<f64> = wd
            .iter()
            .zip(dark.data())
            .map(|(&v, &d)| f64::from(v) - f64::from(d))
            .collect();
        let contrast: Option<Vec<f64>> = black.map(|b| {
            wd.iter()
                .zip(b.data())
                .map(|(&v, &k)| f64::from(v) - f64::from(k))
                .collect()
        });
        for (i, &r) in response.iter().enumerate() {
            let raw = f64::from(wd[i]);
            if !raw.is_finite() || !r.is_finite() {
                note(i, format!("not finite (white {raw})"));
            } else if limits.full_scale_dn.is_some_and(|fs| raw >= fs) {
                note(
                    i,
                    format!(
                        "saturated (white {raw} DN); capture the target with a shorter exposure"
                    ),
                );
            } else if r <= limits.min_response_dn {
                note(
                    i,
                    format!(
                        "white − dark = {r} DN is at most {} DN: the reference is dark (target \
                         missing, projector off, or exposure too short)",
                        limits.min_response_dn
                    ),
                );
            } else if let Some(k) = contrast.as_ref().map(|v| v[i]) {
                if k.is_nan() || k <= limits.min_response_dn {
                    note(
                        i,
                        format!(
                            "white − black = {k} DN is at most {} DN: no projector contrast",
                            limits.min_response_dn
                        ),
                    );
                }
            }
        }
        if let Some((x, y, channel, why)) = bad {
            return Err(FitError::BadReference {
                count,
                x,
                y,
                channel,
                why,
            });
        }
        Ok(Self {
            shape,
            response,
            contrast,
            reflectance,
            exposure_us,
        })
    }

    /// `(width, height, channels)` of the frames.
    pub fn shape(&self) -> (usize, usize, usize) {
        self.shape
    }

    /// The target's diffuse reflectance ρ_ref.
    pub fn reflectance(&self) -> f64 {
        self.reflectance
    }

    /// Exposure of the reference frames, µs.
    pub fn exposure_us(&self) -> f64 {
        self.exposure_us
    }

    /// True when the target's black frame was given (the line normalisation then cancels the
    /// projector's black level exactly).
    pub fn has_contrast(&self) -> bool {
        self.contrast.is_some()
    }

    /// Mean `W − dark` per channel, DN.
    pub fn mean_response_dn(&self) -> Vec<f64> {
        let c = self.shape.2.max(1);
        let mut sum = vec![0.0; c];
        for (i, r) in self.response.iter().enumerate() {
            sum[i % c] += r;
        }
        let n = (self.response.len() / c).max(1) as f64;
        sum.iter().map(|s| s / n).collect()
    }

    /// Reflectance of `signal` (DN at `exposure_us`): `(signal − dark)/(W − dark)·ρ_ref·t_W/t`
    /// per pixel and channel. `dark` is `None` for images that already have the dark level
    /// removed (separated direct and global images).
    pub fn reflectance_image(
        &self,
        signal: &Image,
        dark: Option<&Image>,
        exposure_us: f64,
    ) -> Result<Image, FitError> {
        check_positive("exposure_us", exposure_us)?;
        shape_check(
            "image to calibrate",
            signal,
            "the white reference",
            self.shape,
        )?;
        if let Some(d) = dark {
            shape_check("its dark frame", d, "the white reference", self.shape)?;
        }
        let scale = self.reflectance * self.exposure_us / exposure_us;
        let data: Vec<f32> = signal
            .data()
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let d = dark.map_or(0.0, |d| f64::from(d.data()[i]));
                ((f64::from(v) - d) / self.response[i] * scale) as f32
            })
            .collect();
        let (w, h, c) = self.shape;
        Image::from_vec(w, h, c, data).map_err(|e| FitError::ImageShape {
            what: format!("calibrated image ({e})"),
            reference: "the white reference".into(),
            expected: self.shape,
            got: signal.shape(),
        })
    }

    /// DN per unit reflectance at `exposure_us` per sample: what a dark-subtracted signal of
    /// reflectance 1 reads there (the inverse of [`Self::reflectance_image`]'s scale).
    pub fn dn_per_unit_reflectance(&self, exposure_us: f64) -> Result<Image, FitError> {
        check_positive("exposure_us", exposure_us)?;
        let scale = exposure_us / (self.exposure_us * self.reflectance);
        let data: Vec<f32> = self.response.iter().map(|&r| (r * scale) as f32).collect();
        let (w, h, c) = self.shape;
        Image::from_vec(w, h, c, data).map_err(|e| FitError::ImageShape {
            what: format!("DN scale image ({e})"),
            reference: "the white reference".into(),
            expected: self.shape,
            got: self.shape,
        })
    }

    fn contrast_at(&self, i: usize) -> f64 {
        match &self.contrast {
            Some(c) => c[i],
            None => self.response[i],
        }
    }
}

/// Mean of each channel of `image` over `region`, skipping pixels where `exclude` is true.
pub fn region_mean(
    image: &Image,
    region: &PixelRect,
    exclude: Option<&Mask>,
) -> Result<Vec<f64>, FitError> {
    let (w, h, c) = image.shape();
    region.check(w, h)?;
    let mut sum = vec![0.0f64; c];
    let mut n = 0usize;
    for y in region.y0..region.y1 {
        for x in region.x0..region.x1 {
            if exclude.is_some_and(|m| m.data().get(y * w + x).copied().unwrap_or(true)) {
                continue;
            }
            n += 1;
            for (ch, s) in sum.iter_mut().enumerate() {
                *s += f64::from(image.data()[(y * w + x) * c + ch]);
            }
        }
    }
    if n == 0 {
        return Err(FitError::RegionOutsideFrame {
            x0: region.x0,
            y0: region.y0,
            x1: region.x1,
            y1: region.y1,
            width: w,
            height: h,
            why: "it holds no unmasked pixel",
        });
    }
    Ok(sum.iter().map(|s| s / n as f64).collect())
}

/// The line's direction in the camera image (it may be tilted a few degrees from it).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LineAxis {
    /// The line runs along camera columns (a vertical projector line on an upright camera).
    #[default]
    Vertical,
    /// The line runs along camera rows.
    Horizontal,
}

/// One exposure of the bracket: the line frame and the subject's black frame (projector
/// showing black), both raw DN at `exposure_us`.
#[derive(Debug, Clone, Copy)]
pub struct BracketFrame<'a> {
    /// Exposure of both frames, µs.
    pub exposure_us: f64,
    /// The subject under the line pattern.
    pub line: &'a Image,
    /// The subject under the projector's black frame.
    pub black: &'a Image,
}

/// How to extract a line profile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LineProfileSettings {
    /// Camera pixels to average over: the line runs through it, and it reaches
    /// `half_width_mm` to both sides.
    pub region: PixelRect,
    /// The line's direction in the camera image.
    pub axis: LineAxis,
    /// Size of a camera pixel on the subject, mm.
    pub mm_per_camera_px: f64,
    /// Width of the projected line on the subject, mm (its power per mm of length is
    /// `line_width_mm` times the full-emission irradiance).
    pub line_width_mm: f64,
    /// Profile extent to each side of the line centre, mm.
    pub half_width_mm: f64,
    /// Sample spacing, mm (pixels are binned by their distance from the line).
    pub bin_mm: f64,
    /// An exposure is used for a sample only if the sample's mean signal there is at least this
    /// many DN above black.
    pub noise_floor_dn: f64,
    /// Saturation level of the raw frames, DN.
    pub full_scale_dn: f64,
}

impl LineProfileSettings {
    fn validate(&self) -> Result<(), FitError> {
        check_positive("mm_per_camera_px", self.mm_per_camera_px)?;
        check_positive("line_width_mm", self.line_width_mm)?;
        check_positive("half_width_mm", self.half_width_mm)?;
        check_positive("bin_mm", self.bin_mm)?;
        check_positive("full_scale_dn", self.full_scale_dn)?;
        if self.bin_mm > self.half_width_mm {
            return Err(FitError::BadParameter {
                name: "bin_mm",
                value: self.bin_mm,
                why: "must not exceed half_width_mm",
            });
        }
        if !(self.noise_floor_dn.is_finite() && self.noise_floor_dn >= 0.0) {
            return Err(FitError::BadParameter {
                name: "noise_floor_dn",
                value: self.noise_floor_dn,
                why: "must be ≥ 0 and finite",
            });
        }
        Ok(())
    }
}

/// Where the line was found: across-coordinate `centre_px + slope·(along − along_centre_px)`
/// (camera px, continuous coordinates, pixel centres at +½).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LineFit {
    /// Across-line coordinate of the centre at `along_centre_px`, camera px.
    pub centre_px: f64,
    /// Along-line coordinate the centre refers to (the region's middle), camera px.
    pub along_centre_px: f64,
    /// d(across)/d(along).
    pub slope: f64,
    /// RMS of the per-row centres about the fitted line, px.
    pub rms_px: f64,
    /// Rows (or columns) whose centre went into the fit.
    pub rows: usize,
}

/// How much of the profile one exposure of the bracket supplied.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExposureUse {
    /// The exposure, µs.
    pub exposure_us: f64,
    /// Samples this exposure contributed to.
    pub samples_used: usize,
    /// Samples where it was saturated.
    pub samples_saturated: usize,
}

/// A measured line profile of one channel and how it was made.
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredProfile {
    /// Camera channel index.
    pub channel: usize,
    /// `x_mm,L,stderr` (L in 1/mm for unit incident power per mm of line).
    pub profile: Profile,
    /// Where the line was found (shared by all channels).
    pub line: LineFit,
    /// Per exposure of the bracket (shortest first): how many samples it fed.
    pub exposures: Vec<ExposureUse>,
    /// Bins dropped at the ends because no exposure lifted them above the noise floor.
    pub dropped_below_floor: usize,
    /// ∫L dx over the samples (trapezoid): the total diffuse reflectance seen within the range.
    pub total_reflectance: f64,
    /// [`dynamic_range_decades`] at SNR 3.
    pub dynamic_range_decades: Option<f64>,
}

/// Decades spanned by the samples that stand `min_snr` standard errors above zero:
/// `log10(max/min)` of their values; `None` without stderr or with fewer than two such samples.
pub fn dynamic_range_decades(profile: &Profile, min_snr: f64) -> Option<f64> {
    let vals: Vec<f64> = profile
        .samples()
        .iter()
        .filter_map(|s| {
            let e = s.stderr?;
            (s.value > 0.0 && s.value >= min_snr * e).then_some(s.value)
        })
        .collect();
    if vals.len() < 2 {
        return None;
    }
    let max = vals.iter().cloned().fold(f64::MIN, f64::max);
    let min = vals.iter().cloned().fold(f64::MAX, f64::min);
    Some((max / min).log10())
}

/// Per (exposure, channel, bin) sums.
#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    n: usize,
    sum: f64,
    sum_sq: f64,
    /// Σ of DN per unit L (to turn a value back into a signal level).
    sum_k: f64,
    /// Σ of the quantisation floor of the variance, in L² units.
    sum_q: f64,
    saturated: usize,
}

/// The line profile across a thin projected line, per camera channel (see the module docs and
/// docs/fit.md for every step and formula).
///
/// Per pixel p, channel c and exposure t: `L = (line − black)/(W − B)·ρ_ref·(t_W/t)/w_line`,
/// where `W − B` is the white reference's contrast (its `W − dark` if no black frame of the
/// target was taken; the projector's black level then biases L by its 1 − b). The line centre
/// is fitted on the shortest exposure (a centroid per row, then a straight line through them);
/// pixels are binned by their signed perpendicular distance from it; a bin's value at one
/// exposure is the mean of its pixels and its variance the spread along the line over n. The
/// exposures are merged per bin by inverse-variance weighting over those that are neither
/// saturated (any pixel at full scale in the line or black frame) nor below the noise floor
/// (judged on the merged value of all unsaturated exposures); the profile ends, on each side,
/// at the first bin no exposure lifts above the floor.
pub fn measure_line_profile(
    bracket: &[BracketFrame],
    reference: Option<&WhiteReference>,
    s: &LineProfileSettings,
) -> Result<Vec<MeasuredProfile>, FitError> {
    let reference = reference.ok_or(FitError::NoWhiteReference {
        what: "the line profile",
    })?;
    s.validate()?;
    if bracket.is_empty() {
        return Err(FitError::LineNotFound {
            why: "the exposure bracket is empty".into(),
        });
    }
    let shape = reference.shape();
    let (w, h, cc) = shape;
    for (i, b) in bracket.iter().enumerate() {
        check_positive("exposure_us", b.exposure_us)?;
        shape_check(
            &format!("line frame {i}"),
            b.line,
            "the white reference",
            shape,
        )?;
        shape_check(
            &format!("black frame {i}"),
            b.black,
            "the white reference",
            shape,
        )?;
    }
    s.region.check(w, h)?;
    let mut order: Vec<usize> = (0..bracket.len()).collect();
    order.sort_by(|&a, &b| bracket[a].exposure_us.total_cmp(&bracket[b].exposure_us));
    let bracket: Vec<BracketFrame> = order.iter().map(|&i| bracket[i]).collect();

    // (across, along) ranges and the sample index of (across, along, channel).
    let r = s.region;
    let (ac0, ac1, al0, al1) = match s.axis {
        LineAxis::Vertical => (r.x0, r.x1, r.y0, r.y1),
        LineAxis::Horizontal => (r.y0, r.y1, r.x0, r.x1),
    };
    let idx = |across: usize, along: usize, c: usize| -> usize {
        match s.axis {
            LineAxis::Vertical => (along * w + across) * cc + c,
            LineAxis::Horizontal => (across * w + along) * cc + c,
        }
    };

    let line = fit_line(&bracket[0], reference, (ac0, ac1, al0, al1), cc, &idx)?;

    let k_half = (s.half_width_mm / s.bin_mm).floor() as usize;
    let nb = 2 * k_half + 1;
    let ne = bracket.len();
    let mut geo_n = vec![0usize; nb];
    let mut geo_x = vec![0.0f64; nb];
    let mut acc = vec![Acc::default(); ne * cc * nb];
    let norm = 1.0 / (1.0 + line.slope * line.slope).sqrt();
    let rho = reference.reflectance();
    let t_ref = reference.exposure_us();
    for along in al0..al1 {
        let centre = line.centre_px + line.slope * (along as f64 + 0.5 - line.along_centre_px);
        for across in ac0..ac1 {
            let d_mm = (across as f64 + 0.5 - centre) * norm * s.mm_per_camera_px;
            let k = (d_mm / s.bin_mm).round();
            if k.abs() > k_half as f64 {
                continue;
            }
            let b = (k as i64 + k_half as i64) as usize;
            geo_n[b] += 1;
            geo_x[b] += d_mm;
            for (e, fr) in bracket.iter().enumerate() {
                let (ld, bd) = (fr.line.data(), fr.black.data());
                for c in 0..cc {
                    let i = idx(across, along, c);
                    let contrast = reference.contrast_at(i);
                    // DN per unit L at this pixel and exposure.
                    let k_dn = contrast * (fr.exposure_us / t_ref) * s.line_width_mm / rho;
                    let (lv, bv) = (f64::from(ld[i]), f64::from(bd[i]));
                    let a = &mut acc[(e * cc + c) * nb + b];
                    if lv >= s.full_scale_dn || bv >= s.full_scale_dn {
                        a.saturated += 1;
                    }
                    let v = (lv - bv) / k_dn;
                    a.n += 1;
                    a.sum += v;
                    a.sum_sq += v * v;
                    a.sum_k += k_dn;
                    // Two rounded frames: 2/12 DN² at least.
                    a.sum_q += (2.0 / 12.0) / (k_dn * k_dn);
                }
            }
        }
    }

    let mut out = Vec::with_capacity(cc);
    for c in 0..cc {
        // Per bin: Some((value, stderr, exposures used)), None = below the floor / empty.
        let mut merged: Vec<Option<(f64, f64, Vec<usize>)>> = vec![None; nb];
        let mut saturated_per_e = vec![0usize; ne];
        for b in 0..nb {
            if geo_n[b] < 2 {
                continue;
            }
            let mut cands: Vec<(usize, f64, f64, f64)> = Vec::new(); // (e, mean, var_mean, k̄)
            for e in 0..ne {
                let a = &acc[(e * cc + c) * nb + b];
                if a.saturated > 0 {
                    saturated_per_e[e] += 1;
                    continue;
                }
                let n = a.n as f64;
                let mean = a.sum / n;
                let spread = ((a.sum_sq - n * mean * mean) / (n - 1.0)).max(0.0);
                let q = a.sum_q / n;
                // The rounding averages out over the bin's pixels only where noise dithers it,
                // and then the spread shows it. The part of the two frames' quantisation the
                // spread does not show (q − spread) is common to the pixels — near-identical
                // values round alike (a noise-free camera, a flat black level) — and stays in
                // the mean. Regression: flooring at q/n made a noise-free profile's far tail,
                // a few DN, claim ≈ √n times its real accuracy (z up to 9 against the truth).
                let var_mean = spread.max(q) / n + (q - spread).max(0.0) * (1.0 - 1.0 / n);
                cands.push((e, mean, var_mean, a.sum_k / n));
            }
            if cands.is_empty() {
                return Err(FitError::SaturatedBracket {
                    channel: c,
                    pos_mm: geo_x[b] / geo_n[b] as f64,
                    shortest_exposure_us: bracket[0].exposure_us,
                });
            }
            let pilot = weighted(cands.iter().map(|&(_, m, v, _)| (m, v)));
            let keep: Vec<&(usize, f64, f64, f64)> = cands
                .iter()
                .filter(|cand| pilot.0 * cand.3 >= s.noise_floor_dn)
                .collect();
            if keep.is_empty() {
                continue;
            }
            let (value, var) = weighted(keep.iter().map(|&&(_, m, v, _)| (m, v)));
            merged[b] = Some((value, var.sqrt(), keep.iter().map(|k| k.0).collect()));
        }
        // The profile ends at the first bin below the floor on each side of the centre.
        let mut lo = k_half;
        while lo > 0 && merged[lo - 1].is_some() {
            lo -= 1;
        }
        let mut hi = k_half;
        while hi + 1 < nb && merged[hi + 1].is_some() {
            hi += 1;
        }
        if merged[k_half].is_none() {
            return Err(FitError::LineNotFound {
                why: format!(
                    "channel {c}: the bin at the line centre is below the noise floor of \
                     {} DN in every exposure",
                    s.noise_floor_dn
                ),
            });
        }
        let dropped = (0..nb).filter(|&b| b < lo || b > hi).count();
        let mut used = vec![0usize; ne];
        let mut samples = Vec::with_capacity(hi - lo + 1);
        for b in lo..=hi {
            if let Some((value, stderr, es)) = &merged[b] {
                for &e in es {
                    used[e] += 1;
                }
                samples.push(ProfileSample {
                    pos_mm: geo_x[b] / geo_n[b] as f64,
                    value: *value,
                    stderr: (*stderr > 0.0).then_some(*stderr),
                });
            }
        }
        // A zero spread (a constant synthetic frame) has no stderr: drop them all, as the
        // profile format wants all or none.
        if samples.iter().any(|p| p.stderr.is_none()) {
            samples.iter_mut().for_each(|p| p.stderr = None);
        }
        let profile = Profile::new(
            Geometry::Line,
            samples,
            &format!("line profile channel {c}"),
        )?;
        let total = profile
            .samples()
            .windows(2)
            .map(|p| 0.5 * (p[0].value + p[1].value) * (p[1].pos_mm - p[0].pos_mm))
            .sum();
        let dr = dynamic_range_decades(&profile, 3.0);
        out.push(MeasuredProfile {
            channel: c,
            profile,
            line,
            exposures: (0..ne)
                .map(|e| ExposureUse {
                    exposure_us: bracket[e].exposure_us,
                    samples_used: used[e],
                    samples_saturated: saturated_per_e[e],
                })
                .collect(),
            dropped_below_floor: dropped,
            total_reflectance: total,
            dynamic_range_decades: dr,
        });
    }
    Ok(out)
}

/// Inverse-variance weighted mean of `(value, variance)` pairs and its variance.
fn weighted(items: impl Iterator<Item = (f64, f64)>) -> (f64, f64) {
    let (mut sw, mut swv) = (0.0, 0.0);
    for (v, var) in items {
        let wgt = 1.0 / var.max(f64::MIN_POSITIVE);
        sw += wgt;
        swv += wgt * v;
    }
    if sw > 0.0 {
        (swv / sw, 1.0 / sw)
    } else {
        (0.0, f64::INFINITY)
    }
}

/// Finds the line on one frame: per row, the centroid of the flat-fielded signal within ±4 px
/// of its maximum above the window's lower edge, then a least-squares straight line through
/// the centroids with one pass of outlier rejection.
fn fit_line(
    fr: &BracketFrame,
    reference: &WhiteReference,
    (ac0, ac1, al0, al1): (usize, usize, usize, usize),
    cc: usize,
    idx: &dyn Fn(usize, usize, usize) -> usize,
) -> Result<LineFit, FitError> {
    const HALF: usize = 4;
    let (ld, bd) = (fr.line.data(), fr.black.data());
    let mut pts: Vec<(f64, f64)> = Vec::new();
    let mut v = vec![0.0f64; ac1 - ac0];
    for along in al0..al1 {
        for (j, across) in (ac0..ac1).enumerate() {
            v[j] = (0..cc)
                .map(|c| {
                    let i = idx(across, along, c);
                    (f64::from(ld[i]) - f64::from(bd[i])) / reference.contrast_at(i)
                })
                .sum();
        }
        let (jmax, _) = v
            .iter()
            .enumerate()
            .fold((0, f64::MIN), |m, (j, &x)| if x > m.1 { (j, x) } else { m });
        if jmax < HALF || jmax + HALF >= v.len() {
            continue;
        }
        let base = v[jmax - HALF].min(v[jmax + HALF]);
        let (mut sw, mut sx) = (0.0, 0.0);
        for (j, &vj) in v.iter().enumerate().take(jmax + HALF + 1).skip(jmax - HALF) {
            let wgt = (vj - base).max(0.0);
            sw += wgt;
            sx += wgt * ((ac0 + j) as f64 + 0.5);
        }
        if sw > 0.0 {
            pts.push((along as f64 + 0.5, sx / sw));
        }
    }
    let along_centre = 0.5 * (al0 + al1) as f64;
    let fit = |p: &[(f64, f64)]| -> Option<(f64, f64, f64)> {
        if p.len() < 3 {
            return None;
        }
        let n = p.len() as f64;
        let ma = p.iter().map(|q| q.0 - along_centre).sum::<f64>() / n;
        let mc = p.iter().map(|q| q.1).sum::<f64>() / n;
        let saa: f64 = p.iter().map(|q| (q.0 - along_centre - ma).powi(2)).sum();
        let sac: f64 = p
            .iter()
            .map(|q| (q.0 - along_centre - ma) * (q.1 - mc))
            .sum();
        let slope = if saa > 0.0 { sac / saa } else { 0.0 };
        let c0 = mc - slope * ma;
        let rms = (p
            .iter()
            .map(|q| (q.1 - c0 - slope * (q.0 - along_centre)).powi(2))
            .sum::<f64>()
            / n)
            .sqrt();
        Some((c0, slope, rms))
    };
    let not_found = || FitError::LineNotFound {
        why: format!(
            "fewer than 3 rows of the region show a peak at least {HALF} px inside it \
             (is the line in the region, and lit?)"
        ),
    };
    let (c0, slope, rms) = fit(&pts).ok_or_else(not_found)?;
    let tol = (3.0 * rms).max(0.25);
    let kept: Vec<(f64, f64)> = pts
        .iter()
        .copied()
        .filter(|q| (q.1 - c0 - slope * (q.0 - along_centre)).abs() <= tol)
        .collect();
    let (c0, slope, rms) = fit(&kept).ok_or_else(not_found)?;
    Ok(LineFit {
        centre_px: c0,
        along_centre_px: along_centre,
        slope,
        rms_px: rms,
        rows: kept.len(),
    })
}

#[cfg(test)]
mod tests;
