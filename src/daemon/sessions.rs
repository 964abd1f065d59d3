//! The daemon's sessions: their records, the thread each runs on, and the events they publish.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};

use indicatif::ProgressBar;
use serde::Serialize;
use tokio::sync::broadcast;
use tracing::{info, warn};

use super::devices::{Devices, DevicesStatus};
use super::preview::LivePreview;
use crate::image::Image;
use crate::rig::{DeviceError, Operator, OperatorAction, Rig};
use crate::session::{
    self, FrameEntry, RunOptions, SessionConfig, SessionError, SessionObserver, SessionPhase,
    SessionReport, SessionRun,
};

/// Where a session stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SessionState {
    Running,
    /// An operator step: a person must do what `message` says, then `POST .../continue`.
    Waiting,
    Complete,
    Failed,
    /// Stopped part-way (aborted, or the daemon died): `POST .../resume` continues it.
    Interrupted,
}

/// A session as the API reports it.
#[derive(Debug, Clone, Serialize)]
pub struct SessionStatus {
    pub id: String,
    pub dir: PathBuf,
    pub state: SessionState,
    pub frames_captured: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phase: Option<SessionPhase>,
    /// What the operator must do (`waiting`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The separation's error against ground truth (simulated rig), once complete.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_error: Option<session::manifest::TruthError>,
}

impl SessionStatus {
    /// A session in `state` with nothing captured or said yet.
    fn new(id: &str, dir: PathBuf, state: SessionState) -> Self {
        Self {
            id: id.to_string(),
            dir,
            state,
            frames_captured: 0,
            phase: None,
            message: None,
            error: None,
            truth_error: None,
        }
    }
}

/// One published event (`GET /events`).
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// Increases by one per event: a client that sees a gap missed events.
    pub seq: u64,
    pub session: String,
    /// `state`, `phase`, `frame` or `waiting`.
    pub kind: &'static str,
    pub detail: serde_json::Value,
}

/// Session names are names: 1–64 characters of `A–Z a–z 0–9 . _ -`, not starting with `.`.
pub fn validate_name(name: &str) -> Result<(), String> {
    if name.is_empty() || name.len() > 64 {
        return Err(format!(
            "a session name has 1 to 64 characters, this one {}",
            name.len()
        ));
    }
    if name.starts_with('.') {
        return Err(format!("`{name}`: a session name may not start with `.`"));
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
    {
        return Err(format!(
            "`{}`: a session name is letters, digits, `.`, `_` and `-` only, not {c:?}",
            name.escape_default()
        ));
    }
    Ok(())
}

/// What the API can be refused with.
#[derive(Debug)]
pub enum Refusal {
    BadRequest(String),
    NotFound(String),
    Conflict(String),
    Internal(String),
}

/// A second session while one runs is refused, not queued.
fn one_at_a_time(running: &Option<Running>) -> Result<(), Refusal> {
    match running {
        Some(r) => Err(Refusal::Conflict(format!(
            "session `{}` is running: one session at a time (abort it, or wait)",
            r.id
        ))),
        None => Ok(()),
    }
}

/// The controls of the running session.
struct Running {
    id: String,
    abort: Arc<AtomicBool>,
    /// Set while the session waits for the operator.
    proceed: Arc<Mutex<Option<mpsc::Sender<()>>>>,
}

pub struct Registry {
    root: PathBuf,
    config: SessionConfig,
    sessions: Mutex<BTreeMap<String, SessionStatus>>,
    running: Mutex<Option<Running>>,
    events: broadcast::Sender<Event>,
    seq: AtomicU64,
    devices: Devices,
    /// The running (or last) session's separation so far.
    live: Mutex<Option<(String, LivePreview)>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere must not take the API down: the data is plain records.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Registry {
    /// The registry of `root`'s session folders: complete ones as `complete`, unfinished ones
    /// as `interrupted`.
    pub fn open(root: PathBuf, config: SessionConfig) -> Self {
        let (events, _) = broadcast::channel(256);
        let mut sessions = BTreeMap::new();
        if let Ok(entries) = std::fs::read_dir(&root) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                let dir = e.path();
                if validate_name(&name).is_err() || !dir.join("manifest.json").is_file() {
                    continue;
                }
                let status = match session::read_manifest(&dir) {
                    Ok(m) => {
                        let complete = m.status == "complete";
                        let state = if complete {
                            SessionState::Complete
                        } else {
                            SessionState::Interrupted
                        };
                        SessionStatus {
                            frames_captured: m.frames.len(),
                            error: (!complete).then(|| m.status.clone()),
                            truth_error: m.sim.as_ref().and_then(|s| s.error),
                            ..SessionStatus::new(&name, dir.clone(), state)
                        }
                    }
                    Err(e) => SessionStatus {
                        error: Some(e.to_string()),
                        ..SessionStatus::new(&name, dir.clone(), SessionState::Failed)
                    },
                };
                sessions.insert(name, status);
            }
        }
        info!(
            "{} session folders under {}",
            sessions.len(),
            root.display()
        );
        Self {
            root,
            config,
            sessions: Mutex::new(sessions),
            running: Mutex::new(None),
            events,
            seq: AtomicU64::new(0),
            devices: Devices::default(),
            live: Mutex::new(None),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.events.subscribe()
    }

    fn publish(&self, session: &str, kind: &'static str, detail: serde_json::Value) {
        let seq = self.seq.fetch_add(1, Ordering::Relaxed);
        // No subscriber is no error; a lagging one misses events, it never blocks this.
        let _ = self.events.send(Event {
            seq,
            session: session.to_string(),
            kind,
            detail,
        });
    }

    fn update(&self, id: &str, f: impl FnOnce(&mut SessionStatus)) {
        if let Some(s) = lock(&self.sessions).get_mut(id) {
            f(s);
        }
    }

    fn set_state(&self, id: &str, state: SessionState, error: Option<String>) {
        self.update(id, |s| {
            s.state = state;
            s.error = error.clone();
            if state != SessionState::Waiting {
                s.message = None;
            }
        });
        self.publish(
            id,
            "state",
            serde_json::json!({ "state": state, "error": error }),
        );
    }

    pub fn list(&self) -> Vec<SessionStatus> {
        lock(&self.sessions).values().cloned().collect()
    }

    pub fn get(&self, id: &str) -> Option<SessionStatus> {
        lock(&self.sessions).get(id).cloned()
    }

    pub fn devices(&self) -> DevicesStatus {
        self.devices.status()
    }

    /// Session `id`'s separation so far (`direct` or `global`), from its frames, while it has
    /// no written one.
    pub fn live_preview(&self, id: &str, which: &str) -> Option<(Image, usize)> {
        let live = lock(&self.live);
        let (lid, preview) = live.as_ref()?;
        (lid == id)
            .then(|| preview.image(which).map(|im| (im, preview.frames())))
            .flatten()
    }

    /// Runs a session on the devices `cfg` names (held between sessions, see
    /// [`super::devices`]): `begin` plans it on the rig, then it is stepped to the end.
    fn drive(
        &self,
        cfg: &SessionConfig,
        opts: RunOptions,
        begin: impl for<'a> FnOnce(&'a mut Rig, RunOptions) -> Result<SessionRun<'a>, SessionError>,
    ) -> Result<SessionReport, SessionError> {
        let mut lent = self.devices.lend(cfg)?;
        let result = begin(&mut lent.rig, opts).and_then(SessionRun::run);
        self.devices.give_back(lent, result.as_ref().err());
        result
    }

    pub fn running_id(&self) -> Option<String> {
        lock(&self.running).as_ref().map(|r| r.id.clone())
    }

    /// Starts session `name` with `config_text` (TOML; `None`: the daemon's config).
    pub fn start(
        self: &Arc<Self>,
        name: &str,
        config_text: Option<&str>,
    ) -> Result<SessionStatus, Refusal> {
        validate_name(name).map_err(Refusal::BadRequest)?;
        let cfg = match config_text {
            Some(text) => SessionConfig::from_toml_str(text, "of the start request")
                .map_err(|e| Refusal::BadRequest(e.to_string()))?,
            None => self.config.clone(),
        };
        cfg.validate("of the start request")
            .map_err(|e| Refusal::BadRequest(e.to_string()))?;
        let dir = self.root.join(name);
        let mut running = lock(&self.running);
        one_at_a_time(&running)?;
        if lock(&self.sessions).contains_key(name) || dir.join("manifest.json").exists() {
            return Err(Refusal::Conflict(format!(
                "a session `{name}` exists: choose another name, or resume it"
            )));
        }
        let status = SessionStatus::new(name, dir.clone(), SessionState::Running);
        // The record first, for the thread's first updates; gone again if no thread starts.
        // The thread's end waits for `running`, held here until the controls are in place.
        lock(&self.sessions).insert(name.to_string(), status.clone());
        let spawned = self.spawn(name, move |registry, opts| {
            session::plan::check_config(&cfg)?;
            registry.drive(&cfg, opts, |rig, opts| {
                SessionRun::start(&cfg, rig, &dir, &ProgressBar::hidden(), opts)
            })
        });
        let spawned = match spawned {
            Ok(s) => s,
            Err(e) => {
                lock(&self.sessions).remove(name);
                return Err(e);
            }
        };
        *running = Some(spawned);
        drop(running);
        self.publish(name, "state", serde_json::json!({ "state": "running" }));
        Ok(status)
    }

    /// Resumes interrupted (or failed) session `id`.
    pub fn resume(self: &Arc<Self>, id: &str) -> Result<SessionStatus, Refusal> {
        let mut running = lock(&self.running);
        one_at_a_time(&running)?;
        let status = self
            .get(id)
            .ok_or_else(|| Refusal::NotFound(format!("no session `{id}`")))?;
        if !matches!(
            status.state,
            SessionState::Interrupted | SessionState::Failed
        ) {
            return Err(Refusal::Conflict(format!(
                "session `{id}` is {:?}: only an interrupted or failed session resumes",
                status.state
            )));
        }
        let dir = status.dir.clone();
        self.update(id, |s| {
            s.state = SessionState::Running;
            s.error = None;
        });
        let spawned = self.spawn(id, move |registry, opts| {
            let cfg = session::read_manifest(&dir)?.config;
            registry.drive(&cfg, opts, |rig, opts| {
                SessionRun::resume(&dir, None, rig, &ProgressBar::hidden(), opts)
            })
        });
        let spawned = match spawned {
            Ok(s) => s,
            Err(e) => {
                let before = status.clone();
                self.update(id, |s| *s = before);
                return Err(e);
            }
        };
        *running = Some(spawned);
        drop(running);
        self.publish(id, "state", serde_json::json!({ "state": "running" }));
        Ok(self.get(id).unwrap_or(status))
    }

    /// Asks the running session `id` to stop before its next capture or phase.
    pub fn abort(&self, id: &str) -> Result<(), Refusal> {
        let running = lock(&self.running);
        match running.as_ref() {
            Some(r) if r.id == id => {
                r.abort.store(true, Ordering::Release);
                // A session waiting for the operator stops waiting.
                lock(&r.proceed).take();
                Ok(())
            }
            _ => Err(self.not_running(id)),
        }
    }

    /// Confirms the operator step session `id` waits on.
    pub fn proceed(&self, id: &str) -> Result<(), Refusal> {
        let running = lock(&self.running);
        match running.as_ref() {
            Some(r) if r.id == id => match lock(&r.proceed).take() {
                Some(tx) => {
                    let _ = tx.send(());
                    Ok(())
                }
                None => Err(Refusal::Conflict(format!(
                    "session `{id}` is not waiting for the operator"
                ))),
            },
            _ => Err(self.not_running(id)),
        }
    }

    fn not_running(&self, id: &str) -> Refusal {
        if self.get(id).is_some() {
            Refusal::Conflict(format!("session `{id}` is not running"))
        } else {
            Refusal::NotFound(format!("no session `{id}`"))
        }
    }

    /// Runs `work` on a thread of its own with this registry's observer and operator.
    fn spawn(
        self: &Arc<Self>,
        id: &str,
        work: impl FnOnce(&Registry, RunOptions) -> Result<SessionReport, SessionError> + Send + 'static,
    ) -> Result<Running, Refusal> {
        let abort = Arc::new(AtomicBool::new(false));
        let proceed = Arc::new(Mutex::new(None));
        let observer = DaemonObserver {
            registry: self.clone(),
            id: id.to_string(),
            abort: abort.clone(),
            frames: 0,
        };
        let operator = DaemonOperator {
            registry: self.clone(),
            id: id.to_string(),
            abort: abort.clone(),
            proceed: proceed.clone(),
        };
        let registry = self.clone();
        let id_owned = id.to_string();
        let aborted = abort.clone();
        *lock(&self.live) = Some((id.to_string(), LivePreview::default()));
        std::thread::Builder::new()
            .name(format!("session-{id}"))
            .spawn(move || {
                let opts = RunOptions {
                    operator: Some(Box::new(operator)),
                    observer: Some(Box::new(observer)),
                };
                let result = work(&registry, opts);
                registry.finish(&id_owned, result, aborted.load(Ordering::Acquire));
            })
            .map_err(|e| Refusal::Internal(format!("cannot start the session's thread: {e}")))?;
        Ok(Running {
            id: id.to_string(),
            abort,
            proceed,
        })
    }

    fn finish(
        &self,
        id: &str,
        result: Result<session::SessionReport, SessionError>,
        aborted: bool,
    ) {
        *lock(&self.running) = None;
        match result {
            Ok(report) => {
                self.update(id, |s| {
                    s.frames_captured = report.frames;
                    s.truth_error = report.truth_error;
                    s.phase = None;
                });
                info!("session {id} complete: {} frames", report.frames);
                self.set_state(id, SessionState::Complete, None);
            }
            Err(e) => {
                let resumable = self
                    .get(id)
                    .is_some_and(|s| s.dir.join("manifest.json").exists());
                let stopped = aborted || matches!(e, SessionError::Stopped { .. });
                let state = if stopped && resumable {
                    SessionState::Interrupted
                } else {
                    SessionState::Failed
                };
                warn!("session {id}: {e}");
                self.set_state(id, state, Some(e.to_string()));
            }
        }
    }
}

struct DaemonObserver {
    registry: Arc<Registry>,
    id: String,
    abort: Arc<AtomicBool>,
    frames: usize,
}

impl SessionObserver for DaemonObserver {
    fn phase(&mut self, phase: SessionPhase) {
        self.registry.update(&self.id, |s| s.phase = Some(phase));
        self.registry
            .publish(&self.id, "phase", serde_json::json!({ "phase": phase }));
    }

    fn frame_image(&mut self, entry: &FrameEntry, image: &Image) {
        if let Some((id, live)) = lock(&self.registry.live).as_mut() {
            if *id == self.id {
                live.add(&entry.role, image);
            }
        }
    }

    fn frame_stored(&mut self, entry: &FrameEntry, replayed: bool) {
        self.frames = entry.order + 1;
        let n = self.frames;
        self.registry.update(&self.id, |s| s.frames_captured = n);
        self.registry.publish(
            &self.id,
            "frame",
            serde_json::json!({
                "order": entry.order,
                "pattern": entry.pattern,
                "file": entry.file,
                "replayed": replayed,
            }),
        );
    }

    fn stop_requested(&mut self) -> Option<String> {
        self.abort
            .load(Ordering::Acquire)
            .then(|| "aborted through the control API".to_string())
    }
}

/// The person at a real rig, through the API: the session waits until `POST .../continue`.
struct DaemonOperator {
    registry: Arc<Registry>,
    id: String,
    abort: Arc<AtomicBool>,
    proceed: Arc<Mutex<Option<mpsc::Sender<()>>>>,
}

impl Operator for DaemonOperator {
    fn perform(&mut self, action: OperatorAction, message: &str) -> Result<(), DeviceError> {
        let (tx, rx) = mpsc::channel();
        *lock(&self.proceed) = Some(tx);
        let msg = message.to_string();
        self.registry.update(&self.id, |s| {
            s.state = SessionState::Waiting;
            s.message = Some(msg.clone());
        });
        self.registry.publish(
            &self.id,
            "waiting",
            serde_json::json!({ "action": action, "message": message }),
        );
        // The sender is dropped on abort: the wait ends either way.
        let got = rx.recv();
        lock(&self.proceed).take();
        if got.is_err() || self.abort.load(Ordering::Acquire) {
            return Err(DeviceError::Failed {
                device: "operator".into(),
                reason: "aborted while waiting for the operator".into(),
            });
        }
        self.registry.update(&self.id, |s| {
            s.state = SessionState::Running;
            s.message = None;
        });
        self.registry
            .publish(&self.id, "state", serde_json::json!({ "state": "running" }));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn registry() -> (tempfile::TempDir, Arc<Registry>) {
        let tmp = tempfile::tempdir().unwrap();
        let cfg = SessionConfig::embedded_default().unwrap();
        let r = Arc::new(Registry::open(tmp.path().to_path_buf(), cfg));
        lock(&r.sessions).insert(
            "t".into(),
            SessionStatus::new("t", tmp.path().join("t"), SessionState::Running),
        );
        (tmp, r)
    }

    fn wait_for(r: &Registry, state: SessionState) -> SessionStatus {
        for _ in 0..2000 {
            if let Some(s) = r.get("t").filter(|s| s.state == state) {
                return s;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        panic!("never {state:?}: {:?}", r.get("t"));
    }

    /// A session body that asks the operator once and then stops as aborted.
    fn ask_operator(_: &Registry, opts: RunOptions) -> Result<SessionReport, SessionError> {
        let mut op = opts.operator.expect("the daemon's operator");
        op.perform(
            OperatorAction::PlaceWhiteReference { reflectance: 0.99 },
            "place the target",
        )?;
        Err(SessionError::Stopped {
            reason: "the step was done".into(),
        })
    }

    #[test]
    fn an_operator_step_waits_until_continue() {
        let (_tmp, r) = registry();
        let mut events = r.subscribe();
        let running = r.spawn("t", ask_operator).unwrap();
        *lock(&r.running) = Some(running);
        let s = wait_for(&r, SessionState::Waiting);
        assert_eq!(s.message.as_deref(), Some("place the target"));
        r.proceed("t").unwrap();
        // Continued: the body went on past the step (and ended as it says).
        let s = wait_for(&r, SessionState::Failed);
        assert!(s.error.unwrap_or_default().contains("the step was done"));
        assert!(r.running_id().is_none());
        let mut kinds = Vec::new();
        while let Ok(e) = events.try_recv() {
            kinds.push(e.kind);
        }
        assert!(
            kinds.contains(&"waiting") && kinds.contains(&"state"),
            "{kinds:?}"
        );
        // Nothing waits now.
        assert!(matches!(r.proceed("t"), Err(Refusal::Conflict(_))));
    }

    #[test]
    fn abort_ends_an_operator_wait() {
        let (_tmp, r) = registry();
        let running = r.spawn("t", ask_operator).unwrap();
        *lock(&r.running) = Some(running);
        wait_for(&r, SessionState::Waiting);
        r.abort("t").unwrap();
        let s = wait_for(&r, SessionState::Failed);
        assert!(
            s.error
                .unwrap_or_default()
                .contains("aborted while waiting"),
            "{:?}",
            r.get("t")
        );
    }

    #[test]
    fn names_are_names_not_paths() {
        for ok in ["s1", "face-2026.12.22", "A_b-c.d"] {
            assert!(validate_name(ok).is_ok(), "{ok}");
        }
        for bad in ["", "..", ".hidden", "a/b", "../etc", "a\0b", "x y", "é"] {
            assert!(validate_name(bad).is_err(), "{bad:?}");
        }
        assert!(validate_name(&"a".repeat(65)).is_err());
        assert!(validate_name(&"a".repeat(64)).is_ok());
    }
}
