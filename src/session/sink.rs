//! Where a session's frames go, one capture step at a time: the journaled frame when
//! resuming, else a capture stored in `frames/` and journaled; either way into the manifest's
//! list and to the observer. The subject's patterns and the measurement stage both take their
//! frames through it.

use std::path::Path;

use tracing::warn;

use super::error::SessionError;
use super::manifest::{FrameEntry, Journal, RecordedRole};
use super::observer::{checkpoint, SessionObserver};
use super::resume::Replay;
use crate::image::Image;
use crate::io::{self, IoLayerError};
use crate::rig::{self, CaptureSettings, Frame, Rig};

/// The session folder, its journal, the manifest's frame list, the running capture order,
/// the journal's frames to replay when resuming, and who watches.
pub struct FrameSink<'a> {
    pub dir: &'a Path,
    pub journal: &'a Journal,
    pub frames: &'a mut Vec<FrameEntry>,
    pub order: &'a mut usize,
    pub replay: &'a mut Replay,
    pub observer: &'a mut dyn SessionObserver,
}

/// A frame the sink holds: its file (relative to the session folder) and its image.
pub struct Stored {
    pub file: String,
    pub image: Image,
}

impl FrameSink<'_> {
    /// Capture step `name` as a dark frame taken by the camera itself. `None`: the camera
    /// cannot take one (or, resuming, did not when the session was captured).
    pub fn dark(
        &mut self,
        rig: &mut Rig,
        name: &str,
        role: RecordedRole,
    ) -> Result<Option<Stored>, SessionError> {
        let order = *self.order;
        match self.replay.recorded(order, name, &role, true)? {
            Some(Some((entry, image))) => return self.keep(entry, image, true).map(Some),
            Some(None) => return Ok(None),
            None => {}
        }
        self.before_capture(rig)?;
        let frame = rig::capture_dark(rig).map_err(|e| self.capture_err(e))?;
        let Some(frame) = frame else {
            warn!("{name}: the camera cannot take a dark frame by itself; none subtracted");
            return Ok(None);
        };
        let entry = self.store(name, None, role, &frame)?;
        self.keep(entry, frame.image, false).map(Some)
    }

    /// Capture step `name`: projector raster `raster` captured at `exposure_us` (the set's
    /// pattern `pattern_index`, where it is one).
    #[allow(clippy::too_many_arguments)]
    pub fn pattern(
        &mut self,
        rig: &mut Rig,
        raster: usize,
        pattern_index: Option<usize>,
        name: &str,
        role: RecordedRole,
        exposure_us: f64,
        settings: &CaptureSettings,
    ) -> Result<Stored, SessionError> {
        let order = *self.order;
        if let Some(Some((entry, image))) = self.replay.recorded(order, name, &role, false)? {
            return self.keep(entry, image, true);
        }
        self.before_capture(rig)?;
        let cap = rig::capture_pattern(rig, raster, name, exposure_us, settings)
            .map_err(|e| self.capture_err(e))?;
        let entry = self
            .store(name, pattern_index, role, &cap.frame)?
            .with_capture(&cap);
        self.keep(entry, cap.frame.image, false)
    }

    /// Before a real capture: the stop check, and (the first time when resuming) the
    /// operator's pending step and the camera's counter.
    fn before_capture(&mut self, rig: &mut Rig) -> Result<(), SessionError> {
        checkpoint(&mut *self.observer)?;
        self.replay.before_capture(rig)
    }

    fn capture_err(&self, source: rig::CaptureError) -> SessionError {
        SessionError::Capture {
            captured: *self.order,
            dir: self.dir.to_path_buf(),
            source,
        }
    }

    /// Writes the frame's file (atomically) and makes its entry; the capture loop's timing
    /// evidence is added to a pattern's entry before [`Self::keep`] journals it.
    fn store(
        &mut self,
        name: &str,
        pattern_index: Option<usize>,
        role: RecordedRole,
        frame: &Frame,
    ) -> Result<FrameEntry, SessionError> {
        let order = *self.order;
        let file = store_frame(self.dir, order, name, &frame.image)?;
        self.observer.frame_written(order, &file);
        Ok(FrameEntry::new(
            order,
            file,
            pattern_index,
            name,
            role,
            frame,
        ))
    }

    /// Journals a newly captured entry (its file is in place) or takes a replayed one, and
    /// records it in the manifest's list.
    fn keep(
        &mut self,
        entry: FrameEntry,
        image: Image,
        replayed: bool,
    ) -> Result<Stored, SessionError> {
        if !replayed {
            self.journal
                .append(&entry)
                .map_err(|source| IoLayerError::Io {
                    path: self.dir.to_path_buf(),
                    action: "write",
                    source,
                })?;
        }
        let file = entry.file.clone();
        self.observer.frame_image(&entry, &image);
        self.observer.frame_stored(&entry, replayed);
        self.frames.push(entry);
        *self.order += 1;
        Ok(Stored { file, image })
    }
}

/// Writes capture `order`'s frame as `frames/NNN-<name>` (16-bit PNG or float EXR) and
/// returns its path relative to `dir`.
pub fn store_frame(
    dir: &Path,
    order: usize,
    name: &str,
    image: &Image,
) -> Result<String, SessionError> {
    let stem = super::layout::frame_stem(order, name);
    let written = io::write_frame(&dir.join(&stem), image)?;
    let rel = written
        .strip_prefix(dir)
        .map(|p| p.to_string_lossy().into_owned())
        .unwrap_or_else(|_| written.to_string_lossy().into_owned());
    Ok(rel)
}
