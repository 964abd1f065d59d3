//! The session manifest and journal: what a session folder holds, self-describing enough to be
//! re-separated later without the config that made it.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tracing::warn;

use super::config::SessionConfig;
use super::error::SessionError;
pub use super::layout::{JOURNAL_FILE, MANIFEST_FILE};
use crate::io;
use crate::rig::{AcceptedCameraSettings, CameraInfo, ProjectorInfo};

/// Manifest format tag; bump on incompatible changes.
pub const MANIFEST_FORMAT: &str = "skinrig-session/2";

/// The role a frame played, as recorded (mirrors the pattern's role, plus `dark`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum RecordedRole {
    HighFrequency {
        lit_fraction: f64,
    },
    /// A shifted checkerboard (lit fraction ½), with the geometry the `fit` estimator models.
    Checker {
        square_px: u32,
        offset_px: [u32; 2],
    },
    /// Shifted stripes, with the shift the refinement's split model takes: `offset_px` along
    /// the stripes' axis in a period of `period_px` (sessions before this record them as
    /// `high-frequency`, and the split model then assumes dense equal shifts).
    Stripes {
        lit_fraction: f64,
        period_px: u32,
        offset_px: u32,
    },
    Sinusoid {
        phase_rad: f64,
        phases: usize,
    },
    White,
    Black,
    Line,
    Dark,
    /// The profile's line frame at one exposure of the bracket (subject in place).
    ProfileLine,
    /// The subject under the projector's black frame at one exposure of the bracket.
    ProfileBlack,
    /// The white reference target under full white.
    ReferenceWhite,
    /// The white reference target under the projector's black frame.
    ReferenceBlack,
    /// Camera dark frame at the white reference's exposure.
    ReferenceDark,
    /// The profile's line on the white reference target at the reference's exposure: the line
    /// spread function (line width, projector and camera blur; no subsurface transport). Also
    /// at each of `calibration.line_exposures_us`.
    ReferenceLine,
    /// The white reference target under the projector's black frame at one of
    /// `calibration.line_exposures_us`: the black of the longer reference line frames.
    ReferenceLineBlack,
}

/// One pattern of the set, with its period in projector pixels and on the subject.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PatternEntry {
    pub index: usize,
    pub name: String,
    pub role: RecordedRole,
    pub lit_fraction: f64,
    /// Period along x and along y in projector pixels; absent for flat frames, lines, and the
    /// constant axis of stripes.
    pub period_x_px: Option<f64>,
    pub period_y_px: Option<f64>,
    /// The same on the subject, where the projector's pitch is known.
    pub period_x_mm: Option<f64>,
    pub period_y_mm: Option<f64>,
}

/// One captured frame: its file (relative to the session folder) and its timing evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEntry {
    /// Capture order, from 0.
    pub order: usize,
    pub file: String,
    /// Index into `patterns`; `None` for the dark frame.
    pub pattern_index: Option<usize>,
    pub pattern: String,
    pub role: RecordedRole,
    /// The camera's frame counter.
    pub sequence: u64,
    /// The trigger's count of the exposure (the serial box's pulse counter, the software
    /// trigger's count); 0 where nothing was fired (a dark frame, a free-running camera).
    pub trigger_id: u64,
    /// What the device's timestamp marks (`exposure_start_ns` is estimated from it).
    #[serde(default)]
    pub timestamp: crate::rig::TimestampKind,
    pub presented_ns: Option<u64>,
    pub triggered_ns: Option<u64>,
    pub exposure_start_ns: u64,
    pub exposure_us: f64,
    pub attempt: u32,
    pub stale_frames: u32,
    pub dropped_frames: u32,
    /// Re-delivered buffers drained before this frame.
    #[serde(default)]
    pub duplicate_frames: u32,
    /// Frames the camera counted and never delivered (counter gaps) before this frame.
    #[serde(default)]
    pub lost_frames: u32,
}

impl FrameEntry {
    /// An entry for `frame` with no capture-loop timing (a dark frame); the loop's evidence is
    /// added by [`FrameEntry::with_capture`].
    pub fn new(
        order: usize,
        file: String,
        pattern_index: Option<usize>,
        pattern: &str,
        role: RecordedRole,
        frame: &crate::rig::Frame,
    ) -> Self {
        Self {
            order,
            file,
            pattern_index,
            pattern: pattern.to_string(),
            role,
            sequence: frame.sequence,
            trigger_id: 0,
            timestamp: frame.timestamp,
            presented_ns: None,
            triggered_ns: None,
            exposure_start_ns: frame.exposure_start_ns,
            exposure_us: frame.exposure_us,
            attempt: 0,
            stale_frames: 0,
            dropped_frames: 0,
            duplicate_frames: 0,
            lost_frames: 0,
        }
    }

    /// Adds what the capture loop saw: present and trigger times, retries, stale and drops.
    pub fn with_capture(self, cap: &crate::rig::CapturedFrame) -> Self {
        Self {
            presented_ns: Some(cap.presented.presented_ns),
            triggered_ns: Some(cap.triggered_ns),
            trigger_id: cap.trigger_count.unwrap_or(0),
            attempt: cap.attempt,
            stale_frames: cap.faults.stale,
            dropped_frames: cap.faults.dropped,
            duplicate_frames: cap.faults.duplicate,
            lost_frames: cap.faults.lost,
            ..self
        }
    }
}

/// Software that wrote the session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SoftwareInfo {
    pub name: String,
    pub version: String,
}

impl SoftwareInfo {
    pub fn current() -> Self {
        Self {
            name: env!("CARGO_PKG_NAME").into(),
            version: env!("CARGO_PKG_VERSION").into(),
        }
    }
}

/// Separation outputs and how they were made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeparationRecord {
    pub estimator: String,
    pub black_level: f64,
    pub black_level_source: String,
    pub files: Vec<String>,
    pub stats: serde_json::Value,
}

/// Error of the separated images against the simulator's ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthError {
    /// `‖est − gt‖₂ / ‖gt‖₂` over foreground, unsaturated pixels, all channels.
    pub direct_rel_rmse: f64,
    pub global_rel_rmse: f64,
    /// Mean of `(est − gt) / mean(gt)`: the signed bias.
    pub direct_rel_bias: f64,
    pub global_rel_bias: f64,
    pub pixels: usize,
    /// The same errors of block means: what remains of them at the pattern's scale.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blocks: Option<BlockError>,
}

/// Relative RMSE of the means over square blocks of camera pixels (about one period of the
/// finest pattern), `‖mean(est) − mean(gt)‖₂ / ‖mean(gt)‖₂` over blocks at least half of
/// whose pixels count: the per-pixel noise and the max/min's dependence on where a pixel sits
/// in the pattern's shifts average out, the error the region means of a fit see remains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BlockError {
    pub block_px: usize,
    pub direct_rel_rmse: f64,
    pub global_rel_rmse: f64,
    pub blocks: usize,
}

/// Simulator ground truth: files and parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimRecord {
    pub truth_files: Vec<String>,
    /// K̂(f) per scene channel (R, G, B) at the finest shifted-pattern frequency: the share of
    /// each channel's global transport that the pattern leaks into "direct" (0 = ideal).
    pub kernel_mtf_at_pattern_rgb: Option<[f64; 3]>,
    /// K̂d(f) of the direct kernel at the same frequency (two-layer mode with the top layer's
    /// spread): the share of R1 the pattern keeps in "direct"; the rest goes to "global".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direct_kernel_mtf_at_pattern_rgb: Option<[f64; 3]>,
    pub truth: serde_json::Value,
    pub error: Option<TruthError>,
}

/// Everything a session folder holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub software: SoftwareInfo,
    /// `complete`, or `incomplete: <why>` when capture or separation failed part-way.
    pub status: String,
    pub created_unix_s: u64,
    pub config: SessionConfig,
    pub projector: ProjectorInfo,
    pub camera: CameraInfo,
    pub camera_accepted: AcceptedCameraSettings,
    /// Who fired the exposures, and how frames were matched to patterns (a free-running
    /// camera's by timestamp only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trigger: Option<crate::rig::TriggerInfo>,
    pub pattern_set: String,
    pub pitch_mm_per_px: Option<f64>,
    pub patterns: Vec<PatternEntry>,
    pub frames: Vec<FrameEntry>,
    pub separation: Option<SeparationRecord>,
    pub sim: Option<SimRecord>,
    pub capture_wall_s: f64,
    /// Albedo calibration and the line profile (absent in sessions without them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measurement: Option<MeasurementRecord>,
    /// Why the session has no line spread function at all (no white reference); each
    /// region's own is in `measurement.regions[].line_spread`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line_spread_missing: Option<String>,
    /// When the session was resumed (`skinrig session --resume`), Unix seconds, and from
    /// which frame each time.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resumed: Vec<ResumeRecord>,
    /// Results replaced in the folder after capture (`skinrig fit --session` refitting it),
    /// oldest first, each kept in its own `previous/<n>/`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub superseded: Vec<SupersededRecord>,
}

/// Results a command replaced in a session folder, and where they were kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupersededRecord {
    pub unix_s: u64,
    /// The command whose results replaced them (`fit --session`).
    pub by: String,
    /// The folder they were moved into, relative to the session folder: `previous/<n>`.
    pub kept_in: String,
    /// The files kept: their names in the session folder, and in `kept_in`.
    pub files: Vec<String>,
}

/// One resumption of an interrupted session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeRecord {
    pub unix_s: u64,
    /// Frames taken from the journal; capture went on from this capture order.
    pub frames_kept: usize,
    /// Files removed before resuming: temporary files and the frame in flight at the crash.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub removed: Vec<String>,
}

/// One channel of the line spread function.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineSpreadChannelRecord {
    /// Channel name (`R`, `G`, `B` or `Y`).
    pub channel: String,
    /// `lsf-<C>.csv`, the format of `profile-<C>.csv` (`x_mm,L,stderr`), not normalised.
    pub file: String,
    pub samples: usize,
    /// ∫L dx over the samples (trapezoid): the target's reflectance if nothing is lost, so
    /// divide the samples by it for a unit-area LSF.
    pub area: f64,
    /// Centroid `∫x·L/∫L`, mm (the line centre relative to the face's fitted centre line).
    pub centroid_mm: f64,
    /// RMS width about the centroid `√(∫(x − x̄)²L/∫L)`, mm.
    pub rms_width_mm: f64,
}

/// How the line spread function was measured: the profile's line projected onto the white
/// reference target, extracted like the face's profile (same region, bins, line fit).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineSpreadRecord {
    /// The line frame on the target at the reference's exposure (relative path); its black is
    /// the reference's black frame.
    pub frame: String,
    pub exposure_us: f64,
    /// Every exposure merged into the LSF, µs, in capture order (`exposure_us`, then
    /// `calibration.line_exposures_us`); absent in sessions from before the bracket.
    #[serde(default)]
    pub exposures_us: Vec<f64>,
    /// The line frames at those exposures, and their own black frames beyond the first.
    #[serde(default)]
    pub frames: Vec<String>,
    /// The target's stated reflectance (the LSF's expected area).
    pub reflectance: f64,
    /// Where the line was found on the target.
    pub line_fit: crate::fit::measure::LineFit,
    pub channels: Vec<LineSpreadChannelRecord>,
}

/// The white reference as captured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WhiteReferenceRecord {
    /// The target's diffuse reflectance ρ_ref.
    pub reflectance: f64,
    pub exposure_us: f64,
    /// Mean white − dark per channel, DN.
    pub mean_response_dn: Vec<f64>,
    /// Frames (relative paths): white, black, dark.
    pub frames: Vec<String>,
}

/// One channel of the measured line profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProfileChannelRecord {
    /// Channel name (`R`, `G`, `B` or `Y`).
    pub channel: String,
    pub file: String,
    pub samples: usize,
    /// ∫L dx over the samples: the total diffuse reflectance seen within ±half_width_mm.
    pub total_reflectance: f64,
    /// Decades between the largest and smallest sample at SNR ≥ 3.
    pub dynamic_range_decades: Option<f64>,
    /// Bins cut at the ends, below the noise floor in every exposure.
    pub dropped_below_floor: usize,
    pub exposures: Vec<crate::fit::measure::ExposureUse>,
}

/// How the line profile was measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProfileRecord {
    /// `line` (the CSV's geometry).
    pub geometry: String,
    /// The primary channel's profile: `profile.csv` (the first region's copy, what `skinrig
    /// fit --profile` reads by default), else the region's `profile-<region>-<C>.csv`.
    pub file: String,
    pub pattern: String,
    /// Which line frame of `profile.pattern_set` (0 = the first).
    #[serde(default)]
    pub line_index: usize,
    pub line_width_px: f64,
    /// Line width on the subject: `line_width_px · pitch_mm_per_px`.
    pub line_width_mm: f64,
    pub mm_per_camera_px: f64,
    /// Where `mm_per_camera_px` came from: `config` or `simulated geometry`.
    pub mm_per_camera_px_source: String,
    pub bin_mm: f64,
    pub half_width_mm: f64,
    pub region_px: [usize; 4],
    pub exposures_us: Vec<f64>,
    pub noise_floor_dn: f64,
    /// Optical blur the profile still contains (σ, projector px and camera px), where known.
    pub projector_blur_sigma_px: Option<f64>,
    pub camera_blur_sigma_px: Option<f64>,
    pub line_fit: crate::fit::measure::LineFit,
    pub channels: Vec<ProfileChannelRecord>,
}

/// Albedo calibration and profile measurement of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasurementRecord {
    pub white_reference: WhiteReferenceRecord,
    /// `r_direct.exr`, `r_indirect.exr`: the separated images as reflectance.
    pub reflectance_files: Vec<String>,
    /// The profile regions (`[[profile.regions]]`, or the one of `profile.region_px`), in
    /// config order; without a profile one region, the whole frame, with its totals only.
    pub regions: Vec<RegionRecord>,
}

/// One profile region of a session: its totals, its profile and its line spread function.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionRecord {
    /// The region's name (`profile` for the one region of `profile.region_px`).
    pub name: String,
    /// Camera pixels `[x0, y0, x1, y1]` (ends exclusive).
    pub region_px: [usize; 4],
    /// Mean calibrated direct reflectance per channel over the region (background pixels
    /// skipped).
    pub mean_direct: Vec<f64>,
    /// Mean calibrated indirect reflectance per channel over the region.
    pub mean_indirect: Vec<f64>,
    /// Mean DN per unit reflectance per channel over the region at the separation's exposure
    /// (the white reference's response): the noise correction's scale. Empty in sessions
    /// before it was recorded (their refits take the totals as noise-free).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dn_per_unit_reflectance: Vec<f64>,
    /// The line profile across the region's line.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile: Option<ProfileRecord>,
    /// The region's line on the white reference target (`lsf-<C>.csv`, or
    /// `lsf-<region>-<C>.csv` with several regions), averaged over the same rectangle.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line_spread: Option<LineSpreadRecord>,
    /// Why the region has no line spread function; absent when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line_spread_missing: Option<String>,
}

/// Append-only journal: one JSON line per frame, written after the frame's file is in place,
/// so a crash leaves a folder whose journal names only complete frames.
pub struct Journal {
    path: PathBuf,
}

impl Journal {
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        let path = dir.join(JOURNAL_FILE);
        OpenOptions::new().create(true).append(true).open(&path)?;
        Ok(Self { path })
    }

    pub fn append(&self, entry: &FrameEntry) -> std::io::Result<()> {
        let mut line = serde_json::to_string(entry).map_err(std::io::Error::other)?;
        line.push('\n');
        let mut f = OpenOptions::new().append(true).open(&self.path)?;
        f.write_all(line.as_bytes())?;
        f.sync_data()
    }

    /// Reads a journal back; a torn last line (crash mid-write) is ignored.
    pub fn read(dir: &Path) -> std::io::Result<Vec<FrameEntry>> {
        Ok(Self::read_checked(dir)?.0)
    }

    /// Reads a journal back, strictly: every line but the last must be a frame entry with
    /// the next capture order (anything else is corruption, an error naming the line); a
    /// last line that does not parse, or has no newline after it, is the entry in flight at
    /// a crash and is returned apart as `torn`.
    pub fn read_checked(dir: &Path) -> std::io::Result<(Vec<FrameEntry>, bool)> {
        let path = dir.join(JOURNAL_FILE);
        let len = std::fs::metadata(&path)?.len();
        if len > MAX_JOURNAL_BYTES {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!(
                    "{} is {len} bytes, more than a session writes ({MAX_JOURNAL_BYTES})",
                    path.display()
                ),
            ));
        }
        let text = std::fs::read_to_string(&path)?;
        let complete = text.ends_with('\n');
        let lines: Vec<&str> = text.lines().collect();
        let mut entries = Vec::with_capacity(lines.len());
        let mut torn = false;
        for (i, line) in lines.iter().enumerate() {
            let last = i + 1 == lines.len();
            let parsed = serde_json::from_str::<FrameEntry>(line);
            if last && (!complete || parsed.is_err()) {
                torn = true;
                break;
            }
            match parsed {
                Ok(e) if e.order == entries.len() => entries.push(e),
                Ok(e) => {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidData,
                        format!(
                            "{} line {}: capture order {}, expected {}",
                            path.display(),
                            i + 1,
                            e.order,
                            entries.len()
                        ),
                    ))
                }
                Err(e) => {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidData,
                        format!("{} line {}: not a frame entry: {e}", path.display(), i + 1),
                    ))
                }
            }
        }
        Ok((entries, torn))
    }

    /// Replaces the journal with `entries` (atomically: a crash leaves the old or the new).
    pub fn rewrite(dir: &Path, entries: &[FrameEntry]) -> std::io::Result<()> {
        let mut text = String::new();
        for e in entries {
            text.push_str(&serde_json::to_string(e).map_err(std::io::Error::other)?);
            text.push('\n');
        }
        let path = dir.join(JOURNAL_FILE);
        let tmp = dir.join(format!(".{JOURNAL_FILE}.tmp-{}", std::process::id()));
        {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
        }
        std::fs::rename(&tmp, &path)
    }
}

/// The most a journal may hold before it is refused unread: a session writes a few hundred
/// lines of a few hundred bytes.
pub const MAX_JOURNAL_BYTES: u64 = 64 << 20;

/// Writes the manifest into `dir` (atomically: a crash leaves the old one or the new).
pub fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), SessionError> {
    io::write_json(&dir.join(MANIFEST_FILE), manifest)?;
    Ok(())
}

/// Reads and checks a session folder's `manifest.json`.
pub fn read_manifest(dir: &Path) -> Result<Manifest, SessionError> {
    let mpath = dir.join(MANIFEST_FILE);
    let text = crate::io::read_text_limited(&mpath, "manifest", crate::io::MAX_TEXT_BYTES)?;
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

pub(crate) fn unix_now_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}
