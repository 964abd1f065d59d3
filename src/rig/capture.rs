//! The capture loop: show a pattern, wait for it to settle, trigger, and make sure the frame
//! that comes back was exposed for this pattern.
//!
//! A frame is accepted only if its trigger id is the one this attempt fired and its exposure
//! started at least the settle latency after the pattern was presented. Older trigger ids are
//! stale buffers (drained and logged); a missing frame (timeout) is a drop and the trigger is
//! retried, up to `max_retries` times, after which the loop fails with an error naming the
//! pattern and every attempt's fate.

use serde::{Deserialize, Serialize};
use thiserror::Error;
use tracing::warn;

use super::clock::{ms_to_ns, Clock};
use super::{Camera, DeviceError, Frame, Presented, Projector};

/// Timing and retry policy of the loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureSettings {
    /// Time from "presented" to trigger: covers the projector's input lag, with margin.
    pub settle_ms: f64,
    /// How long to wait for a frame after a trigger, beyond the exposure time.
    pub receive_timeout_ms: f64,
    /// Extra attempts per pattern after a dropped or mismatched frame.
    pub max_retries: u32,
}

impl Default for CaptureSettings {
    fn default() -> Self {
        Self {
            settle_ms: 150.0,
            receive_timeout_ms: 500.0,
            max_retries: 3,
        }
    }
}

impl CaptureSettings {
    pub fn validate(&self) -> Result<(), String> {
        if !self.settle_ms.is_finite() || self.settle_ms < 0.0 {
            return Err(format!(
                "capture.settle_ms must be ≥ 0 ms, got {}",
                self.settle_ms
            ));
        }
        if !self.receive_timeout_ms.is_finite() || self.receive_timeout_ms <= 0.0 {
            return Err(format!(
                "capture.receive_timeout_ms must be > 0 ms, got {}",
                self.receive_timeout_ms
            ));
        }
        if self.max_retries > 100 {
            return Err(format!(
                "capture.max_retries must be ≤ 100, got {}",
                self.max_retries
            ));
        }
        Ok(())
    }
}

/// A frame accepted for a pattern, with its timing evidence.
#[derive(Debug, Clone)]
pub struct CapturedFrame {
    pub pattern_index: usize,
    pub presented: Presented,
    pub triggered_ns: u64,
    /// 0 for the first try.
    pub attempt: u32,
    /// Stale buffers drained and drops seen before this frame was accepted.
    pub stale_frames: u32,
    pub dropped_frames: u32,
    pub frame: Frame,
}

/// Why capturing one pattern failed.
#[derive(Debug, Error)]
pub enum CaptureError {
    #[error("pattern {pattern_index} ('{pattern}'): no valid frame after {attempts} attempts ({history})")]
    Exhausted {
        pattern_index: usize,
        pattern: String,
        attempts: u32,
        history: String,
    },
    #[error("pattern {pattern_index} ('{pattern}'): {source}")]
    Device {
        pattern_index: usize,
        pattern: String,
        #[source]
        source: DeviceError,
    },
    #[error("dark frame: {0}")]
    Dark(#[source] DeviceError),
}

/// Shows `pattern_index`, waits `settle_ms`, triggers and returns the matching frame.
pub fn capture_pattern(
    projector: &mut dyn Projector,
    camera: &mut dyn Camera,
    clock: &dyn Clock,
    pattern_index: usize,
    pattern_name: &str,
    exposure_us: f64,
    settings: &CaptureSettings,
) -> Result<CapturedFrame, CaptureError> {
    let device_err = |source| CaptureError::Device {
        pattern_index,
        pattern: pattern_name.to_string(),
        source,
    };
    let settle_ns = ms_to_ns(settings.settle_ms);
    let timeout_ns = ms_to_ns(settings.receive_timeout_ms) + ms_to_ns(exposure_us / 1e3);
    let presented = projector.show(pattern_index).map_err(device_err)?;
    let earliest_exposure_ns = presented.presented_ns.saturating_add(settle_ns);
    let mut history = Vec::new();
    let (mut stale, mut dropped) = (0u32, 0u32);
    for attempt in 0..=settings.max_retries {
        clock.sleep_until_ns(earliest_exposure_ns);
        let triggered_ns = clock.now_ns();
        let trigger_id = camera.trigger().map_err(device_err)?;
        // Drain until this trigger's frame, a timeout, or something from the future.
        let outcome = loop {
            match camera.receive(timeout_ns) {
                Ok(frame) if frame.trigger_id < trigger_id => {
                    stale += 1;
                    warn!(
                        pattern = pattern_name,
                        got = frame.trigger_id,
                        expected = trigger_id,
                        "discarding stale frame"
                    );
                    history.push(format!("stale frame of trigger {}", frame.trigger_id));
                }
                Ok(frame) if frame.trigger_id > trigger_id => {
                    break Err(format!(
                        "frame of trigger {} arrived for trigger {trigger_id}",
                        frame.trigger_id
                    ));
                }
                Ok(frame) if frame.exposure_start_ns < earliest_exposure_ns => {
                    break Err(format!(
                        "exposure started {:.3} ms before the pattern settled",
                        (earliest_exposure_ns - frame.exposure_start_ns) as f64 / 1e6
                    ));
                }
                Ok(frame) => break Ok(frame),
                Err(DeviceError::Timeout { waited_ms, .. }) => {
                    dropped += 1;
                    break Err(format!("dropped (no frame in {waited_ms:.0} ms)"));
                }
                Err(e) => return Err(device_err(e)),
            }
        };
        match outcome {
            Ok(frame) => {
                return Ok(CapturedFrame {
                    pattern_index,
                    presented,
                    triggered_ns,
                    attempt,
                    stale_frames: stale,
                    dropped_frames: dropped,
                    frame,
                })
            }
            Err(why) => {
                warn!(pattern = pattern_name, attempt, reason = %why, "retrying capture");
                history.push(format!("attempt {attempt}: {why}"));
            }
        }
    }
    Err(CaptureError::Exhausted {
        pattern_index,
        pattern: pattern_name.to_string(),
        attempts: settings.max_retries + 1,
        history: history.join("; "),
    })
}

/// A dark frame from the camera, if it can take one itself.
pub fn capture_dark(camera: &mut dyn Camera) -> Result<Option<Frame>, CaptureError> {
    camera.dark_frame().map_err(CaptureError::Dark)
}
