//! Sessions: config, capture plan, the crash-safe session folder, manifest and re-separation.
//!
//! A session folder holds `frames/` (every captured frame, written atomically), `journal.jsonl`
//! (one line per frame, appended after its file is in place), the separated images, QA maps and
//! `manifest.json` (written when capture starts, at every phase and at the end), which records the resolved config, the devices as they reported themselves,
//! every pattern with its period in px and mm, and every frame with its timing evidence.

pub mod config;
pub mod error;
pub mod export;
pub mod fit_step;
pub mod manifest;
pub mod measure;
pub mod resume;
pub mod run;
pub mod sink;

pub use config::{ConfigError, SessionConfig};
pub use manifest::{FrameEntry, Manifest, RecordedRole};
pub use measure::Measurement;
pub use run::{
    open_rig, reseparate, resume_session, run_session, run_session_on, run_session_opts,
    run_session_with, RunOptions, SessionError, SessionObserver, SessionPhase, SessionReport,
};
