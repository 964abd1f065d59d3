//! The capture step: the dark frame and the subject's patterns in plan order, each frame
//! stored through the [`FrameSink`] and folded into the separator as it arrives.

use indicatif::ProgressBar;

use super::config::SessionConfig;
use super::error::SessionError;
use super::manifest::RecordedRole;
use super::plan::{frame_role, recorded_role};
use super::sink::FrameSink;
use crate::pattern::PatternSet;
use crate::rig::Rig;
use crate::separate::Separator;

/// The dark frame (when the config asks for one) and every pattern of `set` in `plan` order
/// at `exposure_us`, into `sink` and `separator`.
#[allow(clippy::too_many_arguments)]
pub fn capture_patterns(
    cfg: &SessionConfig,
    set: &PatternSet,
    plan: &[usize],
    exposure_us: f64,
    rig: &mut Rig,
    sink: &mut FrameSink<'_>,
    separator: &mut Separator,
    progress: &ProgressBar,
) -> Result<(), SessionError> {
    if cfg.session.dark_frame {
        if let Some(dark) = sink.dark(rig, "dark", RecordedRole::Dark)? {
            separator.set_dark(&dark.image)?;
        }
        progress.inc(1);
    }
    for &pi in plan {
        let p = &set.patterns[pi];
        progress.set_message(p.name.clone());
        let role = recorded_role(p);
        let frame_role = frame_role(&role);
        let stored = sink.pattern(rig, pi, Some(pi), &p.name, role, exposure_us, &cfg.capture)?;
        if let Some(fr) = frame_role {
            // The frame is on disk; hand its buffer over so the separator can fold frames in
            // batches without copying them.
            separator.push_owned(stored.image, fr, &p.name)?;
        }
        progress.inc(1);
    }
    Ok(())
}
