//! Who watches a session and how it is run beyond its config: the phases a session goes
//! through, the observer told of each phase and frame (a progress display, the control API's
//! event stream) that may ask it to stop, and the operator at a real rig.

use super::error::SessionError;
use super::manifest::FrameEntry;
use crate::image::Image;
use crate::rig;

/// The phases of a session, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SessionPhase {
    /// Devices open and configured, the manifest written: frames are captured.
    Capturing,
    Separating,
    /// Writing the separated images and previews.
    Exporting,
    /// Albedo calibration and the line profiles.
    Measuring,
    Fitting,
    /// Ground truth and the final manifest.
    Finishing,
}

impl SessionPhase {
    pub fn name(self) -> &'static str {
        match self {
            Self::Capturing => "capturing",
            Self::Separating => "separating",
            Self::Exporting => "exporting",
            Self::Measuring => "measuring",
            Self::Fitting => "fitting",
            Self::Finishing => "finishing",
        }
    }
}

/// Who watches a session as it goes (a progress display, a control API's event stream).
/// Every method has a default that does nothing.
pub trait SessionObserver: Send {
    /// A phase begins.
    fn phase(&mut self, phase: SessionPhase) {
        let _ = phase;
    }
    /// Capture `order`'s frame file is in place; its journal line is not written yet.
    fn frame_written(&mut self, order: usize, file: &str) {
        let _ = (order, file);
    }
    /// A frame's image, as it is stored (or read back when resuming): for a live look at the
    /// session (the daemon's preview). Called before [`Self::frame_stored`].
    fn frame_image(&mut self, entry: &FrameEntry, image: &Image) {
        let _ = (entry, image);
    }
    /// A frame is journaled (captured now, or read back from the journal when resuming:
    /// `replayed`).
    fn frame_stored(&mut self, entry: &FrameEntry, replayed: bool) {
        let _ = (entry, replayed);
    }
    /// Asked before every capture and at every phase: `Some(reason)` stops the session there
    /// ([`SessionError::Stopped`]), leaving a folder that can be resumed.
    fn stop_requested(&mut self) -> Option<String> {
        None
    }
}

/// Stops the session here if the observer asks.
pub(crate) fn checkpoint(observer: &mut dyn SessionObserver) -> Result<(), SessionError> {
    match observer.stop_requested() {
        Some(reason) => Err(SessionError::Stopped { reason }),
        None => Ok(()),
    }
}

/// Nobody watching.
#[derive(Debug, Default)]
pub struct NoObserver;

impl SessionObserver for NoObserver {}

/// How a session is run beyond its config.
#[derive(Default)]
pub struct RunOptions {
    /// The person at a real rig (the simulated rig has its own).
    pub operator: Option<Box<dyn rig::Operator>>,
    pub observer: Option<Box<dyn SessionObserver>>,
}
