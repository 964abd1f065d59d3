//! The simulated camera and the shared world both simulated devices live in.
//!
//! The world holds the virtual clock, the uploaded patterns and a timeline of what the projector
//! showed and when it became visible (presented + input lag). A triggered exposure sees the
//! pattern visible at its mid-point: with a settle latency shorter than the projector's input
//! lag, the camera captures the previous pattern, exactly as on a real rig. Dropped frames and
//! stale re-delivered buffers come from the simulator's deterministic fault plan.

use std::collections::VecDeque;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, MutexGuard};

use super::{
    AcceptedCameraSettings, Camera, CameraInfo, CameraSettings, Frame, TimestampKind, TriggerMode,
};
use crate::rig::clock::{ms_to_ns, Clock, VirtualClock};
use crate::rig::projector::{PatternRaster, ProjectorInfo};
use crate::rig::{DeviceError, OperatorAction};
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
    /// Pulses on the camera's trigger input not yet turned into exposures.
    pulses: Arc<AtomicU64>,
}

/// The simulated camera's trigger input: wire a trigger box's output to it (the box
/// simulator's `on_pulse`). Each pulse starts one exposure in
/// [`TriggerMode::External`], at the rig clock's time when the camera next looks.
#[derive(Clone)]
pub struct SimTriggerInput(Arc<AtomicU64>);

impl SimTriggerInput {
    pub fn pulse(&self) {
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }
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
                pulses: Arc::new(AtomicU64::new(0)),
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
    /// The camera's trigger input, for a trigger box.
    pub fn trigger_input(&self) -> SimTriggerInput {
        SimTriggerInput(self.inner.pulses.clone())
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

/// How the simulated camera's exposures start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SimMode {
    Software,
    /// Pulses on the trigger input ([`SimTriggerInput`]) start exposures.
    External,
    /// Exposures back to back from `origin_ns`, one every `period_ns`, into `buffers` driver
    /// buffers: while every buffer is full the sensor's frames are lost (counter gaps), and
    /// the oldest filled buffer is delivered first, as a V4L2 driver does.
    FreeRun {
        origin_ns: u64,
        period_ns: u64,
        /// Frame counter and capture index before slot 0.
        base_sequence: u64,
        base_index: u64,
    },
}

/// Driver buffers of the free-running simulated camera.
const FREE_RUN_BUFFERS: usize = 4;

/// The simulated camera. Its frame counter counts every exposure, so a frame the fault plan
/// drops leaves a gap, and a stale fault re-delivers the previous buffer (a repeated counter).
pub struct SimCamera {
    world: SimWorld,
    exposure_us: f64,
    mode: SimMode,
    /// Every exposure ever taken (trigger, free-run slot or dark): indexes the noise stream
    /// and the fault plan.
    capture_index: u64,
    /// Frame counter of the last exposure.
    exposures: u64,
    queue: VecDeque<(u64, Frame)>,
    last_delivered: Option<Frame>,
    /// Free-run: filled buffers (slot numbers) and the next slot the sensor exposes.
    filled: VecDeque<u64>,
    next_slot: u64,
}

impl SimCamera {
    pub fn new(world: SimWorld) -> Self {
        let exposure_us = world.rig().config().camera.exposure_us;
        Self {
            world,
            exposure_us,
            mode: SimMode::Software,
            capture_index: 0,
            exposures: 0,
            queue: VecDeque::new(),
            last_delivered: None,
            filled: VecDeque::new(),
            next_slot: 0,
        }
    }

    fn sim_error(e: impl std::fmt::Display) -> DeviceError {
        DeviceError::Failed {
            device: "simulated camera".into(),
            reason: e.to_string(),
        }
    }

    fn exposure_ns(&self) -> u64 {
        (self.exposure_us * 1e3).round() as u64
    }

    /// Exposure `sequence` starting at `start_ns`, through the fault plan: `None` where the
    /// frame is lost, the previous buffer again where it is stale, and how late it arrives.
    fn expose(
        &mut self,
        start_ns: u64,
        sequence: u64,
        capture_index: u64,
    ) -> Result<Option<(Frame, u64)>, DeviceError> {
        self.capture_index = self.capture_index.max(capture_index + 1);
        self.exposures = self.exposures.max(sequence);
        let exposure_ns = self.exposure_ns();
        let rig = self.world.rig();
        let fault = rig.fault_for(capture_index);
        let late_ns = match fault {
            Fault::Late => ms_to_ns(rig.config().faults.late_ms),
            _ => 0,
        };
        Ok(match fault {
            Fault::Drop => None,
            Fault::Stale => self.last_delivered.clone().map(|f| (f, 0)),
            Fault::None | Fault::Late => {
                let (w, h) = rig.projector_size();
                let drive = self
                    .world
                    .visible_at(start_ns + exposure_ns / 2)
                    .unwrap_or_else(|| vec![0u8; w as usize * h as usize]);
                let subject = self.world.subject();
                let image = rig
                    .capture_of(subject, &drive, self.exposure_us, capture_index)
                    .map_err(Self::sim_error)?;
                Some((
                    Frame {
                        sequence,
                        exposure_start_ns: start_ns,
                        exposure_us: self.exposure_us,
                        timestamp: TimestampKind::StartOfExposure,
                        image,
                    },
                    late_ns,
                ))
            }
        })
    }

    fn timeout(timeout_ns: u64) -> DeviceError {
        DeviceError::Timeout {
            device: "simulated camera".into(),
            what: "a frame".into(),
            waited_ms: timeout_ns as f64 / 1e6,
        }
    }

    /// One exposure from now into the delivery queue (software trigger, a trigger pulse).
    fn expose_now(&mut self) -> Result<(), DeviceError> {
        let start_ns = self.world.clock().now_ns();
        let ready_ns = start_ns + self.exposure_ns() + READOUT_NS;
        if let Some((f, late_ns)) = self.expose(start_ns, self.exposures + 1, self.capture_index)? {
            self.queue.push_back((ready_ns + late_ns, f));
        }
        Ok(())
    }

    /// The fault plan's unplugged camera: an error once `disconnect_after` exposures are taken.
    fn check_connected(&self) -> Result<(), DeviceError> {
        match self.world.rig().config().faults.disconnect_after {
            Some(n) if self.exposures >= n => Err(DeviceError::Disconnected {
                device: "simulated camera".into(),
                reason: format!("unplugged after {n} exposures (sim.faults.disconnect_after)"),
            }),
            _ => Ok(()),
        }
    }

    fn deliver(&mut self, frame: Frame) -> Frame {
        self.last_delivered = Some(frame.clone());
        frame
    }

    /// Free-run: fills buffers with the slots exposed by `now_ns` while any is free, and
    /// skips the slots that started while all were full.
    fn fill_buffers(&mut self, origin_ns: u64, period_ns: u64, now_ns: u64) {
        let busy_ns = self.exposure_ns() + READOUT_NS;
        let ready = |slot: u64| {
            origin_ns
                .saturating_add(slot.saturating_mul(period_ns))
                .saturating_add(busy_ns)
        };
        while self.filled.len() < FREE_RUN_BUFFERS && ready(self.next_slot) <= now_ns {
            self.filled.push_back(self.next_slot);
            self.next_slot += 1;
        }
        if self.filled.len() == FREE_RUN_BUFFERS {
            // Every slot that starts before a buffer frees again is lost: the sensor exposes
            // it, the driver has nowhere to put it.
            let first_free = now_ns.saturating_sub(origin_ns).div_ceil(period_ns);
            self.next_slot = self.next_slot.max(first_free);
        }
    }

    fn receive_free_run(
        &mut self,
        origin_ns: u64,
        period_ns: u64,
        base: (u64, u64),
        timeout_ns: u64,
    ) -> Result<Frame, DeviceError> {
        let clock = self.world.virtual_clock();
        let deadline = clock.now_ns().saturating_add(timeout_ns);
        loop {
            self.fill_buffers(origin_ns, period_ns, clock.now_ns());
            let Some(slot) = self.filled.pop_front() else {
                let next_ready = origin_ns
                    .saturating_add(self.next_slot.saturating_mul(period_ns))
                    .saturating_add(self.exposure_ns() + READOUT_NS);
                if next_ready > deadline {
                    clock.advance_to(deadline);
                    return Err(Self::timeout(timeout_ns));
                }
                clock.advance_to(next_ready);
                continue;
            };
            // The slot's exposure is rendered only now that it is dequeued: what is visible
            // during it is already on the timeline.
            let start = origin_ns.saturating_add(slot.saturating_mul(period_ns));
            // A late fault means nothing to a free-running camera read in order.
            if let Some((frame, _)) = self.expose(start, base.0 + slot + 1, base.1 + slot)? {
                return Ok(self.deliver(frame));
            }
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
                crate::num::Num(settings.exposure_us)
            )));
        }
        // Like real sensors: whole microseconds, within the supported range.
        self.exposure_us = settings.exposure_us.round().clamp(10.0, 10_000_000.0);
        if matches!(self.mode, SimMode::FreeRun { .. }) {
            // A free-running sensor's frame period follows its exposure, from now on.
            self.set_trigger_mode(&TriggerMode::FreeRun)?;
        }
        Ok(AcceptedCameraSettings::new(self.exposure_us, 0.0))
    }

    fn set_trigger_mode(&mut self, mode: &TriggerMode) -> Result<(), DeviceError> {
        self.queue.clear();
        self.filled.clear();
        self.mode = match mode {
            TriggerMode::Software => SimMode::Software,
            TriggerMode::FreeRun => {
                let clock = self.world.clock();
                let origin_ns = clock.now_ns();
                let period_ns = (self.exposure_ns() + READOUT_NS).max(1);
                self.next_slot = 0;
                SimMode::FreeRun {
                    origin_ns,
                    period_ns,
                    base_sequence: self.exposures,
                    base_index: self.capture_index,
                }
            }
            TriggerMode::External { .. } => {
                // Pulses from before the camera was armed start nothing.
                self.world
                    .inner
                    .pulses
                    .store(0, std::sync::atomic::Ordering::SeqCst);
                SimMode::External
            }
        };
        Ok(())
    }

    fn software_trigger(&mut self) -> Result<(), DeviceError> {
        self.check_connected()?;
        if self.mode != SimMode::Software {
            return Err(Self::sim_error(
                "software trigger while not in software trigger mode",
            ));
        }
        self.expose_now()
    }

    fn receive(&mut self, timeout_ns: u64) -> Result<Frame, DeviceError> {
        self.check_connected()?;
        if self.mode == SimMode::External {
            let pulses = self
                .world
                .inner
                .pulses
                .swap(0, std::sync::atomic::Ordering::SeqCst);
            for _ in 0..pulses {
                self.expose_now()?;
            }
        }
        if let SimMode::FreeRun {
            origin_ns,
            period_ns,
            base_sequence,
            base_index,
        } = self.mode
        {
            return self.receive_free_run(
                origin_ns,
                period_ns,
                (base_sequence, base_index),
                timeout_ns,
            );
        }
        let clock = self.world.virtual_clock();
        let deadline = clock.now_ns().saturating_add(timeout_ns);
        match self.queue.front() {
            Some(&(ready_ns, _)) if ready_ns <= deadline => {
                clock.advance_to(ready_ns);
                let frame = self.queue.pop_front().map(|(_, f)| f);
                frame
                    .map(|f| self.deliver(f))
                    .ok_or_else(|| Self::timeout(timeout_ns))
            }
            _ => {
                clock.advance_to(deadline);
                Err(Self::timeout(timeout_ns))
            }
        }
    }

    /// Triggered modes take one exposure per trigger, so after the frame counted
    /// `last_sequence` the next exposure is that count plus one, and so is its noise index.
    /// A free-running camera's slots restart from there too.
    fn continue_after(&mut self, last_sequence: u64) {
        self.exposures = last_sequence;
        self.capture_index = last_sequence;
        self.queue.clear();
        self.filled.clear();
        if let SimMode::FreeRun {
            base_sequence,
            base_index,
            ..
        } = &mut self.mode
        {
            *base_sequence = last_sequence;
            *base_index = last_sequence;
        }
    }

    fn dark_frame(&mut self) -> Result<Option<Frame>, DeviceError> {
        self.check_connected()?;
        let clock = self.world.virtual_clock();
        let capture_index = self.capture_index;
        self.capture_index += 1;
        self.exposures += 1;
        if let SimMode::FreeRun {
            base_sequence,
            base_index,
            ..
        } = &mut self.mode
        {
            // The free-running slots not yet read come after the dark frame: their counter
            // and noise index move past it.
            *base_sequence += 1;
            *base_index += 1;
        }
        let start_ns = clock.now_ns();
        let rig = self.world.rig();
        let image = rig
            .capture_dark(self.exposure_us, capture_index)
            .map_err(Self::sim_error)?;
        clock.advance_to(start_ns + self.exposure_ns() + READOUT_NS);
        Ok(Some(Frame {
            sequence: self.exposures,
            exposure_start_ns: start_ns,
            exposure_us: self.exposure_us,
            timestamp: TimestampKind::StartOfExposure,
            image,
        }))
    }
}

impl crate::rig::GroundTruth for SimWorld {
    fn simulator(&self) -> Arc<SimRig> {
        self.rig()
    }
}

/// The simulated world's operator: puts the white target in front of the rig and takes it
/// away, as a person does at a real rig.
struct SimOperator(SimWorld);

impl crate::rig::Operator for SimOperator {
    fn perform(&mut self, action: OperatorAction, message: &str) -> Result<(), DeviceError> {
        self.0.set_subject(match action {
            OperatorAction::PlaceWhiteReference { reflectance } => {
                Subject::WhiteTarget { reflectance }
            }
            OperatorAction::RemoveWhiteReference => Subject::Scene,
        });
        tracing::info!("simulated rig does the operator's step: {message}");
        Ok(())
    }
}

/// Opens the simulated rig: projector and camera in one simulated world, with its ground
/// truth, its operator and the trigger `trigger` names (software or free-run).
pub fn open_rig(
    sim: &SimConfig,
    trigger: &crate::rig::TriggerSettings,
) -> Result<crate::rig::Rig, DeviceError> {
    let world = SimWorld::new(sim)?;
    open_rig_in(world, trigger)
}

/// [`open_rig`] around an already built world.
pub fn open_rig_in(
    world: SimWorld,
    trigger: &crate::rig::TriggerSettings,
) -> Result<crate::rig::Rig, DeviceError> {
    let trigger = crate::rig::trigger::open(trigger)?;
    let mut rig = crate::rig::Rig::new(
        Box::new(crate::rig::projector::sim::SimProjector::new(world.clone())),
        Box::new(SimCamera::new(world.clone())),
        trigger,
        world.clock(),
    )?;
    rig.operator = Box::new(SimOperator(world.clone()));
    rig.truth = Some(Arc::new(world));
    Ok(rig)
}
