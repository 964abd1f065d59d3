//! The camera device trait.
//!
//! Who *fires* an exposure is separate from who *delivers* the frame: a camera is put into a
//! [`TriggerMode`] once, and then either its own software trigger, a pulse on its trigger input
//! (a serial trigger box, [`crate::rig::trigger`]) or its own free-running clock starts each
//! exposure. The capture loop ([`crate::rig::capture`]) matches delivered frames to the patterns
//! by the camera's frame counter and the exposure's timestamp.

#[cfg(feature = "aravis")]
pub mod aravis;
#[cfg(feature = "nokhwa")]
pub mod nokhwa;
#[cfg(any(feature = "v4l2", feature = "nokhwa"))]
pub mod pixels;
#[cfg(feature = "screen")]
pub mod screen;
pub mod sim;
#[cfg(feature = "v4l2")]
pub mod v4l2;

use serde::{Deserialize, Serialize};

use super::DeviceError;
use crate::image::Image;

/// What a camera reports about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub bit_depth: u32,
}

/// What the session asks of the camera (the `[camera]` table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSettings {
    pub exposure_us: f64,
    pub gain_db: f64,
}

impl Default for CameraSettings {
    fn default() -> Self {
        Self {
            exposure_us: 10_000.0,
            gain_db: 0.0,
        }
    }
}

impl CameraSettings {
    /// For a camera whose gain is in device units (V4L2, nokhwa): `exposure_us` must be a
    /// positive number of µs and `gain_db` 0, the gain being set by name in `[rig.camera]
    /// controls` instead. `backend` names whose units they are; `gain_hint` is appended to
    /// the error (the device's gain range, say).
    pub fn check_device_units(
        &self,
        backend: &str,
        device: &str,
        gain_hint: &str,
    ) -> Result<(), DeviceError> {
        if self.gain_db != 0.0 {
            return Err(DeviceError::Config {
                setting: "camera.gain_db".into(),
                reason: format!(
                    "{backend} gain is in device units, not dB, so {} dB cannot be set on {device}: leave gain_db at 0 and set [rig.camera] controls.gain{gain_hint}",
                    self.gain_db
                ),
            });
        }
        if !(self.exposure_us.is_finite() && self.exposure_us > 0.0) {
            return Err(DeviceError::Config {
                setting: "camera.exposure_us".into(),
                reason: format!(
                    "must be a positive number of µs, got {}",
                    crate::num::Num(self.exposure_us)
                ),
            });
        }
        Ok(())
    }
}

/// `v4l2-ctl`'s name for a control label: lower case, every run of characters that are not
/// ASCII letters or digits becomes one `_`, none at either end (`Gain, Automatic` →
/// `gain_automatic`). Applied to user keys too, so `Gain Automatic` and `GAIN-AUTOMATIC` match.
pub fn control_name(label: &str) -> String {
    let mut out = String::with_capacity(label.len());
    let mut gap = false;
    for c in label.chars() {
        if c.is_ascii_alphanumeric() {
            if gap && !out.is_empty() {
                out.push('_');
            }
            gap = false;
            out.push(c.to_ascii_lowercase());
        } else {
            gap = true;
        }
    }
    out
}

/// One setting as the device took it: what was asked, what it reads back, or why it is absent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceSetting {
    /// The device's own name for it (`gain`, `ExposureTimeAbs`, `pixel_format`, ...).
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub requested: Option<String>,
    /// The value read back from the device after setting it; `None` where it has no such
    /// setting or would not report one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accepted: Option<String>,
    /// Why it differs or is missing ("the device has no exposure control", "rounded", ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl DeviceSetting {
    pub fn new(name: &str, requested: Option<String>, accepted: Option<String>) -> Self {
        Self {
            name: name.to_string(),
            requested,
            accepted,
            note: None,
        }
    }

    pub fn with_note(mut self, note: impl Into<String>) -> Self {
        self.note = Some(note.into());
        self
    }
}

/// What the camera actually accepted (drivers round and clamp); recorded in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcceptedCameraSettings {
    /// The exposure in effect. A camera without an exposure control reports its frame
    /// interval here and says so in `settings`.
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Everything else the device was asked and read back: format, size, frame rate, each
    /// control, the controls it lacks, the conversion applied to its pixels.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub settings: Vec<DeviceSetting>,
}

impl AcceptedCameraSettings {
    pub fn new(exposure_us: f64, gain_db: f64) -> Self {
        Self {
            exposure_us,
            gain_db,
            settings: Vec::new(),
        }
    }
}

/// How the camera's exposures start.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "mode")]
pub enum TriggerMode {
    /// [`Camera::software_trigger`] starts one exposure.
    Software,
    /// A pulse on the camera's trigger input `line` (e.g. GenICam `Line1`) starts one
    /// exposure; something else (a serial trigger box) sends the pulses.
    External { line: String },
    /// The camera runs on its own clock; frames are matched to patterns by timestamp.
    FreeRun,
}

impl std::fmt::Display for TriggerMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Software => f.write_str("software"),
            Self::External { line } => write!(f, "external ({line})"),
            Self::FreeRun => f.write_str("free-run"),
        }
    }
}

/// Which instant a frame's device timestamp marks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimestampKind {
    /// Start of exposure (the simulator, GenICam's exposure-start stamp, V4L2 SOE).
    #[default]
    StartOfExposure,
    /// End of frame, as most V4L2 drivers stamp: the start is estimated by subtracting the
    /// exposure (or the frame interval).
    EndOfFrame,
    /// The host's receive time (no device stamp): the start is estimated the same way.
    HostReceive,
}

/// One delivered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The camera's own frame counter (V4L2 buffer sequence, GenICam frame id, the
    /// simulator's exposure count): one step per exposure, so a gap is a frame lost in the
    /// camera or driver and a repeat is a re-delivered buffer.
    pub sequence: u64,
    /// Start of exposure on the rig's clock (estimated where the device stamps another
    /// instant; see `timestamp`).
    pub exposure_start_ns: u64,
    pub exposure_us: f64,
    /// What the device's timestamp marks.
    pub timestamp: TimestampKind,
    /// Linear digital numbers, black offset included.
    pub image: Image,
}

/// A camera. Five required methods; see the module notes for the trigger model.
pub trait Camera: Send {
    fn info(&self) -> CameraInfo;
    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError>;
    /// Puts the camera in `mode` and starts delivering frames. A mode the camera cannot do is
    /// [`DeviceError::Config`] naming the camera and the mode.
    fn set_trigger_mode(&mut self, mode: &TriggerMode) -> Result<(), DeviceError>;
    /// Starts one exposure now ([`TriggerMode::Software`]).
    fn software_trigger(&mut self) -> Result<(), DeviceError>;
    /// The next delivered frame, or [`DeviceError::Timeout`] after `timeout_ns`.
    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError>;
    /// A frame with no light on the sensor, where the camera can take one by itself (a
    /// mechanical shutter, the simulator). `Ok(None)`: it can't; cap the lens and capture instead.
    fn dark_frame(&mut self) -> Result<Option<Frame>, DeviceError> {
        Ok(None)
    }
    /// How much earlier than the true start a frame's `exposure_start_ns` may lie: 0 for a
    /// start-of-exposure stamp; for a stamp estimated from the frame's arrival (less the
    /// exposure and a transfer margin), the exposure plus that margin. The capture loop
    /// widens the "exposed after the trigger" check by it, so such a frame is checked only
    /// for having *arrived* after its trigger.
    fn timestamp_uncertainty_ns(&self) -> u64 {
        0
    }
    /// A resumed session goes on capturing after the frame whose counter was
    /// `last_sequence` (the journal's last). A real camera counts on by itself and ignores
    /// this; the simulated camera restarts its counter there, and with it its noise streams
    /// and fault plan, so that a resumed session captures what the uninterrupted one would.
    fn continue_after(&mut self, last_sequence: u64) {
        let _ = last_sequence;
    }
    /// The stream's counters where the camera keeps any (GenICam: completed, failed and
    /// underrun buffers, missing and resent packets), by the device's names.
    fn stream_stats(&self) -> std::collections::BTreeMap<String, u64> {
        std::collections::BTreeMap::new()
    }
}

/// The error for a trigger mode a camera cannot do.
pub fn unsupported_mode(camera: &str, mode: &TriggerMode, why: &str) -> DeviceError {
    DeviceError::Config {
        setting: format!("rig.trigger ({mode})"),
        reason: format!("{camera} cannot be triggered this way: {why}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_names_take_v4l2_ctl_spelling() {
        assert_eq!(control_name("Gain, Automatic"), "gain_automatic");
        assert_eq!(
            control_name("Percentage of Dropped Buffers"),
            "percentage_of_dropped_buffers"
        );
        assert_eq!(
            control_name("Exposure Time, Absolute"),
            "exposure_time_absolute"
        );
        assert_eq!(
            control_name("  Inject VIDIOC_STREAMON Error "),
            "inject_vidioc_streamon_error"
        );
        assert_eq!(control_name("U8 2x3x4x5 Array"), "u8_2x3x4x5_array");
        assert_eq!(control_name("gain-automatic"), "gain_automatic");
    }

    #[test]
    fn device_unit_cameras_refuse_db_gain_and_bad_exposures() {
        let ok = CameraSettings::default();
        assert!(ok.check_device_units("V4L2", "/dev/video0", "").is_ok());
        let gain = CameraSettings {
            gain_db: 3.0,
            ..ok.clone()
        };
        let e = gain
            .check_device_units("V4L2", "/dev/video0", " (gain 0..255)")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("camera.gain_db") && e.contains("/dev/video0") && e.contains("0..255"),
            "{e}"
        );
        for bad in [0.0, -5.0, f64::NAN, f64::INFINITY] {
            let s = CameraSettings {
                exposure_us: bad,
                ..ok.clone()
            };
            let e = s.check_device_units("nokhwa", "nokhwa:0", "").unwrap_err();
            assert!(e.to_string().contains("camera.exposure_us"), "{e}");
        }
    }
}
