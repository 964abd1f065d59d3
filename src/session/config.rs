//! Session configuration: serde structs that only parse and validate.
//!
//! The embedded default (`config/sim.toml`) runs the simulated rig. A user config is read the
//! same way; any table or key it leaves out takes its default, an unknown key is an error.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::io::ExrCompression;
use crate::rig::{CameraSettings, CaptureSettings, RigSettings};
use crate::separate::SeparationSettings;
use crate::sim::{SimConfig, SimError};

/// The embedded default config: the simulated rig.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../config/sim.toml");

/// A config that can't be used. The user's fault: the message names the file and the key.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config {source_name}: {message}")]
    Parse {
        source_name: String,
        message: String,
    },
    #[error("config {source_name}: {key}: {message}")]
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

/// A whole session config file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SessionConfig {
    pub session: SessionSettings,
    pub rig: RigSettings,
    pub camera: CameraSettings,
    pub capture: CaptureSettings,
    pub separation: SeparationSettings,
    pub export: ExportSettings,
    pub sim: SimConfig,
}

impl SessionConfig {
    /// The embedded simulated-rig config.
    pub fn embedded_default() -> Result<Self, ConfigError> {
        Self::from_toml_str(DEFAULT_CONFIG_TOML, "<embedded config/sim.toml>")
    }

    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates. `source_name` appears in every error.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let cfg: SessionConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            source_name: source_name.to_string(),
            message: e.to_string(),
        })?;
        cfg.validate(source_name)?;
        Ok(cfg)
    }

    pub fn validate(&self, source_name: &str) -> Result<(), ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            source_name: source_name.to_string(),
            key: key.to_string(),
            message,
        };
        let s = &self.session;
        if s.pattern_set.trim().is_empty() {
            return Err(invalid("session.pattern_set", "must name a set".into()));
        }
        if !s.blur_half_width_px.is_finite() || s.blur_half_width_px < 0.0 {
            return Err(invalid(
                "session.blur_half_width_px",
                format!("must be ≥ 0, got {}", s.blur_half_width_px),
            ));
        }
        if let Some(p) = s.pitch_mm_per_px {
            if !p.is_finite() || p <= 0.0 {
                return Err(invalid(
                    "session.pitch_mm_per_px",
                    format!("must be > 0 mm/px, got {p}"),
                ));
            }
        }
        let e = self.camera.exposure_us;
        if !e.is_finite() || e <= 0.0 {
            return Err(invalid(
                "camera.exposure_us",
                format!("must be > 0 µs, got {e}"),
            ));
        }
        self.capture.validate().map_err(|m| invalid("capture", m))?;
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
