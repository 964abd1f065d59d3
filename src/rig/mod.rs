//! Devices and the capture loop.
//!
//! Small traits for the two devices a session drives — [`Projector`] and [`Camera`] — plus a
//! [`Clock`] so that the same loop runs in real time on hardware and in virtual time on the
//! simulated rig (no sleeps in tests), and [`capture::capture_pattern`], which shows a pattern,
//! waits for it to settle, triggers, and checks that the frame it receives belongs to it;
//! [`latency::measure_latency`] measures how long that settle must be.
//!
//! Backends: `projector::sim` and `camera::sim` (always built); real backends (window, V4L2,
//! Aravis, serial trigger, the X11 screen-grab camera `camera::screen`) sit behind cargo
//! features and, when not built, [`open`] returns [`DeviceError::Unsupported`]. [`xserver`]
//! starts private X servers (Xvfb, Xorg with the dummy driver) for tests and demos.

pub mod camera;
pub mod capture;
pub mod clock;
pub mod latency;
pub mod projector;
pub mod xserver;

pub use camera::{AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, Frame};
pub use capture::{capture_dark, capture_pattern, CaptureError, CaptureSettings, CapturedFrame};
pub use clock::{Clock, SystemClock, VirtualClock};
pub use latency::{measure_latency, LatencyError, LatencyReport, LatencySettings, LatencyTrial};
pub use projector::{PatternRaster, Presented, Projector, ProjectorInfo};

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A device failed or misbehaved (the device's fault), or the rig config asks for devices that
/// cannot work together ([`DeviceError::Config`]).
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
    /// The rig config names devices that cannot work together (the user's setting, caught
    /// before any device opens).
    #[error("rig config: {setting}: {reason}")]
    Config { setting: String, reason: String },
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
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSettings {
    #[serde(default)]
    pub projector: ProjectorBackend,
    #[serde(default)]
    pub camera: CameraBackend,
    /// The projector window (`projector = "window"`).
    #[serde(default)]
    pub window: projector::window::WindowSettings,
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

/// The window projector and the screen-grab camera over its area: the whole capture loop
/// through the real window, with no camera (CI, and checking a display path).
#[cfg(all(feature = "window", feature = "screen"))]
fn open_window_loopback(settings: &RigSettings) -> Result<Rig, DeviceError> {
    let host = projector::window::current_host().ok_or_else(window_host_missing)?;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let projector = host.open_projector(&settings.window, clock.clone(), None)?;
    let m = projector.monitor().clone();
    let rect = camera::screen::ScreenRect {
        x: m.x,
        y: m.y,
        width: m.width,
        height: m.height,
    };
    let camera = camera::screen::ScreenCamera::open(None, rect, 1, clock.clone())?;
    Ok(Rig {
        projector: Box::new(projector),
        camera: Box::new(camera),
        clock,
        sim: None,
        sim_world: None,
    })
}

#[cfg(not(all(feature = "window", feature = "screen")))]
fn open_window_loopback(_settings: &RigSettings) -> Result<Rig, DeviceError> {
    if cfg!(feature = "window") {
        Err(DeviceError::Unsupported {
            backend: "X11 screen-grab camera".into(),
            feature: "screen".into(),
        })
    } else {
        Err(window_host_missing())
    }
}

fn window_host_missing() -> DeviceError {
    if cfg!(feature = "window") {
        DeviceError::Failed {
            device: "projector window".into(),
            reason: "no window host is running: the window projector is opened through \
                     `skinrig` commands (or `rig::projector::window::run_host`)"
                .into(),
        }
    } else {
        DeviceError::Unsupported {
            backend: "window projector".into(),
            feature: "window".into(),
        }
    }
}

/// Whether opening this rig needs the window host running (`run_host`).
pub fn needs_window_host(settings: &RigSettings) -> bool {
    settings.projector == ProjectorBackend::Window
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
        (ProjectorBackend::Window, CameraBackend::Sim) => Err(DeviceError::Config {
            setting: "rig.camera = \"sim\"".into(),
            reason: "the simulated camera sees the simulated projector only; with \
                     rig.projector = \"window\" use a real camera or rig.camera = \"screen\""
                .into(),
        }),
        #[cfg(feature = "screen")]
        (ProjectorBackend::Sim, CameraBackend::Screen) => Err(DeviceError::Config {
            setting: "rig.camera = \"screen\"".into(),
            reason: "the screen camera grabs the window projector's area; set \
                     rig.projector = \"window\""
                .into(),
        }),
        (ProjectorBackend::Window, CameraBackend::Screen) => open_window_loopback(settings),
        (_, CameraBackend::V4l2) => Err(DeviceError::Unsupported {
            backend: "V4L2 camera".into(),
            feature: "v4l2".into(),
        }),
        (_, CameraBackend::Aravis) => Err(DeviceError::Unsupported {
            backend: "Aravis (GenICam) camera".into(),
            feature: "aravis".into(),
        }),
        // With the feature on, (Sim, Screen) is refused above and (Window, _) is the window's.
        #[cfg(not(feature = "screen"))]
        (_, CameraBackend::Screen) => Err(DeviceError::Unsupported {
            backend: "X11 screen-grab camera".into(),
            feature: "screen".into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn screen_camera_without_the_window_projector_is_refused() {
        let settings = RigSettings {
            projector: ProjectorBackend::Sim,
            camera: CameraBackend::Screen,
            ..RigSettings::default()
        };
        let err = open(&settings, &crate::sim::SimConfig::default())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        if cfg!(feature = "screen") {
            assert!(err.contains("rig.projector = \"window\""), "{err}");
        } else {
            assert!(err.contains("feature `screen`"), "{err}");
        }
    }
}
