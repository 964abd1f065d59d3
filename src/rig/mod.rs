//! Devices and the capture loop.
//!
//! Small traits for the two devices a session drives — [`Projector`] and [`Camera`] — plus a
//! [`Clock`] so that the same loop runs in real time on hardware and in virtual time on the
//! simulated rig (no sleeps in tests), and [`capture::capture_pattern`], which shows a pattern,
//! waits for it to settle, triggers, and checks that the frame it receives belongs to it;
//! [`latency::measure_latency`] measures how long that settle must be.
//!
//! Backends: `projector::sim` and `camera::sim` (always built); real backends (window, V4L2,
//! Aravis, serial trigger) sit behind cargo features and, when not built, [`open`] returns
//! [`DeviceError::Unsupported`].

pub mod camera;
pub mod capture;
pub mod clock;
pub mod latency;
pub mod projector;

pub use camera::{AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, Frame};
pub use capture::{capture_dark, capture_pattern, CaptureError, CaptureSettings, CapturedFrame};
pub use clock::{Clock, SystemClock, VirtualClock};
pub use latency::{measure_latency, LatencyError, LatencyReport, LatencySettings, LatencyTrial};
pub use projector::{PatternRaster, Presented, Projector, ProjectorInfo};

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A device failed or misbehaved. The device's fault, not the user's input.
#[derive(Debug, Error)]
pub enum DeviceError {
    #[error("{device}: timed out after {waited_ms:.1} ms waiting for {what}")]
    Timeout {
        device: String,
        what: String,
        waited_ms: f64,
    },
    #[error(
        "{backend} backend is not supported by this build (rebuild with cargo feature `{feature}`)"
    )]
    Unsupported { backend: String, feature: String },
    #[error("{device}: {reason}")]
    Failed { device: String, reason: String },
    #[error("{device}: pattern index {index} is out of range ({count} patterns uploaded)")]
    NoSuchPattern {
        device: String,
        index: usize,
        count: usize,
    },
}

/// Which backends to open. Parsed from the `[rig]` table of a session config.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSettings {
    #[serde(default)]
    pub projector: ProjectorBackend,
    #[serde(default)]
    pub camera: CameraBackend,
}

/// Projector backends known to skinrig.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProjectorBackend {
    #[default]
    Sim,
    /// Full-screen winit + wgpu window (cargo feature `window`).
    Window,
}

/// Camera backends known to skinrig.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraBackend {
    #[default]
    Sim,
    /// Video4Linux2 (cargo feature `v4l2`).
    V4l2,
    /// GenICam through Aravis (cargo feature `aravis`).
    Aravis,
    /// X11 screen grab of the projector window (cargo feature `screen`).
    Screen,
}

/// An opened rig: the two devices and the clock they share.
pub struct Rig {
    pub projector: Box<dyn Projector>,
    pub camera: Box<dyn Camera>,
    pub clock: Arc<dyn Clock>,
    /// Ground truth and true parameters when the rig is simulated.
    pub sim: Option<Arc<crate::sim::SimRig>>,
    /// The simulated world, where the session swaps the subject for the white reference target
    /// (on a real rig the operator does it).
    pub sim_world: Option<camera::sim::SimWorld>,
}

/// Opens the devices a config names. A backend that is not compiled in gives
/// [`DeviceError::Unsupported`].
pub fn open(settings: &RigSettings, sim: &crate::sim::SimConfig) -> Result<Rig, DeviceError> {
    match (settings.projector, settings.camera) {
        (ProjectorBackend::Sim, CameraBackend::Sim) => {
            let world = camera::sim::SimWorld::new(sim)?;
            Ok(Rig {
                projector: Box::new(projector::sim::SimProjector::new(world.clone())),
                camera: Box::new(camera::sim::SimCamera::new(world.clone())),
                clock: world.clock(),
                sim: Some(world.rig()),
                sim_world: Some(world.clone()),
            })
        }
        (ProjectorBackend::Window, _) => Err(DeviceError::Unsupported {
            backend: "window projector".into(),
            feature: "window".into(),
        }),
        (_, CameraBackend::V4l2) => Err(DeviceError::Unsupported {
            backend: "V4L2 camera".into(),
            feature: "v4l2".into(),
        }),
        (_, CameraBackend::Aravis) => Err(DeviceError::Unsupported {
            backend: "Aravis (GenICam) camera".into(),
            feature: "aravis".into(),
        }),
        (_, CameraBackend::Screen) => Err(DeviceError::Unsupported {
            backend: "X11 screen-grab camera".into(),
            feature: "screen".into(),
        }),
    }
}
