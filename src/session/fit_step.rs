//! The session's fit step: per profile region and channel, the seed procedure and the joint
//! refinement on the measured line profile, with the region's calibrated totals; `fit.json`,
//! one `fit-<channel>.svg` per channel (`fit-<region>-<channel>.svg` with several regions) and
//! the per-pixel maps, each pixel with its nearest region's length scales.
//!
//! A channel whose fit fails (a profile too short, totals no two-layer model produces) is
//! recorded with its error in `fit.json`; it does not fail the session, whose frames and
//! separation are already on disk.

use std::path::Path;

use rayon::prelude::*;
use serde::Serialize;
use tracing::{info, warn};

use super::config::{FitConfig, SessionConfig, SPLIT_CHOICES};
use super::error::SessionError;
use super::layout::{is_fit_output, region_file, FIT_FILE};
use crate::fit::maps::{
    compute_maps, Interface, MapInput, MapSet, MapTables, RegionIds, RegionParams,
    DEFAULT_TABLE_TOLERANCE,
};
use crate::fit::refine::{refine_with, RefineInputs};
use crate::fit::report::{svg_with, FitReport};
use crate::fit::seed::{seed, SeedSettings, Totals};
use crate::fit::transport::{refine_transport, TransportInputs, TransportStage};
use crate::fit::{FitError, Profile};
use crate::image::Image;
use crate::model::separation::noise::SplitNoise;
use crate::model::transport::skin_table;
use crate::model::{PatternKind, SampledGeometry, SeparationResponse};
use crate::sim::skin::TwoLayerTruth;

/// Channel names, in channel order, for file names and reports.
pub const CHANNEL_NAMES: [&str; 3] = ["R", "G", "B"];

/// The split a max/min separation with `patterns` makes, as the refinement models it: the
/// first high-frequency pattern's kind and period on the subject. `None` where no pattern has a
/// modelled split (stripes with a fill other than ½, no period in mm).
pub fn separation_response(
    patterns: &[super::manifest::PatternEntry],
) -> Option<SeparationResponse> {
    use super::manifest::RecordedRole;
    let p = patterns.iter().find(|p| {
        matches!(
            p.role,
            RecordedRole::HighFrequency { .. }
                | RecordedRole::Checker { .. }
                | RecordedRole::Stripes { .. }
                | RecordedRole::Sinusoid { .. }
        )
    })?;
    let half = (p.lit_fraction - 0.5).abs() < 1e-6;
    let (kind, period) = match (&p.role, p.period_x_mm, p.period_y_mm) {
        (RecordedRole::Checker { .. }, Some(x), _) => (PatternKind::Checker, x),
        (RecordedRole::Sinusoid { .. }, x, y) => (PatternKind::Sinusoid, x.or(y)?),
        (RecordedRole::HighFrequency { .. }, Some(x), Some(y)) if half && (x - y).abs() < 1e-9 => {
            (PatternKind::Checker, x)
        }
        (RecordedRole::HighFrequency { .. } | RecordedRole::Stripes { .. }, x, None)
        | (RecordedRole::HighFrequency { .. } | RecordedRole::Stripes { .. }, None, x)
            if half =>
        {
            (PatternKind::Stripes, x?)
        }
        _ => return None,
    };
    SeparationResponse::new(kind, period).ok()
}

/// The separation's split as `cfg.split` asks the refinement to model it, resolved once per
/// session: the sampled split's weights depend on the pattern and its shifts only, so every
/// region and channel shares them and only adds its own blur ([`SplitPlan::inputs`]).
#[derive(Debug, Clone)]
pub struct SplitPlan {
    /// The ideal split (`pattern-ideal`), or the pattern's kind and period (`pattern`).
    ideal: Option<SeparationResponse>,
    /// The sampled split's geometry (`pattern` only).
    sampled: Option<SampledGeometry>,
    /// Whether the manifest recorded the set's shifts (else the split averages dense ones,
    /// and the noise correction, which depends on how many frames were taken, is off).
    shifts_recorded: bool,
}

impl SplitPlan {
    /// Reads `cfg.split` against the session's `patterns`; says once in the log where the
    /// pattern has no modelled split.
    pub fn new(
        cfg: &FitConfig,
        patterns: &[super::manifest::PatternEntry],
    ) -> Result<Self, FitError> {
        let (ideal, sampled) = match cfg.split.as_str() {
            "pattern" | "pattern-ideal" => {
                let r = separation_response(patterns);
                if r.is_none() {
                    warn!("the separation pattern has no modelled split: the refinement takes R1 = R_direct");
                }
                (r, cfg.split == "pattern")
            }
            "total" => (None, false),
            other => {
                return Err(FitError::BadSetting {
                    name: "fit.split",
                    text: other.to_string(),
                    why: SPLIT_CHOICES.into(),
                })
            }
        };
        let shifts_recorded = ideal
            .as_ref()
            .is_some_and(|r| recorded_offsets(patterns, r.kind()).is_some());
        let sampled = match (&ideal, sampled) {
            (Some(r), true) => Some(SampledGeometry::new(
                r.kind(),
                r.period_mm(),
                &pattern_offsets(patterns, r.kind()),
            )?),
            _ => None,
        };
        Ok(Self {
            ideal,
            sampled,
            shifts_recorded,
        })
    }

    /// The refinement's inputs per channel (indexed by channel) of one profile region: this
    /// split, and the region's white-target line spread function read from `dir` per
    /// `cfg.lsf` (the sampled split blurred by it, the line's `line_width_mm` divided out). A
    /// missing or unreadable LSF file leaves that channel without one and says why in the log.
    pub fn inputs(
        &self,
        dir: &Path,
        cfg: &FitConfig,
        line_spread: Option<&super::manifest::LineSpreadRecord>,
        line_width_mm: Option<f64>,
        noise: &[Option<SplitNoise>],
    ) -> Result<Vec<RefineInputs>, FitError> {
        let mut out = vec![
            RefineInputs {
                response: self.ideal.clone(),
                ..RefineInputs::default()
            };
            CHANNEL_NAMES.len()
        ];
        if let (true, Some(rec)) = (cfg.lsf, line_spread) {
            for ch in &rec.channels {
                let Some(c) = CHANNEL_NAMES.iter().position(|n| *n == ch.channel) else {
                    continue;
                };
                let path = dir.join(&ch.file);
                let lsf = crate::io::read_text_limited(&path, "LSF", crate::io::MAX_TABLE_BYTES)
                    .map_err(|e| e.to_string())
                    .and_then(|text| {
                        Profile::parse_csv(&text, &path.display().to_string())
                            .map_err(|e| e.to_string())
                    })
                    .and_then(|p| RefineInputs::lsf_from_profile(&p).map_err(|e| e.to_string()));
                match lsf {
                    Ok(l) => out[c].lsf = Some(l),
                    Err(why) => {
                        warn!(channel = %ch.channel, "line spread function not used: {why}")
                    }
                }
            }
        }
        if let Some(geometry) = &self.sampled {
            let width = line_width_mm.unwrap_or(0.0);
            if cfg.lsf && out.iter().any(|i| i.lsf.is_none()) {
                warn!("a channel has no line spread function: its split models the shifts but not the optics' blur");
            }
            if !self.shifts_recorded && noise.iter().any(Option::is_some) {
                info!("the session did not record its shifts: no noise correction (it depends on how many frames the max/min took)");
            }
            for (c, inp) in out.iter_mut().enumerate() {
                inp.response = Some(geometry.blurred_through(inp.lsf.as_ref(), width)?);
                if self.shifts_recorded {
                    inp.noise = noise.get(c).copied().flatten();
                }
            }
        }
        Ok(out)
    }
}

/// The separation's noise per channel of a region as the refinement's noise correction needs
/// it: the session's noise model (`[separation] noise`, or the simulated camera's), the
/// separation's black level and the region's DN scale; the ADC's rounding (1/12 DN²) unless
/// the simulated camera reports its mean output. Empty where any is missing, where the
/// separation was not max/min, or where `[fit] noise_correction` is off.
pub fn split_noise(
    manifest: &super::manifest::Manifest,
    region: &super::manifest::RegionRecord,
    cfg: &FitConfig,
) -> Vec<Option<SplitNoise>> {
    let max_min = crate::separate::EstimatorKind::MaxMin.name();
    let (Some(sep), Some(model), true) = (
        manifest
            .separation
            .as_ref()
            .filter(|s| s.estimator == max_min),
        manifest.config.separation.noise.as_ref(),
        cfg.noise_correction && cfg.split == "pattern",
    ) else {
        return Vec::new();
    };
    let quantised = manifest.sim.is_none() || manifest.config.sim.camera.quantise;
    region
        .dn_per_unit_reflectance
        .iter()
        .map(|&scale| {
            let n = SplitNoise {
                dn_per_unit_reflectance: scale,
                gain_dn_per_electron: model.gain_dn_per_electron,
                read_noise_dn: model.read_noise_dn,
                quantisation_var_dn2: if quantised { 1.0 / 12.0 } else { 0.0 },
                black_level: sep.black_level,
            };
            n.validate().is_ok().then_some(n)
        })
        .collect()
}

/// Shifts the sampled split averages over where the manifest does not record them: this many
/// equal steps of the period (per axis), close to continuous shifts.
pub const DENSE_SHIFTS: usize = 32;

/// The separation's shifts as fractions of the period, `[x, y]`: [`recorded_offsets`], or for
/// sinusoids and sessions that did not record them [`DENSE_SHIFTS`] equal steps.
pub fn pattern_offsets(
    patterns: &[super::manifest::PatternEntry],
    kind: PatternKind,
) -> Vec<[f64; 2]> {
    recorded_offsets(patterns, kind)
        .unwrap_or_else(|| SeparationResponse::equal_offsets(kind, DENSE_SHIFTS))
}

/// The shifts the manifest records, as fractions of the period, `[x, y]`: the offsets of the
/// checkerboards with the first one's square size, or of the stripes (`[offset, 0]`) with the
/// first one's period; `None` for sinusoids and for sessions that did not record them.
pub fn recorded_offsets(
    patterns: &[super::manifest::PatternEntry],
    kind: PatternKind,
) -> Option<Vec<[f64; 2]>> {
    use super::manifest::RecordedRole;
    if kind == PatternKind::Stripes {
        let mut period = None;
        let offsets: Vec<[f64; 2]> = patterns
            .iter()
            .filter_map(|p| match p.role {
                RecordedRole::Stripes {
                    period_px,
                    offset_px,
                    ..
                } if period_px > 0 && *period.get_or_insert(period_px) == period_px => {
                    Some([offset_px as f64 / period_px as f64, 0.0])
                }
                _ => None,
            })
            .collect();
        if !offsets.is_empty() {
            return Some(offsets);
        }
    }
    if kind != PatternKind::Checker {
        return None;
    }
    let mut square = None;
    let mut offsets = Vec::new();
    for p in patterns {
        if let RecordedRole::Checker {
            square_px,
            offset_px,
        } = p.role
        {
            if *square.get_or_insert(square_px) == square_px && square_px > 0 {
                let period = 2.0 * square_px as f64;
                offsets.push([offset_px[0] as f64 / period, offset_px[1] as f64 / period]);
            }
        }
    }
    (!offsets.is_empty()).then_some(offsets)
}

/// The separation pattern's period on the subject (the first pattern with one), recorded
/// with the fit.
pub fn pattern_period_mm(patterns: &[super::manifest::PatternEntry]) -> Option<f64> {
    patterns
        .iter()
        .find_map(|p| p.period_x_mm.or(p.period_y_mm))
}

/// One channel's fit as `fit.json` records it.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelFit {
    /// "R", "G" or "B".
    pub channel: String,
    /// The fit, when it ran to a report.
    pub fit: Option<FitReport>,
    /// Why there is no report.
    pub error: Option<String>,
    /// The plot's file, relative to the session folder.
    pub plot: Option<String>,
    /// The simulated skin's true layers (two-layer simulated rig only).
    pub truth: Option<TwoLayerTruth>,
    /// (recovered − true)/true of the layer parameters, where both exist.
    pub relative_error: Option<LayerErrors>,
    /// What the refinement's split model says the separation should have measured on the
    /// simulated skin (two-layer simulated rig with a split constraint only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_split: Option<TruthSplit>,
}

/// The true layers' direct/global split by the refinement's separation model: compare
/// `r_direct` with the measured region mean to see how well the model describes the rig's
/// separation, independently of the fit.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TruthSplit {
    /// The model's direct part for the true layers (the refinement's response: the set's
    /// shifts and the optics' blur where `sampled`).
    pub r_direct: f64,
    /// R1 + Î(0) − r_direct.
    pub r_indirect: f64,
    /// The ideal separation's direct part at the same period (continuous shifts, no blur).
    pub ideal_r_direct: f64,
    /// Whether `r_direct` is from the sampled response.
    pub sampled: bool,
}

/// [`TruthSplit`] of one channel's truth under `response`.
pub fn truth_split(t: &TwoLayerTruth, response: &SeparationResponse) -> Option<TruthSplit> {
    let m = t.kernel().ok()?;
    let k_hat = |k: f64| m.direct_hankel(k) + m.indirect_hankel(k);
    let split = response.split(k_hat);
    let ideal = SeparationResponse::new(response.kind(), response.period_mm())
        .ok()?
        .direct(k_hat)
        .0;
    Some(TruthSplit {
        r_direct: split.direct,
        r_indirect: split.global,
        ideal_r_direct: ideal,
        sampled: response.sampled_shifts().is_some(),
    })
}

/// Relative errors of the recovered layer parameters against the simulator's.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LayerErrors {
    pub top_sigma_a: f64,
    pub top_sigma_s_prime: f64,
    pub bottom_sigma_a: f64,
    pub bottom_sigma_s_prime: f64,
}

/// `fit.json`.
#[derive(Debug, Clone, Serialize)]
pub struct SessionFit {
    /// The settings every channel was fitted with.
    pub settings: SeedSettings,
    /// Per profile region, in config order, every channel's fit.
    pub regions: Vec<RegionFit>,
    /// The per-pixel maps (`maps.exr`), for the channels with a fitted estimate.
    pub maps: Option<MapsRecord>,
    /// Why the refinement's split model may not be what the separation did ([`split_caveat`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub split_caveat: Option<String>,
    /// Where the fit this one replaced in the session folder was kept (`previous/<n>`, listed
    /// in the manifest's `superseded`); absent when it replaced none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub previous: Option<String>,
}

/// The refinement models the split of a max/min separation over the set's shifts. Other
/// estimators assign a spread top layer's light differently: on the simulated two-layer rig the
/// `fit` estimator calls about 2 % more of it direct than max/min, and `classify` about 2 %
/// less, which the refinement then puts on the layers (docs/fit.md, "The session's fit step").
pub fn split_caveat(estimator: crate::separate::EstimatorKind, split: &str) -> Option<String> {
    use crate::separate::EstimatorKind;
    let modelled = matches!(estimator, EstimatorKind::MaxMin | EstimatorKind::Sinusoid);
    (split != "total" && !modelled).then(|| {
        format!(
            "the refinement models a max/min separation's split, but the images were separated \
             by `{}`, which calls a few percent more or less of the top layer's light direct; \
             for layer parameters set [separation] estimator = \"max-min\"",
            estimator.name()
        )
    })
}

/// One profile region's fits in `fit.json`.
#[derive(Debug, Clone, Serialize)]
pub struct RegionFit {
    /// The region's name (`profile` for the one region of `profile.region_px`).
    pub name: String,
    /// Camera pixels `[x0, y0, x1, y1]` (ends exclusive).
    pub region_px: [usize; 4],
    /// The measured totals the fits were constrained by, per channel.
    pub r_direct: Vec<f64>,
    /// R_indirect per channel.
    pub r_indirect: Vec<f64>,
    pub channels: Vec<ChannelFit>,
}

/// How `maps.exr` gives each pixel its region's length scales.
pub const MAP_ASSIGNMENT: &str = "each pixel takes the fitted length scales of the nearest \
    profile region with a fit in its channel (distance to the region's rectangle; inside it, \
    that region; ties to the first)";

/// What `maps.exr` holds.
#[derive(Debug, Clone, Serialize)]
pub struct MapsRecord {
    pub file: String,
    /// Channels with maps (those whose fit gave both layers in some region).
    pub channels: Vec<String>,
    /// Per channel, the regions whose length scales the map uses.
    pub regions: Vec<Vec<String>>,
    /// Per channel and region, how its pixels' separated reflectances were taken back to R1
    /// and Î(0) before the inversion ([`Unsplit`]).
    pub unsplit: Vec<Vec<Unsplit>>,
    /// How pixels are given a region ([`MAP_ASSIGNMENT`]).
    pub assignment: String,
    /// Per channel, pixels per status (`valid`, `masked`, `km_invalid`, …).
    pub status_counts: Vec<Vec<(String, u64)>>,
}

/// Per pixel, the index into `rects` of the nearest rectangle (see [`MAP_ASSIGNMENT`]).
fn nearest_region(width: usize, height: usize, rects: &[[usize; 4]]) -> Vec<u8> {
    let gap = |v: usize, lo: usize, hi: usize| -> usize {
        if v < lo {
            lo - v
        } else if v >= hi {
            v + 1 - hi
        } else {
            0
        }
    };
    let mut out = vec![0u8; width * height];
    if rects.len() < 2 {
        return out;
    }
    for y in 0..height {
        for x in 0..width {
            let mut best = (usize::MAX, 0);
            for (i, r) in rects.iter().enumerate() {
                let (dx, dy) = (gap(x, r[0], r[2]), gap(y, r[1], r[3]));
                let d = dx * dx + dy * dy;
                if d < best.0 {
                    best = (d, i);
                }
            }
            out[y * width + x] = u8::try_from(best.1).unwrap_or(u8::MAX);
        }
    }
    out
}

/// Most profile regions a map can use (region ids are `u8`).
pub const MAX_MAP_REGIONS: usize = 255;

/// One channel's maps input: its fitted regions' rectangles, names and length scales.
struct ChannelMapRegions {
    channel: usize,
    rects: Vec<[usize; 4]>,
    names: Vec<String>,
    params: Vec<RegionParams>,
    unsplit: Vec<Unsplit>,
}

/// How one region's maps take the separated images back to the layering's R1 and Î(0): the
/// noise bias its refinement subtracted, then the split undone with the fractions its estimate
/// gives (`docs/fit.md`, "Per-pixel maps in a session"). The identity where the layers came
/// from the seed or the refinement had no split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Unsplit {
    /// D(R̂1)/R1 at the region's estimate (1 without a split).
    pub direct_fraction_r1: f64,
    /// D(Î)/Î(0) at the region's estimate (0 without a split).
    pub direct_fraction_indirect: f64,
    /// The noise bias subtracted from R_direct (0 without a correction).
    pub noise_bias_direct: f64,
    /// The noise bias subtracted from R_indirect.
    pub noise_bias_indirect: f64,
}

impl Unsplit {
    /// No change: R1 = R_direct.
    pub const IDENTITY: Unsplit = Unsplit {
        direct_fraction_r1: 1.0,
        direct_fraction_indirect: 0.0,
        noise_bias_direct: 0.0,
        noise_bias_indirect: 0.0,
    };

    /// From a report: its refinement's fractions and noise correction when the layers are the
    /// refined ones and the split can be undone (the fractions distinct), else the identity.
    pub fn of(report: &FitReport) -> Unsplit {
        let Some(rf) = report
            .refined
            .as_ref()
            .filter(|_| report.layers_from == "refined")
        else {
            return Self::IDENTITY;
        };
        let i = &rf.inputs;
        let (bd, bg) = i
            .noise_correction
            .map_or((0.0, 0.0), |n| (n.bias.direct, n.bias.global));
        match (i.model_direct_fraction_r1, i.model_direct_fraction_indirect) {
            (Some(c1), Some(c2)) if c1 - c2 > 1e-6 => Unsplit {
                direct_fraction_r1: c1,
                direct_fraction_indirect: c2,
                noise_bias_direct: bd,
                noise_bias_indirect: bg,
            },
            // No split to undo (the `total` constraint) or none that can be: the totals the
            // refinement met are the images' own.
            _ => Self::IDENTITY,
        }
    }

    /// (R1, Î(0)) of a pixel from its (R_direct, R_indirect): with R_d − ΔD = c1·R1 + c2·I and
    /// R_d + R_i − ΔD − ΔG = R1 + I. A background pixel (both 0) stays 0.
    pub fn apply(&self, r_direct: f32, r_indirect: f32) -> (f32, f32) {
        if r_direct == 0.0 && r_indirect == 0.0 {
            return (0.0, 0.0);
        }
        let rd = f64::from(r_direct) - self.noise_bias_direct;
        let ri = f64::from(r_indirect) - self.noise_bias_indirect;
        let (c1, c2) = (self.direct_fraction_r1, self.direct_fraction_indirect);
        let r1 = (rd - c2 * (rd + ri)) / (c1 - c2);
        // I = total − R1 written so that the identity returns R_indirect bit for bit.
        (r1 as f32, (ri + (rd - r1)) as f32)
    }
}

/// Per-pixel maps of every channel with fitted length scales, each pixel with its region's
/// ([`MAP_ASSIGNMENT`]); pixels with no light in both reflectance images (background) skipped.
fn write_maps(
    dir: &Path,
    r_direct: &Image,
    r_indirect: &Image,
    per_channel: &[ChannelMapRegions],
) -> Result<MapsRecord, SessionError> {
    let (w, h, c) = r_direct.shape();
    let mut sets = Vec::new();
    let mut used = Vec::new();
    let mut unsplit = Vec::new();
    for cm in per_channel {
        let ch = cm.channel;
        if ch >= c || r_indirect.shape() != (w, h, c) || cm.params.is_empty() {
            continue;
        }
        let n = cm.params.len().min(MAX_MAP_REGIONS);
        if n < cm.params.len() {
            warn!(
                channel = ch,
                "maps use the first {MAX_MAP_REGIONS} of {} fitted regions",
                cm.params.len()
            );
        }
        let (rd, ri) = (r_direct.channel_plane(ch), r_indirect.channel_plane(ch));
        let skip: Vec<bool> = rd
            .iter()
            .zip(&ri)
            .map(|(a, b)| *a == 0.0 && *b == 0.0)
            .collect();
        let tables = MapTables::new(&cm.params[..n], DEFAULT_TABLE_TOLERANCE)?;
        let ids = (n > 1).then(|| nearest_region(w, h, &cm.rects[..n]));
        // The maps invert the layering from R1 and Î(0); the images hold the separation's
        // split of them (and its noise bias), which each region's fit undid for its totals.
        let regions: Vec<Unsplit> = (0..n)
            .map(|k| cm.unsplit.get(k).copied().unwrap_or(Unsplit::IDENTITY))
            .collect();
        let (rd, ri): (Vec<f32>, Vec<f32>) = rd
            .iter()
            .zip(&ri)
            .enumerate()
            .map(|(p, (&d, &i))| {
                let k = ids.as_ref().map_or(0, |ids| usize::from(ids[p]));
                regions[k].apply(d, i)
            })
            .unzip();
        unsplit.push(regions);
        let input = MapInput {
            width: w,
            height: h,
            r_direct: &rd,
            r_indirect: &ri,
            skip: Some(&skip),
            regions: match &ids {
                Some(ids) => RegionIds::U8(ids),
                None => RegionIds::Single,
            },
        };
        let set = compute_maps(&input, &tables)?;
        let name = CHANNEL_NAMES.get(ch).copied().unwrap_or("Y");
        sets.push((name, set));
        used.push(cm.names[..n].to_vec());
    }
    let refs: Vec<(&str, &MapSet)> = sets.iter().map(|(n, s)| (*n, s)).collect();
    crate::io::write_map_sets(dir, &refs, crate::io::ExrCompression::default())?;
    Ok(MapsRecord {
        file: crate::io::MAPS_EXR.to_string(),
        channels: sets.iter().map(|(n, _)| n.to_string()).collect(),
        regions: used,
        unsplit,
        assignment: MAP_ASSIGNMENT.into(),
        status_counts: sets
            .iter()
            .map(|(_, s)| {
                s.counts()
                    .into_iter()
                    .map(|(st, n)| (st.name().to_string(), n))
                    .collect()
            })
            .collect(),
    })
}

/// One profile region's fit inputs.
pub struct RegionInput<'a> {
    /// Its name.
    pub name: String,
    /// Camera pixels `[x0, y0, x1, y1]`.
    pub region_px: [usize; 4],
    /// `(channel, profile)` pairs.
    pub profiles: Vec<(usize, &'a Profile)>,
    /// Measured R_direct per channel over the region.
    pub r_direct: Vec<f64>,
    /// Measured R_indirect per channel.
    pub r_indirect: Vec<f64>,
    /// The refinement's inputs per channel ([`SplitPlan::inputs`]).
    pub inputs: Vec<RefineInputs>,
}

/// Fits every region's channel profiles with the region's totals and writes `fit.json`, the
/// plots (`fit-<C>.svg`, or `fit-<region>-<C>.svg` with several regions) and the maps.
// The session and `fit --session` pass their pieces from different owners (a live
// measurement, files read back), so they are arguments rather than one borrowed struct.
#[allow(clippy::too_many_arguments)]
/// Which stages after the seed a session's fit runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stages {
    /// The joint diffusion refinement.
    pub refine: bool,
    /// The transport stage on the built-in table.
    pub transport: bool,
}

impl Stages {
    /// The stages `[fit]` asks for.
    pub fn of(cfg: &FitConfig) -> Self {
        Self {
            refine: cfg.refine,
            transport: cfg.transport,
        }
    }
}

/// The transport stage of one channel on the built-in table, from the refinement's estimate
/// (else the seed's, else the table's centre), with the totals the refinement's noise
/// correction settled on; `None` (logged) where the fit's η is not the table's.
fn transport_stage(
    profile: &Profile,
    totals: Totals,
    sd: &crate::fit::seed::SeedResult,
    rf: Option<&crate::fit::refine::Refined>,
    settings: &SeedSettings,
    inputs: &RefineInputs,
) -> Result<Option<TransportStage>, FitError> {
    let table = skin_table().map_err(|e| FitError::BadSetting {
        name: "fit.transport",
        text: "true".into(),
        why: e.to_string(),
    })?;
    if let Err(e) = table.check_medium(table.settings().g, settings.eta) {
        info!("transport stage skipped: {e} (the built-in table's)");
        return Ok(None);
    }
    let start = rf
        .and_then(|r| r.estimate)
        .or(sd.estimate)
        .map(|e| (e.top.sigma_s_prime_per_mm, e.bottom.sigma_s_prime_per_mm))
        .unwrap_or_else(|| {
            let [(a, b), (c, d), ..] = table.ranges(settings.thickness_mm);
            ((a * b).sqrt(), (c * d).sqrt())
        });
    let totals = match rf.and_then(|r| r.inputs.noise_correction.as_ref()) {
        Some(n) => Totals::new(n.r_direct, n.r_indirect)?,
        None => totals,
    };
    let plain = RefineInputs {
        noise: None,
        ..inputs.clone()
    };
    refine_transport(
        profile,
        totals,
        start,
        settings,
        &plain,
        TransportInputs {
            table,
            g: table.settings().g,
            bin_mm: None,
        },
    )
    .map(Some)
}

pub fn fit_regions(
    dir: &Path,
    regions: &[RegionInput],
    settings: &SeedSettings,
    stages: Stages,
    truth: &[Option<Vec<TwoLayerTruth>>],
    reflectance: Option<(&Image, &Image)>,
    split_caveat: Option<String>,
) -> Result<SessionFit, SessionError> {
    if let Some(c) = &split_caveat {
        // The summary and fit.json carry it; a warning on every default run would alarm.
        info!("{c}");
    }
    let several = regions.len() > 1;
    // Every (region, channel) is an independent fit and a refinement takes seconds: fit them
    // all at once, then write their files in order.
    let jobs: Vec<(usize, usize, &Profile)> = regions
        .iter()
        .enumerate()
        .flat_map(|(r, reg)| reg.profiles.iter().map(move |&(c, p)| (r, c, p)))
        .collect();
    let outcomes: Vec<Result<(FitReport, String), FitError>> = jobs
        .par_iter()
        .map(|&(r, c, profile)| {
            let reg = &regions[r];
            let (rd, ri) = (
                reg.r_direct.get(c).copied().unwrap_or(f64::NAN),
                reg.r_indirect.get(c).copied().unwrap_or(f64::NAN),
            );
            let totals = Totals::new(rd, ri)?;
            let sd = seed(profile, totals, settings)?;
            let none = RefineInputs::default();
            let inputs = reg.inputs.get(c).unwrap_or(&none);
            let rf = if stages.refine {
                Some(refine_with(profile, totals, &sd, settings, inputs)?)
            } else {
                None
            };
            let tr = if stages.transport {
                transport_stage(profile, totals, &sd, rf.as_ref(), settings, inputs)?
            } else {
                None
            };
            // The plot draws the refined model as fitted: through this channel's LSF.
            Ok((
                FitReport::new(profile, settings, &sd, rf.as_ref()).with_transport(tr.as_ref()),
                svg_with(profile, settings, &sd, rf.as_ref(), inputs.lsf.as_ref()),
            ))
        })
        .collect();
    let mut out_regions: Vec<RegionFit> = regions
        .iter()
        .map(|reg| RegionFit {
            name: reg.name.clone(),
            region_px: reg.region_px,
            r_direct: reg.r_direct.clone(),
            r_indirect: reg.r_indirect.clone(),
            channels: Vec::new(),
        })
        .collect();
    let mut map_regions: Vec<ChannelMapRegions> = Vec::new();
    for (&(r, c, _), outcome) in jobs.iter().zip(outcomes) {
        let reg = &regions[r];
        let name = CHANNEL_NAMES.get(c).copied().unwrap_or("Y").to_string();
        let t = truth
            .get(r)
            .and_then(|t| t.as_ref())
            .and_then(|t| t.get(c))
            .cloned();
        let mut entry = ChannelFit {
            channel: name.clone(),
            fit: None,
            error: None,
            plot: None,
            truth: t.clone(),
            relative_error: None,
            truth_split: None,
        };
        if let (Some(t), Some(resp)) = (&t, reg.inputs.get(c).and_then(|i| i.response.as_ref())) {
            entry.truth_split = truth_split(t, resp);
        }
        match outcome {
            Ok((report, plot)) => {
                let file = region_file("fit", &reg.name, several, &name, "svg");
                crate::io::write_text(&dir.join(&file), &plot)?;
                entry.plot = Some(file);
                if let (Some(t), Some(l1), Some(l2)) = (&t, &report.layer1, &report.layer2) {
                    let rel = |got: f64, want: f64| (got - want) / want;
                    entry.relative_error = Some(LayerErrors {
                        top_sigma_a: rel(l1.sigma_a_per_mm, t.top_sigma_a_per_mm),
                        top_sigma_s_prime: rel(l1.sigma_s_prime_per_mm, t.top_sigma_s_prime_per_mm),
                        bottom_sigma_a: rel(l2.sigma_a_per_mm, t.bottom_sigma_a_per_mm),
                        bottom_sigma_s_prime: rel(
                            l2.sigma_s_prime_per_mm,
                            t.bottom_sigma_s_prime_per_mm,
                        ),
                    });
                }
                if let (Some(l1), Some(l2)) = (&report.layer1, &report.layer2) {
                    let k = match map_regions.iter().position(|m| m.channel == c) {
                        Some(k) => k,
                        None => {
                            map_regions.push(ChannelMapRegions {
                                channel: c,
                                rects: Vec::new(),
                                names: Vec::new(),
                                params: Vec::new(),
                                unsplit: Vec::new(),
                            });
                            map_regions.len() - 1
                        }
                    };
                    let m = &mut map_regions[k];
                    m.rects.push(reg.region_px);
                    m.names.push(reg.name.clone());
                    m.params.push(RegionParams {
                        sigma_t_prime1_per_mm: l1.sigma_t_prime_per_mm,
                        thickness_mm: settings.thickness_mm,
                        sigma_t_prime2_per_mm: l2.sigma_t_prime_per_mm,
                        eta: settings.eta,
                        interface: Interface::IndexMatched { eta2: settings.eta },
                        boundary: settings.boundary,
                    });
                    m.unsplit.push(Unsplit::of(&report));
                }
                info!(region = %reg.name, channel = %name, layers_from = report.layers_from, "profile fitted");
                entry.fit = Some(report);
            }
            Err(e) => {
                warn!(region = %reg.name, channel = %name, error = %e, "fit failed");
                entry.error = Some(e.to_string());
            }
        }
        out_regions[r].channels.push(entry);
    }
    map_regions.sort_by_key(|m| m.channel);
    let maps = match reflectance {
        Some((rd, ri)) if !map_regions.is_empty() => Some(write_maps(dir, rd, ri, &map_regions)?),
        _ => None,
    };
    let out = SessionFit {
        settings: settings.clone(),
        regions: out_regions,
        maps,
        split_caveat,
        previous: None,
    };
    write_fit_json(dir, &out)?;
    Ok(out)
}

/// Writes `fit` as `dir/fit.json`.
fn write_fit_json(dir: &Path, fit: &SessionFit) -> Result<(), SessionError> {
    let mut json = serde_json::to_string_pretty(fit).map_err(|e| SessionError::Manifest {
        dir: dir.to_path_buf(),
        message: format!("cannot serialise {FIT_FILE}: {e}"),
    })?;
    json.push('\n');
    crate::io::write_text(&dir.join(FIT_FILE), &json)?;
    Ok(())
}

/// Fits a captured session folder again (`skinrig fit --session DIR`): every profile region's
/// profiles and totals its manifest records, with its `[fit]` settings as `adjust` leaves
/// them; writes `fit.json`, the plots and the maps into `out`. `out` is the session folder
/// itself, whose fit this one replaces (the old one is kept in `previous/<n>/`, recorded in
/// the manifest and in the new `fit.json`), or a new or empty folder.
pub fn refit_session(
    dir: &Path,
    out: &Path,
    adjust: impl FnOnce(&mut FitConfig),
) -> Result<SessionFit, SessionError> {
    let manifest = super::manifest::read_manifest(dir)?;
    let no = |message: String| SessionError::Manifest {
        dir: dir.to_path_buf(),
        message,
    };
    let m = manifest.measurement.as_ref().ok_or_else(|| {
        no("the session has no measurement (no white reference or profile): nothing to fit".into())
    })?;
    if m.regions.iter().all(|r| r.profile.is_none()) {
        return Err(no(
            "the session measured no line profile: nothing to fit".into()
        ));
    }
    let truth: Option<Vec<TwoLayerTruth>> = manifest
        .sim
        .as_ref()
        .and_then(|s| s.truth.get("two_layer"))
        .and_then(|v| serde_json::from_value(v.clone()).ok());
    let sim_truth: Option<crate::sim::SimTruth> = manifest
        .sim
        .as_ref()
        .and_then(|s| serde_json::from_value(s.truth.clone()).ok());
    let mut cfg = manifest.config.fit.clone();
    adjust(&mut cfg);
    let period_mm = pattern_period_mm(&manifest.patterns);
    let settings = cfg.resolve(truth.as_ref().and_then(|t| t.first()), period_mm)?;
    // Read every region's profiles first: the inputs borrow them.
    let mut read: Vec<Vec<(usize, Profile)>> = Vec::new();
    for reg in &m.regions {
        let mut profiles = Vec::new();
        for rec in reg.profile.iter().flat_map(|p| &p.channels) {
            let c = CHANNEL_NAMES
                .iter()
                .position(|n| *n == rec.channel)
                .unwrap_or(0);
            let path = dir.join(&rec.file);
            let text = crate::io::read_text_limited(&path, "profile", crate::io::MAX_TABLE_BYTES)?;
            profiles.push((c, Profile::parse_csv(&text, &path.display().to_string())?));
        }
        read.push(profiles);
    }
    let in_place = crate::io::same_dir(dir, out);
    if !in_place {
        crate::io::claim_output_dir(out)?;
    }
    let plan = SplitPlan::new(&cfg, &manifest.patterns)?;
    let mut regions = Vec::new();
    for (reg, profiles) in m.regions.iter().zip(&read) {
        let Some(prof) = &reg.profile else {
            continue;
        };
        regions.push(RegionInput {
            name: reg.name.clone(),
            region_px: reg.region_px,
            profiles: profiles.iter().map(|(c, p)| (*c, p)).collect(),
            r_direct: reg.mean_direct.clone(),
            r_indirect: reg.mean_indirect.clone(),
            inputs: plan.inputs(
                dir,
                &cfg,
                reg.line_spread.as_ref(),
                Some(prof.line_width_mm),
                &split_noise(&manifest, reg, &cfg),
            )?,
        });
    }
    let images = match m.reflectance_files.as_slice() {
        [rd, ri, ..] => Some((
            crate::io::read_image(&dir.join(rd))?,
            crate::io::read_image(&dir.join(ri))?,
        )),
        _ => None,
    };
    // Every input is read and checked: only now is the old fit moved aside, so a refit that
    // cannot start leaves the folder as it was.
    let kept = if in_place {
        super::previous::set_aside(dir, "fit --session", is_fit_output)?
    } else {
        None
    };
    if let Some(k) = &kept {
        let mut manifest = manifest.clone();
        manifest.superseded.push(k.clone());
        super::manifest::write_manifest(dir, &manifest)?;
    }
    let truths = region_truths(&regions, sim_truth.as_ref(), truth.as_deref());
    let mut fit = fit_regions(
        out,
        &regions,
        &settings,
        Stages::of(&cfg),
        &truths,
        images.as_ref().map(|(a, b)| (a, b)),
        split_caveat(manifest.config.separation.estimator, &cfg.split),
    )?;
    if let Some(k) = kept {
        fit.previous = Some(k.kept_in);
        write_fit_json(out, &fit)?;
    }
    Ok(fit)
}

/// Each region's true layers: the medium under its rectangle's centre (`fallback`, plain
/// skin's, where the simulator's record cannot say).
fn region_truths(
    regions: &[RegionInput],
    sim: Option<&crate::sim::SimTruth>,
    fallback: Option<&[TwoLayerTruth]>,
) -> Vec<Option<Vec<TwoLayerTruth>>> {
    regions
        .iter()
        .map(|reg| {
            let [x0, y0, x1, y1] = reg.region_px;
            let (x, y) = ((x0 + x1) as f64 / 2.0, (y0 + y1) as f64 / 2.0);
            sim.and_then(|s| s.two_layer_at(x, y))
                .or_else(|| fallback.map(|t| t.to_vec()))
        })
        .collect()
}

/// The fit of every profile region of a measured session.
pub(crate) fn fit_measured(
    cfg: &SessionConfig,
    dir: &Path,
    manifest: &super::manifest::Manifest,
    m: &super::measure::Measurement,
    sim: Option<&crate::sim::SimRig>,
) -> Result<super::fit_step::SessionFit, SessionError> {
    let truth = sim.and_then(|s| s.ground_truth().params.two_layer.clone());
    let period_mm = super::fit_step::pattern_period_mm(&manifest.patterns);
    let settings = cfg
        .fit
        .resolve(truth.as_ref().and_then(|t| t.first()), period_mm)?;
    let records = manifest.measurement.as_ref().map(|r| r.regions.as_slice());
    let plan = super::fit_step::SplitPlan::new(&cfg.fit, &manifest.patterns)?;
    let mut regions = Vec::new();
    for (i, reg) in m.regions.iter().enumerate() {
        if reg.profiles.is_empty() {
            continue;
        }
        let rec = records.and_then(|r| r.get(i));
        regions.push(super::fit_step::RegionInput {
            name: reg.name.clone(),
            region_px: [reg.region.x0, reg.region.y0, reg.region.x1, reg.region.y1],
            profiles: reg
                .profiles
                .iter()
                .map(|p| (p.channel, &p.profile))
                .collect(),
            r_direct: reg.mean_direct.clone(),
            r_indirect: reg.mean_indirect.clone(),
            inputs: plan.inputs(
                dir,
                &cfg.fit,
                rec.and_then(|r| r.line_spread.as_ref()),
                rec.and_then(|r| r.profile.as_ref())
                    .map(|p| p.line_width_mm),
                &rec.map(|r| super::fit_step::split_noise(manifest, r, &cfg.fit))
                    .unwrap_or_default(),
            )?,
        });
    }
    let truths = region_truths(
        &regions,
        sim.map(|s| &s.ground_truth().params),
        truth.as_deref(),
    );
    super::fit_step::fit_regions(
        dir,
        &regions,
        &settings,
        Stages::of(&cfg.fit),
        &truths,
        Some((&m.r_direct, &m.r_indirect)),
        super::fit_step::split_caveat(cfg.separation.estimator, &cfg.fit.split),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Boundary, Medium, TwoLayer};
    use crate::session::manifest::{PatternEntry, RecordedRole};

    fn entry(role: RecordedRole, lit: f64, x: Option<f64>, y: Option<f64>) -> PatternEntry {
        PatternEntry {
            index: 0,
            name: "p".into(),
            role,
            lit_fraction: lit,
            period_x_px: x.map(|v| v * 10.0),
            period_y_px: y.map(|v| v * 10.0),
            period_x_mm: x,
            period_y_mm: y,
        }
    }

    /// The noise bias depends on how many frames the max/min took: a session that did not
    /// record its shifts (its split averages 32 dense ones) gets no correction. Regression
    /// (review of the correction): it was computed for 32 × 32 shifts, over-correcting.
    #[test]
    fn the_noise_correction_needs_the_recorded_shifts() {
        let noise = crate::model::separation::noise::test_camera(4000.0);
        let cfg = FitConfig {
            lsf: false,
            ..FitConfig::default()
        };
        let white = entry(RecordedRole::White, 1.0, None, None);
        let shifts: Vec<PatternEntry> = (0..5)
            .map(|i| {
                entry(
                    RecordedRole::Checker {
                        square_px: 8,
                        offset_px: [3 * i, 0],
                    },
                    0.5,
                    Some(1.6),
                    Some(1.6),
                )
            })
            .collect();
        let hf = entry(
            RecordedRole::HighFrequency { lit_fraction: 0.5 },
            0.5,
            Some(1.6),
            Some(1.6),
        );
        for (patterns, corrected) in [
            ([vec![white.clone()], shifts].concat(), true),
            (vec![white, hf], false),
        ] {
            let inputs = SplitPlan::new(&cfg, &patterns)
                .unwrap()
                .inputs(Path::new("."), &cfg, None, None, &[Some(noise); 3])
                .unwrap();
            for i in &inputs {
                assert!(i.response.is_some());
                assert_eq!(i.noise.is_some(), corrected, "{patterns:?}");
            }
        }
    }

    #[test]
    fn the_separation_pattern_gives_the_modelled_split() {
        let white = entry(RecordedRole::White, 1.0, None, None);
        let checker = RecordedRole::Checker {
            square_px: 8,
            offset_px: [0, 0],
        };
        let hf = RecordedRole::HighFrequency { lit_fraction: 0.5 };
        let cases = [
            (
                entry(checker, 0.5, Some(1.6), Some(1.6)),
                Some((PatternKind::Checker, 1.6)),
            ),
            (
                entry(hf.clone(), 0.5, Some(1.2), Some(1.2)),
                Some((PatternKind::Checker, 1.2)),
            ),
            (
                entry(hf.clone(), 0.5, None, Some(0.8)),
                Some((PatternKind::Stripes, 0.8)),
            ),
            (
                entry(hf.clone(), 0.5, Some(0.9), None),
                Some((PatternKind::Stripes, 0.9)),
            ),
            (
                entry(
                    RecordedRole::Sinusoid {
                        phase_rad: 0.0,
                        phases: 3,
                    },
                    0.5,
                    Some(2.0),
                    None,
                ),
                Some((PatternKind::Sinusoid, 2.0)),
            ),
            // A fill other than ½ has no modelled split; neither has a pattern without mm.
            (
                entry(
                    RecordedRole::HighFrequency { lit_fraction: 0.25 },
                    0.25,
                    Some(1.0),
                    None,
                ),
                None,
            ),
            (entry(hf, 0.5, None, None), None),
        ];
        for (p, want) in cases {
            // The flat frames before it are skipped.
            let got =
                separation_response(&[white.clone(), p.clone()]).map(|r| (r.kind(), r.period_mm()));
            assert_eq!(got, want, "{p:?}");
        }
        assert_eq!(separation_response(&[white]), None);
    }

    /// Regression: stripe sets were recorded as plain high-frequency frames, and the split
    /// model assumed 32 dense shifts where `stripes-vertical` makes 8.
    #[test]
    fn stripes_record_their_shifts_for_the_split_model() {
        let stripes = |offset_px: u32| {
            entry(
                RecordedRole::Stripes {
                    lit_fraction: 0.5,
                    period_px: 16,
                    offset_px,
                },
                0.5,
                Some(1.6),
                None,
            )
        };
        let set: Vec<PatternEntry> = (0..8).map(|k| stripes(2 * k)).collect();
        let r = separation_response(&set).unwrap();
        assert_eq!((r.kind(), r.period_mm()), (PatternKind::Stripes, 1.6));
        let offsets = pattern_offsets(&set, PatternKind::Stripes);
        let want: Vec<[f64; 2]> = (0..8).map(|k| [k as f64 / 8.0, 0.0]).collect();
        assert_eq!(offsets, want);
        // A session from before (plain high-frequency entries) keeps the dense shifts.
        let old = [entry(
            RecordedRole::HighFrequency { lit_fraction: 0.5 },
            0.5,
            Some(1.6),
            None,
        )];
        assert_eq!(
            pattern_offsets(&old, PatternKind::Stripes).len(),
            DENSE_SHIFTS
        );
        // The shipped set records what it projects.
        let shipped = crate::pattern::PatternSet::shipped("stripes-vertical").unwrap();
        let roles: Vec<RecordedRole> = shipped
            .patterns
            .iter()
            .map(crate::session::plan::recorded_role)
            .filter(|r| matches!(r, RecordedRole::Stripes { .. }))
            .collect();
        assert_eq!(roles.len(), 8);
        assert!(roles.iter().enumerate().all(|(k, r)| matches!(
            r,
            RecordedRole::Stripes { period_px: 16, offset_px, .. } if *offset_px == 2 * k as u32
        )));
    }

    #[test]
    fn an_unknown_split_is_a_setting_error() {
        let cfg = FitConfig {
            split: "both".into(),
            ..FitConfig::default()
        };
        let e = SplitPlan::new(&cfg, &[]).unwrap_err();
        assert!(e.to_string().contains("fit.split"), "{e}");
        let none = FitConfig {
            split: "total".into(),
            ..FitConfig::default()
        };
        let inputs = SplitPlan::new(&none, &[])
            .unwrap()
            .inputs(Path::new("."), &none, None, None, &[])
            .unwrap();
        assert!(inputs
            .iter()
            .all(|i| i.response.is_none() && i.lsf.is_none()));
    }

    #[test]
    fn each_pixel_takes_the_nearest_region() {
        // Two rectangles in a 10 × 3 image: [1, 0, 3, 3) and [6, 1, 8, 2).
        let ids = nearest_region(10, 3, &[[1, 0, 3, 3], [6, 1, 8, 2]]);
        let row = |y: usize| ids[y * 10..(y + 1) * 10].to_vec();
        assert_eq!(row(1), [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]);
        // x = 4 is 2 px from the first, 2 px (and 1 row) from the second: the first.
        assert_eq!(row(0), [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]);
        // Inside a rectangle is that region, even where they overlap: the first listed.
        assert_eq!(
            nearest_region(4, 1, &[[0, 0, 3, 1], [1, 0, 4, 1]]),
            [0, 0, 0, 1]
        );
        assert_eq!(nearest_region(3, 2, &[[0, 0, 1, 1]]), [0; 6]);
    }

    #[test]
    fn maps_of_forward_totals_are_valid_and_the_background_is_skipped() {
        let (top, bottom) = (
            Medium::new(0.3, 4.0, 1.4).unwrap(),
            Medium::new(0.03, 1.2, 1.4).unwrap(),
        );
        let m = TwoLayer::index_matched(top, 0.5, bottom, Boundary::PartialCurrent).unwrap();
        let (rd, ri) = (
            m.direct_reflectance() as f32,
            m.indirect_reflectance() as f32,
        );
        let (w, h) = (6, 4);
        // RGB images whose first row is background (zero in both).
        let img = |v: f32| {
            let data = (0..w * h * 3)
                .map(|i| if i < w * 3 { 0.0 } else { v })
                .collect();
            Image::from_vec(w, h, 3, data).unwrap()
        };
        let params = RegionParams {
            sigma_t_prime1_per_mm: 4.3,
            thickness_mm: 0.5,
            sigma_t_prime2_per_mm: 1.23,
            eta: 1.4,
            interface: Interface::IndexMatched { eta2: 1.4 },
            boundary: Boundary::PartialCurrent,
        };
        let dir = tempfile::tempdir().unwrap();
        let one = ChannelMapRegions {
            channel: 1,
            rects: vec![[0, 0, w, h]],
            names: vec!["profile".into()],
            params: vec![params],
            unsplit: vec![Unsplit::IDENTITY],
        };
        let rec = write_maps(dir.path(), &img(rd), &img(ri), &[one]).unwrap();
        assert_eq!(rec.channels, ["G"]);
        let counts: std::collections::HashMap<_, _> =
            rec.status_counts[0].iter().cloned().collect();
        assert_eq!(counts["valid"], (w * (h - 1)) as u64);
        assert_eq!(counts["masked"], w as u64);
        assert!(dir.path().join(crate::io::MAPS_EXR).exists());
    }

    /// A pixel holding a model's split (plus a noise bias) is taken back to the model's R1 and
    /// Î(0) by the fractions of that split; the identity leaves it as it is; background stays 0.
    #[test]
    fn unsplit_gives_the_layerings_totals_back() {
        let (top, bottom) = (
            Medium::new(0.3, 4.0, 1.4).unwrap(),
            Medium::new(0.03, 1.2, 1.4).unwrap(),
        );
        let m = TwoLayer::index_matched(top, 0.5, bottom, Boundary::Classical).unwrap();
        let offsets = SeparationResponse::equal_offsets(PatternKind::Checker, 5);
        let resp = SampledGeometry::new(PatternKind::Checker, 1.6, &offsets)
            .unwrap()
            .blurred(|k| (-0.5 * (0.1 * k).powi(2)).exp())
            .unwrap();
        let (r1, ind) = (m.direct_reflectance(), m.indirect_reflectance());
        let d1 = resp.direct_fast(|k| m.direct_hankel(k));
        let d2 = resp.direct_fast(|k| m.indirect_hankel(k));
        let u = Unsplit {
            direct_fraction_r1: d1 / r1,
            direct_fraction_indirect: d2 / ind,
            noise_bias_direct: 1e-3,
            noise_bias_indirect: -6e-4,
        };
        let (rd, ri) = (d1 + d2 + 1e-3, r1 + ind - d1 - d2 - 6e-4);
        let (a, b) = u.apply(rd as f32, ri as f32);
        assert!((f64::from(a) / r1 - 1.0).abs() < 1e-6, "{a} vs {r1}");
        assert!((f64::from(b) / ind - 1.0).abs() < 1e-5, "{b} vs {ind}");
        assert!(rd < 0.6 * r1, "the split calls about half of R1 direct");
        assert_eq!(Unsplit::IDENTITY.apply(0.2, 0.1), (0.2, 0.1));
        assert_eq!(u.apply(0.0, 0.0), (0.0, 0.0));
    }
}
