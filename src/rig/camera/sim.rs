//! The simulated camera and the shared world both simulated devices live in.
//!
//! The world holds the virtual clock, the uploaded patterns and a timeline of what the projector
//! showed and when it became visible (presented + input lag). A triggered exposure sees the
//! pattern visible at its mid-point: with a settle latency shorter than the projector's input
//! lag, the camera captures the previous pattern, exactly as on a real rig. Dropped frames and
//! stale re-delivered buffers come from the simulator's deterministic fault plan.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use super::{AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, Frame};
use crate::rig::clock::{ms_to_ns, Clock, VirtualClock};
use crate::rig::projector::{PatternRaster, ProjectorInfo};
use crate::rig::DeviceError;
use crate::sim::{Fault, SimConfig, SimRig, Subject};

/// Time from end of exposure until the frame is delivered.
const READOUT_NS: u64 = 2_000_000;
/// The refresh rate the simulated display presents at.
const SIM_REFRESH_HZ: f64 = 60.0;

struct WorldState {
    patterns: Vec<PatternRaster>,
    /// (visible_from_ns, pattern index), in the order shown.
    timeline: Vec<(u64, usize)>,
    /// What stands in front of the rig (the face, or the white reference target).
    subject: Subject,
}

struct WorldInner {
    rig: Arc<SimRig>,
    clock: Arc<VirtualClock>,
    input_lag_ns: u64,
    refresh_period_ns: u64,
    state: Mutex<WorldState>,
}

/// Shared state of the simulated projector and camera.
#[derive(Clone)]
pub struct SimWorld {
    inner: Arc<WorldInner>,
}

impl SimWorld {
    pub fn new(cfg: &SimConfig) -> Result<Self, DeviceError> {
        let rig = SimRig::new(cfg).map_err(|e| DeviceError::Failed {
            device: "simulated rig".into(),
            reason: e.to_string(),
        })?;
        Ok(Self::from_rig(Arc::new(rig), cfg.projector.input_lag_ms))
    }

    /// A world around an already built simulator (the scene is expensive to build).
    pub fn from_rig(rig: Arc<SimRig>, input_lag_ms: f64) -> Self {
        Self {
            inner: Arc::new(WorldInner {
                rig,
                clock: Arc::new(VirtualClock::new()),
                input_lag_ns: ms_to_ns(input_lag_ms),
                refresh_period_ns: (1e9 / SIM_REFRESH_HZ).round() as u64,
                state: Mutex::new(WorldState {
                    patterns: Vec::new(),
                    timeline: Vec::new(),
                    subject: Subject::Scene,
                }),
            }),
        }
    }

    fn state(&self) -> MutexGuard<'_, WorldState> {
        // A panic while holding the lock leaves plain data behind; keep using it.
        self.inner
            .state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    pub fn clock(&self) -> Arc<dyn Clock> {
        self.inner.clock.clone()
    }
    pub fn virtual_clock(&self) -> Arc<VirtualClock> {
        self.inner.clock.clone()
    }
    pub fn rig(&self) -> Arc<SimRig> {
        self.inner.rig.clone()
    }
    pub fn refresh_period_ns(&self) -> u64 {
        self.inner.refresh_period_ns.max(1)
    }

    pub fn projector_info(&self) -> ProjectorInfo {
        let (width, height) = self.inner.rig.projector_size();
        ProjectorInfo {
            name: "simulated projector".into(),
            width,
            height,
            refresh_hz: Some(SIM_REFRESH_HZ),
            origin_px: None,
        }
    }

    pub(crate) fn set_patterns(&self, patterns: Vec<PatternRaster>) {
        let mut st = self.state();
        st.patterns = patterns;
        st.timeline.clear();
    }

    /// Puts `subject` in front of the rig (what an operator does by hand on a real rig); every
    /// later exposure sees it.
    pub fn set_subject(&self, subject: Subject) {
        self.state().subject = subject;
    }

    /// What stands in front of the rig now.
    pub fn subject(&self) -> Subject {
        self.state().subject
    }

    pub(crate) fn pattern_count(&self) -> usize {
        self.state().patterns.len()
    }

    pub(crate) fn record_shown(&self, index: usize, presented_ns: u64) {
        let visible = presented_ns.saturating_add(self.inner.input_lag_ns);
        self.state().timeline.push((visible, index));
    }

    /// The drive raster visible at `t_ns`, or `None` while the projector still shows black
    /// (nothing shown yet, or the first pattern still in the input-lag pipeline).
    fn visible_at(&self, t_ns: u64) -> Option<Vec<u8>> {
        let st = self.state();
        let index = st
            .timeline
            .iter()
            .rev()
            .find(|(visible, _)| *visible <= t_ns)
            .map(|(_, i)| *i)?;
        st.patterns.get(index).map(|p| p.data.clone())
    }
}

/// The simulated camera.
pub struct SimCamera {
    world: SimWorld,
    exposure_us: f64,
    next_trigger_id: u64,
    /// Every exposure ever taken (trigger or dark): indexes the noise stream and the fault plan.
    capture_index: u64,
    delivered: u64,
    queue: VecDeque<(u64, Frame)>,
    last_delivered: Option<Frame>,
}

impl SimCamera {
    pub fn new(world: SimWorld) -> Self {
        let exposure_us = world.rig().config().camera.exposure_us;
        Self {
            world,
            exposure_us,
            next_trigger_id: 1,
            capture_index: 0,
            delivered: 0,
            queue: VecDeque::new(),
            last_delivered: None,
        }
    }

    fn sim_error(e: impl std::fmt::Display) -> DeviceError {
        DeviceError::Failed {
            device: "simulated camera".into(),
            reason: e.to_string(),
        }
    }
}

impl Camera for SimCamera {
    fn info(&self) -> CameraInfo {
        let rig = self.world.rig();
        let (width, height, channels) = rig.camera_shape();
        CameraInfo {
            name: "simulated camera".into(),
            width,
            height,
            channels,
            bit_depth: rig.config().camera.bit_depth,
        }
    }

    fn configure(
        &mut self,
        settings: &CameraSettings,
    ) -> Result<AcceptedCameraSettings, DeviceError> {
        if !settings.exposure_us.is_finite() || settings.exposure_us <= 0.0 {
            return Err(Self::sim_error(format!(
                "exposure_us must be positive, got {}",
                settings.exposure_us
            )));
        }
        // Like real sensors: whole microseconds, within the supported range.
        self.exposure_us = settings.exposure_us.round().clamp(10.0, 10_000_000.0);
        Ok(AcceptedCameraSettings {
            exposure_us: self.exposure_us,
            gain_db: 0.0,
        })
    }

    fn trigger(&mut self) -> Result<u64, DeviceError> {
        let clock = self.world.clock();
        let trigger_id = self.next_trigger_id;
        self.next_trigger_id += 1;
        let capture_index = self.capture_index;
        self.capture_index += 1;
        let start_ns = clock.now_ns();
        let exposure_ns = (self.exposure_us * 1e3).round() as u64;
        let ready_ns = start_ns + exposure_ns + READOUT_NS;
        let rig = self.world.rig();
        let fault = rig.fault_for(capture_index);
        let frame = match fault {
            Fault::Drop => None,
            Fault::Stale => self.last_delivered.clone(),
            Fault::None => {
                let (w, h) = rig.projector_size();
                let drive = self
                    .world
                    .visible_at(start_ns + exposure_ns / 2)
                    .unwrap_or_else(|| vec![0u8; w as usize * h as usize]);
                let subject = self.world.subject();
                let image = rig
                    .capture_of(subject, &drive, self.exposure_us, capture_index)
                    .map_err(Self::sim_error)?;
                self.delivered += 1;
                Some(Frame {
                    sequence: self.delivered,
                    trigger_id,
                    exposure_start_ns: start_ns,
                    exposure_us: self.exposure_us,
                    image,
                })
            }
        };
        if let Some(f) = frame {
            self.queue.push_back((ready_ns, f));
        }
        Ok(trigger_id)
    }

    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
        let clock = self.world.virtual_clock();
        match self.queue.pop_front() {
            Some((ready_ns, frame)) => {
                clock.advance_to(ready_ns);
                self.last_delivered = Some(frame.clone());
                Ok(frame)
            }
            None => {
                clock.sleep_ns(timeout_ns);
                Err(DeviceError::Timeout {
                    device: "simulated camera".into(),
                    what: "a frame".into(),
                    waited_ms: timeout_ns as f64 / 1e6,
                })
            }
        }
    }

    fn dark_frame(&mut self) -> Result<Option<Frame>, DeviceError> {
        let clock = self.world.virtual_clock();
        let capture_index = self.capture_index;
        self.capture_index += 1;
        let start_ns = clock.now_ns();
        let rig = self.world.rig();
        let image = rig
            .capture_dark(self.exposure_us, capture_index)
            .map_err(Self::sim_error)?;
        clock.advance_to(start_ns + (self.exposure_us * 1e3).round() as u64 + READOUT_NS);
        self.delivered += 1;
        Ok(Some(Frame {
            sequence: self.delivered,
            trigger_id: 0,
            exposure_start_ns: start_ns,
            exposure_us: self.exposure_us,
            image,
        }))
    }
}
