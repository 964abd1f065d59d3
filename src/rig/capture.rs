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

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use super::*;
    use crate::image::Image;
    use crate::rig::camera::{AcceptedCameraSettings, CameraInfo, CameraSettings};
    use crate::rig::clock::VirtualClock;
    use crate::rig::projector::{PatternRaster, ProjectorInfo};

    /// What the scripted camera does on each receive after a trigger.
    #[derive(Clone, Copy)]
    enum Reply {
        /// A frame of the trigger `offset` back from the latest (0 = this one).
        Frame {
            offset: u64,
            start_delta_ns: i64,
        },
        Timeout,
    }

    struct Scripted<'a> {
        clock: &'a VirtualClock,
        replies: VecDeque<Reply>,
        last_trigger: u64,
        last_start: u64,
        receives: usize,
    }

    impl Camera for Scripted<'_> {
        fn info(&self) -> CameraInfo {
            CameraInfo {
                name: "scripted".into(),
                width: 1,
                height: 1,
                channels: 1,
                bit_depth: 12,
            }
        }
        fn configure(&mut self, s: &CameraSettings) -> Result<AcceptedCameraSettings, DeviceError> {
            Ok(AcceptedCameraSettings {
                exposure_us: s.exposure_us,
                gain_db: 0.0,
            })
        }
        fn trigger(&mut self) -> Result<u64, DeviceError> {
            self.last_trigger += 1;
            self.last_start = self.clock.now_ns();
            Ok(self.last_trigger)
        }
        fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
            self.receives += 1;
            match self.replies.pop_front().unwrap_or(Reply::Timeout) {
                Reply::Timeout => {
                    self.clock.sleep_ns(timeout_ns);
                    Err(DeviceError::Timeout {
                        device: "scripted".into(),
                        what: "a frame".into(),
                        waited_ms: timeout_ns as f64 / 1e6,
                    })
                }
                Reply::Frame {
                    offset,
                    start_delta_ns,
                } => Ok(Frame {
                    sequence: self.receives as u64,
                    trigger_id: self.last_trigger.wrapping_sub(offset),
                    exposure_start_ns: self.last_start.saturating_add_signed(start_delta_ns),
                    exposure_us: 100.0,
                    image: Image::zeros(1, 1, 1).unwrap(),
                }),
            }
        }
    }

    struct OneShot<'a> {
        clock: &'a VirtualClock,
    }

    impl Projector for OneShot<'_> {
        fn info(&self) -> ProjectorInfo {
            ProjectorInfo {
                name: "test".into(),
                width: 1,
                height: 1,
                refresh_hz: None,
                origin_px: None,
            }
        }
        fn upload(&mut self, _: &[PatternRaster]) -> Result<(), DeviceError> {
            Ok(())
        }
        fn show(&mut self, index: usize) -> Result<Presented, DeviceError> {
            let t = self.clock.now_ns();
            Ok(Presented {
                index,
                submitted_ns: t,
                presented_ns: t + 1_000,
            })
        }
    }

    fn run(replies: &[Reply]) -> (Result<CapturedFrame, CaptureError>, u64) {
        let clock = VirtualClock::new();
        let mut cam = Scripted {
            clock: &clock,
            replies: replies.iter().copied().collect(),
            last_trigger: 10,
            last_start: 0,
            receives: 0,
        };
        let mut proj = OneShot { clock: &clock };
        let settings = CaptureSettings {
            settle_ms: 2.0,
            receive_timeout_ms: 50.0,
            max_retries: 2,
        };
        let r = capture_pattern(&mut proj, &mut cam, &clock, 3, "p3", 100.0, &settings);
        (r, clock.now_ns())
    }

    const GOOD: Reply = Reply::Frame {
        offset: 0,
        start_delta_ns: 0,
    };

    #[test]
    fn waits_the_settle_latency_before_triggering() {
        let (r, _) = run(&[GOOD]);
        let c = r.unwrap();
        assert_eq!(c.attempt, 0);
        assert_eq!(c.frame.trigger_id, 11);
        assert!(c.triggered_ns >= c.presented.presented_ns + 2_000_000);
        assert_eq!(c.pattern_index, 3);
    }

    #[test]
    fn stale_buffers_are_drained_then_the_right_frame_accepted() {
        let stale = Reply::Frame {
            offset: 1,
            start_delta_ns: -5_000_000,
        };
        let c = run(&[stale, stale, GOOD]).0.unwrap();
        assert_eq!((c.attempt, c.stale_frames, c.dropped_frames), (0, 2, 0));
        assert_eq!(c.frame.trigger_id, 11);
    }

    #[test]
    fn a_dropped_frame_is_retried_with_a_new_trigger() {
        let c = run(&[Reply::Timeout, GOOD]).0.unwrap();
        assert_eq!((c.attempt, c.dropped_frames), (1, 1));
        assert_eq!(c.frame.trigger_id, 12);
    }

    #[test]
    fn a_frame_exposed_before_the_pattern_settled_is_rejected() {
        let early = Reply::Frame {
            offset: 0,
            start_delta_ns: -1_500_000,
        };
        let c = run(&[early, GOOD]).0.unwrap();
        assert_eq!(c.attempt, 1);
    }

    #[test]
    fn a_frame_from_a_later_trigger_is_not_accepted() {
        let future = Reply::Frame {
            offset: u64::MAX, // trigger id + 1
            start_delta_ns: 0,
        };
        let c = run(&[future, GOOD]).0.unwrap();
        assert_eq!(c.attempt, 1);
    }

    #[test]
    fn gives_up_after_max_retries_naming_the_pattern_and_history() {
        let (r, now) = run(&[]);
        let e = r.unwrap_err().to_string();
        assert!(e.contains("pattern 3 ('p3')"), "{e}");
        assert!(e.contains("3 attempts"), "{e}");
        assert_eq!(e.matches("dropped").count(), 3, "{e}");
        // Three timeouts of 50 ms + exposure, in virtual time: nothing slept for real.
        assert!(now >= 3 * 50_000_000);
    }
}
