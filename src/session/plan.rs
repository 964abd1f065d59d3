//! Planning a session before any device moves: the config and pattern set checked, the
//! capture order, each pattern's role as the manifest records it and as the separator takes
//! it, and the session folder prepared.

use std::path::Path;

use super::config::{CaptureOrder, SessionConfig};
use super::error::{io_err, SessionError};
use super::layout::{FRAMES_DIR, JOURNAL_FILE, MANIFEST_FILE};
use super::manifest::{PatternEntry, RecordedRole};
use crate::pattern::{Pattern, PatternKind, PatternRole, PatternSet};
use crate::rig::{self, DeviceError};
use crate::separate::{CheckerShift, FrameRole};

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

/// Prepares `dir` as a new session folder: it may exist, but must hold no file (a session's
/// folder is refused as in use, any other as holding other results).
pub(crate) fn prepare_dir(dir: &Path) -> Result<(), SessionError> {
    if dir.join(MANIFEST_FILE).exists() || dir.join(JOURNAL_FILE).exists() {
        return Err(SessionError::FolderInUse(dir.to_path_buf()));
    }
    crate::io::check_output_dir(dir)?;
    let frames = dir.join(FRAMES_DIR);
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

/// The config validated and its pattern set resolved and checked, before any device opens.
pub(crate) fn check_config(cfg: &SessionConfig) -> Result<PatternSet, SessionError> {
    cfg.validate(cfg.origin())?;
    let set = PatternSet::resolve(&cfg.session.pattern_set)?;
    set.check_coverage(cfg.session.blur_half_width_px)?;
    check_estimator_fits_set(cfg, &set)?;
    Ok(set)
}

/// Everything a session would refuse in `cfg` that can be known before any device opens: the
/// config check a session starts with, the profile's line frames, and, on the simulated
/// camera (whose frame size the config states), the profile regions inside the frame.
/// `skinrig config FILE` runs it, so a config it prints is one a session starts with.
pub fn check_before_devices(cfg: &SessionConfig) -> Result<(), SessionError> {
    check_config(cfg)?;
    crate::session::measure::resolve_lines(cfg)?;
    if cfg.profile.enabled && cfg.rig.camera.kind == crate::rig::CameraBackend::Sim {
        let (w, h) = (
            cfg.sim.camera.width as usize,
            cfg.sim.camera.height as usize,
        );
        for (i, spec) in cfg.profile.resolved_regions().iter().enumerate() {
            crate::fit::measure::PixelRect::from_array(spec.region_px)
                .check(w, h)
                .map_err(|e| {
                    cfg.invalid(
                        cfg.profile.region_key(i, "region_px"),
                        format!("region '{}': {e}", spec.name),
                    )
                })?;
        }
    }
    Ok(())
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
        Some(why) => Err(cfg
            .invalid(
                "separation.estimator",
                format!(
                    "estimator '{}' {why} (pattern set '{}')",
                    cfg.separation.estimator, set.name
                ),
            )
            .into()),
        None => Ok(()),
    }
}

/// Every pattern of `set` as the manifest records it, periods in px and (given the pitch) mm.
pub(crate) fn pattern_entries(set: &PatternSet, pitch_mm_per_px: Option<f64>) -> Vec<PatternEntry> {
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
