//! The projector device trait.
//!
//! A projector is given its whole pattern sequence once ([`Projector::upload`]) and then shows
//! patterns by index, so that a switch costs one draw and no upload on real hardware.

pub mod sim;
pub mod window;

use serde::{Deserialize, Serialize};

use super::DeviceError;

/// What a projector reports about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProjectorInfo {
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// `None` where the display has no refresh rate (Xvfb, the simulator without one).
    pub refresh_hz: Option<f64>,
    /// Top-left of the projector's output on the desktop, px, where it has one (a window).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_px: Option<[i32; 2]>,
}

/// One pattern as 8-bit drive values, row-major, one byte per projector pixel (grey).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatternRaster {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// When a pattern was handed to the display and when the display reported it presented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Presented {
    pub index: usize,
    pub submitted_ns: u64,
    pub presented_ns: u64,
}

/// A projector: upload once, show by index.
pub trait Projector: Send {
    fn info(&self) -> ProjectorInfo;
    /// Replaces the uploaded pattern list. Every raster must match the projector's size.
    fn upload(&mut self, patterns: &[PatternRaster]) -> Result<(), DeviceError>;
    /// Shows uploaded pattern `index` and returns once the display has presented it (vsync).
    /// What the subject sees may lag further (projector input lag): the capture loop waits the
    /// configured settle latency after `presented_ns`.
    fn show(&mut self, index: usize) -> Result<Presented, DeviceError>;
}

/// Every pattern of `set` as 8-bit drive values at `width` × `height`, exactly as
/// `skinrig patterns render` writes them (the set's gamma table applied).
pub fn rasterise(set: &crate::pattern::PatternSet, width: u32, height: u32) -> Vec<PatternRaster> {
    set.patterns
        .iter()
        .map(|p| PatternRaster {
            name: p.name.clone(),
            width,
            height,
            data: p.render_u8(width, height, &set.gamma),
        })
        .collect()
}

/// Checks that rasters fit a projector, with an error naming the first that doesn't.
pub fn check_rasters(info: &ProjectorInfo, patterns: &[PatternRaster]) -> Result<(), DeviceError> {
    for p in patterns {
        let expected = info.width as usize * info.height as usize;
        if p.width != info.width || p.height != info.height || p.data.len() != expected {
            return Err(DeviceError::Failed {
                device: info.name.clone(),
                reason: format!(
                    "pattern '{}' is {}x{} ({} bytes) but the projector is {}x{}; \
                     render the set at the projector's resolution",
                    p.name,
                    p.width,
                    p.height,
                    p.data.len(),
                    info.width,
                    info.height
                ),
            });
        }
    }
    Ok(())
}
