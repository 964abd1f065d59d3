//! The session's measurement stage: the line-profile exposure bracket and the white reference
//! target, captured after the separation patterns, then turned into reflectance images, a
//! line profile and the line spread function (the same line on the target) by
//! [`crate::fit::measure`].
//!
//! The plan is a list of [`MeasurementStep`]s. An [`MeasurementStep::Operator`] step is what a
//! person does on a real rig (put the white target in place, take it away); the simulated rig
//! does it itself, a hardware session stops with the step's message.

use std::path::Path;

use tracing::warn;

use super::config::SessionConfig;
use super::error::SessionError;
use super::layout::{region_file, LSF_PREFIX, PROFILE_FILE, R_DIRECT_FILE, R_INDIRECT_FILE};
use super::manifest::{
    LineSpreadChannelRecord, LineSpreadRecord, MeasurementRecord, ProfileChannelRecord,
    ProfileRecord, RecordedRole, RegionRecord, WhiteReferenceRecord,
};
use super::sink::{FrameSink, Stored};
use crate::fit::measure::{
    measure_line_profile, region_mean, BracketFrame, LineProfileSettings, MeasuredProfile,
    PixelRect, ReferenceLimits, WhiteReference,
};
use crate::image::Image;
use crate::io::{self, ExrCompression};
use crate::pattern::{Pattern, PatternKind, PatternRole, PatternSet};
use crate::rig::{CameraSettings, PatternRaster, Rig};
use crate::separate::Separation;

/// Extra rasters the measurement stage uploads after the pattern set's: the first line,
/// white, black, then the other lines ([`extra_of_line`]).
pub const EXTRA_LINE: usize = 0;
/// Index (among the extras) of the full-white raster.
pub const EXTRA_WHITE: usize = 1;
/// Index (among the extras) of the full-black raster.
pub const EXTRA_BLACK: usize = 2;

/// The extra raster of the session's `j`-th captured line: the first keeps [`EXTRA_LINE`]
/// (one-line sessions keep their raster order), the others follow the black.
pub fn extra_of_line(j: usize) -> usize {
    if j == 0 {
        EXTRA_LINE
    } else {
        EXTRA_BLACK + j
    }
}

/// The captured line an extra raster shows, if it is one.
pub fn line_of_extra(extra: usize) -> Option<usize> {
    match extra {
        EXTRA_LINE => Some(0),
        EXTRA_WHITE | EXTRA_BLACK => None,
        e => Some(e - EXTRA_BLACK),
    }
}

pub use crate::rig::OperatorAction;

/// One step of the measurement stage.
#[derive(Debug, Clone, PartialEq)]
pub enum MeasurementStep {
    /// Set the camera's exposure.
    Exposure { exposure_us: f64 },
    /// Show extra raster `extra` (see `EXTRA_*`) and capture it with this role.
    Capture { extra: usize, role: RecordedRole },
    /// A camera dark frame at the current exposure.
    Dark,
    /// A person's action, with the message a real rig shows them.
    Operator {
        action: OperatorAction,
        message: String,
    },
}

/// The measurement stage of `cfg`: for each bracket exposure a black frame and a frame of
/// each line the profile regions use, then the white target (placed by the operator) under
/// white and black at `calibration.exposure_us`, a dark frame there, then each line on it (the
/// line spread functions; their black is the target's black frame).
pub fn measurement_plan(cfg: &SessionConfig) -> Vec<MeasurementStep> {
    let mut plan = Vec::new();
    let lines = if cfg.profile.enabled {
        cfg.profile.line_indices().len()
    } else {
        0
    };
    // Per exposure: one black frame, then every line.
    let bracket = |plan: &mut Vec<MeasurementStep>,
                   exposures: &[f64],
                   black: RecordedRole,
                   line: RecordedRole| {
        for &e in exposures.iter().filter(|_| lines > 0) {
            plan.push(MeasurementStep::Exposure { exposure_us: e });
            plan.push(MeasurementStep::Capture {
                extra: EXTRA_BLACK,
                role: black.clone(),
            });
            for j in 0..lines {
                plan.push(MeasurementStep::Capture {
                    extra: extra_of_line(j),
                    role: line.clone(),
                });
            }
        }
    };
    bracket(
        &mut plan,
        &cfg.profile.exposures_us,
        RecordedRole::ProfileBlack,
        RecordedRole::ProfileLine,
    );
    if cfg.calibration.white_reference {
        let rho = cfg.calibration.reflectance;
        plan.push(MeasurementStep::Operator {
            action: OperatorAction::PlaceWhiteReference { reflectance: rho },
            message: format!(
                "place the white reference target (diffuse reflectance {rho}) in the subject \
                 plane, filling the camera's view, and keep the rig still"
            ),
        });
        plan.push(MeasurementStep::Exposure {
            exposure_us: cfg.calibration.exposure_us,
        });
        for (extra, role) in [
            (EXTRA_WHITE, RecordedRole::ReferenceWhite),
            (EXTRA_BLACK, RecordedRole::ReferenceBlack),
        ] {
            plan.push(MeasurementStep::Capture { extra, role });
        }
        plan.push(MeasurementStep::Dark);
        // Last, so that every frame before it keeps its capture index (and a simulated rig
        // its noise streams) from sessions without it.
        for j in 0..lines {
            plan.push(MeasurementStep::Capture {
                extra: extra_of_line(j),
                role: RecordedRole::ReferenceLine,
            });
        }
        // The LSF's bracket: the longer exposures, each with its own black.
        bracket(
            &mut plan,
            &cfg.calibration.line_exposures_us,
            RecordedRole::ReferenceLineBlack,
            RecordedRole::ReferenceLine,
        );
        plan.push(MeasurementStep::Operator {
            action: OperatorAction::RemoveWhiteReference,
            message: "remove the white reference target".into(),
        });
    }
    plan
}

/// A profile line pattern, resolved from the config.
#[derive(Debug, Clone)]
pub struct ProfileLine {
    /// Its index among the set's line frames (`line_index`).
    pub line_index: usize,
    /// The line pattern.
    pub pattern: Pattern,
    /// Its width in projector pixels.
    pub width_px: f64,
    /// The set's gamma (a binary line does not see it).
    pub gamma: crate::pattern::GammaTable,
}

fn invalid(cfg: &SessionConfig, key: &str, message: String) -> SessionError {
    cfg.invalid(key, message).into()
}

/// Resolves `profile.pattern_set` and picks the line frames the profile regions use, in the
/// order of [`crate::session::config::ProfileConfig::line_indices`] (empty without a profile).
pub fn resolve_lines(cfg: &SessionConfig) -> Result<Vec<ProfileLine>, SessionError> {
    if !cfg.profile.enabled {
        return Ok(Vec::new());
    }
    let set = PatternSet::resolve(&cfg.profile.pattern_set)?;
    let lines: Vec<&Pattern> = set
        .patterns
        .iter()
        .filter(|p| p.role() == PatternRole::Line)
        .collect();
    let mut out = Vec::new();
    for index in cfg.profile.line_indices() {
        let p = lines.get(index).ok_or_else(|| {
            invalid(
                cfg,
                "profile.line_index",
                format!(
                    "{index} but set '{}' has {} line frame(s)",
                    set.name,
                    lines.len()
                ),
            )
        })?;
        let PatternKind::Line { width_px, .. } = p.kind else {
            return Err(invalid(
                cfg,
                "profile.pattern_set",
                "not a line pattern".into(),
            ));
        };
        out.push(ProfileLine {
            line_index: index,
            pattern: (*p).clone(),
            width_px,
            gamma: set.gamma.clone(),
        });
    }
    Ok(out)
}

/// The extra rasters at the projector's size: the first line, white, black, then the other
/// lines (see [`extra_of_line`]).
pub fn extra_rasters(lines: &[ProfileLine], width: u32, height: u32) -> Vec<PatternRaster> {
    let n = width as usize * height as usize;
    let raster = |l: &ProfileLine| PatternRaster {
        name: l.pattern.name.clone(),
        width,
        height,
        data: l.pattern.render_u8(width, height, &l.gamma),
    };
    let first = match lines.first() {
        Some(l) => raster(l),
        None => PatternRaster {
            name: "no-line".into(),
            width,
            height,
            data: vec![0; n],
        },
    };
    let mut out = vec![
        first,
        PatternRaster {
            name: "reference-white".into(),
            width,
            height,
            data: vec![255; n],
        },
        PatternRaster {
            name: "reference-black".into(),
            width,
            height,
            data: vec![0; n],
        },
    ];
    out.extend(lines.iter().skip(1).map(raster));
    out
}

/// The frames of one exposure of a bracket (the profile's, or the LSF's on the white target),
/// each with its file.
#[derive(Debug, Default)]
pub struct BracketStep {
    pub exposure_us: f64,
    /// The black frame at this exposure; `None` for the LSF at the reference's exposure, whose
    /// black is [`MeasurementFrames::reference_black`].
    pub black: Option<(String, Image)>,
    /// Each captured line's frame, by line.
    pub lines: Vec<Option<(String, Image)>>,
}

/// Adds line `j`'s frame to the last step if that is at `exposure_us` and has no frame of line
/// `j` yet, else to a new step without a black frame.
fn add_line(steps: &mut Vec<BracketStep>, exposure_us: f64, j: usize, frame: (String, Image)) {
    let fits = steps.last().is_some_and(|last| {
        last.exposure_us == exposure_us && last.lines.get(j).is_none_or(|l| l.is_none())
    });
    if !fits {
        steps.push(BracketStep {
            exposure_us,
            ..Default::default()
        });
    }
    if let Some(last) = steps.last_mut() {
        put_line(&mut last.lines, j, frame);
    }
}

/// Line `j`'s bracket: each step that has its frame, with the step's black frame or else
/// `fallback` (steps with neither are skipped), in capture order; and per frame its line's
/// file and the black's own file (`None` where it is the fallback).
fn line_bracket<'a>(
    steps: &'a [BracketStep],
    j: usize,
    fallback: Option<&'a Image>,
) -> Vec<(BracketFrame<'a>, &'a str, Option<&'a str>)> {
    steps
        .iter()
        .filter_map(|s| {
            let (file, line) = s.lines.get(j)?.as_ref()?;
            let (black, black_file) = match &s.black {
                Some((f, b)) => (b, Some(f.as_str())),
                None => (fallback?, None),
            };
            let frame = BracketFrame {
                exposure_us: s.exposure_us,
                line,
                black,
            };
            Some((frame, file.as_str(), black_file))
        })
        .collect()
}

/// Checks, before anything is captured, that every profile line lands on the projector and
/// every region inside the camera frame (config errors, naming the key).
pub fn check_fits(
    cfg: &SessionConfig,
    extras: &[PatternRaster],
    camera_width: usize,
    camera_height: usize,
) -> Result<(), SessionError> {
    if !cfg.profile.enabled {
        return Ok(());
    }
    for (j, index) in cfg.profile.line_indices().into_iter().enumerate() {
        if extras
            .get(extra_of_line(j))
            .is_none_or(|r| r.data.iter().all(|&v| v == 0))
        {
            return Err(invalid(
                cfg,
                "profile.pattern_set",
                format!(
                    "line {index} of '{}' lights no pixel of the {}x{} projector",
                    cfg.profile.pattern_set,
                    extras.first().map_or(0, |r| r.width),
                    extras.first().map_or(0, |r| r.height)
                ),
            ));
        }
    }
    for (i, r) in cfg.profile.resolved_regions().iter().enumerate() {
        PixelRect::from_array(r.region_px)
            .check(camera_width, camera_height)
            .map_err(|e| invalid(cfg, &cfg.profile.region_key(i, "region_px"), e.to_string()))?;
    }
    Ok(())
}

/// Frames the measurement stage captured.
#[derive(Debug, Default)]
pub struct MeasurementFrames {
    /// The profile's bracket, one step per exposure.
    pub bracket: Vec<BracketStep>,
    /// The white target under full white.
    pub reference_white: Option<Image>,
    /// The white target under the projector's black frame.
    pub reference_black: Option<Image>,
    /// The camera dark frame at the reference exposure.
    pub reference_dark: Option<Image>,
    /// Exposure of the reference frames, µs.
    pub reference_exposure_us: f64,
    /// Relative paths of the reference frames (white, black, dark).
    pub reference_files: Vec<String>,
    /// The lines on the white target, per exposure: at the reference's exposure first (its
    /// black is `reference_black`), then at each of `calibration.line_exposures_us`.
    pub reference_lines: Vec<BracketStep>,
}

/// Runs the measurement plan: every frame is stored and journalled like the others (or,
/// when resuming, read back from the journal).
pub fn capture_measurement(
    cfg: &SessionConfig,
    rig: &mut Rig,
    extras_base: usize,
    extra_names: &[String],
    sink: &mut FrameSink<'_>,
    progress: &indicatif::ProgressBar,
) -> Result<MeasurementFrames, SessionError> {
    let mut out = MeasurementFrames::default();
    let mut exposure = cfg.camera.exposure_us;
    for step in measurement_plan(cfg) {
        match step {
            MeasurementStep::Exposure { exposure_us } => {
                let accepted = rig.camera.configure(&CameraSettings {
                    exposure_us,
                    gain_db: cfg.camera.gain_db,
                })?;
                exposure = accepted.exposure_us;
            }
            MeasurementStep::Operator { action, message } => {
                sink.replay.operator(rig, *sink.order, action, &message)?;
            }
            MeasurementStep::Dark => {
                if let Some(dark) = sink.dark(rig, "reference-dark", RecordedRole::ReferenceDark)? {
                    out.reference_files.push(dark.file);
                    out.reference_dark = Some(dark.image);
                }
                progress.inc(1);
            }
            MeasurementStep::Capture { extra, role } => {
                let base_name = extra_names.get(extra).cloned().unwrap_or_default();
                let name = match role {
                    RecordedRole::ProfileLine => format!("{base_name}-{}us", exposure.round()),
                    RecordedRole::ProfileBlack => format!("profile-black-{}us", exposure.round()),
                    RecordedRole::ReferenceLine if exposure != out.reference_exposure_us => {
                        format!("reference-{base_name}-{}us", exposure.round())
                    }
                    RecordedRole::ReferenceLine => format!("reference-{base_name}"),
                    RecordedRole::ReferenceLineBlack => {
                        format!("reference-black-{}us", exposure.round())
                    }
                    _ => base_name,
                };
                progress.set_message(name.clone());
                let Stored { file, image } = sink.pattern(
                    rig,
                    extras_base + extra,
                    None,
                    &name,
                    role.clone(),
                    exposure,
                    &cfg.capture,
                )?;
                let j = line_of_extra(extra).unwrap_or(0);
                match role {
                    RecordedRole::ProfileBlack => out.bracket.push(BracketStep {
                        exposure_us: exposure,
                        black: Some((file, image)),
                        lines: Vec::new(),
                    }),
                    RecordedRole::ProfileLine => {
                        add_line(&mut out.bracket, exposure, j, (file, image))
                    }
                    RecordedRole::ReferenceWhite => {
                        out.reference_exposure_us = exposure;
                        out.reference_files.push(file);
                        out.reference_white = Some(image);
                    }
                    RecordedRole::ReferenceBlack => {
                        out.reference_files.push(file);
                        out.reference_black = Some(image);
                    }
                    RecordedRole::ReferenceLineBlack => out.reference_lines.push(BracketStep {
                        exposure_us: exposure,
                        black: Some((file, image)),
                        lines: Vec::new(),
                    }),
                    RecordedRole::ReferenceLine => {
                        add_line(&mut out.reference_lines, exposure, j, (file, image))
                    }
                    _ => {}
                }
                progress.inc(1);
            }
        }
    }
    Ok(out)
}

/// Stores captured line `j`'s frame in its slot, growing the list as lines arrive.
fn put_line<T>(slots: &mut Vec<Option<T>>, j: usize, frame: T) {
    if slots.len() <= j {
        slots.resize_with(j + 1, || None);
    }
    slots[j] = Some(frame);
}

/// What the fit step takes from a session: the calibrated images and, per profile region,
/// the line profiles and the totals.
#[derive(Debug, Clone)]
pub struct Measurement {
    /// The profile regions in config order (without a profile: the whole frame, no profiles).
    pub regions: Vec<RegionMeasurement>,
    /// The channel written as `profile.csv`.
    pub primary_channel: usize,
    /// Direct reflectance per pixel and channel (R_direct).
    pub r_direct: Image,
    /// Indirect (global) reflectance per pixel and channel (R_indirect).
    pub r_indirect: Image,
}

/// One profile region's measurement.
#[derive(Debug, Clone)]
pub struct RegionMeasurement {
    /// The region's name.
    pub name: String,
    /// The region the profile was averaged over (camera px).
    pub region: PixelRect,
    /// One per camera channel, in channel order.
    pub profiles: Vec<MeasuredProfile>,
    /// Mean R_direct per channel over the region, background skipped.
    pub mean_direct: Vec<f64>,
    /// Mean R_indirect per channel over the region.
    pub mean_indirect: Vec<f64>,
    /// Mean DN per unit reflectance per channel over the region at the separation's exposure.
    pub dn_per_unit_reflectance: Vec<f64>,
}

/// Geometry the profile needs that the session knows (from the simulated rig or the config).
#[derive(Debug, Clone, Copy)]
pub struct ProfileGeometry<'a> {
    /// Projector pixel pitch on the subject, mm.
    pub pitch_mm_per_px: Option<f64>,
    /// The simulated rig's truth: its geometry gives the camera pixel size on the subject at
    /// each region ([`crate::sim::SimTruth::mm_per_camera_px_at`]).
    pub sim: Option<&'a crate::sim::SimTruth>,
    /// Projector blur σ, projector px, where known.
    pub projector_blur_sigma_px: Option<f64>,
    /// Camera blur σ, camera px, where known.
    pub camera_blur_sigma_px: Option<f64>,
    /// Saturation level of raw frames, DN.
    pub full_scale_dn: f64,
}

/// Calibrates the separation, writes `r_direct.exr` and `r_indirect.exr`, and per profile
/// region extracts the profile (`profile-<C>.csv`, the first region's primary channel also as
/// `profile.csv`) and the line spread function of its line on the white target
/// (`lsf-<C>.csv`); with several regions the files carry the region's name
/// ([`region_file`]). A failed LSF is recorded in its region, not an error: the face's
/// measurement stands without it.
#[allow(clippy::too_many_arguments)]
pub fn process_measurement(
    cfg: &SessionConfig,
    dir: &Path,
    frames: MeasurementFrames,
    lines: &[ProfileLine],
    sep: &Separation,
    separation_exposure_us: f64,
    geo: &ProfileGeometry,
    compression: ExrCompression,
) -> Result<(MeasurementRecord, Measurement), SessionError> {
    let no_ref = || {
        SessionError::Fit(crate::fit::FitError::NoWhiteReference {
            what: "the albedo calibration",
        })
    };
    let white = frames.reference_white.as_ref().ok_or_else(no_ref)?;
    let dark = frames.reference_dark.as_ref().ok_or_else(|| {
        invalid(
            cfg,
            "calibration.white_reference",
            "the camera cannot take a dark frame by itself, which the calibration needs".into(),
        )
    })?;
    let reference = WhiteReference::new(
        white,
        frames.reference_black.as_ref(),
        dark,
        cfg.calibration.reflectance,
        frames.reference_exposure_us,
        &ReferenceLimits {
            min_response_dn: 1.0,
            full_scale_dn: Some(geo.full_scale_dn),
        },
    )?;
    let r_direct = reference.reflectance_image(&sep.direct, None, separation_exposure_us)?;
    let r_indirect = reference.reflectance_image(&sep.global, None, separation_exposure_us)?;
    let dn_scale = reference.dn_per_unit_reflectance(separation_exposure_us)?;
    io::write_exr(&dir.join(R_DIRECT_FILE), &r_direct, compression)?;
    io::write_exr(&dir.join(R_INDIRECT_FILE), &r_indirect, compression)?;
    let (w, h, _) = white.shape();
    let bg = Some(&sep.qa.background);
    let channels = white.channel_names();
    let primary = cfg.profile.primary_channel;
    let mut record = MeasurementRecord {
        white_reference: WhiteReferenceRecord {
            reflectance: reference.reflectance(),
            exposure_us: reference.exposure_us(),
            mean_response_dn: reference.mean_response_dn(),
            frames: frames.reference_files.clone(),
        },
        reflectance_files: vec![R_DIRECT_FILE.into(), R_INDIRECT_FILE.into()],
        regions: Vec::new(),
    };
    let mut regions = Vec::new();
    if lines.is_empty() {
        // Without a profile the totals are the whole frame's.
        let region = PixelRect::from_array([0, 0, w, h]);
        let (mean_direct, mean_indirect) = (
            region_mean(&r_direct, &region, bg)?,
            region_mean(&r_indirect, &region, bg)?,
        );
        let dn_per_unit_reflectance = region_mean(&dn_scale, &region, bg)?;
        record.regions.push(RegionRecord {
            name: "frame".into(),
            region_px: [0, 0, w, h],
            mean_direct: mean_direct.clone(),
            mean_indirect: mean_indirect.clone(),
            dn_per_unit_reflectance: dn_per_unit_reflectance.clone(),
            profile: None,
            line_spread: None,
            line_spread_missing: Some(
                "the profile is off (profile.enabled = false): no line to measure on the white \
                 target"
                    .into(),
            ),
        });
        regions.push(RegionMeasurement {
            name: "frame".into(),
            region,
            profiles: Vec::new(),
            mean_direct,
            mean_indirect,
            dn_per_unit_reflectance,
        });
    } else {
        let pr = &cfg.profile;
        let pitch = geo.pitch_mm_per_px.ok_or_else(|| {
            invalid(
                cfg,
                "session.pitch_mm_per_px",
                "the line's width in mm needs the projector pitch on the subject".into(),
            )
        })?;
        if primary >= channels.len() {
            return Err(invalid(
                cfg,
                "profile.primary_channel",
                format!(
                    "{primary}, but the camera has {} channel(s)",
                    channels.len()
                ),
            ));
        }
        let specs = pr.resolved_regions();
        let several = specs.len() > 1;
        for (i, spec) in specs.iter().enumerate() {
            let index = spec.line_index.unwrap_or(pr.line_index);
            let j = lines
                .iter()
                .position(|l| l.line_index == index)
                .ok_or_else(|| {
                    invalid(
                        cfg,
                        "profile.line_index",
                        format!("line {index} of region '{}' was not captured", spec.name),
                    )
                })?;
            let line = &lines[j];
            let region = PixelRect::from_array(spec.region_px);
            let (mm_per_camera_px, source) = region_scale(pr, spec, geo).ok_or_else(|| {
                invalid(
                    cfg,
                    &pr.region_key(i, "mm_per_camera_px"),
                    "a real rig must state its camera pixel size on the subject \
                         (profile.mm_per_camera_px, or per region)"
                        .into(),
                )
            })?;
            let (mean_direct, mean_indirect) = (
                region_mean(&r_direct, &region, bg)?,
                region_mean(&r_indirect, &region, bg)?,
            );
            let dn_per_unit_reflectance = region_mean(&dn_scale, &region, bg)?;
            let bracket: Vec<BracketFrame> = line_bracket(&frames.bracket, j, None)
                .into_iter()
                .map(|(b, ..)| b)
                .collect();
            let bin_mm = pr.bin_mm.unwrap_or(mm_per_camera_px);
            let settings = LineProfileSettings {
                region,
                axis: pr.axis,
                mm_per_camera_px,
                line_width_mm: line.width_px * pitch,
                half_width_mm: pr.half_width_mm,
                bin_mm,
                noise_floor_dn: pr.noise_floor_dn,
                full_scale_dn: geo.full_scale_dn,
            };
            let profiles = measure_line_profile(&bracket, Some(&reference), &settings)
                .map_err(|e| in_region(several, &spec.name, e))?;
            let mut ch_records = Vec::new();
            let mut primary_file = None;
            for m in &profiles {
                let name = channels.get(m.channel).cloned().unwrap_or_default();
                let file = region_file("profile", &spec.name, several, &name, "csv");
                let header = format!(
                    "# skinrig session line profile, region {}, channel {name}: L in 1/mm for unit \
                     incident power per mm of line; line {:.4} mm wide, {:.5} mm per camera px, \
                     bracket {:?} µs\n",
                    spec.name, settings.line_width_mm, mm_per_camera_px, pr.exposures_us
                );
                let text = format!("{header}{}", m.profile.to_csv());
                io::write_text(&dir.join(&file), &text)?;
                if m.channel == primary {
                    if i == 0 {
                        io::write_text(&dir.join(PROFILE_FILE), &text)?;
                        primary_file = Some(PROFILE_FILE.to_string());
                    } else {
                        primary_file = Some(file.clone());
                    }
                }
                ch_records.push(ProfileChannelRecord {
                    channel: name,
                    file,
                    samples: m.profile.samples().len(),
                    total_reflectance: m.total_reflectance,
                    dynamic_range_decades: m.dynamic_range_decades,
                    dropped_below_floor: m.dropped_below_floor,
                    exposures: m.exposures.clone(),
                });
            }
            let line_fit = profiles.first().map(|m| m.line).ok_or_else(|| {
                SessionError::Fit(crate::fit::FitError::LineNotFound {
                    why: format!("no channel in region '{}'", spec.name),
                })
            })?;
            let profile = ProfileRecord {
                geometry: "line".into(),
                file: primary_file.unwrap_or_else(|| PROFILE_FILE.into()),
                pattern: line.pattern.name.clone(),
                line_index: line.line_index,
                line_width_px: line.width_px,
                line_width_mm: settings.line_width_mm,
                mm_per_camera_px,
                mm_per_camera_px_source: source.into(),
                bin_mm,
                half_width_mm: pr.half_width_mm,
                region_px: spec.region_px,
                exposures_us: bracket.iter().map(|b| b.exposure_us).collect(),
                noise_floor_dn: pr.noise_floor_dn,
                projector_blur_sigma_px: geo.projector_blur_sigma_px,
                camera_blur_sigma_px: geo.camera_blur_sigma_px,
                line_fit,
                channels: ch_records,
            };
            let lsf = reference_bracket(&frames, j).and_then(|(bracket, files)| {
                measure_line_profile(&bracket, Some(&reference), &settings)
                    .map_err(|e| format!("the line on the white target: {e}"))
                    .and_then(|m| {
                        let names = LsfNames {
                            region: &spec.name,
                            several,
                            channels: &channels,
                        };
                        let exposures: Vec<f64> = bracket.iter().map(|b| b.exposure_us).collect();
                        write_line_spread(
                            dir, &m, &names, &files, &exposures, &settings, &reference,
                        )
                        .map_err(|e| e.to_string())
                    })
            });
            if let Err(why) = &lsf {
                warn!(region = %spec.name, "no line spread function: {why}");
            }
            let (line_spread, line_spread_missing) = match lsf {
                Ok(l) => (Some(l), None),
                Err(why) => (None, Some(why)),
            };
            record.regions.push(RegionRecord {
                name: spec.name.clone(),
                region_px: spec.region_px,
                mean_direct: mean_direct.clone(),
                mean_indirect: mean_indirect.clone(),
                dn_per_unit_reflectance: dn_per_unit_reflectance.clone(),
                profile: Some(profile),
                line_spread,
                line_spread_missing,
            });
            regions.push(RegionMeasurement {
                name: spec.name.clone(),
                region,
                profiles,
                mean_direct,
                mean_indirect,
                dn_per_unit_reflectance,
            });
        }
    }
    let measurement = Measurement {
        regions,
        primary_channel: primary,
        r_direct,
        r_indirect,
    };
    Ok((record, measurement))
}

/// The camera pixel size on the subject across a region's line, mm, and where it came from:
/// the region's own, the profile's, else the simulated geometry at the region's centre.
fn region_scale(
    pr: &crate::session::config::ProfileConfig,
    spec: &crate::session::config::ProfileRegion,
    geo: &ProfileGeometry,
) -> Option<(f64, &'static str)> {
    if let Some(v) = spec.mm_per_camera_px {
        return Some((v, "config (region)"));
    }
    if let Some(v) = pr.mm_per_camera_px {
        return Some((v, "config"));
    }
    let [x0, y0, x1, y1] = spec.region_px;
    let across = match pr.axis {
        crate::fit::measure::LineAxis::Vertical => (1.0, 0.0),
        crate::fit::measure::LineAxis::Horizontal => (0.0, 1.0),
    };
    let (cx, cy) = (0.5 * (x0 + x1) as f64, 0.5 * (y0 + y1) as f64);
    geo.sim?
        .mm_per_camera_px_at(cx, cy, across)
        .map(|v| (v, "simulated geometry at the region's centre"))
}

/// Line `j`'s frames on the white target, in capture order (the reference's exposure first,
/// with the reference's black frame), and their files: the line at each exposure, then the
/// longer exposures' own blacks.
fn reference_bracket(
    frames: &MeasurementFrames,
    j: usize,
) -> Result<(Vec<BracketFrame<'_>>, Vec<String>), String> {
    let black0 = frames
        .reference_black
        .as_ref()
        .ok_or("no black frame of the white target was captured")?;
    let steps = line_bracket(&frames.reference_lines, j, Some(black0));
    if !steps.iter().any(|(_, _, own_black)| own_black.is_none()) {
        return Err("no frame of the line on the white target was captured".into());
    }
    let files = steps
        .iter()
        .map(|(_, line, _)| line.to_string())
        .chain(steps.iter().filter_map(|(_, _, b)| b.map(str::to_string)))
        .collect();
    Ok((steps.into_iter().map(|(b, ..)| b).collect(), files))
}

/// A profile error, with the region named where the session has several.
fn in_region(several: bool, name: &str, e: crate::fit::FitError) -> SessionError {
    if several {
        SessionError::Region {
            region: name.to_string(),
            source: Box::new(SessionError::Fit(e)),
        }
    } else {
        SessionError::Fit(e)
    }
}

/// How a region's LSF files are named.
struct LsfNames<'a> {
    region: &'a str,
    several: bool,
    channels: &'a [String],
}

/// Writes `lsf-<C>.csv` per channel (the profile CSV format, unnormalised) and returns the
/// record with each channel's area, centroid and RMS width.
fn write_line_spread(
    dir: &Path,
    measured: &[MeasuredProfile],
    names: &LsfNames,
    files: &[String],
    exposures_us: &[f64],
    settings: &LineProfileSettings,
    reference: &WhiteReference,
) -> Result<LineSpreadRecord, SessionError> {
    let mut recs = Vec::with_capacity(measured.len());
    for m in measured {
        let name = names.channels.get(m.channel).cloned().unwrap_or_default();
        let file = region_file(LSF_PREFIX, names.region, names.several, &name, "csv");
        let header = format!(
            "# skinrig session line spread function, channel {name}: the profile's line on the \
             white reference target (reflectance {}), L in 1/mm for unit incident power per mm of \
             line, not normalised (area = the target's reflectance); line {:.4} mm wide, {:.5} mm \
             per camera px, bracket {:?} µs\n",
            reference.reflectance(),
            settings.line_width_mm,
            settings.mm_per_camera_px,
            exposures_us
        );
        io::write_text(&dir.join(&file), &format!("{header}{}", m.profile.to_csv()))?;
        let s = m.profile.samples();
        // Trapezoid moments, like `total_reflectance`.
        let moment = |f: &dyn Fn(f64) -> f64| -> f64 {
            s.windows(2)
                .map(|p| {
                    0.5 * (p[0].value * f(p[0].pos_mm) + p[1].value * f(p[1].pos_mm))
                        * (p[1].pos_mm - p[0].pos_mm)
                })
                .sum()
        };
        let area = m.total_reflectance;
        let centroid = if area > 0.0 {
            moment(&|x| x) / area
        } else {
            0.0
        };
        let var = if area > 0.0 {
            moment(&|x| (x - centroid) * (x - centroid)) / area
        } else {
            0.0
        };
        recs.push(LineSpreadChannelRecord {
            channel: name,
            file,
            samples: s.len(),
            area,
            centroid_mm: centroid,
            rms_width_mm: var.max(0.0).sqrt(),
        });
    }
    let line_fit = measured.first().map(|m| m.line).ok_or_else(|| {
        SessionError::Fit(crate::fit::FitError::LineNotFound {
            why: "no channel in the white target's line frame".into(),
        })
    })?;
    Ok(LineSpreadRecord {
        frame: files.first().cloned().unwrap_or_default(),
        exposure_us: reference.exposure_us(),
        exposures_us: exposures_us.to_vec(),
        frames: files.to_vec(),
        reflectance: reference.reflectance(),
        line_fit,
        channels: recs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_captures_each_regions_line_over_the_bracket_and_on_the_target() {
        let text = format!(
            "{}\n[[profile.regions]]\nname = \"a\"\nregion_px = [0, 0, 9, 9]\nline_index = 1\n\
             [[profile.regions]]\nname = \"b\"\nregion_px = [0, 0, 9, 9]\nline_index = 2\n\
             [[profile.regions]]\nname = \"c\"\nregion_px = [0, 0, 9, 9]\nline_index = 1\n",
            crate::session::config::one_region_toml()
        );
        let cfg = SessionConfig::from_toml_str(&text, "t").unwrap();
        let plan = measurement_plan(&cfg);
        let captures = |role: RecordedRole| -> Vec<usize> {
            plan.iter()
                .filter_map(|s| match s {
                    MeasurementStep::Capture { extra, role: r } if *r == role => Some(*extra),
                    _ => None,
                })
                .collect()
        };
        // Two distinct lines (regions a and c share one): per exposure both, then both on the
        // white target; the first keeps the one-line session's raster.
        let n = cfg.profile.exposures_us.len();
        let lines = captures(RecordedRole::ProfileLine);
        assert_eq!(lines.len(), 2 * n);
        assert_eq!(&lines[..2], &[EXTRA_LINE, extra_of_line(1)]);
        // Both again at each longer exposure of the LSF's bracket, after one black.
        let more = cfg.calibration.line_exposures_us.len();
        assert_eq!(more, 1);
        assert_eq!(
            captures(RecordedRole::ReferenceLine),
            [EXTRA_LINE, extra_of_line(1), EXTRA_LINE, extra_of_line(1)]
        );
        assert_eq!(captures(RecordedRole::ReferenceLineBlack), [EXTRA_BLACK]);
        assert_eq!(captures(RecordedRole::ProfileBlack).len(), n);
        for j in 0..4 {
            assert_eq!(line_of_extra(extra_of_line(j)), Some(j));
        }
        assert_eq!(line_of_extra(EXTRA_WHITE), None);
        assert_eq!(line_of_extra(EXTRA_BLACK), None);
        // The rasters follow: profile-line's lines 1 and 2 (x = 256 and 384).
        let lines = resolve_lines(&SessionConfig {
            profile: crate::session::config::ProfileConfig {
                pattern_set: "profile-line".into(),
                ..cfg.profile.clone()
            },
            ..cfg.clone()
        })
        .unwrap();
        assert_eq!(
            lines.iter().map(|l| l.line_index).collect::<Vec<_>>(),
            [1, 2]
        );
        let extras = extra_rasters(&lines, 640, 480);
        assert_eq!(extras.len(), 4);
        let lit_column = |r: &PatternRaster| r.data[..640].iter().position(|&v| v > 0);
        assert_eq!(lit_column(&extras[extra_of_line(0)]), Some(255));
        assert_eq!(lit_column(&extras[extra_of_line(1)]), Some(383));
        // One region: the plan of sessions before regions.
        let one = SessionConfig::embedded_default().unwrap();
        let plan = measurement_plan(&one);
        assert_eq!(
            plan.iter()
                .filter(|s| matches!(s, MeasurementStep::Capture { .. }))
                .count(),
            2 * one.profile.exposures_us.len() + 3 + 2 * one.calibration.line_exposures_us.len()
        );
    }
}
