//! Sessions: the config, the plan, the capture, separation, measurement and fit steps, and the
//! crash-safe session folder they write.
//!
//! A session is one state machine ([`run::SessionRun`]) that the CLI and the daemon both drive.
//! Its folder ([`layout`]) holds `frames/` (every captured frame, written atomically),
//! `journal.jsonl` (one line per frame, appended after its file is in place), the separated
//! images, QA maps, the measurement and fit, and `manifest.json` (written when capture starts,
//! at every phase and at the end), which records the resolved config, the devices as they
//! reported themselves, every pattern with its period in px and mm, and every frame with its
//! timing evidence.
//!
//! The modules depend one way: `layout` and `config` on nothing of the session; `error` on
//! `config`; `manifest` on those; `plan`, `observer`, `previous`, `resume`, `sink` on the
//! manifest; the steps (`capture`, `measure`, `separation`, `export`, `fit_step`, `truth`) on
//! those; `run`, the state machine, on everything.

pub mod capture;
pub mod config;
pub mod error;
pub mod export;
pub mod fit_step;
pub mod layout;
pub mod manifest;
pub mod measure;
pub mod observer;
pub mod plan;
pub mod previous;
pub mod resume;
pub mod run;
pub mod separation;
pub mod sink;
pub mod truth;

pub use config::{ConfigError, SessionConfig};
pub use error::SessionError;
pub use manifest::{read_manifest, FrameEntry, Manifest, RecordedRole};
pub use measure::Measurement;
pub use observer::{NoObserver, RunOptions, SessionObserver, SessionPhase};
pub use plan::open_rig;
pub use run::{
    resume_session, run_session, run_session_on, run_session_opts, run_session_with, SessionReport,
    SessionRun, Step,
};
pub use separation::reseparate;
