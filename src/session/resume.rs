//! Resuming an interrupted session (`skinrig session --resume DIR`).
//!
//! A session folder is crash-safe by construction: every frame file is written atomically
//! (a temporary file renamed into place), and its journal line is appended only after that,
//! so the journal names complete frames only. The manifest is written when capture starts
//! and at every phase. Resuming:
//! 1. reads the manifest (the config as resolved, the devices as they accepted their
//!    settings, the pattern plan) and the journal strictly: a torn last line is the entry in
//!    flight at the crash, anything else that does not parse is corruption (an error);
//! 2. checks every journaled frame file is there, removes temporary files and any frame file
//!    the journal does not name (the frame in flight is never trusted), and rewrites the
//!    journal without a torn tail;
//! 3. runs the session again with the recorded config: the devices must report what was
//!    recorded and the plan must name the same patterns (a mismatch is an error, not a mixed
//!    session); each journaled frame is read back from disk in place of capturing it, and
//!    capture goes on from the first frame not in the journal. The operator's last step
//!    before that point (the white target placed) is asked for again, and the camera's frame
//!    counter continues after the journal's last frame ([`crate::rig::Camera::continue_after`]).
//!
//! Separation, measurement, fit and export are rerun from the frames, so a folder interrupted
//! at any point resumes to the outputs of an uninterrupted session; on the simulated rig
//! (triggered) those are the same bytes.

use std::path::{Path, PathBuf};

use tracing::{info, warn};

use super::config::SessionConfig;
use super::error::SessionError;
use super::layout::{FOLDERS, FRAMES_DIR, JOURNAL_FILE};
use super::manifest::read_manifest;
use super::manifest::{FrameEntry, Journal, Manifest, RecordedRole, ResumeRecord};
use crate::image::Image;
use crate::io;
use crate::rig::{OperatorAction, Rig};

/// What a session folder holds for resuming: the recorded manifest and the frames its
/// journal names, checked.
#[derive(Debug, Clone)]
pub struct Resumable {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub frames: Vec<FrameEntry>,
    /// Files removed (relative to the folder): temporary files and the frame in flight.
    pub removed: Vec<String>,
}

impl Resumable {
    /// The record of this resumption for the manifest.
    pub fn record(&self) -> ResumeRecord {
        ResumeRecord {
            unix_s: super::manifest::unix_now_s(),
            frames_kept: self.frames.len(),
            removed: self.removed.clone(),
        }
    }
}

fn resume_err(dir: &Path, message: impl Into<String>) -> SessionError {
    SessionError::Resume {
        dir: dir.to_path_buf(),
        message: message.into(),
    }
}

/// A temporary file of the atomic writer (`.<name>.tmp-<pid>-<n>`) or of the journal.
fn is_temp_name(name: &str) -> bool {
    name.starts_with('.') && name.contains(".tmp-")
}

/// A path a journal entry may name: relative, inside `frames/`, no `..`.
fn frame_path_ok(file: &str) -> bool {
    let p = Path::new(file);
    p.starts_with("frames")
        && p.components()
            .all(|c| matches!(c, std::path::Component::Normal(_)))
}

/// Reads and checks `dir` for resuming, and tidies it (see the module notes). `user_cfg`, if
/// given, must be the config the session recorded.
pub fn prepare(dir: &Path, user_cfg: Option<&SessionConfig>) -> Result<Resumable, SessionError> {
    let manifest = read_manifest(dir).map_err(|e| match e {
        SessionError::Io(io) => resume_err(
            dir,
            format!("{io}: not a session folder (or the session never started capturing)"),
        ),
        other => other,
    })?;
    if manifest.status == "complete" {
        return Err(resume_err(
            dir,
            "the session is complete: nothing to resume (re-separate or refit it with `separate --session` / `fit --session`)",
        ));
    }
    if let Some(user) = user_cfg {
        check_config(dir, &manifest.config, user)?;
    }
    let (frames, torn) =
        Journal::read_checked(dir).map_err(|e| resume_err(dir, format!("journal: {e}")))?;
    if torn {
        warn!(
            "{}: the journal's last line was torn by the crash: that frame is captured again",
            dir.display()
        );
    }
    for f in &frames {
        if !frame_path_ok(&f.file) {
            return Err(resume_err(
                dir,
                format!(
                    "journal frame {} names `{}`, not a file under frames/",
                    f.order, f.file
                ),
            ));
        }
        let path = dir.join(&f.file);
        if !path.is_file() {
            return Err(resume_err(
                dir,
                format!(
                    "journal frame {} ({}) is missing: the folder was changed after the crash",
                    f.order, f.file
                ),
            ));
        }
    }
    let mut removed = Vec::new();
    // Temporary files anywhere the session writes, and frames the journal does not name.
    for sub in FOLDERS {
        let d = dir.join(sub);
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let rel = if sub == "." {
                name.clone()
            } else {
                format!("{sub}/{name}")
            };
            let stray_frame = sub == FRAMES_DIR && !frames.iter().any(|f| f.file == rel);
            if (is_temp_name(&name) || stray_frame) && entry.path().is_file() {
                std::fs::remove_file(entry.path()).map_err(|source| io::IoLayerError::Io {
                    path: entry.path(),
                    action: "remove",
                    source,
                })?;
                info!(
                    "{}: removed {rel} (not a complete, journaled file)",
                    dir.display()
                );
                removed.push(rel);
            }
        }
    }
    removed.sort();
    Journal::rewrite(dir, &frames).map_err(|source| io::IoLayerError::Io {
        path: dir.join(JOURNAL_FILE),
        action: "write",
        source,
    })?;
    Ok(Resumable {
        dir: dir.to_path_buf(),
        manifest,
        frames,
        removed,
    })
}

/// The user's config must be the recorded one. The session fills in the separator's noise
/// model from the simulated camera where the config leaves it out; that difference is not
/// one.
fn check_config(
    dir: &Path,
    recorded: &SessionConfig,
    user: &SessionConfig,
) -> Result<(), SessionError> {
    let mut user = user.clone();
    if user.separation.noise.is_none() {
        user.separation.noise = recorded.separation.noise;
    }
    if &user == recorded {
        return Ok(());
    }
    let table = |c: &SessionConfig| toml::Value::try_from(c).ok();
    let differing: Vec<String> = match (table(recorded), table(&user)) {
        (Some(toml::Value::Table(a)), Some(toml::Value::Table(b))) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter()
                .filter(|k| a.get(*k) != b.get(*k))
                .map(|k| format!("[{k}]"))
                .collect()
        }
        _ => Vec::new(),
    };
    Err(resume_err(
        dir,
        format!(
            "the config differs from the one the session recorded ({}): resume with the recorded one (leave out --config) or start a new session",
            if differing.is_empty() {
                "in some setting".to_string()
            } else {
                differing.join(", ")
            }
        ),
    ))
}

/// During a run: the journaled frames stand in for captures until they run out.
pub struct Replay {
    dir: PathBuf,
    frames: Vec<FrameEntry>,
    /// The operator's last step while replaying: asked for again before the next capture.
    pending_operator: Option<(OperatorAction, String)>,
    capturing: bool,
}

impl Replay {
    /// Nothing to replay: a new session.
    pub fn none(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            frames: Vec::new(),
            pending_operator: None,
            capturing: true,
        }
    }

    pub fn from(r: &Resumable) -> Self {
        Self {
            dir: r.dir.clone(),
            frames: r.frames.clone(),
            pending_operator: None,
            capturing: r.frames.is_empty(),
        }
    }

    /// Frames taken from the journal.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Capture `order`'s journaled frame, where there is one, read back from its file; the
    /// plan's `name` and `role` must be what was recorded. `optional`: a step the camera may
    /// have skipped (a dark frame it cannot take), so a journaled frame of another kind at
    /// this order means the step took none: `Ok(Some(None))`.
    pub fn recorded(
        &mut self,
        order: usize,
        name: &str,
        role: &RecordedRole,
        optional: bool,
    ) -> Result<Option<Option<(FrameEntry, Image)>>, SessionError> {
        let Some(entry) = self.frames.get(order) else {
            return Ok(None);
        };
        if entry.pattern != name || &entry.role != role {
            if optional {
                return Ok(Some(None));
            }
            return Err(resume_err(
                &self.dir,
                format!(
                    "journal frame {order} is '{}' ({:?}), the plan now captures '{name}' ({role:?}) there: the session was made by another plan",
                    entry.pattern, entry.role
                ),
            ));
        }
        let image = io::read_image(&self.dir.join(&entry.file))?;
        Ok(Some(Some((entry.clone(), image))))
    }

    /// Whether capture `order` comes from the journal.
    pub fn covers(&self, order: usize) -> bool {
        order < self.frames.len()
    }

    /// An operator step: done now, or (while frames still come from the journal) kept for
    /// before the first real capture, since only the last one before it matters.
    pub fn operator(
        &mut self,
        rig: &mut Rig,
        order: usize,
        action: OperatorAction,
        message: &str,
    ) -> Result<(), SessionError> {
        if self.covers(order) {
            self.pending_operator = Some((action, message.to_string()));
            return Ok(());
        }
        self.pending_operator = None;
        perform(rig, action, message)
    }

    /// Before each real capture: on the first, the operator's pending step and the camera's
    /// counter after the journal's last frame.
    pub fn before_capture(&mut self, rig: &mut Rig) -> Result<(), SessionError> {
        if self.capturing {
            return Ok(());
        }
        self.capturing = true;
        if let Some((action, message)) = self.pending_operator.take() {
            perform(rig, action, &format!("resuming the session: {message}"))?;
        }
        if let Some(last) = self.frames.last() {
            rig.camera.continue_after(last.sequence);
            info!(
                "resuming capture at frame {} after the journal's {} frames",
                self.frames.len(),
                self.frames.len()
            );
        }
        Ok(())
    }
}

fn perform(rig: &mut Rig, action: OperatorAction, message: &str) -> Result<(), SessionError> {
    rig.operator
        .perform(action, message)
        .map_err(|e| SessionError::Operator {
            message: format!("{message}: {e}"),
        })
}

/// A recorded device or plan must be what the resumed session has now.
fn check_same<T: PartialEq + std::fmt::Debug>(
    dir: &Path,
    what: &str,
    recorded: &T,
    now: &T,
) -> Result<(), SessionError> {
    if recorded == now {
        return Ok(());
    }
    Err(SessionError::Resume {
        dir: dir.to_path_buf(),
        message: format!(
            "the {what} differs from what the session recorded (recorded {recorded:?}, now {now:?}): resume with the same devices and software, or start a new session"
        ),
    })
}

/// A resumed session's plan and devices must be what its manifest recorded.
pub(crate) fn check_resumed_rig(
    dir: &Path,
    rec: &Manifest,
    now: &Manifest,
) -> Result<(), SessionError> {
    check_same(dir, "pattern plan", &rec.patterns, &now.patterns)?;
    check_same(dir, "projector", &rec.projector, &now.projector)?;
    check_same(dir, "camera", &rec.camera, &now.camera)?;
    check_same(
        dir,
        "camera's accepted settings",
        &rec.camera_accepted,
        &now.camera_accepted,
    )?;
    check_same(dir, "trigger", &rec.trigger, &now.trigger)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_and_frame_names() {
        assert!(is_temp_name(".003-white.png.tmp-123-4"));
        assert!(is_temp_name(".journal.jsonl.tmp-99"));
        assert!(!is_temp_name("003-white.png"));
        assert!(frame_path_ok("frames/003-white.png"));
        assert!(!frame_path_ok("frames/../manifest.json"));
        assert!(!frame_path_ok("/etc/passwd"));
        assert!(!frame_path_ok("direct.exr"));
    }
}
