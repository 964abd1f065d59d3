//! The capture loop: show a pattern, wait for it to settle, fire an exposure, and make sure the
//! frame that comes back was exposed for this pattern.
//!
//! Frames are matched by the camera's frame counter and the exposure's timestamp, never by
//! timing alone ([`FrameTracker`] keeps the counter across a session):
//! - a frame whose counter is not newer than the last one seen is a **duplicate** (a
//!   re-delivered buffer): drained;
//! - a frame whose exposure started before this attempt's trigger fired (less
//!   `timestamp_tolerance_ms`), or, free-running, before the pattern settled, is **stale** (an
//!   earlier trigger's late frame, an extra exposure, a buffer filled before the switch):
//!   drained;
//! - a gap in the counter is frames **lost** in the camera or driver: counted;
//! - no frame before the timeout is a **drop**, and the attempt is retried with a new trigger,
//!   up to `max_retries` times, after which the loop fails with an error naming the pattern and
//!   every attempt's fate. A device error (a disconnected camera, a trigger box that reset) is
//!   not retried.

use serde::{Deserialize, Serialize};
use thiserror::Error;
use tracing::{debug, warn};

use super::clock::{ms_to_ns, Clock};
use super::trigger::{Fired, FrameMatching, Trigger};
use super::{Camera, DeviceError, Frame, Presented, Rig};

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
    /// How far before the trigger a triggered frame's exposure stamp may lie and still be
    /// this trigger's (device and host clocks differ a little). Earlier frames are stale.
    pub timestamp_tolerance_ms: f64,
}

impl Default for CaptureSettings {
    fn default() -> Self {
        Self {
            settle_ms: 150.0,
            receive_timeout_ms: 500.0,
            max_retries: 3,
            timestamp_tolerance_ms: 5.0,
        }
    }
}

impl CaptureSettings {
    pub fn validate(&self) -> Result<(), String> {
        if !self.settle_ms.is_finite() || self.settle_ms < 0.0 {
            return Err(format!(
                "capture.settle_ms must be ≥ 0 ms, got {}",
                crate::num::Num(self.settle_ms)
            ));
        }
        if !self.receive_timeout_ms.is_finite()
            || self.receive_timeout_ms <= 0.0
            || self.receive_timeout_ms > 600_000.0
        {
            return Err(format!(
                "capture.receive_timeout_ms must be in (0, 600000] ms, got {}",
                crate::num::Num(self.receive_timeout_ms)
            ));
        }
        if self.max_retries > 100 {
            return Err(format!(
                "capture.max_retries must be ≤ 100, got {}",
                self.max_retries
            ));
        }
        if !self.timestamp_tolerance_ms.is_finite()
            || self.timestamp_tolerance_ms < 0.0
            || self.timestamp_tolerance_ms > 1000.0
        {
            return Err(format!(
                "capture.timestamp_tolerance_ms must be in [0, 1000] ms, got {}",
                crate::num::Num(self.timestamp_tolerance_ms)
            ));
        }
        Ok(())
    }
}

/// What the capture loop knows of the camera's frame counter, across a session.
#[derive(Debug, Clone, Default)]
pub struct FrameTracker {
    last_sequence: Option<u64>,
}

impl FrameTracker {
    /// The counter of the last frame seen.
    pub fn last_sequence(&self) -> Option<u64> {
        self.last_sequence
    }
}

/// Frames drained or missed on the way to an accepted frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameFaults {
    /// Frames exposed before the trigger or before the pattern settled.
    pub stale: u32,
    /// Re-delivered buffers (a counter not newer than the last).
    pub duplicate: u32,
    /// Attempts with no frame before the timeout.
    pub dropped: u32,
    /// Frames the camera counted and never delivered (counter gaps).
    pub lost: u32,
}

/// Frames one attempt may drain (repeated or stale) before it gives up: a driver that hands
/// back old buffers without end must not hold the loop, whatever its clock does.
pub const MAX_DRAINED_PER_SHOT: u32 = 10_000;

/// Drained frames one attempt lists in the error history; the rest are only counted.
const HISTORY_PER_SHOT: u32 = 16;

/// The outcome of one attempt: its frame, or why it has none (a retry may fix it).
pub enum Shot {
    Frame {
        frame: Frame,
        fired: Option<Fired>,
        triggered_ns: u64,
    },
    Missed(String),
}

/// Fires one exposure (or, free-running, waits for one) and takes the frame it produced,
/// draining duplicates and stale frames into `faults` and `history`. The exposure must start
/// no earlier than `earliest_ns`.
#[allow(clippy::too_many_arguments)]
pub fn shoot(
    camera: &mut dyn Camera,
    trigger: &mut dyn Trigger,
    clock: &dyn Clock,
    tracker: &mut FrameTracker,
    earliest_ns: u64,
    timeout_ns: u64,
    tolerance_ns: u64,
    faults: &mut FrameFaults,
    history: &mut Vec<String>,
) -> Result<Shot, DeviceError> {
    let free_run = trigger.info().matching == FrameMatching::TimestampOnly;
    let mut drained = 0u32;
    if !free_run {
        // Whatever the camera delivered before this trigger fires was exposed before it: take
        // it out now, so that a frame still queued from an earlier trigger (a late one, an
        // extra exposure) cannot pass for this trigger's when its stamp is only the arrival.
        loop {
            if drained >= MAX_DRAINED_PER_SHOT {
                return Ok(Shot::Missed(format!(
                    "{drained} frames queued before the trigger and still coming"
                )));
            }
            match camera.receive(0) {
                Ok(frame) => {
                    drained += 1;
                    match tracker.last_sequence {
                        Some(last) if frame.sequence <= last => faults.duplicate += 1,
                        _ => {
                            faults.stale += 1;
                            tracker.last_sequence = Some(frame.sequence);
                        }
                    }
                    if drained <= HISTORY_PER_SHOT {
                        history.push(format!(
                            "frame #{} queued before the trigger",
                            frame.sequence
                        ));
                    }
                }
                Err(DeviceError::Timeout { .. }) => break,
                Err(e) => return Err(e),
            }
        }
    }
    let fired = match trigger.fire(camera, clock) {
        Ok(f) => f,
        // The box did not acknowledge in time: the pulse may or may not have gone out. The
        // trigger resynchronises its counter before its next command; this attempt is a miss.
        Err(DeviceError::Timeout {
            device, waited_ms, ..
        }) => {
            faults.dropped += 1;
            return Ok(Shot::Missed(format!(
                "{device} did not acknowledge the trigger in {waited_ms:.0} ms"
            )));
        }
        Err(e) => return Err(e),
    };
    let triggered_ns = fired.map_or_else(|| clock.now_ns(), |f| f.fired_ns);
    // A triggered exposure starts after its trigger (its stamp may lie up to the camera's
    // uncertainty earlier); a free-running one must start after the pattern settled, and its
    // stamp is the earliest the exposure can have started.
    let not_before_ns = match fired {
        Some(f) if !free_run => f
            .fired_ns
            .max(earliest_ns)
            .saturating_sub(tolerance_ns)
            .saturating_sub(camera.timestamp_uncertainty_ns()),
        _ => earliest_ns,
    };
    let deadline_ns = clock.now_ns().saturating_add(timeout_ns);
    loop {
        let now = clock.now_ns();
        if drained >= MAX_DRAINED_PER_SHOT {
            return Ok(Shot::Missed(format!(
                "{drained} frames drained without one exposed after the {} (the first \
                 {HISTORY_PER_SHOT} listed)",
                if free_run {
                    "pattern settled"
                } else {
                    "trigger"
                }
            )));
        }
        drained += 1;
        if now >= deadline_ns {
            faults.dropped += 1;
            return Ok(Shot::Missed(format!(
                "no frame exposed after the {} in {:.0} ms",
                if free_run {
                    "pattern settled"
                } else {
                    "trigger"
                },
                timeout_ns as f64 / 1e6
            )));
        }
        match camera.receive(deadline_ns - now) {
            Ok(frame) => {
                if let Some(last) = tracker.last_sequence {
                    if frame.sequence <= last {
                        faults.duplicate += 1;
                        debug!(
                            got = frame.sequence,
                            last, "discarding a re-delivered frame"
                        );
                        if drained <= HISTORY_PER_SHOT {
                            history.push(format!("repeated frame #{}", frame.sequence));
                        }
                        continue;
                    }
                    let gap = frame.sequence - last - 1;
                    faults.lost = faults
                        .lost
                        .saturating_add(u32::try_from(gap).unwrap_or(u32::MAX));
                    if gap > 0 {
                        history.push(format!(
                            "{gap} frame(s) lost before #{} (counter gap)",
                            frame.sequence
                        ));
                    }
                }
                tracker.last_sequence = Some(frame.sequence);
                if frame.exposure_start_ns < not_before_ns {
                    faults.stale += 1;
                    let early_ms = (not_before_ns - frame.exposure_start_ns) as f64 / 1e6;
                    debug!(
                        sequence = frame.sequence,
                        early_ms, "discarding a stale frame"
                    );
                    if drained <= HISTORY_PER_SHOT {
                        history.push(format!(
                            "stale frame #{} (exposed {early_ms:.3} ms too early)",
                            frame.sequence
                        ));
                    }
                    continue;
                }
                return Ok(Shot::Frame {
                    frame,
                    fired,
                    triggered_ns,
                });
            }
            Err(DeviceError::Timeout { waited_ms, .. }) => {
                faults.dropped += 1;
                return Ok(Shot::Missed(format!(
                    "dropped (no frame in {waited_ms:.0} ms)"
                )));
            }
            Err(e) => return Err(e),
        }
    }
}

/// A frame accepted for a pattern, with its timing evidence.
#[derive(Debug, Clone)]
pub struct CapturedFrame {
    pub pattern_index: usize,
    pub presented: Presented,
    pub triggered_ns: u64,
    /// The trigger's count of the exposure (the box's pulse counter); `None` free-running.
    pub trigger_count: Option<u64>,
    /// 0 for the first try.
    pub attempt: u32,
    /// Frames drained, dropped and lost before this frame was accepted.
    pub faults: FrameFaults,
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

/// Shows `pattern_index`, waits `settle_ms`, fires and returns the matching frame.
pub fn capture_pattern(
    rig: &mut Rig,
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
    let timeout_ns =
        ms_to_ns(settings.receive_timeout_ms).saturating_add(ms_to_ns(exposure_us / 1e3));
    let tolerance_ns = ms_to_ns(settings.timestamp_tolerance_ms);
    let presented = rig.projector.show(pattern_index).map_err(device_err)?;
    let earliest_exposure_ns = presented.presented_ns.saturating_add(settle_ns);
    let mut history = Vec::new();
    let mut faults = FrameFaults::default();
    for attempt in 0..=settings.max_retries {
        rig.clock.sleep_until_ns(earliest_exposure_ns);
        let shot = shoot(
            rig.camera.as_mut(),
            rig.trigger.as_mut(),
            rig.clock.as_ref(),
            &mut rig.frames,
            earliest_exposure_ns,
            timeout_ns,
            tolerance_ns,
            &mut faults,
            &mut history,
        )
        .map_err(device_err)?;
        match shot {
            Shot::Frame {
                frame,
                fired,
                triggered_ns,
            } => {
                return Ok(CapturedFrame {
                    pattern_index,
                    presented,
                    triggered_ns,
                    trigger_count: fired.map(|f| f.count),
                    attempt,
                    faults,
                    frame,
                })
            }
            Shot::Missed(why) => {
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
pub fn capture_dark(rig: &mut Rig) -> Result<Option<Frame>, CaptureError> {
    let frame = rig.camera.dark_frame().map_err(CaptureError::Dark)?;
    if let Some(f) = &frame {
        let last = rig
            .frames
            .last_sequence
            .map_or(f.sequence, |s| s.max(f.sequence));
        rig.frames.last_sequence = Some(last);
    }
    Ok(frame)
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::sync::Arc;

    use super::*;
    use crate::image::Image;
    use crate::rig::camera::{
        AcceptedCameraSettings, CameraInfo, CameraSettings, TimestampKind, TriggerMode,
    };
    use crate::rig::clock::VirtualClock;
    use crate::rig::projector::{PatternRaster, Projector, ProjectorInfo};
    use crate::rig::trigger::{FreeRun, SoftwareTrigger};

    /// What the scripted camera does on each receive.
    #[derive(Clone, Copy)]
    enum Reply {
        /// A frame whose counter is `seq_step` past the last one delivered, exposed
        /// `start_ns` after the last trigger (or, free-running, after now).
        Frame {
            seq_step: i64,
            start_ns: i64,
        },
        Timeout,
        Unplugged,
    }

    const GOOD: Reply = Reply::Frame {
        seq_step: 1,
        start_ns: 0,
    };

    struct Scripted {
        clock: Arc<VirtualClock>,
        replies: VecDeque<Reply>,
        sequence: u64,
        last_trigger_ns: Option<u64>,
        triggers: u32,
        uncertainty_ns: u64,
        /// Frames already delivered when the loop looks before firing.
        queued: VecDeque<Reply>,
    }

    impl Camera for Scripted {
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
            Ok(AcceptedCameraSettings::new(s.exposure_us, 0.0))
        }
        fn set_trigger_mode(&mut self, _: &TriggerMode) -> Result<(), DeviceError> {
            Ok(())
        }
        fn timestamp_uncertainty_ns(&self) -> u64 {
            self.uncertainty_ns
        }
        fn software_trigger(&mut self) -> Result<(), DeviceError> {
            self.triggers += 1;
            self.last_trigger_ns = Some(self.clock.now_ns());
            Ok(())
        }
        fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
            // A look without waiting (before a trigger) sees what was queued before it.
            let next = if timeout_ns == 0 {
                self.queued.pop_front()
            } else {
                self.replies.pop_front()
            };
            match next.unwrap_or(Reply::Timeout) {
                Reply::Timeout => {
                    self.clock.sleep_ns(timeout_ns);
                    Err(DeviceError::Timeout {
                        device: "scripted".into(),
                        what: "a frame".into(),
                        waited_ms: timeout_ns as f64 / 1e6,
                    })
                }
                Reply::Unplugged => Err(DeviceError::Disconnected {
                    device: "scripted".into(),
                    reason: "unplugged".into(),
                }),
                Reply::Frame { seq_step, start_ns } => {
                    // Free-running: one frame every 10 ms.
                    if self.last_trigger_ns.is_none() {
                        self.clock.sleep_ns(10_000_000);
                    }
                    let base = self.last_trigger_ns.unwrap_or_else(|| self.clock.now_ns());
                    self.sequence = self.sequence.saturating_add_signed(seq_step);
                    Ok(Frame {
                        sequence: self.sequence,
                        exposure_start_ns: base.saturating_add_signed(start_ns),
                        exposure_us: 100.0,
                        timestamp: TimestampKind::StartOfExposure,
                        image: Image::zeros(1, 1, 1).unwrap(),
                    })
                }
            }
        }
    }

    struct OneShot {
        clock: Arc<VirtualClock>,
    }

    impl Projector for OneShot {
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

    fn rig(replies: &[Reply], free_run: bool) -> (Rig, Arc<VirtualClock>) {
        rig_with(replies, free_run, 0)
    }

    fn rig_with(
        replies: &[Reply],
        free_run: bool,
        uncertainty_ns: u64,
    ) -> (Rig, Arc<VirtualClock>) {
        let clock = Arc::new(VirtualClock::new());
        let cam = Scripted {
            clock: clock.clone(),
            replies: replies.iter().copied().collect(),
            sequence: 40,
            last_trigger_ns: None,
            triggers: 0,
            uncertainty_ns,
            queued: VecDeque::new(),
        };
        let trigger: Box<dyn Trigger> = if free_run {
            Box::new(FreeRun)
        } else {
            Box::new(SoftwareTrigger::default())
        };
        let mut rig = Rig::new(
            Box::new(OneShot {
                clock: clock.clone(),
            }),
            Box::new(cam),
            trigger,
            clock.clone(),
        )
        .unwrap();
        // The counter of the last frame before this capture.
        rig.frames.last_sequence = Some(40);
        (rig, clock)
    }

    fn settings() -> CaptureSettings {
        CaptureSettings {
            settle_ms: 2.0,
            receive_timeout_ms: 50.0,
            max_retries: 2,
            timestamp_tolerance_ms: 1.0,
        }
    }

    fn run_on(replies: &[Reply], free_run: bool) -> (Result<CapturedFrame, CaptureError>, u64) {
        let (mut rig, clock) = rig(replies, free_run);
        let r = capture_pattern(&mut rig, 3, "p3", 100.0, &settings());
        (r, clock.now_ns())
    }

    fn run(replies: &[Reply]) -> Result<CapturedFrame, CaptureError> {
        run_on(replies, false).0
    }

    #[test]
    fn waits_the_settle_latency_before_triggering() {
        let c = run(&[GOOD]).unwrap();
        assert_eq!(c.attempt, 0);
        assert_eq!(c.trigger_count, Some(1));
        assert_eq!(c.frame.sequence, 41);
        assert!(c.triggered_ns >= c.presented.presented_ns + 2_000_000);
        assert_eq!(c.pattern_index, 3);
        assert_eq!(c.faults, FrameFaults::default());
    }

    #[test]
    fn repeated_frames_are_drained_then_the_new_frame_accepted() {
        let repeat = Reply::Frame {
            seq_step: 0,
            start_ns: 0,
        };
        let older = Reply::Frame {
            seq_step: -1,
            start_ns: 0,
        };
        let c = run(&[
            repeat,
            older,
            Reply::Frame {
                seq_step: 2,
                start_ns: 0,
            },
        ])
        .unwrap();
        assert_eq!((c.attempt, c.faults.duplicate, c.faults.stale), (0, 2, 0));
        assert_eq!(c.frame.sequence, 41);
    }

    #[test]
    fn a_frame_exposed_before_the_trigger_is_stale() {
        let early = Reply::Frame {
            seq_step: 1,
            start_ns: -5_000_000,
        };
        let c = run(&[early, GOOD]).unwrap();
        assert_eq!((c.attempt, c.faults.stale), (0, 1));
        assert_eq!(c.frame.sequence, 42);
    }

    #[test]
    fn a_stamp_within_the_tolerance_before_the_trigger_is_this_triggers() {
        let jitter = Reply::Frame {
            seq_step: 1,
            start_ns: -900_000,
        };
        let c = run(&[jitter]).unwrap();
        assert_eq!(c.faults, FrameFaults::default());
    }

    #[test]
    fn a_stamp_estimated_from_the_arrival_is_widened_by_the_cameras_uncertainty() {
        // Arrival less exposure and transfer margin: 30 ms early, within 40 ms uncertainty.
        let estimated = Reply::Frame {
            seq_step: 1,
            start_ns: -30_000_000,
        };
        let (mut rig, _) = rig_with(&[estimated], false, 40_000_000);
        let c = capture_pattern(&mut rig, 3, "p3", 100.0, &settings()).unwrap();
        assert_eq!(c.faults, FrameFaults::default());
        // Without it the same frame is stale.
        let (r, _) = run_on(&[estimated, GOOD], false);
        assert_eq!(r.unwrap().faults.stale, 1);
    }

    /// A camera whose stamps only say when a frame arrived: a frame queued from an earlier
    /// trigger looks as fresh as this trigger's, so it must be gone before the trigger fires.
    #[test]
    fn frames_queued_before_the_trigger_are_drained_before_it_fires() {
        let old = Reply::Frame {
            seq_step: 1,
            start_ns: 0,
        };
        let (mut rig, _) = rig_with(&[GOOD], false, 40_000_000);
        let cam = Scripted {
            clock: Arc::new(VirtualClock::new()),
            replies: [GOOD].into_iter().collect(),
            sequence: 40,
            last_trigger_ns: None,
            triggers: 0,
            uncertainty_ns: 40_000_000,
            queued: [old, old].into_iter().collect(),
        };
        let clock = cam.clock.clone();
        rig.camera = Box::new(cam);
        rig.clock = clock;
        let c = capture_pattern(&mut rig, 3, "p3", 100.0, &settings()).unwrap();
        assert_eq!((c.faults.stale, c.frame.sequence), (2, 43));
    }

    /// A trigger box that did not acknowledge one pulse in time.
    struct SlowBox {
        silent_once: bool,
        count: u64,
    }

    impl Trigger for SlowBox {
        fn info(&self) -> crate::rig::TriggerInfo {
            crate::rig::TriggerInfo {
                kind: crate::rig::TriggerKind::Serial,
                name: "slow box".into(),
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
            if std::mem::take(&mut self.silent_once) {
                return Err(DeviceError::Timeout {
                    device: "trigger box on /dev/pts/9".into(),
                    what: "OK to PULSE 100".into(),
                    waited_ms: 1000.0,
                });
            }
            let fired_ns = clock.now_ns();
            camera.software_trigger()?;
            self.count += 1;
            Ok(Some(Fired {
                count: self.count,
                fired_ns,
            }))
        }
    }

    #[test]
    fn a_trigger_not_acknowledged_in_time_is_a_missed_attempt_not_the_end() {
        let (mut rig, _) = rig(&[GOOD], false);
        rig.trigger = Box::new(SlowBox {
            silent_once: true,
            count: 0,
        });
        let c = capture_pattern(&mut rig, 3, "p3", 100.0, &settings()).unwrap();
        assert_eq!(
            (c.attempt, c.faults.dropped, c.trigger_count),
            (1, 1, Some(1))
        );
    }

    #[test]
    fn a_counter_gap_is_counted_as_lost_frames() {
        let c = run(&[Reply::Frame {
            seq_step: 3,
            start_ns: 0,
        }])
        .unwrap();
        assert_eq!((c.faults.lost, c.frame.sequence), (2, 43));
    }

    #[test]
    fn a_camera_repeating_one_buffer_without_end_cannot_hold_the_loop() {
        // The scripted camera's clock never moves: only the drain bound ends each attempt.
        let repeat = Reply::Frame {
            seq_step: 0,
            start_ns: 0,
        };
        let replies = vec![repeat; 3 * MAX_DRAINED_PER_SHOT as usize + 10];
        let e = run(&replies).unwrap_err().to_string();
        assert!(e.contains("3 attempts"), "{e}");
        assert_eq!(e.matches("frames drained without one").count(), 3, "{e}");
        // Each attempt lists its first drained frames only: the message stays readable.
        assert_eq!(e.matches("repeated frame").count(), 3 * 16, "{e}");
    }

    #[test]
    fn a_dropped_frame_is_retried_with_a_new_trigger() {
        let c = run(&[Reply::Timeout, GOOD]).unwrap();
        assert_eq!((c.attempt, c.faults.dropped), (1, 1));
        assert_eq!(c.trigger_count, Some(2));
    }

    #[test]
    fn a_late_frame_of_a_missed_trigger_is_not_taken_for_the_retry() {
        // The first trigger's frame arrives after its timeout: by its stamp it belongs to
        // the first trigger, so the retry drains it and takes the next one.
        let late = Reply::Frame {
            seq_step: 1,
            start_ns: -60_000_000,
        };
        let c = run(&[Reply::Timeout, late, GOOD]).unwrap();
        assert_eq!((c.attempt, c.faults.dropped, c.faults.stale), (1, 1, 1));
        assert_eq!(c.frame.sequence, 42);
    }

    #[test]
    fn a_disconnected_camera_is_an_error_at_once_not_a_retry() {
        let e = run(&[Reply::Unplugged, GOOD]).unwrap_err();
        assert!(matches!(
            e,
            CaptureError::Device {
                source: DeviceError::Disconnected { .. },
                ..
            }
        ));
        assert!(e.to_string().contains("pattern 3 ('p3')"), "{e}");
    }

    #[test]
    fn gives_up_after_max_retries_naming_the_pattern_and_history() {
        let (r, now) = run_on(&[], false);
        let e = r.unwrap_err().to_string();
        assert!(e.contains("pattern 3 ('p3')"), "{e}");
        assert!(e.contains("3 attempts"), "{e}");
        assert_eq!(e.matches("dropped").count(), 3, "{e}");
        // Three timeouts of 50 ms + exposure, in virtual time: nothing slept for real.
        assert!(now >= 3 * 50_000_000);
    }

    #[test]
    fn free_run_takes_the_first_new_frame_exposed_after_the_settle() {
        // Buffers filled before the pattern settled come first (one frame every 10 ms).
        let before = Reply::Frame {
            seq_step: 1,
            start_ns: -30_000_000,
        };
        let (r, _) = run_on(&[before, before, GOOD], true);
        let c = r.unwrap();
        assert_eq!(c.trigger_count, None);
        assert_eq!((c.faults.stale, c.frame.sequence), (2, 43));
        assert!(c.frame.exposure_start_ns >= c.presented.presented_ns + 2_000_000);
    }

    #[test]
    fn free_run_gets_no_timestamp_tolerance() {
        // A free-running exposure that began 0.5 ms before the settle straddles the switch,
        // even though a triggered stamp that early would be within the tolerance.
        let straddling = Reply::Frame {
            seq_step: 1,
            start_ns: -10_500_000,
        };
        let (r, _) = run_on(&[straddling, GOOD], true);
        let c = r.unwrap();
        assert_eq!((c.faults.stale, c.frame.sequence), (1, 42));
        assert!(c.frame.exposure_start_ns >= c.presented.presented_ns + 2_000_000);
    }
}
