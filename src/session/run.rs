//! Running a session: plan, capture, store, separate, export, measure, fit; resuming one
//! through the same steps ([`super::resume`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::ProgressBar;
use tracing::{info, warn};

use super::config::{CaptureOrder, ConfigError, SessionConfig};
use super::export::write_separation;
use super::manifest::{
    FrameEntry, Journal, Manifest, PatternEntry, RecordedRole, SeparationRecord, SimRecord,
    SoftwareInfo, TruthError, MANIFEST_FILE, MANIFEST_FORMAT,
};
use crate::image::{Image, Mask};
use crate::io::{self, IoLayerError};
use crate::pattern::{Pattern, PatternKind, PatternRole, PatternSet};
use crate::rig::{self, DeviceError};
use crate::separate::{CheckerShift, FrameRole, NoiseModel, Separation, Separator};

pub use super::error::SessionError;

/// What a finished session reports.
#[derive(Debug, Clone)]
pub struct SessionReport {
    pub dir: PathBuf,
    pub frames: usize,
    pub retries: u32,
    pub stale_frames: u32,
    pub dropped_frames: u32,
    /// Re-delivered buffers drained.
    pub duplicate_frames: u32,
    /// Frames the camera counted and never delivered.
    pub lost_frames: u32,
    pub wall_s: f64,
    pub estimator: String,
    pub black_level: f64,
    pub truth_error: Option<TruthError>,
    pub manifest: Manifest,
    /// The albedo calibration and line profile, for the fit step (absent when the config
    /// turns them off).
    pub measurement: Option<super::measure::Measurement>,
    /// The fit of every channel's profile (absent when there is no profile or `[fit]` is off).
    pub fit: Option<super::fit_step::SessionFit>,
}

/// The phases of a session, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SessionPhase {
    /// Devices open and configured, the manifest written: frames are captured.
    Capturing,
    Separating,
    /// Writing the separated images and previews.
    Exporting,
    /// Albedo calibration and the line profiles.
    Measuring,
    Fitting,
    /// Ground truth and the final manifest.
    Finishing,
}

impl SessionPhase {
    pub fn name(self) -> &'static str {
        match self {
            Self::Capturing => "capturing",
            Self::Separating => "separating",
            Self::Exporting => "exporting",
            Self::Measuring => "measuring",
            Self::Fitting => "fitting",
            Self::Finishing => "finishing",
        }
    }
}

/// Who watches a session as it goes (a progress display, a control API's event stream).
/// Every method has a default that does nothing.
pub trait SessionObserver: Send {
    /// A phase begins.
    fn phase(&mut self, phase: SessionPhase) {
        let _ = phase;
    }
    /// Capture `order`'s frame file is in place; its journal line is not written yet.
    fn frame_written(&mut self, order: usize, file: &str) {
        let _ = (order, file);
    }
    /// A frame is journaled (captured now, or read back from the journal when resuming:
    /// `replayed`).
    fn frame_stored(&mut self, entry: &FrameEntry, replayed: bool) {
        let _ = (entry, replayed);
    }
    /// Asked before every capture and at every phase: `Some(reason)` stops the session there
    /// ([`SessionError::Stopped`]), leaving a folder that can be resumed.
    fn stop_requested(&mut self) -> Option<String> {
        None
    }
}

/// Stops the session here if the observer asks.
pub(crate) fn checkpoint(observer: &mut dyn SessionObserver) -> Result<(), SessionError> {
    match observer.stop_requested() {
        Some(reason) => Err(SessionError::Stopped { reason }),
        None => Ok(()),
    }
}

/// Nobody watching.
#[derive(Debug, Default)]
pub struct NoObserver;

impl SessionObserver for NoObserver {}

/// How a session is run beyond its config.
#[derive(Default)]
pub struct RunOptions {
    /// The person at a real rig (the simulated rig has its own).
    pub operator: Option<Box<dyn rig::Operator>>,
    pub observer: Option<Box<dyn SessionObserver>>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> IoLayerError + '_ {
    move |source| IoLayerError::Io {
        path: path.to_path_buf(),
        action: "write",
        source,
    }
}

/// How the manifest records a pattern's role (with the geometry the fit's split model needs).
pub fn recorded_role(p: &Pattern) -> RecordedRole {
    if let PatternKind::Checker {
        square_px,
        offset_px,
    } = p.kind
    {
        return RecordedRole::Checker {
            square_px,
            offset_px,
        };
    }
    if let PatternKind::Stripes {
        period_px,
        offset_px,
        ..
    } = p.kind
    {
        return RecordedRole::Stripes {
            lit_fraction: p.lit_fraction(),
            period_px,
            offset_px,
        };
    }
    match p.role() {
        PatternRole::HighFrequency => RecordedRole::HighFrequency {
            lit_fraction: p.lit_fraction(),
        },
        PatternRole::Sinusoid {
            phase_rad, phases, ..
        } => RecordedRole::Sinusoid { phase_rad, phases },
        PatternRole::White => RecordedRole::White,
        PatternRole::Black => RecordedRole::Black,
        PatternRole::Line => RecordedRole::Line,
    }
}

/// The separator's view of a pattern; `None` for frames it does not take (lines).
pub fn pattern_frame_role(p: &Pattern) -> Option<FrameRole> {
    frame_role(&recorded_role(p))
}

/// The separator's view of a recorded role; `None` for frames it does not take (lines, dark).
pub fn frame_role(role: &RecordedRole) -> Option<FrameRole> {
    match *role {
        RecordedRole::HighFrequency { lit_fraction }
        | RecordedRole::Stripes { lit_fraction, .. } => {
            Some(FrameRole::HighFrequency { lit_fraction })
        }
        RecordedRole::Checker {
            square_px,
            offset_px,
        } => Some(FrameRole::Checker(CheckerShift {
            square_px,
            offset_px,
        })),
        RecordedRole::Sinusoid { phase_rad, phases } => {
            Some(FrameRole::Sinusoid { phase_rad, phases })
        }
        RecordedRole::White => Some(FrameRole::White),
        RecordedRole::Black => Some(FrameRole::Black),
        RecordedRole::Line
        | RecordedRole::Dark
        | RecordedRole::ProfileLine
        | RecordedRole::ProfileBlack
        | RecordedRole::ReferenceWhite
        | RecordedRole::ReferenceBlack
        | RecordedRole::ReferenceDark
        | RecordedRole::ReferenceLine
        | RecordedRole::ReferenceLineBlack => None,
    }
}

/// The order patterns are captured in: calibration (white, black) first by default, then the
/// rest, optionally shuffled with a seed (a deterministic Fisher–Yates over SplitMix64).
pub fn capture_plan(
    set: &PatternSet,
    order: CaptureOrder,
    shuffle_seed: Option<u64>,
) -> Vec<usize> {
    let is_cal = |i: &usize| {
        matches!(
            set.patterns[*i].role(),
            PatternRole::White | PatternRole::Black
        )
    };
    let all: Vec<usize> = (0..set.patterns.len()).collect();
    let (mut first, mut rest): (Vec<usize>, Vec<usize>) = match order {
        CaptureOrder::CalibrationFirst => all.into_iter().partition(is_cal),
        CaptureOrder::AsListed => (Vec::new(), all),
    };
    if let Some(seed) = shuffle_seed {
        let mut state = seed;
        for i in (1..rest.len()).rev() {
            let j = (splitmix64(&mut state) % (i as u64 + 1)) as usize;
            rest.swap(i, j);
        }
    }
    first.append(&mut rest);
    first
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

pub(crate) fn unix_now_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Prepares `dir` as a new session folder: it may exist, but must not hold a session.
fn prepare_dir(dir: &Path) -> Result<(), SessionError> {
    if dir.join(MANIFEST_FILE).exists() || dir.join(super::manifest::JOURNAL_FILE).exists() {
        return Err(SessionError::FolderInUse(dir.to_path_buf()));
    }
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).map_err(io_err(&frames))?;
    Ok(())
}

/// Opens the rig a session config names: the simulated rig from its `[sim]` table, any other
/// from `[rig]`.
pub fn open_rig(cfg: &SessionConfig) -> Result<rig::Rig, DeviceError> {
    if cfg.rig.camera.kind == rig::CameraBackend::Sim
        && cfg.rig.projector == rig::ProjectorBackend::Sim
    {
        rig::camera::sim::open_rig(&cfg.sim, &cfg.rig.trigger)
    } else {
        rig::open(&cfg.rig)
    }
}

/// Runs a whole session into `dir` and returns its report.
pub fn run_session(
    cfg: &SessionConfig,
    dir: &Path,
    progress: &ProgressBar,
) -> Result<SessionReport, SessionError> {
    run_session_with(cfg, dir, progress, None)
}

/// [`run_session`] with the person at a real rig: `operator` does the steps (placing the white
/// target) on a rig that has no operator of its own (the simulated rig does them itself).
pub fn run_session_with(
    cfg: &SessionConfig,
    dir: &Path,
    progress: &ProgressBar,
    operator: Option<Box<dyn rig::Operator>>,
) -> Result<SessionReport, SessionError> {
    run_session_opts(
        cfg,
        dir,
        progress,
        RunOptions {
            operator,
            observer: None,
        },
    )
}

/// [`run_session`] with an operator and an observer.
pub fn run_session_opts(
    cfg: &SessionConfig,
    dir: &Path,
    progress: &ProgressBar,
    opts: RunOptions,
) -> Result<SessionReport, SessionError> {
    let started = Instant::now();
    let set = check_config(cfg)?;
    let mut rig = open_rig(cfg)?;
    let observer = attach(&mut rig, opts);
    run_prepared(cfg, &set, rig, dir, progress, started, observer, None)
}

/// Continues the interrupted session in `dir` (see [`super::resume`]) with the config it
/// recorded; `user_cfg`, if given, must be that config. The result is the whole session's,
/// as if it had not been interrupted.
pub fn resume_session(
    dir: &Path,
    user_cfg: Option<&SessionConfig>,
    progress: &ProgressBar,
    opts: RunOptions,
) -> Result<SessionReport, SessionError> {
    let started = Instant::now();
    let resumable = super::resume::prepare(dir, user_cfg)?;
    let cfg = resumable.manifest.config.clone();
    let set = check_config(&cfg)?;
    let mut rig = open_rig(&cfg)?;
    let observer = attach(&mut rig, opts);
    run_prepared(
        &cfg,
        &set,
        rig,
        dir,
        progress,
        started,
        observer,
        Some(resumable),
    )
}

fn attach(rig: &mut rig::Rig, opts: RunOptions) -> Box<dyn SessionObserver> {
    if let (Some(op), None) = (opts.operator, &rig.truth) {
        rig.operator = op;
    }
    opts.observer.unwrap_or_else(|| Box::new(NoObserver))
}

/// [`run_session`] on a rig opened by the caller (devices wired together by hand, as a test
/// wires a trigger box simulator to the simulated camera's trigger input).
pub fn run_session_on(
    cfg: &SessionConfig,
    rig: rig::Rig,
    dir: &Path,
    progress: &ProgressBar,
) -> Result<SessionReport, SessionError> {
    let started = Instant::now();
    let set = check_config(cfg)?;
    run_prepared(
        cfg,
        &set,
        rig,
        dir,
        progress,
        started,
        Box::new(NoObserver),
        None,
    )
}

/// The config validated and its pattern set resolved and checked, before any device opens.
fn check_config(cfg: &SessionConfig) -> Result<PatternSet, SessionError> {
    cfg.validate("session config")?;
    let set = PatternSet::resolve(&cfg.session.pattern_set)?;
    set.check_coverage(cfg.session.blur_half_width_px)?;
    check_estimator_fits_set(cfg, &set)?;
    Ok(set)
}

/// A recorded device or plan must be what the resumed session has now.
fn check_same<T: PartialEq + std::fmt::Debug>(
    dir: &Path,
    what: &str,
    recorded: &T,
    now: &T,
) -> Result<(), SessionError> {
    if recorded == now {
        return Ok(());
    }
    Err(SessionError::Resume {
        dir: dir.to_path_buf(),
        message: format!(
            "the {what} differs from what the session recorded (recorded {recorded:?}, now {now:?}): resume with the same devices and software, or start a new session"
        ),
    })
}

#[allow(clippy::too_many_arguments)]
fn run_prepared(
    cfg: &SessionConfig,
    set: &PatternSet,
    mut rig: rig::Rig,
    dir: &Path,
    progress: &ProgressBar,
    started: Instant,
    mut observer: Box<dyn SessionObserver>,
    resume: Option<super::resume::Resumable>,
) -> Result<SessionReport, SessionError> {
    let sim = rig.truth.as_ref().map(|t| t.simulator());
    let pinfo = rig.projector.info();
    let cinfo = rig.camera.info();
    let pitch_mm_per_px = match &sim {
        Some(sim) => Some(sim.config().scene.pitch_mm_per_px),
        None => cfg.session.pitch_mm_per_px,
    };

    let profile_lines = super::measure::resolve_lines(cfg)?;
    let mut rasters = crate::rig::projector::rasterise(set, pinfo.width, pinfo.height);
    // The measurement stage's line, white and black go after the set's patterns.
    let extras_base = rasters.len();
    let extras = super::measure::extra_rasters(&profile_lines, pinfo.width, pinfo.height);
    super::measure::check_fits(cfg, &extras, cinfo.width, cinfo.height)?;
    let extra_names: Vec<String> = extras.iter().map(|r| r.name.clone()).collect();
    rasters.extend(extras);
    rig.projector.upload(&rasters)?;
    let accepted = rig.camera.configure(&cfg.camera)?;
    info!(exposure_us = accepted.exposure_us, "camera configured");

    if resume.is_none() {
        prepare_dir(dir)?;
    }

    let patterns = pattern_entries(set, pitch_mm_per_px);

    let mut manifest = Manifest {
        format: MANIFEST_FORMAT.into(),
        software: SoftwareInfo::current(),
        status: "incomplete: capturing".into(),
        created_unix_s: unix_now_s(),
        config: cfg.clone(),
        projector: pinfo.clone(),
        camera: cinfo.clone(),
        camera_accepted: accepted.clone(),
        trigger: Some(rig.trigger.info()),
        pattern_set: set.name.clone(),
        pitch_mm_per_px,
        patterns,
        frames: Vec::new(),
        separation: None,
        sim: None,
        capture_wall_s: 0.0,
        measurement: None,
        line_spread_missing: None,
        resumed: Vec::new(),
    };
    let mut replay = super::resume::Replay::none(dir);
    if let Some(r) = &resume {
        let rec = &r.manifest;
        check_resumed_rig(dir, rec, &manifest)?;
        manifest.created_unix_s = rec.created_unix_s;
        manifest.resumed = rec.resumed.clone();
        manifest.resumed.push(r.record());
        replay = super::resume::Replay::from(r);
        info!(
            frames = replay.len(),
            "resuming {}: {} frames from the journal",
            dir.display(),
            replay.len()
        );
    }

    let separation = separation_settings(cfg, sim.as_deref());
    manifest.config.separation = separation.clone();
    let mut separator = Separator::new(cinfo.width, cinfo.height, cinfo.channels, separation)?;
    // The manifest before the journal: a folder with a journal can always be resumed.
    write_manifest(dir, &manifest)?;
    let journal = Journal::create(dir).map_err(io_err(dir))?;
    observer.phase(SessionPhase::Capturing);

    let plan = capture_plan(set, cfg.session.capture_order, cfg.session.shuffle_seed);
    let measurement_steps = super::measure::measurement_plan(cfg)
        .iter()
        .filter(|s| {
            matches!(
                s,
                super::measure::MeasurementStep::Capture { .. }
                    | super::measure::MeasurementStep::Dark
            )
        })
        .count() as u64;
    progress.set_length(plan.len() as u64 + u64::from(cfg.session.dark_frame) + measurement_steps);

    let mut order = 0usize;
    let mut sink = super::sink::FrameSink {
        dir,
        journal: &journal,
        frames: &mut manifest.frames,
        order: &mut order,
        replay: &mut replay,
        observer: observer.as_mut(),
    };
    let capture_result = (|| -> Result<super::measure::MeasurementFrames, SessionError> {
        if cfg.session.dark_frame {
            if let Some(dark) = sink.dark(&mut rig, "dark", RecordedRole::Dark)? {
                separator.set_dark(&dark.image)?;
            }
            progress.inc(1);
        }
        for &pi in &plan {
            let p = &set.patterns[pi];
            progress.set_message(p.name.clone());
            let role = recorded_role(p);
            let frame_role = frame_role(&role);
            let stored = sink.pattern(
                &mut rig,
                pi,
                Some(pi),
                &p.name,
                role,
                accepted.exposure_us,
                &cfg.capture,
            )?;
            if let Some(fr) = frame_role {
                // The frame is on disk; hand its buffer over so the separator can fold
                // frames in batches without copying them.
                separator.push_owned(stored.image, fr, &p.name)?;
            }
            progress.inc(1);
        }
        // The profile bracket and the white reference, after the subject's separation
        // patterns.
        super::measure::capture_measurement(
            cfg,
            &mut rig,
            extras_base,
            &extra_names,
            &mut sink,
            progress,
        )
    })();
    manifest.capture_wall_s = started.elapsed().as_secs_f64();
    let measurement_frames = match capture_result {
        Ok(f) => f,
        Err(e) => {
            manifest.status = format!("incomplete: {e}");
            write_manifest(dir, &manifest)?;
            return Err(e);
        }
    };

    progress.set_message("separating");
    manifest.status = "incomplete: separating".into();
    write_manifest(dir, &manifest)?;
    observer.phase(SessionPhase::Separating);
    checkpoint(observer.as_mut())?;
    let sep = match separator.finish() {
        Ok(s) => s,
        Err(e) => {
            manifest.status = format!("incomplete: separation failed: {e}");
            write_manifest(dir, &manifest)?;
            return Err(e.into());
        }
    };
    observer.phase(SessionPhase::Exporting);
    checkpoint(observer.as_mut())?;
    let files = write_separation(dir, &sep, cfg.export.exr_compression, cfg.export.previews)?;
    manifest.separation = Some(separation_record(dir, &sep, files)?);

    let mut measurement = None;
    if !cfg.calibration.white_reference {
        manifest.line_spread_missing =
            Some("no white reference in this session (calibration.white_reference = false)".into());
    } else {
        progress.set_message("measuring the profile");
        observer.phase(SessionPhase::Measuring);
        checkpoint(observer.as_mut())?;
        let geo = super::measure::ProfileGeometry {
            pitch_mm_per_px,
            sim: sim.as_ref().map(|s| &s.ground_truth().params),
            projector_blur_sigma_px: sim.as_ref().map(|s| s.config().projector.blur_sigma_px),
            camera_blur_sigma_px: sim.as_ref().map(|s| s.config().camera.blur_sigma_px),
            full_scale_dn: ((1u64 << cinfo.bit_depth.min(32)) - 1) as f64,
        };
        match super::measure::process_measurement(
            cfg,
            dir,
            measurement_frames,
            &profile_lines,
            &sep,
            accepted.exposure_us,
            &geo,
            cfg.export.exr_compression,
        ) {
            Ok((record, m)) => {
                manifest.measurement = Some(record);
                measurement = Some(m);
            }
            Err(e) => {
                manifest.status = format!("incomplete: measurement failed: {e}");
                write_manifest(dir, &manifest)?;
                return Err(e);
            }
        }
    }

    let mut fit = None;
    if let (Some(m), true) = (&measurement, cfg.fit.enabled) {
        progress.set_message("fitting");
        observer.phase(SessionPhase::Fitting);
        checkpoint(observer.as_mut())?;
        fit = Some(fit_measured(cfg, dir, &manifest, m, sim.as_deref())?);
    }

    observer.phase(SessionPhase::Finishing);
    checkpoint(observer.as_mut())?;
    let truth_error = match &sim {
        Some(sim) => record_truth(cfg, dir, sim, &sep, &mut manifest)?,
        None => None,
    };
    manifest.status = "complete".into();
    write_manifest(dir, &manifest)?;
    Ok(report(
        dir,
        started,
        &sep,
        truth_error,
        manifest,
        measurement,
        fit,
    ))
}

/// Every pattern of `set` as the manifest records it, periods in px and (given the pitch) mm.
fn pattern_entries(set: &PatternSet, pitch_mm_per_px: Option<f64>) -> Vec<PatternEntry> {
    set.patterns
        .iter()
        .enumerate()
        .map(|(index, p)| {
            let axis = |i: usize| {
                p.period_px()
                    .map(|v| v[i])
                    .filter(|v| v.is_finite() && *v > 0.0)
            };
            let mm = |px: Option<f64>| px.zip(pitch_mm_per_px).map(|(px, pitch)| px * pitch);
            PatternEntry {
                index,
                name: p.name.clone(),
                role: recorded_role(p),
                lit_fraction: p.lit_fraction(),
                period_x_px: axis(0),
                period_y_px: axis(1),
                period_x_mm: mm(axis(0)),
                period_y_mm: mm(axis(1)),
            }
        })
        .collect()
}

/// A resumed session's plan and devices must be what its manifest recorded.
fn check_resumed_rig(dir: &Path, rec: &Manifest, now: &Manifest) -> Result<(), SessionError> {
    check_same(dir, "pattern plan", &rec.patterns, &now.patterns)?;
    check_same(dir, "projector", &rec.projector, &now.projector)?;
    check_same(dir, "camera", &rec.camera, &now.camera)?;
    check_same(
        dir,
        "camera's accepted settings",
        &rec.camera_accepted,
        &now.camera_accepted,
    )?;
    check_same(dir, "trigger", &rec.trigger, &now.trigger)
}

/// The separator's settings: the config's, with the noise model the simulated camera knows
/// where the config gives none.
fn separation_settings(
    cfg: &SessionConfig,
    sim: Option<&crate::sim::SimRig>,
) -> crate::separate::SeparationSettings {
    let mut separation = cfg.separation.clone();
    if separation.noise.is_none() {
        if let Some(sim) = sim {
            let cam = &sim.config().camera;
            if !cam.noise_free {
                separation.noise = Some(NoiseModel {
                    gain_dn_per_electron: cam.gain_dn_per_e,
                    read_noise_dn: cam.read_noise_e * cam.gain_dn_per_e,
                });
            }
        }
    }
    separation
}

/// The fit of every profile region of a measured session.
fn fit_measured(
    cfg: &SessionConfig,
    dir: &Path,
    manifest: &Manifest,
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
    super::fit_step::fit_regions(
        dir,
        &regions,
        &settings,
        cfg.fit.refine,
        truth.as_deref(),
        Some((&m.r_direct, &m.r_indirect)),
        super::fit_step::split_caveat(cfg.separation.estimator, &cfg.fit.split),
    )
}

/// On the simulated rig: the ground truth written to `truth/`, the separation's error
/// against it and the simulator's record in the manifest.
fn record_truth(
    cfg: &SessionConfig,
    dir: &Path,
    sim: &crate::sim::SimRig,
    sep: &Separation,
    manifest: &mut Manifest,
) -> Result<Option<TruthError>, SessionError> {
    let gt = sim.ground_truth();
    let tdir = dir.join("truth");
    std::fs::create_dir_all(&tdir).map_err(io_err(&tdir))?;
    io::write_exr(
        &tdir.join("direct.exr"),
        &gt.direct,
        cfg.export.exr_compression,
    )?;
    io::write_exr(
        &tdir.join("global.exr"),
        &gt.global,
        cfg.export.exr_compression,
    )?;
    io::write_exr(
        &tdir.join("background.exr"),
        &gt.background.to_image(),
        cfg.export.exr_compression,
    )?;
    let err = truth_error_of(sep, &gt.direct, &gt.global, &gt.background);
    // The finest pattern period on the subject sets how much global light leaks into direct.
    let finest_mm = manifest
        .patterns
        .iter()
        .flat_map(|p| [p.period_x_mm, p.period_y_mm])
        .flatten()
        .fold(f64::INFINITY, f64::min);
    let kernel_mtf_at_pattern_rgb = finest_mm
        .is_finite()
        .then(|| crate::sim::SceneChannel::ALL.map(|ch| sim.kernel_mtf(ch, 1.0 / finest_mm)));
    let spread = gt
        .params
        .two_layer
        .as_ref()
        .is_some_and(|t| t.iter().all(|t| t.direct_spread));
    let direct_kernel_mtf_at_pattern_rgb = (spread && finest_mm.is_finite()).then(|| {
        crate::sim::SceneChannel::ALL.map(|ch| sim.direct_kernel_mtf(ch, 1.0 / finest_mm))
    });
    manifest.sim = Some(SimRecord {
        kernel_mtf_at_pattern_rgb,
        direct_kernel_mtf_at_pattern_rgb,
        truth_files: vec![
            "truth/direct.exr".into(),
            "truth/global.exr".into(),
            "truth/background.exr".into(),
        ],
        truth: serde_json::to_value(&gt.params).map_err(|e| SessionError::Manifest {
            dir: dir.to_path_buf(),
            message: e.to_string(),
        })?,
        error: err,
    });
    Ok(err)
}

/// The finished session's summary.
fn report(
    dir: &Path,
    started: Instant,
    sep: &Separation,
    truth_error: Option<TruthError>,
    manifest: Manifest,
    measurement: Option<super::measure::Measurement>,
    fit: Option<super::fit_step::SessionFit>,
) -> SessionReport {
    let frames = manifest.frames.len();
    let sum = |f: fn(&FrameEntry) -> u32| {
        manifest
            .frames
            .iter()
            .map(f)
            .fold(0u32, |a, b| a.saturating_add(b))
    };
    let (retries, stale_frames, dropped_frames) = (
        sum(|f| f.attempt),
        sum(|f| f.stale_frames),
        sum(|f| f.dropped_frames),
    );
    let (duplicate_frames, lost_frames) = (sum(|f| f.duplicate_frames), sum(|f| f.lost_frames));
    SessionReport {
        dir: dir.to_path_buf(),
        frames,
        retries,
        stale_frames,
        dropped_frames,
        duplicate_frames,
        lost_frames,
        wall_s: started.elapsed().as_secs_f64(),
        estimator: sep.estimator.to_string(),
        black_level: sep.black_level,
        truth_error,
        manifest,
        measurement,
        fit,
    }
}

fn check_estimator_fits_set(cfg: &SessionConfig, set: &PatternSet) -> Result<(), SessionError> {
    let has_sin = set
        .patterns
        .iter()
        .any(|p| matches!(p.role(), PatternRole::Sinusoid { .. }));
    let has_hf = set
        .patterns
        .iter()
        .any(|p| matches!(p.role(), PatternRole::HighFrequency));
    let wants_sin = cfg.separation.estimator.needs_sinusoids();
    let problem = match (wants_sin, has_sin, has_hf) {
        (true, false, _) => Some("needs sinusoid patterns, and the set has none"),
        (false, _, false) => Some("needs shifted binary patterns, and the set has none"),
        _ => None,
    };
    match problem {
        Some(why) => Err(ConfigError::Invalid {
            source_name: "session config".into(),
            key: "separation.estimator".into(),
            message: format!(
                "estimator '{}' {why} (pattern set '{}')",
                cfg.separation.estimator, set.name
            ),
        }
        .into()),
        None => Ok(()),
    }
}

fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), SessionError> {
    io::write_json(&dir.join(MANIFEST_FILE), manifest)?;
    Ok(())
}

fn separation_record(
    dir: &Path,
    sep: &Separation,
    files: Vec<String>,
) -> Result<SeparationRecord, SessionError> {
    Ok(SeparationRecord {
        estimator: sep.estimator.to_string(),
        black_level: sep.black_level,
        black_level_source: format!("{:?}", sep.black_level_source),
        files,
        stats: serde_json::to_value(&sep.stats).map_err(|e| SessionError::Manifest {
            dir: dir.to_path_buf(),
            message: e.to_string(),
        })?,
    })
}

/// Relative RMSE and bias of direct and global against ground truth, over pixels that are
/// foreground in the truth, not masked as background by the separation, and unsaturated.
pub fn truth_error_of(
    sep: &Separation,
    gt_direct: &Image,
    gt_global: &Image,
    gt_background: &Mask,
) -> Option<TruthError> {
    if sep.direct.shape() != gt_direct.shape() || sep.global.shape() != gt_global.shape() {
        return None;
    }
    let c = gt_direct.channels();
    let (mut dd, mut dg, mut nd, mut ng, mut bd, mut bg) = (0.0f64, 0.0f64, 0.0, 0.0, 0.0, 0.0);
    let (mut sd, mut sg) = (0.0f64, 0.0f64);
    let mut pixels = 0usize;
    for p in 0..gt_direct.pixel_count() {
        let skip = gt_background.data().get(p).copied().unwrap_or(true)
            || sep.qa.background.data().get(p).copied().unwrap_or(true)
            || sep.qa.saturation.data().get(p).copied().unwrap_or(true);
        if skip {
            continue;
        }
        pixels += 1;
        for ch in 0..c {
            let i = p * c + ch;
            let (ed, td) = (
                f64::from(sep.direct.data()[i]),
                f64::from(gt_direct.data()[i]),
            );
            let (eg, tg) = (
                f64::from(sep.global.data()[i]),
                f64::from(gt_global.data()[i]),
            );
            dd += (ed - td).powi(2);
            dg += (eg - tg).powi(2);
            nd += td * td;
            ng += tg * tg;
            bd += ed - td;
            bg += eg - tg;
            sd += td;
            sg += tg;
        }
    }
    if pixels == 0 || nd <= 0.0 || ng <= 0.0 {
        return None;
    }
    Some(TruthError {
        direct_rel_rmse: (dd / nd).sqrt(),
        global_rel_rmse: (dg / ng).sqrt(),
        direct_rel_bias: bd / sd,
        global_rel_bias: bg / sg,
        pixels,
    })
}

/// Reads and checks a session folder's `manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest, SessionError> {
    let mpath = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&mpath).map_err(|source| IoLayerError::Io {
        path: mpath.clone(),
        action: "read",
        source,
    })?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| SessionError::Manifest {
        dir: dir.to_path_buf(),
        message: format!("{MANIFEST_FILE} is not a skinrig manifest: {e}"),
    })?;
    if manifest.format != MANIFEST_FORMAT {
        return Err(SessionError::Manifest {
            dir: dir.to_path_buf(),
            message: format!(
                "manifest format '{}' is not '{MANIFEST_FORMAT}'",
                manifest.format
            ),
        });
    }
    let mut manifest = manifest;
    if manifest.status != "complete" {
        // Interrupted: the journal knows every frame stored, the manifest only those up to
        // its last phase.
        match Journal::read_checked(dir) {
            Ok((frames, _)) if frames.len() > manifest.frames.len() => manifest.frames = frames,
            Ok(_) => {}
            Err(e) => warn!("{}: journal: {e}", dir.display()),
        }
    }
    Ok(manifest)
}

/// Re-separates a session folder from its manifest, with the recorded separation settings
/// changed by `adjust` (pass `|_| {}` to keep them).
pub fn reseparate(
    dir: &Path,
    adjust: impl FnOnce(&mut crate::separate::SeparationSettings),
) -> Result<(Separation, Manifest), SessionError> {
    let manifest = read_manifest(dir)?;
    let mut settings = manifest.config.separation.clone();
    adjust(&mut settings);
    settings.validate()?;
    let c = &manifest.camera;
    let mut sep = Separator::new(c.width, c.height, c.channels, settings)?;
    for f in &manifest.frames {
        let path = dir.join(&f.file);
        let image = io::read_image(&path)?;
        match f.role {
            RecordedRole::Dark => sep.set_dark(&image)?,
            ref role => {
                if let Some(fr) = frame_role(role) {
                    sep.push(&image, fr, &f.file)?;
                }
            }
        }
    }
    Ok((sep.finish()?, manifest))
}
