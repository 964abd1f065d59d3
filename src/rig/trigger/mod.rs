//! Who fires an exposure: the camera's own software trigger, a serial trigger box wired to the
//! camera's trigger input, or nobody (a free-running camera).
//!
//! A [`Trigger`] fires; the [`Camera`] delivers. The capture loop asks the trigger to fire,
//! then matches what the camera delivers by its frame counter and exposure timestamp
//! ([`crate::rig::capture`]). [`open`] builds one from the `[rig.trigger]` table.

#[cfg(feature = "serial")]
pub mod boxsim;
#[cfg(feature = "serial")]
pub mod serial;

use serde::{Deserialize, Serialize};

use super::camera::{Camera, TriggerMode};
use super::clock::Clock;
use super::DeviceError;

/// Trigger kinds known to skinrig (`[rig.trigger] kind`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TriggerKind {
    /// The camera's own software trigger.
    #[default]
    Software,
    /// A serial trigger box (docs/trigger.md) wired to the camera's trigger input (cargo
    /// feature `serial`).
    Serial,
    /// No trigger: the camera runs on its own clock (a webcam), and frames are matched to
    /// patterns by exposure timestamp after the settle time.
    FreeRun,
}

impl std::fmt::Display for TriggerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Software => "software",
            Self::Serial => "serial",
            Self::FreeRun => "free-run",
        })
    }
}

/// The `[rig.trigger]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TriggerSettings {
    pub kind: TriggerKind,
    /// The trigger box's serial port (`kind = "serial"`), e.g. `/dev/ttyACM0`.
    pub port: Option<String>,
    /// Line speed; the protocol's is 115200 (8N1).
    pub baud: u32,
    /// Width of each trigger pulse, µs.
    pub pulse_width_us: u32,
    /// The camera input the box is wired to (GenICam `Line1`, ...): the camera is put in
    /// external trigger mode on this line.
    pub line: String,
    /// How long to wait for each reply of the box.
    pub reply_timeout_ms: f64,
    /// How long to wait for the box's `READY` line after opening the port (opening it may
    /// reset an Arduino-class board).
    pub ready_timeout_ms: f64,
}

impl Default for TriggerSettings {
    fn default() -> Self {
        Self {
            kind: TriggerKind::default(),
            port: None,
            baud: 115_200,
            pulse_width_us: 100,
            line: "Line1".into(),
            reply_timeout_ms: 1000.0,
            ready_timeout_ms: 3000.0,
        }
    }
}

impl TriggerSettings {
    pub fn validate(&self) -> Result<(), String> {
        if self.kind == TriggerKind::Serial && self.port.as_deref().is_none_or(str::is_empty) {
            return Err(
                "rig.trigger.port: kind = \"serial\" needs the box's port, e.g. \
                        port = \"/dev/ttyACM0\""
                    .into(),
            );
        }
        if self.baud == 0 {
            return Err("rig.trigger.baud must be > 0".into());
        }
        if !(1..=1_000_000).contains(&self.pulse_width_us) {
            return Err(format!(
                "rig.trigger.pulse_width_us must be in 1..=1000000 µs, got {}",
                self.pulse_width_us
            ));
        }
        for (key, v) in [
            ("reply_timeout_ms", self.reply_timeout_ms),
            ("ready_timeout_ms", self.ready_timeout_ms),
        ] {
            if !v.is_finite() || v <= 0.0 || v > 600_000.0 {
                return Err(format!(
                    "rig.trigger.{key} must be in (0, 600000] ms, got {}",
                    crate::num::Num(v)
                ));
            }
        }
        if self.line.trim().is_empty() {
            return Err("rig.trigger.line must name the camera's trigger input".into());
        }
        Ok(())
    }

    /// The mode the camera must be put in for this trigger.
    pub fn camera_mode(&self) -> TriggerMode {
        match self.kind {
            TriggerKind::Software => TriggerMode::Software,
            TriggerKind::Serial => TriggerMode::External {
                line: self.line.clone(),
            },
            TriggerKind::FreeRun => TriggerMode::FreeRun,
        }
    }
}

/// How the capture loop tells which frame an exposure produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameMatching {
    /// One frame per fired trigger: the camera's frame counter (new, gaps counted as lost
    /// frames) and an exposure that started after the trigger fired.
    SequenceAndTimestamp,
    /// Free-running camera: the first new frame (by counter) whose exposure started after
    /// the pattern settled. Nothing ties a frame to a trigger.
    TimestampOnly,
}

/// What a trigger is, for the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TriggerInfo {
    pub kind: TriggerKind,
    /// A name for logs ("camera software trigger", "serial box /dev/ttyACM0").
    pub name: String,
    /// What the device said it is (the box's `ID` line), where it says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identity: Option<String>,
    pub matching: FrameMatching,
}

/// One fired exposure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fired {
    /// The trigger's count of this exposure: 1 for the first (the box's pulse counter).
    pub count: u64,
    /// When it was fired, on the rig's clock (before the command went out: the exposure
    /// cannot start earlier).
    pub fired_ns: u64,
}

/// Fires exposures. Three required methods.
pub trait Trigger: Send {
    fn info(&self) -> TriggerInfo;
    /// The mode the camera must be in for this trigger's pulses to start exposures.
    fn camera_mode(&self) -> TriggerMode;
    /// Fires one exposure now. `Ok(None)`: this trigger fires nothing (free-run).
    fn fire(
        &mut self,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
    ) -> Result<Option<Fired>, DeviceError>;
}

/// The camera's own software trigger.
#[derive(Debug, Default)]
pub struct SoftwareTrigger {
    count: u64,
}

impl Trigger for SoftwareTrigger {
    fn info(&self) -> TriggerInfo {
        TriggerInfo {
            kind: TriggerKind::Software,
            name: "camera software trigger".into(),
            identity: None,
            matching: FrameMatching::SequenceAndTimestamp,
        }
    }
    fn camera_mode(&self) -> TriggerMode {
        TriggerMode::Software
    }
    fn fire(
        &mut self,
        camera: &mut dyn Camera,
        clock: &dyn Clock,
    ) -> Result<Option<Fired>, DeviceError> {
        let fired_ns = clock.now_ns();
        camera.software_trigger()?;
        self.count += 1;
        Ok(Some(Fired {
            count: self.count,
            fired_ns,
        }))
    }
}

/// No trigger: the camera free-runs.
#[derive(Debug, Default)]
pub struct FreeRun;

impl Trigger for FreeRun {
    fn info(&self) -> TriggerInfo {
        TriggerInfo {
            kind: TriggerKind::FreeRun,
            name: "free-running camera (no trigger)".into(),
            identity: None,
            matching: FrameMatching::TimestampOnly,
        }
    }
    fn camera_mode(&self) -> TriggerMode {
        TriggerMode::FreeRun
    }
    fn fire(&mut self, _: &mut dyn Camera, _: &dyn Clock) -> Result<Option<Fired>, DeviceError> {
        Ok(None)
    }
}

/// Opens the trigger `settings` name. A serial box is opened, waited for and identified here.
pub fn open(settings: &TriggerSettings) -> Result<Box<dyn Trigger>, DeviceError> {
    settings.validate().map_err(|reason| DeviceError::Config {
        setting: "rig.trigger".into(),
        reason,
    })?;
    match settings.kind {
        TriggerKind::Software => Ok(Box::new(SoftwareTrigger::default())),
        TriggerKind::FreeRun => Ok(Box::new(FreeRun)),
        TriggerKind::Serial => open_serial(settings),
    }
}

#[cfg(feature = "serial")]
fn open_serial(settings: &TriggerSettings) -> Result<Box<dyn Trigger>, DeviceError> {
    Ok(Box::new(serial::SerialTrigger::open(settings)?))
}

#[cfg(not(feature = "serial"))]
fn open_serial(_: &TriggerSettings) -> Result<Box<dyn Trigger>, DeviceError> {
    Err(DeviceError::Unsupported {
        backend: "serial trigger box".into(),
        feature: "serial".into(),
    })
}
