//! Session configuration: serde structs that only parse and validate.
//!
//! The embedded default (`config/sim.toml`) runs the simulated rig. A user config is read the
//! same way; any table or key it leaves out takes its default, an unknown key is an error.

mod fit;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::io::ExrCompression;
use crate::num::Num;
use crate::rig::{CameraSettings, CaptureSettings, LatencySettings, RigSettings};
use crate::separate::SeparationSettings;
use crate::sim::{SimConfig, SimError};

pub use fit::{FitConfig, SPLIT_CHOICES};

/// The embedded default config: the simulated rig.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../../config/sim.toml");

/// A config that can't be used. The user's fault: the message names the file and the key.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("config {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: crate::io::IoLayerError,
    },
    #[error("config {source_name}: {message}")]
    Parse {
        source_name: String,
        message: String,
    },
    /// `source_name` is where the config came from ([`SessionConfig::origin`]), empty when
    /// that is not known.
    #[error("config{}: {}", at(source_name), keyed(key, message))]
    Invalid {
        source_name: String,
        key: String,
        message: String,
    },
}

/// In what order the plan captures the frames of a set.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CaptureOrder {
    /// White and black first, so the background mask is known before the shifted patterns
    /// arrive and every later fold skips background pixels.
    #[default]
    CalibrationFirst,
    /// The order of the pattern set file.
    AsListed,
}

/// The `[session]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SessionSettings {
    /// A shipped set name (`skinrig patterns list`) or a path to a pattern-set TOML file.
    pub pattern_set: String,
    pub capture_order: CaptureOrder,
    /// Shuffle the shifted patterns with this seed: decorrelates subject drift from shift
    /// position. `None` keeps the order.
    pub shuffle_seed: Option<u64>,
    /// Take a camera dark frame (where the camera can) and subtract it from every frame.
    pub dark_frame: bool,
    /// Blur half-width (projector px) the coverage check allows for.
    pub blur_half_width_px: f64,
    /// Projector pixel pitch on the subject, for periods in mm. The simulated rig knows its own.
    pub pitch_mm_per_px: Option<f64>,
}

impl Default for SessionSettings {
    fn default() -> Self {
        Self {
            pattern_set: "nayar-checker".into(),
            capture_order: CaptureOrder::default(),
            shuffle_seed: None,
            dark_frame: true,
            blur_half_width_px: 1.0,
            pitch_mm_per_px: None,
        }
    }
}

/// The `[export]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExportSettings {
    pub exr_compression: ExrCompression,
    /// 16-bit PNG previews of direct, global and the white frame.
    pub previews: bool,
}

impl Default for ExportSettings {
    fn default() -> Self {
        Self {
            exr_compression: ExrCompression::default(),
            previews: true,
        }
    }
}

/// The `[calibration]` table: the white reference target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationSettings {
    /// Capture a white diffuse reference target after the subject (the simulated rig swaps it
    /// in; a real rig asks the operator).
    pub white_reference: bool,
    /// The target's diffuse reflectance (Spectralon-like: 0.99).
    pub reflectance: f64,
    /// Exposure of the target frames, µs: shorter than the subject's, as the target is about
    /// twice as bright as skin. Must not saturate.
    pub exposure_us: f64,
    /// Longer exposures at which the profile's line on the target is captured as well (each
    /// with its own black frame), merged with the one at `exposure_us` into one HDR line
    /// spread function like the profile's bracket. At `exposure_us` alone the LSF ends where
    /// its samples fall below `profile.noise_floor_dn` (±0.27 mm on the simulated rig, 0.1 %
    /// of its light cut), and the fit's split model, which meets the totals exactly, turns
    /// that into ≈ 1 % of σa. Saturated samples of a longer exposure are not used.
    pub line_exposures_us: Vec<f64>,
    /// Put every operator step to the session's operator (the terminal, or the control API's
    /// `continue`) on the simulated rig too, which then does the step itself once confirmed:
    /// for rehearsing the operator's part and for testing clients. A real rig always asks.
    pub ask_operator: bool,
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        Self {
            white_reference: true,
            reflectance: 0.99,
            exposure_us: 2500.0,
            line_exposures_us: vec![40_000.0],
            ask_operator: false,
        }
    }
}

/// The `[profile]` table: the scattering profile across a projected thin line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProfileConfig {
    /// Measure the profile (needs `calibration.white_reference`).
    pub enabled: bool,
    /// A set with line frames and a black frame (shipped name or path).
    pub pattern_set: String,
    /// Which of the set's line frames to use (0 = the first), for the one region of
    /// `region_px`.
    pub line_index: usize,
    /// The exposure bracket, µs: each gets a dark, a black and a line frame.
    pub exposures_us: Vec<f64>,
    /// Rectangle of camera pixels `[x0, y0, x1, y1]` (ends exclusive) to average over: the line
    /// runs through it and it reaches `half_width_mm` to both sides. The session's one profile
    /// region, unless `regions` lists several.
    pub region_px: [usize; 4],
    /// Several profile regions (`[[profile.regions]]`), each fitted on its own: the face's
    /// regions differ, and one fit across them mixes them. Empty: one region, `region_px`
    /// with `line_index`, named [`DEFAULT_REGION_NAME`].
    pub regions: Vec<ProfileRegion>,
    /// The line's direction in the camera image.
    pub axis: crate::fit::measure::LineAxis,
    /// Profile extent to each side of the line, mm.
    pub half_width_mm: f64,
    /// Sample spacing, mm (default: one camera pixel).
    pub bin_mm: Option<f64>,
    /// Size of a camera pixel on the subject, mm, as the rig's geometric calibration measured
    /// it; the simulated rig knows its own.
    pub mm_per_camera_px: Option<f64>,
    /// An exposure contributes to a sample only above this mean signal, DN.
    pub noise_floor_dn: f64,
    /// Channel written as `profile.csv` (all channels go to `profile-<channel>.csv`).
    pub primary_channel: usize,
}

impl Default for ProfileConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            pattern_set: "profile-centre".into(),
            line_index: 0,
            exposures_us: vec![10_000.0, 40_000.0, 160_000.0, 640_000.0],
            region_px: [168, 148, 345, 186],
            axis: crate::fit::measure::LineAxis::Vertical,
            half_width_mm: 8.0,
            bin_mm: None,
            mm_per_camera_px: None,
            noise_floor_dn: 2.0,
            primary_channel: 0,
            regions: Vec::new(),
        }
    }
}

/// Name of the one profile region of a config without `[[profile.regions]]`.
pub const DEFAULT_REGION_NAME: &str = "profile";

/// One `[[profile.regions]]` entry: a rectangle the profile is averaged over, with the line
/// that runs through it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileRegion {
    /// Names the region in `fit.json` and in its files (`profile-<name>-<C>.csv`): letters,
    /// digits, `-` and `_`.
    pub name: String,
    /// Camera pixels `[x0, y0, x1, y1]` (ends exclusive).
    pub region_px: [usize; 4],
    /// Which of the set's line frames runs through it; default `profile.line_index`.
    #[serde(default)]
    pub line_index: Option<usize>,
    /// Size of a camera pixel on the subject across the line here, mm; default
    /// `profile.mm_per_camera_px`. A face is not flat and a rig's keystone is not nil: the
    /// scale differs between regions, and the layer-2 fit is that sensitive to it (0.27 % of
    /// scale moved layer 2's σ's by 3–5 % on the simulated rig).
    #[serde(default)]
    pub mm_per_camera_px: Option<f64>,
}

impl ProfileConfig {
    /// The profile regions: `regions`, or the one of `region_px` and `line_index`, each with
    /// its line index resolved.
    pub fn resolved_regions(&self) -> Vec<ProfileRegion> {
        if self.regions.is_empty() {
            return vec![ProfileRegion {
                name: DEFAULT_REGION_NAME.into(),
                region_px: self.region_px,
                line_index: Some(self.line_index),
                mm_per_camera_px: None,
            }];
        }
        self.regions
            .iter()
            .map(|r| ProfileRegion {
                line_index: Some(r.line_index.unwrap_or(self.line_index)),
                ..r.clone()
            })
            .collect()
    }

    /// The config key of region `i`'s `key`: `profile.<key>` for the one region of
    /// `region_px`, `profile.regions[i].<key>` for a listed one.
    pub fn region_key(&self, i: usize, key: &str) -> String {
        if self.regions.is_empty() {
            format!("profile.{key}")
        } else {
            format!("profile.regions[{i}].{key}")
        }
    }

    /// The distinct line indices the regions use, in order of first use: the lines the
    /// session captures.
    pub fn line_indices(&self) -> Vec<usize> {
        let mut out: Vec<usize> = Vec::new();
        for r in self.resolved_regions() {
            let i = r.line_index.unwrap_or(self.line_index);
            if !out.contains(&i) {
                out.push(i);
            }
        }
        out
    }
}

/// " NAME" after "config" in a message, nothing for an unknown origin.
fn at(source_name: &str) -> String {
    if source_name.is_empty() {
        String::new()
    } else {
        format!(" {source_name}")
    }
}

/// Where a config was read from (a file name, `<embedded config/sim.toml>`), for the errors
/// found in it after parsing (a pattern set it names, a region outside the frame). Not part of
/// the config's value: the same settings read from two files are equal, and a manifest does not
/// record it.
#[derive(Debug, Clone, Default)]
pub struct ConfigOrigin(String);

impl PartialEq for ConfigOrigin {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// "KEY: MESSAGE", the message alone where it starts with the key already (the settings of a
/// table check themselves and name their full key: "capture.settle_ms must be ..."), and
/// "KEY = VALUE: ..." for a message that starts with "= VALUE".
fn keyed(key: &str, message: &str) -> String {
    if message.starts_with(key) {
        message.to_string()
    } else if message.starts_with("= ") {
        format!("{key} {message}")
    } else {
        format!("{key}: {message}")
    }
}

/// A whole session config file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SessionConfig {
    pub session: SessionSettings,
    pub rig: RigSettings,
    pub camera: CameraSettings,
    pub capture: CaptureSettings,
    /// `skinrig calibrate latency` (not used by a session run).
    pub latency: LatencySettings,
    pub separation: SeparationSettings,
    pub export: ExportSettings,
    pub calibration: CalibrationSettings,
    pub profile: ProfileConfig,
    pub fit: FitConfig,
    pub sim: SimConfig,
    #[serde(skip)]
    pub(crate) origin: ConfigOrigin,
}

impl SessionConfig {
    /// The embedded simulated-rig config.
    pub fn embedded_default() -> Result<Self, ConfigError> {
        Self::from_toml_str(DEFAULT_CONFIG_TOML, "<embedded config/sim.toml>")
    }

    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = crate::io::read_text_limited(path, "config", crate::io::MAX_TEXT_BYTES)
            .map_err(|source| ConfigError::Read {
                path: path.to_path_buf(),
                source,
            })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates. `source_name` appears in every error.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let mut cfg: SessionConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            source_name: source_name.to_string(),
            message: e.to_string(),
        })?;
        cfg.origin = ConfigOrigin(source_name.to_string());
        cfg.validate(source_name)?;
        Ok(cfg)
    }

    /// Where the config was read from (what [`Self::from_toml_str`] was given), empty for a
    /// config built in code or read back from a manifest.
    pub fn origin(&self) -> &str {
        &self.origin.0
    }

    /// An [`ConfigError::Invalid`] for `key` of this config, naming where it came from.
    pub fn invalid(&self, key: impl Into<String>, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            source_name: self.origin().to_string(),
            key: key.into(),
            message: message.into(),
        }
    }

    pub fn validate(&self, source_name: &str) -> Result<(), ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            source_name: source_name.to_string(),
            key: key.to_string(),
            message,
        };
        self.rig
            .window
            .validate()
            .map_err(|m| invalid("rig.window", m))?;
        self.rig
            .camera
            .validate()
            .map_err(|m| invalid("rig.camera", m))?;
        self.rig
            .trigger
            .validate()
            .map_err(|m| invalid("rig.trigger", m))?;
        let s = &self.session;
        if s.pattern_set.trim().is_empty() {
            return Err(invalid("session.pattern_set", "must name a set".into()));
        }
        if !s.blur_half_width_px.is_finite() || s.blur_half_width_px < 0.0 {
            return Err(invalid(
                "session.blur_half_width_px",
                format!("must be ≥ 0, got {}", Num(s.blur_half_width_px)),
            ));
        }
        if let Some(p) = s.pitch_mm_per_px {
            if !p.is_finite() || p <= 0.0 {
                return Err(invalid(
                    "session.pitch_mm_per_px",
                    format!("must be > 0 mm/px, got {}", Num(p)),
                ));
            }
        }
        let e = self.camera.exposure_us;
        if !e.is_finite() || e <= 0.0 {
            return Err(invalid(
                "camera.exposure_us",
                format!("must be > 0 µs, got {}", Num(e)),
            ));
        }
        self.capture.validate().map_err(|m| invalid("capture", m))?;
        self.latency.validate().map_err(|e| match e {
            crate::rig::LatencyError::Setting { key, value, reason } => {
                invalid(&format!("latency.{key}"), format!("= {value}: {reason}"))
            }
            other => invalid("latency", other.to_string()),
        })?;
        if !matches!(
            self.fit.split.as_str(),
            "pattern" | "pattern-ideal" | "total"
        ) {
            return Err(invalid(
                "fit.split",
                format!("{}, got {:?}", SPLIT_CHOICES, self.fit.split),
            ));
        }
        let cal = &self.calibration;
        if !(cal.reflectance.is_finite() && cal.reflectance > 0.0 && cal.reflectance <= 1.0) {
            return Err(invalid(
                "calibration.reflectance",
                format!("must be in (0, 1], got {}", Num(cal.reflectance)),
            ));
        }
        if !(cal.exposure_us.is_finite() && cal.exposure_us > 0.0) {
            return Err(invalid(
                "calibration.exposure_us",
                format!("must be > 0 µs, got {}", Num(cal.exposure_us)),
            ));
        }
        if let Some(e) = cal
            .line_exposures_us
            .iter()
            .find(|e| !(e.is_finite() && **e > cal.exposure_us))
        {
            return Err(invalid(
                "calibration.line_exposures_us",
                format!(
                    "every exposure must be longer than calibration.exposure_us ({} µs), got {}",
                    Num(cal.exposure_us),
                    Num(*e)
                ),
            ));
        }
        let pr = &self.profile;
        if pr.enabled {
            if !cal.white_reference {
                return Err(invalid(
                    "profile.enabled",
                    "the profile is normalised by the white reference: set \
                     calibration.white_reference = true or profile.enabled = false"
                        .into(),
                ));
            }
            if pr.pattern_set.trim().is_empty() {
                return Err(invalid("profile.pattern_set", "must name a set".into()));
            }
            if pr.exposures_us.is_empty() {
                return Err(invalid(
                    "profile.exposures_us",
                    "needs at least one exposure".into(),
                ));
            }
            if let Some(e) = pr
                .exposures_us
                .iter()
                .find(|e| !(e.is_finite() && **e > 0.0))
            {
                return Err(invalid(
                    "profile.exposures_us",
                    format!("every exposure must be > 0 µs, got {}", Num(*e)),
                ));
            }
            if !pr.regions.is_empty() && pr.region_px != ProfileConfig::default().region_px {
                return Err(invalid(
                    "profile.region_px",
                    "is not used with [[profile.regions]]: give each region its region_px".into(),
                ));
            }
            let regions = pr.resolved_regions();
            for (i, r) in regions.iter().enumerate() {
                let [x0, y0, x1, y1] = r.region_px;
                if x0 >= x1 || y0 >= y1 {
                    return Err(invalid(
                        &pr.region_key(i, "region_px"),
                        format!("[{x0}, {y0}, {x1}, {y1}] is empty: needs x0 < x1 and y0 < y1"),
                    ));
                }
                let ok = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
                if r.name.is_empty() || !r.name.chars().all(ok) {
                    return Err(invalid(
                        &pr.region_key(i, "name"),
                        format!(
                            "{:?}: a region name is part of file names: letters, digits, - and _",
                            r.name
                        ),
                    ));
                }
                if let Some(v) = r.mm_per_camera_px.filter(|v| !(v.is_finite() && *v > 0.0)) {
                    return Err(invalid(
                        &pr.region_key(i, "mm_per_camera_px"),
                        format!("must be > 0 mm, got {}", Num(v)),
                    ));
                }
                if regions[..i].iter().any(|o| o.name == r.name) {
                    return Err(invalid(
                        &pr.region_key(i, "name"),
                        format!("{:?} names two regions", r.name),
                    ));
                }
            }
            for (key, v) in [
                ("profile.half_width_mm", Some(pr.half_width_mm)),
                ("profile.bin_mm", pr.bin_mm),
                ("profile.mm_per_camera_px", pr.mm_per_camera_px),
            ] {
                if let Some(v) = v {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(invalid(key, format!("must be > 0 mm, got {}", Num(v))));
                    }
                }
            }
            if !(pr.noise_floor_dn.is_finite() && pr.noise_floor_dn >= 0.0) {
                return Err(invalid(
                    "profile.noise_floor_dn",
                    format!("must be ≥ 0 DN, got {}", Num(pr.noise_floor_dn)),
                ));
            }
        }
        self.separation
            .validate()
            .map_err(|m| invalid("separation", m.to_string()))?;
        self.sim.validate().map_err(|e| match e {
            // The simulator names its keys from its own root; in a session config they sit
            // under [sim].
            SimError::Setting { key, value, reason } => {
                invalid(&format!("sim.{key}"), format!("= {value}: {reason}"))
            }
            other => invalid("sim", other.to_string()),
        })?;
        Ok(())
    }
}

/// The embedded default with one profile region (`profile.region_px`) in place of its list of
/// regions: the base of tests that list regions of their own.
#[cfg(test)]
pub(crate) fn one_region_toml() -> String {
    let text = DEFAULT_CONFIG_TOML;
    let start = text
        .find("[[profile.regions]]")
        .and_then(|i| text[..i].rfind("\n#").map(|j| j + 1))
        .expect("config/sim.toml lists profile regions after a comment");
    let end = text
        .find("\n[fit]")
        .expect("config/sim.toml has a [fit] table");
    format!(
        "{}region_px = [168, 148, 345, 186]\n{}",
        &text[..start],
        &text[end..]
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(extra: &str) -> Result<SessionConfig, ConfigError> {
        SessionConfig::from_toml_str(&format!("{}\n{extra}", one_region_toml()), "test.toml")
    }

    const TWO: &str = "[[profile.regions]]\nname = \"left\"\nregion_px = [10, 20, 30, 40]\n\
                       line_index = 2\n[[profile.regions]]\nname = \"right_2\"\n\
                       region_px = [50, 20, 90, 40]\n";

    #[test]
    fn one_region_without_a_list_and_the_listed_ones_with_their_lines() {
        let embedded = SessionConfig::embedded_default().unwrap();
        let names: Vec<String> = embedded
            .profile
            .resolved_regions()
            .into_iter()
            .map(|r| r.name)
            .collect();
        assert_eq!(names, ["forehead", "cheek", "chin"]);
        let one = SessionConfig::from_toml_str(&one_region_toml(), "one.toml").unwrap();
        let r = one.profile.resolved_regions();
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].name, DEFAULT_REGION_NAME);
        assert_eq!(r[0].region_px, one.profile.region_px);
        assert_eq!(one.profile.line_indices(), [0]);
        let two = parse(TWO).unwrap();
        let r = two.profile.resolved_regions();
        assert_eq!(
            r.iter().map(|r| r.name.as_str()).collect::<Vec<_>>(),
            ["left", "right_2"]
        );
        // The second region takes profile.line_index; the lines are captured in first use.
        assert_eq!(r[1].line_index, Some(0));
        assert_eq!(two.profile.line_indices(), [2, 0]);
    }

    #[test]
    fn the_lsf_bracket_must_lengthen_the_reference_exposure() {
        assert_eq!(
            SessionConfig::embedded_default()
                .unwrap()
                .calibration
                .line_exposures_us,
            [40_000.0]
        );
        for bad in ["[2500]", "[1000, 40000]", "[nan]"] {
            let text = DEFAULT_CONFIG_TOML.replace(
                "line_exposures_us = [40000]",
                &format!("line_exposures_us = {bad}"),
            );
            let e = SessionConfig::from_toml_str(&text, "t")
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("calibration.line_exposures_us") && e.contains("2500 µs"),
                "{bad}: {e}"
            );
        }
        let none =
            DEFAULT_CONFIG_TOML.replace("line_exposures_us = [40000]", "line_exposures_us = []");
        assert!(SessionConfig::from_toml_str(&none, "t").is_ok());
    }

    #[test]
    fn bad_regions_name_their_key() {
        let cases = [
            (
                TWO.replace("right_2", "left"),
                "profile.regions[1].name",
                "names two regions",
            ),
            (
                TWO.replace("right_2", "cheek/left"),
                "profile.regions[1].name",
                "file names",
            ),
            (
                TWO.replace("[50, 20, 90, 40]", "[50, 20, 50, 40]"),
                "profile.regions[1].region_px",
                "is empty",
            ),
        ];
        for (text, key, why) in &cases {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(key) && e.contains(why), "{e}");
        }
        // The one-region key beside a list is refused rather than silently unused.
        let text = one_region_toml().replace(
            "region_px = [168, 148, 345, 186]",
            "region_px = [1, 2, 300, 200]",
        );
        let e = SessionConfig::from_toml_str(&format!("{text}\n{TWO}"), "t")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("profile.region_px") && e.contains("[[profile.regions]]"),
            "{e}"
        );
    }
}
