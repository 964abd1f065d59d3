//! Devices and the capture loop.
//!
//! Small traits for the devices a session drives — [`Projector`], [`Camera`] and [`Trigger`]
//! (who fires an exposure is separate from who delivers the frame) — plus a [`Clock`] so that
//! the same loop runs in real time on hardware and in virtual time on the simulated rig (no
//! sleeps in tests), and [`capture::capture_pattern`], which shows a pattern, waits for it to
//! settle, fires, and checks by frame counter and exposure timestamp that the frame it
//! receives belongs to it; [`latency::measure_latency`] measures how long that settle must be.
//!
//! Backends: `projector::sim` and `camera::sim` (always built; opened by
//! [`camera::sim::open_rig`] from the simulator's config, and the only backend with
//! [`GroundTruth`]); real backends (window, V4L2, Aravis, serial trigger, the X11
//! screen-grab camera `camera::screen`) sit behind cargo features and, when not built,
//! [`open`] returns [`DeviceError::Unsupported`]. [`xserver`] starts private X servers (Xvfb,
//! Xorg with the dummy driver) for tests and demos.

pub mod camera;
pub mod capture;
pub mod clock;
pub mod latency;
pub mod projector;
pub mod trigger;
pub mod xserver;

pub use camera::{
    AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, DeviceSetting, Frame,
    TimestampKind, TriggerMode,
};
pub use capture::{
    capture_dark, capture_pattern, CaptureError, CaptureSettings, CapturedFrame, FrameTracker,
};
pub use clock::{Clock, SystemClock, VirtualClock};
pub use latency::{measure_latency, LatencyError, LatencyReport, LatencySettings, LatencyTrial};
pub use projector::{PatternRaster, Presented, Projector, ProjectorInfo};
pub use trigger::{Fired, FrameMatching, Trigger, TriggerInfo, TriggerKind, TriggerSettings};

use std::collections::BTreeMap;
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
    /// The device went away (unplugged, powered off, the driver disconnected it): nothing
    /// more will come from it this session.
    #[error("{device}: disconnected: {reason}")]
    Disconnected { device: String, reason: String },
    #[error("{device}: pattern index {index} is out of range ({count} patterns uploaded)")]
    NoSuchPattern {
        device: String,
        index: usize,
        count: usize,
    },
}

impl DeviceError {
    pub fn failed(device: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Failed {
            device: device.into(),
            reason: reason.into(),
        }
    }
}

/// Which backends to open. Parsed from the `[rig]` table of a session config.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSettings {
    #[serde(default)]
    pub projector: ProjectorBackend,
    /// Which camera and how to open it: `camera = "v4l2"`, or a `[rig.camera]` table with
    /// `kind` and the device settings.
    #[serde(default, deserialize_with = "camera_config")]
    pub camera: CameraConfig,
    /// The projector window (`projector = "window"`).
    #[serde(default)]
    pub window: projector::window::WindowSettings,
    /// Who fires each exposure (`[rig.trigger]`).
    #[serde(default)]
    pub trigger: TriggerSettings,
}

/// The `[rig.camera]` table: which camera device, and how the driver is to run it. The
/// exposure and gain the session asks for are in `[camera]`. `camera = "v4l2"` is short for a
/// table with only `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub kind: CameraBackend,
    /// V4L2: the device node (`/dev/video0`). Aravis: the device id as `skinrig cameras`
    /// lists it (`Aravis-Fake-GV01`), a serial number or an IP address.
    /// `None`: the first camera found.
    pub device: Option<String>,
    /// V4L2 fourcc (`GREY`, `Y16`, `YUYV`, `MJPG`) or GenICam `PixelFormat` (`Mono8`,
    /// `Mono16`). `None`: what the device is set to.
    pub pixel_format: Option<String>,
    pub width: Option<u32>,
    pub height: Option<u32>,
    /// Frame rate to ask for (free-running cameras, and the V4L2 frame interval that caps
    /// the exposure).
    pub frame_rate_hz: Option<f64>,
    /// Driver buffers to stream with (2–32).
    pub buffers: u32,
    /// GigE Vision packet size, bytes; `None`: the camera's.
    pub packet_size: Option<u32>,
    /// Device controls to set by name after the standard ones (a V4L2 control name as
    /// `v4l2-ctl -l` prints it, or a GenICam integer feature), each read back and recorded.
    pub controls: BTreeMap<String, i64>,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            kind: CameraBackend::default(),
            device: None,
            pixel_format: None,
            width: None,
            height: None,
            frame_rate_hz: None,
            buffers: 4,
            packet_size: None,
            controls: BTreeMap::new(),
        }
    }
}

impl From<CameraBackend> for CameraConfig {
    fn from(kind: CameraBackend) -> Self {
        Self {
            kind,
            ..Self::default()
        }
    }
}

/// `camera = "v4l2"` or a `[rig.camera]` table.
fn camera_config<'de, D: serde::Deserializer<'de>>(d: D) -> Result<CameraConfig, D::Error> {
    struct V;
    impl<'de> serde::de::Visitor<'de> for V {
        type Value = CameraConfig;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str(
                "a camera kind (\"sim\", \"v4l2\", \"aravis\", \"nokhwa\", \"screen\") or a [rig.camera] table",
            )
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<CameraConfig, E> {
            CameraBackend::deserialize(serde::de::value::StrDeserializer::<E>::new(v))
                .map(CameraConfig::from)
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<CameraConfig, A::Error> {
            CameraConfig::deserialize(serde::de::value::MapAccessDeserializer::new(map))
        }
    }
    d.deserialize_any(V)
}

impl CameraConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(2..=32).contains(&self.buffers) {
            return Err(format!(
                "rig.camera.buffers must be in 2..=32, got {}",
                self.buffers
            ));
        }
        for (key, v) in [("width", self.width), ("height", self.height)] {
            if v.is_some_and(|v| v == 0 || v > 65_536) {
                return Err(format!("rig.camera.{key} must be in 1..=65536, got {v:?}"));
            }
        }
        if let Some(f) = self.frame_rate_hz {
            if !f.is_finite() || f <= 0.0 || f > 100_000.0 {
                return Err(format!(
                    "rig.camera.frame_rate_hz must be in (0, 100000], got {}",
                    crate::num::Num(f)
                ));
            }
        }
        if let Some(p) = self.packet_size {
            if !(576..=16_384).contains(&p) {
                return Err(format!(
                    "rig.camera.packet_size must be in 576..=16384 bytes, got {p}"
                ));
            }
        }
        Ok(())
    }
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
    /// Webcams through nokhwa (cargo feature `nokhwa`): free-run only, the fallback where
    /// V4L2 and Aravis are not available.
    Nokhwa,
}

impl std::fmt::Display for CameraBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Sim => "sim",
            Self::V4l2 => "v4l2",
            Self::Aravis => "aravis",
            Self::Screen => "screen",
            Self::Nokhwa => "nokhwa",
        })
    }
}

/// The ground truth of a simulated rig: what the session scores its results against. Only
/// the simulated backend has one.
pub trait GroundTruth: Send + Sync {
    fn simulator(&self) -> Arc<crate::sim::SimRig>;
}

/// What the operator does between captures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "action")]
pub enum OperatorAction {
    /// Put the white diffuse reference target where the subject was.
    PlaceWhiteReference { reflectance: f64 },
    /// Take the target away again.
    RemoveWhiteReference,
}

/// Whoever changes what stands in front of the rig: a person at a real rig, the simulator on
/// the simulated one.
pub trait Operator: Send {
    /// Does `action` (or has it done) and returns once it is done.
    fn perform(&mut self, action: OperatorAction, message: &str) -> Result<(), DeviceError>;
}

/// An operator that cannot be asked (no terminal): every step is an error that says what was
/// needed.
#[derive(Debug, Default)]
pub struct NoOperator;

impl Operator for NoOperator {
    fn perform(&mut self, _: OperatorAction, message: &str) -> Result<(), DeviceError> {
        Err(DeviceError::Config {
            setting: "calibration.white_reference".into(),
            reason: format!(
                "this step needs the operator ({message}) and nobody can be asked here: run \
                 `skinrig session` on a terminal, or set calibration.white_reference = false"
            ),
        })
    }
}

/// An opened rig: the devices, the clock they share, and the capture loop's record of the
/// camera's frame counter.
pub struct Rig {
    pub projector: Box<dyn Projector>,
    pub camera: Box<dyn Camera>,
    pub trigger: Box<dyn Trigger>,
    pub clock: Arc<dyn Clock>,
    pub frames: FrameTracker,
    pub operator: Box<dyn Operator>,
    /// Ground truth, where the rig is simulated.
    pub truth: Option<Arc<dyn GroundTruth>>,
}

impl Rig {
    /// A rig of these devices with nobody to ask for operator steps and no ground truth. The
    /// camera is put into the trigger's mode.
    pub fn new(
        projector: Box<dyn Projector>,
        mut camera: Box<dyn Camera>,
        trigger: Box<dyn Trigger>,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, DeviceError> {
        camera.set_trigger_mode(&trigger.camera_mode())?;
        Ok(Self {
            projector,
            camera,
            trigger,
            clock,
            frames: FrameTracker::default(),
            operator: Box::new(NoOperator),
            truth: None,
        })
    }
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
    let trigger = trigger::open(&settings.trigger)?;
    Rig::new(Box::new(projector), Box::new(camera), trigger, clock)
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

/// [`DeviceError::Unsupported`] where `kind`'s backend is not in this build.
pub fn camera_built(kind: CameraBackend) -> Result<(), DeviceError> {
    let (built, backend, feature) = match kind {
        CameraBackend::V4l2 => (cfg!(feature = "v4l2"), "V4L2 camera", "v4l2"),
        CameraBackend::Aravis => (
            cfg!(feature = "aravis"),
            "Aravis (GenICam) camera",
            "aravis",
        ),
        CameraBackend::Screen => (cfg!(feature = "screen"), "X11 screen-grab camera", "screen"),
        CameraBackend::Nokhwa => (cfg!(feature = "nokhwa"), "nokhwa camera", "nokhwa"),
        CameraBackend::Sim => (true, "", ""),
    };
    if built {
        Ok(())
    } else {
        Err(DeviceError::Unsupported {
            backend: backend.into(),
            feature: feature.into(),
        })
    }
}

/// Opens the real camera `settings` names (not `sim` or `screen`, which belong to their
/// projectors). A backend that is not compiled in gives [`DeviceError::Unsupported`].
pub fn open_camera(
    settings: &CameraConfig,
    clock: Arc<dyn Clock>,
) -> Result<Box<dyn Camera>, DeviceError> {
    settings.validate().map_err(|reason| DeviceError::Config {
        setting: "rig.camera".into(),
        reason,
    })?;
    camera_built(settings.kind)?;
    let _ = &clock;
    let backend = settings.kind;
    match backend {
        #[cfg(feature = "v4l2")]
        CameraBackend::V4l2 => Ok(Box::new(camera::v4l2::V4l2Camera::open(settings, clock)?)),
        #[cfg(feature = "aravis")]
        CameraBackend::Aravis => Ok(Box::new(camera::aravis::AravisCamera::open(
            settings, clock,
        )?)),
        // Not built: refused by `camera_built` above.
        #[cfg(not(feature = "v4l2"))]
        CameraBackend::V4l2 => Err(DeviceError::Unsupported {
            backend: backend.to_string(),
            feature: backend.to_string(),
        }),
        #[cfg(not(feature = "aravis"))]
        CameraBackend::Aravis => Err(DeviceError::Unsupported {
            backend: backend.to_string(),
            feature: backend.to_string(),
        }),
        #[cfg(feature = "nokhwa")]
        CameraBackend::Nokhwa => Ok(Box::new(camera::nokhwa::NokhwaCamera::open(
            settings, clock,
        )?)),
        #[cfg(not(feature = "nokhwa"))]
        CameraBackend::Nokhwa => Err(DeviceError::Unsupported {
            backend: backend.to_string(),
            feature: backend.to_string(),
        }),
        CameraBackend::Sim | CameraBackend::Screen => Err(DeviceError::Config {
            setting: format!("rig.camera = \"{backend}\""),
            reason: "this camera is opened together with its projector, not on its own".into(),
        }),
    }
}

/// Opens the devices a config names. The simulated rig is opened from the simulator's own
/// config by [`camera::sim::open_rig`]; here `sim` is refused. A backend that is not compiled
/// in gives [`DeviceError::Unsupported`].
pub fn open(settings: &RigSettings) -> Result<Rig, DeviceError> {
    // A backend missing from the build is the first thing to say: no other setting helps.
    camera_built(settings.camera.kind)?;
    settings
        .trigger
        .validate()
        .map_err(|reason| DeviceError::Config {
            setting: "rig.trigger".into(),
            reason,
        })?;
    match (settings.projector, settings.camera.kind) {
        (_, CameraBackend::Sim) | (ProjectorBackend::Sim, _) => Err(DeviceError::Config {
            setting: format!(
                "rig.projector = \"{}\", rig.camera = \"{}\"",
                match settings.projector {
                    ProjectorBackend::Sim => "sim",
                    ProjectorBackend::Window => "window",
                },
                settings.camera.kind
            ),
            reason: "the simulated camera sees the simulated projector only and the \
                     simulated projector lights no real subject: use both (rig.projector = \
                     rig.camera = \"sim\"), or the window with a real camera or \
                     rig.camera = \"screen\""
                .into(),
        }),
        (ProjectorBackend::Window, CameraBackend::Screen) => open_window_loopback(settings),
        (ProjectorBackend::Window, _) => open_window_with_camera(settings),
    }
}

#[cfg(feature = "window")]
fn open_window_with_camera(settings: &RigSettings) -> Result<Rig, DeviceError> {
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    // Open the camera before the window goes full-screen: a missing camera is the commoner
    // mistake, and its error should not hide behind a blank projector.
    let camera = open_camera(&settings.camera, clock.clone())?;
    let trigger = trigger::open(&settings.trigger)?;
    let host = projector::window::current_host().ok_or_else(window_host_missing)?;
    let projector = host.open_projector(&settings.window, clock.clone(), None)?;
    Rig::new(Box::new(projector), camera, trigger, clock)
}

#[cfg(not(feature = "window"))]
fn open_window_with_camera(_: &RigSettings) -> Result<Rig, DeviceError> {
    Err(window_host_missing())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn screen_camera_without_the_window_projector_is_refused() {
        let settings = RigSettings {
            projector: ProjectorBackend::Sim,
            camera: CameraBackend::Screen.into(),
            ..RigSettings::default()
        };
        let err = open(&settings)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        // A build without the screen camera says that first: no other setting helps.
        let want = if cfg!(feature = "screen") {
            "rig.projector = \"sim\""
        } else {
            "cargo feature `screen`"
        };
        assert!(err.contains(want), "{err}");
    }

    #[test]
    fn the_camera_is_a_kind_or_a_table() {
        let short: RigSettings = toml::from_str("camera = \"v4l2\"").unwrap();
        assert_eq!(short.camera, CameraConfig::from(CameraBackend::V4l2));
        let table: RigSettings = toml::from_str(
            "[camera]\nkind = \"aravis\"\ndevice = \"Aravis-Fake-GV01\"\nbuffers = 8\n\
             [camera.controls]\nGevSCPD = 1000\n",
        )
        .unwrap();
        assert_eq!(table.camera.kind, CameraBackend::Aravis);
        assert_eq!(table.camera.device.as_deref(), Some("Aravis-Fake-GV01"));
        assert_eq!(table.camera.buffers, 8);
        assert_eq!(table.camera.controls.get("GevSCPD"), Some(&1000));
        // What it writes reads back.
        let again: RigSettings = toml::from_str(&toml::to_string(&table).unwrap()).unwrap();
        assert_eq!(again, table);
        for (bad, needle) in [
            ("camera = \"gphoto\"", "gphoto"),
            ("[camera]\nkind = \"v4l2\"\nexposure = 3\n", "exposure"),
        ] {
            let e = toml::from_str::<RigSettings>(bad).unwrap_err().to_string();
            assert!(e.contains(needle), "{bad}: {e}");
        }
    }

    #[test]
    fn a_backend_not_built_says_which_feature_builds_it() {
        for (kind, feature, built) in [
            (CameraBackend::V4l2, "v4l2", cfg!(feature = "v4l2")),
            (CameraBackend::Aravis, "aravis", cfg!(feature = "aravis")),
            (CameraBackend::Nokhwa, "nokhwa", cfg!(feature = "nokhwa")),
        ] {
            if built {
                assert!(camera_built(kind).is_ok());
                continue;
            }
            let cfg = CameraConfig::from(kind);
            let e = open_camera(&cfg, Arc::new(SystemClock::new()))
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.contains(&format!("cargo feature `{feature}`")), "{e}");
        }
    }
}
