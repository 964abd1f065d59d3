//! A session as one state machine: [`SessionRun::start`] (or [`SessionRun::resume`]) plans it
//! and each [`SessionRun::step`] runs the next phase — capture, separate, export, measure,
//! fit, finish — writing the manifest's status as it goes, so a folder stopped between any
//! two steps (or killed inside one) can be resumed. The CLI runs it to the end
//! ([`SessionRun::run`], [`run_session`]); the daemon steps it and reports each phase.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::ProgressBar;
use tracing::{info, warn};

use super::capture::capture_patterns;
use super::config::SessionConfig;
use super::error::{io_err, SessionError};
use super::export::write_separation;
use super::fit_step::{fit_measured, SessionFit};
use super::manifest::{
    unix_now_s, write_manifest, FrameEntry, Journal, Manifest, SoftwareInfo, TruthError,
    MANIFEST_FORMAT,
};
use super::measure::{
    capture_measurement, check_fits, extra_rasters, measurement_plan, process_measurement,
    resolve_lines, Measurement, MeasurementFrames, MeasurementStep, ProfileGeometry, ProfileLine,
};
use super::observer::{checkpoint, NoObserver, RunOptions, SessionObserver, SessionPhase};
use super::plan::{capture_plan, check_config, open_rig, pattern_entries, prepare_dir};
use super::resume::{check_resumed_rig, Replay, Resumable};
use super::separation::{separation_record, separation_settings};
use super::sink::FrameSink;
use super::truth::record_truth;
use crate::pattern::PatternSet;
use crate::rig::{self, Rig};
use crate::separate::{Separation, Separator};
use crate::sim::SimRig;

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
    pub measurement: Option<Measurement>,
    /// The fit of every channel's profile (absent when there is no profile or `[fit]` is off).
    pub fit: Option<SessionFit>,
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

/// [`run_session`] with an operator and an observer, on the rig the config names.
pub fn run_session_opts(
    cfg: &SessionConfig,
    dir: &Path,
    progress: &ProgressBar,
    opts: RunOptions,
) -> Result<SessionReport, SessionError> {
    let started = Instant::now();
    let set = check_config(cfg)?;
    let mut rig = open_rig(cfg)?;
    SessionRun::plan(
        cfg.clone(),
        set,
        &mut rig,
        dir,
        progress,
        opts,
        None,
        started,
    )?
    .run()
}

/// Continues the interrupted session in `dir` (see [`super::resume`]) with the config it
/// recorded, on the rig that config names; `user_cfg`, if given, must be that config. The
/// result is the whole session's, as if it had not been interrupted.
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
    SessionRun::plan(
        cfg,
        set,
        &mut rig,
        dir,
        progress,
        opts,
        Some(resumable),
        started,
    )?
    .run()
}

/// [`run_session`] on a rig opened by the caller (devices wired together by hand, as a test
/// wires a trigger box simulator to the simulated camera's trigger input).
pub fn run_session_on(
    cfg: &SessionConfig,
    mut rig: Rig,
    dir: &Path,
    progress: &ProgressBar,
) -> Result<SessionReport, SessionError> {
    SessionRun::start(cfg, &mut rig, dir, progress, RunOptions::default())?.run()
}

/// Where a [`SessionRun`] is: what the finished steps hand to the next.
// One stage exists at a time and moves once a step, inside the boxed `SessionRun` that
// `Step::Next` hands back, so the later stages' size costs a memcpy a step, not memory.
#[allow(clippy::large_enum_variant)]
enum Stage {
    Capture {
        separator: Separator,
    },
    Separate {
        separator: Separator,
        frames: MeasurementFrames,
    },
    Export {
        sep: Separation,
        frames: MeasurementFrames,
    },
    Measure {
        sep: Separation,
        frames: MeasurementFrames,
    },
    Fit {
        sep: Separation,
        measurement: Option<Measurement>,
    },
    Finish {
        sep: Separation,
        measurement: Option<Measurement>,
        fit: Option<SessionFit>,
    },
}

/// What a step leaves: the session, ready for its next step, or its report.
pub enum Step<'r> {
    Next(Box<SessionRun<'r>>),
    Done(Box<SessionReport>),
}

/// A session between two steps. It borrows its rig, so whoever opened the devices (the CLI
/// for one session, the daemon for as long as it runs) keeps them after the session.
pub struct SessionRun<'r> {
    ctx: Context<'r>,
    stage: Stage,
}

/// What every step of a session works on.
struct Context<'r> {
    cfg: SessionConfig,
    set: PatternSet,
    rig: &'r mut Rig,
    dir: PathBuf,
    progress: ProgressBar,
    observer: Box<dyn SessionObserver>,
    started: Instant,
    sim: Option<std::sync::Arc<SimRig>>,
    manifest: Manifest,
    journal: Journal,
    replay: Replay,
    /// The next frame's place in capture order.
    order: usize,
    /// The subject's patterns, in capture order.
    plan: Vec<usize>,
    profile_lines: Vec<ProfileLine>,
    /// The projector's index of the first measurement raster, and every measurement raster's
    /// name.
    extras_base: usize,
    extra_names: Vec<String>,
}

impl<'r> SessionRun<'r> {
    /// Plans a new session into `dir` on `rig`: the config checked, the patterns uploaded, the
    /// camera configured, the folder, manifest and journal created.
    pub fn start(
        cfg: &SessionConfig,
        rig: &'r mut Rig,
        dir: &Path,
        progress: &ProgressBar,
        opts: RunOptions,
    ) -> Result<Self, SessionError> {
        let started = Instant::now();
        let set = check_config(cfg)?;
        Self::plan(cfg.clone(), set, rig, dir, progress, opts, None, started)
    }

    /// Plans the rest of the interrupted session in `dir` on `rig` (see [`super::resume`]),
    /// with the config it recorded; `user_cfg`, if given, must be that config.
    pub fn resume(
        dir: &Path,
        user_cfg: Option<&SessionConfig>,
        rig: &'r mut Rig,
        progress: &ProgressBar,
        opts: RunOptions,
    ) -> Result<Self, SessionError> {
        let started = Instant::now();
        let resumable = super::resume::prepare(dir, user_cfg)?;
        let cfg = resumable.manifest.config.clone();
        let set = check_config(&cfg)?;
        Self::plan(cfg, set, rig, dir, progress, opts, Some(resumable), started)
    }

    #[allow(clippy::too_many_arguments)]
    fn plan(
        cfg: SessionConfig,
        set: PatternSet,
        rig: &'r mut Rig,
        dir: &Path,
        progress: &ProgressBar,
        opts: RunOptions,
        resume: Option<Resumable>,
        started: Instant,
    ) -> Result<Self, SessionError> {
        attach_operator(rig, opts.operator, cfg.calibration.ask_operator);
        let mut observer = opts.observer.unwrap_or_else(|| Box::new(NoObserver));
        let sim = rig.truth.as_ref().map(|t| t.simulator());
        let pinfo = rig.projector.info();
        let cinfo = rig.camera.info();
        let pitch_mm_per_px = match &sim {
            Some(sim) => Some(sim.config().scene.pitch_mm_per_px),
            None => cfg.session.pitch_mm_per_px,
        };

        let profile_lines = resolve_lines(&cfg)?;
        let mut rasters = crate::rig::projector::rasterise(&set, pinfo.width, pinfo.height);
        // The measurement stage's line, white and black go after the set's patterns.
        let extras_base = rasters.len();
        let extras = extra_rasters(&profile_lines, pinfo.width, pinfo.height);
        check_fits(&cfg, &extras, cinfo.width, cinfo.height)?;
        let extra_names: Vec<String> = extras.iter().map(|r| r.name.clone()).collect();
        rasters.extend(extras);
        rig.projector.upload(&rasters)?;
        let accepted = rig.camera.configure(&cfg.camera)?;
        info!(exposure_us = accepted.exposure_us, "camera configured");

        if resume.is_none() {
            prepare_dir(dir)?;
        }

        let mut manifest = Manifest {
            format: MANIFEST_FORMAT.into(),
            software: SoftwareInfo::current(),
            status: "incomplete: capturing".into(),
            created_unix_s: unix_now_s(),
            config: cfg.clone(),
            projector: pinfo,
            camera: cinfo.clone(),
            camera_accepted: accepted,
            trigger: Some(rig.trigger.info()),
            pattern_set: set.name.clone(),
            pitch_mm_per_px,
            patterns: pattern_entries(&set, pitch_mm_per_px),
            frames: Vec::new(),
            separation: None,
            sim: None,
            capture_wall_s: 0.0,
            measurement: None,
            line_spread_missing: None,
            resumed: Vec::new(),
            superseded: Vec::new(),
        };
        let mut replay = Replay::none(dir);
        if let Some(r) = &resume {
            let rec = &r.manifest;
            check_resumed_rig(dir, rec, &manifest)?;
            manifest.created_unix_s = rec.created_unix_s;
            manifest.resumed = rec.resumed.clone();
            manifest.resumed.push(r.record());
            manifest.superseded = rec.superseded.clone();
            replay = Replay::from(r);
            info!(
                frames = replay.len(),
                "resuming {}: {} frames from the journal",
                dir.display(),
                replay.len()
            );
        }

        let separation = separation_settings(&cfg, sim.as_deref());
        manifest.config.separation = separation.clone();
        let separator = Separator::new(cinfo.width, cinfo.height, cinfo.channels, separation)?;
        // The manifest before the journal: a folder with a journal can always be resumed.
        write_manifest(dir, &manifest)?;
        let journal = Journal::create(dir).map_err(io_err(dir))?;
        observer.phase(SessionPhase::Capturing);

        let plan = capture_plan(&set, cfg.session.capture_order, cfg.session.shuffle_seed);
        let measurement_steps = measurement_plan(&cfg)
            .iter()
            .filter(|s| matches!(s, MeasurementStep::Capture { .. } | MeasurementStep::Dark))
            .count() as u64;
        progress
            .set_length(plan.len() as u64 + u64::from(cfg.session.dark_frame) + measurement_steps);

        let ctx = Context {
            cfg,
            set,
            rig,
            dir: dir.to_path_buf(),
            progress: progress.clone(),
            observer,
            started,
            sim,
            manifest,
            journal,
            replay,
            order: 0,
            plan,
            profile_lines,
            extras_base,
            extra_names,
        };
        Ok(Self {
            ctx,
            stage: Stage::Capture { separator },
        })
    }

    /// The phase the next [`step`](Self::step) runs.
    pub fn phase(&self) -> SessionPhase {
        match self.stage {
            Stage::Capture { .. } => SessionPhase::Capturing,
            Stage::Separate { .. } => SessionPhase::Separating,
            Stage::Export { .. } => SessionPhase::Exporting,
            Stage::Measure { .. } => SessionPhase::Measuring,
            Stage::Fit { .. } => SessionPhase::Fitting,
            Stage::Finish { .. } => SessionPhase::Finishing,
        }
    }

    /// The session folder.
    pub fn dir(&self) -> &Path {
        &self.ctx.dir
    }

    /// Runs every remaining step.
    pub fn run(self) -> Result<SessionReport, SessionError> {
        let mut run = self;
        loop {
            match run.step()? {
                Step::Next(next) => run = *next,
                Step::Done(report) => return Ok(*report),
            }
        }
    }

    /// Runs the next phase. A step that fails leaves the folder as its manifest says
    /// (`incomplete: …`), resumable.
    pub fn step(self) -> Result<Step<'r>, SessionError> {
        let SessionRun { mut ctx, stage } = self;
        let stage = match stage {
            Stage::Capture { mut separator } => {
                let frames = ctx.capture(&mut separator)?;
                ctx.begin(SessionPhase::Separating, "separating")?;
                Stage::Separate { separator, frames }
            }
            Stage::Separate { separator, frames } => match separator.finish() {
                Ok(sep) => {
                    ctx.begin(SessionPhase::Exporting, "")?;
                    Stage::Export { sep, frames }
                }
                Err(e) => {
                    return Err(ctx.fail(format!("separation failed: {e}"), e.into()));
                }
            },
            Stage::Export { sep, frames } => {
                let c = &ctx.cfg.export;
                let files = write_separation(&ctx.dir, &sep, c.exr_compression, c.previews)?;
                ctx.manifest.separation = Some(separation_record(&ctx.dir, &sep, files)?);
                if ctx.cfg.calibration.white_reference {
                    ctx.begin(SessionPhase::Measuring, "measuring the profile")?;
                    Stage::Measure { sep, frames }
                } else {
                    ctx.manifest.line_spread_missing = Some(
                        "no white reference in this session (calibration.white_reference = false)"
                            .into(),
                    );
                    ctx.after_measure(sep, None)?
                }
            }
            Stage::Measure { sep, frames } => {
                let measurement = ctx.measure(&sep, frames)?;
                ctx.after_measure(sep, Some(measurement))?
            }
            Stage::Fit { sep, measurement } => {
                let fit = match &measurement {
                    Some(m) => Some(fit_measured(
                        &ctx.cfg,
                        &ctx.dir,
                        &ctx.manifest,
                        m,
                        ctx.sim.as_deref(),
                    )?),
                    None => None,
                };
                ctx.begin(SessionPhase::Finishing, "")?;
                Stage::Finish {
                    sep,
                    measurement,
                    fit,
                }
            }
            Stage::Finish {
                sep,
                measurement,
                fit,
            } => {
                return ctx
                    .finish(sep, measurement, fit)
                    .map(|r| Step::Done(Box::new(r)))
            }
        };
        Ok(Step::Next(Box::new(SessionRun { ctx, stage })))
    }
}

impl<'r> Context<'r> {
    /// The dark frame, the subject's patterns and the measurement stage's frames.
    fn capture(&mut self, separator: &mut Separator) -> Result<MeasurementFrames, SessionError> {
        let exposure_us = self.manifest.camera_accepted.exposure_us;
        let mut sink = FrameSink {
            dir: &self.dir,
            journal: &self.journal,
            frames: &mut self.manifest.frames,
            order: &mut self.order,
            replay: &mut self.replay,
            observer: self.observer.as_mut(),
        };
        let result = capture_patterns(
            &self.cfg,
            &self.set,
            &self.plan,
            exposure_us,
            self.rig,
            &mut sink,
            separator,
            &self.progress,
        )
        .and_then(|()| {
            // The profile bracket and the white reference, after the subject's separation
            // patterns.
            capture_measurement(
                &self.cfg,
                self.rig,
                self.extras_base,
                &self.extra_names,
                &mut sink,
                &self.progress,
            )
        });
        self.manifest.capture_wall_s = self.started.elapsed().as_secs_f64();
        result.map_err(|e| self.fail(e.to_string(), e))
    }

    /// The albedo calibration and the line profiles from the measurement frames.
    fn measure(
        &mut self,
        sep: &Separation,
        frames: MeasurementFrames,
    ) -> Result<Measurement, SessionError> {
        let sim = self.sim.as_deref();
        let geo = ProfileGeometry {
            pitch_mm_per_px: self.manifest.pitch_mm_per_px,
            sim: sim.map(|s| &s.ground_truth().params),
            projector_blur_sigma_px: sim.map(|s| s.config().projector.blur_sigma_px),
            camera_blur_sigma_px: sim.map(|s| s.config().camera.blur_sigma_px),
            full_scale_dn: ((1u64 << self.manifest.camera.bit_depth.min(32)) - 1) as f64,
        };
        match process_measurement(
            &self.cfg,
            &self.dir,
            frames,
            &self.profile_lines,
            sep,
            self.manifest.camera_accepted.exposure_us,
            &geo,
            self.cfg.export.exr_compression,
        ) {
            Ok((record, m)) => {
                self.manifest.measurement = Some(record);
                Ok(m)
            }
            Err(e) => Err(self.fail(format!("measurement failed: {e}"), e)),
        }
    }

    /// The fit next if there is a measurement to fit and the config asks for it, else the
    /// finish.
    fn after_measure(
        &mut self,
        sep: Separation,
        measurement: Option<Measurement>,
    ) -> Result<Stage, SessionError> {
        if measurement.is_some() && self.cfg.fit.enabled {
            self.begin(SessionPhase::Fitting, "fitting")?;
            return Ok(Stage::Fit { sep, measurement });
        }
        self.begin(SessionPhase::Finishing, "")?;
        Ok(Stage::Finish {
            sep,
            measurement,
            fit: None,
        })
    }

    /// Ground truth (simulated rig), the manifest marked complete, the report.
    fn finish(
        mut self,
        sep: Separation,
        measurement: Option<Measurement>,
        fit: Option<SessionFit>,
    ) -> Result<SessionReport, SessionError> {
        let truth_error = match &self.sim {
            Some(sim) => record_truth(&self.cfg, &self.dir, sim, &sep, &mut self.manifest)?,
            None => None,
        };
        self.manifest.status = "complete".into();
        write_manifest(&self.dir, &self.manifest)?;
        Ok(report(
            &self.dir,
            self.started,
            &sep,
            truth_error,
            self.manifest,
            measurement,
            fit,
        ))
    }

    /// A phase begins: the manifest says so if the phase is `Separating` (the first after
    /// capture, where a crash leaves every frame journaled), the observer is told and may stop
    /// the session here.
    fn begin(&mut self, phase: SessionPhase, message: &str) -> Result<(), SessionError> {
        if !message.is_empty() {
            self.progress.set_message(message.to_string());
        }
        if phase == SessionPhase::Separating {
            self.manifest.status = "incomplete: separating".into();
            write_manifest(&self.dir, &self.manifest)?;
        }
        self.observer.phase(phase);
        checkpoint(self.observer.as_mut())
    }

    /// Records why the session stopped in its manifest and hands back the error; the
    /// manifest write's own failure wins, being the worse news for the folder.
    fn fail(&mut self, why: String, e: SessionError) -> SessionError {
        self.manifest.status = format!("incomplete: {why}");
        match write_manifest(&self.dir, &self.manifest) {
            Ok(()) => e,
            Err(w) => w,
        }
    }
}

/// The session's operator at the rig: on a real rig the person (`person`), on the simulated
/// rig the simulator itself, or with `ask` the person first and then the simulator.
fn attach_operator(rig: &mut Rig, person: Option<Box<dyn rig::Operator>>, ask: bool) {
    match (person, rig.truth.is_some(), ask) {
        (Some(person), false, _) => rig.operator = person,
        (Some(person), true, true) => {
            let world = std::mem::replace(&mut rig.operator, Box::new(rig::NoOperator));
            rig.operator = Box::new(AskFirst { person, world });
        }
        (None, true, true) => {
            warn!("calibration.ask_operator: nobody to ask here; the simulated rig does its steps itself")
        }
        _ => {}
    }
}

/// The person confirms a step, then the simulated world does it.
struct AskFirst {
    person: Box<dyn rig::Operator>,
    world: Box<dyn rig::Operator>,
}

impl rig::Operator for AskFirst {
    fn perform(
        &mut self,
        action: rig::OperatorAction,
        message: &str,
    ) -> Result<(), rig::DeviceError> {
        self.person.perform(action, message)?;
        self.world.perform(action, message)
    }
}

/// The finished session's summary.
fn report(
    dir: &Path,
    started: Instant,
    sep: &Separation,
    truth_error: Option<TruthError>,
    manifest: Manifest,
    measurement: Option<Measurement>,
    fit: Option<SessionFit>,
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
