//! The camera device trait.

#[cfg(feature = "screen")]
pub mod screen;
pub mod sim;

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

/// What the session asks of the camera.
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

/// What the camera actually accepted (drivers round and clamp); recorded in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcceptedCameraSettings {
    pub exposure_us: f64,
    pub gain_db: f64,
}

/// One delivered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The camera's own delivered-frame counter.
    pub sequence: u64,
    /// The id [`Camera::trigger`] returned for the exposure this frame came from.
    pub trigger_id: u64,
    /// Start of exposure on the rig's clock.
    pub exposure_start_ns: u64,
    pub exposure_us: f64,
    /// Linear digital numbers, black offset included.
    pub image: Image,
}

/// A triggered camera.
pub trait Camera: Send {
    fn info(&self) -> CameraInfo;
    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError>;
    /// Starts one exposure now and returns its trigger id (increasing).
    fn trigger(&mut self) -> Result<u64, DeviceError>;
    /// The next delivered frame, or [`DeviceError::Timeout`] after `timeout_ns`.
    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError>;
    /// A frame with no light on the sensor, where the camera can take one by itself (a
    /// mechanical shutter, the simulator). `Ok(None)`: it can't; cap the lens and capture instead.
    fn dark_frame(&mut self) -> Result<Option<Frame>, DeviceError> {
        Ok(None)
    }
}
