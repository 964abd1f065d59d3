//! Why a session stops, by whose fault: the config, the pattern set, a device, the capture,
//! the separation, files, the session folder, the operator, the measurement.

use std::path::{Path, PathBuf};

use thiserror::Error;

use super::config::ConfigError;
use crate::io::IoLayerError;
use crate::pattern::PatternError;
use crate::rig::{CaptureError, DeviceError};
use crate::separate::SeparateError;

/// Why a session stopped. Frames captured before the failure stay on disk, listed in the
/// journal and in a manifest marked `incomplete`.
#[derive(Debug, Error)]
pub enum SessionError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Pattern(#[from] PatternError),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error("capture failed after {captured} frames (kept in {dir}): {source}")]
    Capture {
        captured: usize,
        dir: PathBuf,
        #[source]
        source: CaptureError,
    },
    #[error(transparent)]
    Separate(#[from] SeparateError),
    #[error(transparent)]
    Io(#[from] IoLayerError),
    #[error("session folder {0} already holds a session; choose another --out, or continue an interrupted one with `skinrig session --resume`")]
    FolderInUse(PathBuf),
    /// Stopped on request (the control API's abort); the folder can be resumed.
    #[error("stopped: {reason}")]
    Stopped { reason: String },
    /// The folder cannot be resumed, or not with these devices, config or plan.
    #[error("cannot resume {dir}: {message}")]
    Resume { dir: PathBuf, message: String },
    #[error("session {dir}: {message}")]
    Manifest { dir: PathBuf, message: String },
    /// A plan step needs a person at the rig, and nobody did it.
    #[error("operator step: {message}")]
    Operator { message: String },
    /// Albedo calibration or profile measurement failed on the captured frames.
    #[error("measurement: {0}")]
    Fit(#[from] crate::fit::FitError),
    /// A step failed in one of several profile regions.
    #[error("profile region '{region}': {source}")]
    Region {
        region: String,
        #[source]
        source: Box<SessionError>,
    },
}

/// A failed write (or folder creation) at `path`, for `map_err`.
pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> IoLayerError + '_ {
    move |source| IoLayerError::Io {
        path: path.to_path_buf(),
        action: "write",
        source,
    }
}
