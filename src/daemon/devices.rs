//! The devices the daemon holds between sessions.
//!
//! A real rig (camera, trigger, projector window) is opened by the first session that names
//! it and kept open after that session, so the next session with the same `[rig]` table takes
//! it as it is: no reopening, no renegotiated formats, the window never closed. A session
//! naming other devices closes the held rig first. A rig that failed (a device error) is
//! closed, so the next session opens it afresh.
//!
//! The simulated rig is not held: it is built from the session's own `[sim]` table, and its
//! random streams are part of the session's result, so each session gets a fresh one and the
//! daemon's folders are the same, byte for byte, as the CLI's.

use std::sync::Mutex;

use serde::Serialize;
use tracing::info;

use crate::rig::{DeviceError, NoOperator, Rig};
use crate::session::{self, SessionConfig, SessionError};

/// What `GET /status` says of the devices.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DevicesStatus {
    /// A rig is open between sessions.
    pub held: bool,
    /// The held rig's camera and projector, as they report themselves.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub projector: Option<String>,
    /// Sessions run on the held rig since it was opened.
    pub sessions_on_held: u64,
    /// Rigs opened since the daemon started (real and simulated).
    pub opened: u64,
}

struct Held {
    key: String,
    rig: Rig,
    sessions: u64,
}

/// The rig slot.
#[derive(Default)]
pub struct Devices {
    held: Mutex<Option<Held>>,
    opened: Mutex<u64>,
}

/// A rig lent to one session: [`Devices::give_back`] returns it.
pub struct Lent {
    pub rig: Rig,
    key: Option<String>,
    sessions: u64,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// What makes two sessions' rigs the same: the whole `[rig]` table. `None` for the simulated
/// rig, which is never held.
fn rig_key(cfg: &SessionConfig) -> Option<String> {
    let sim = cfg.rig.camera.kind == crate::rig::CameraBackend::Sim
        && cfg.rig.projector == crate::rig::ProjectorBackend::Sim;
    if sim {
        return None;
    }
    serde_json::to_string(&cfg.rig).ok()
}

impl Devices {
    /// The rig `cfg` names: the held one if it is the same, else a newly opened one (the held
    /// one, if any, closed first: two rigs may share a device).
    pub fn lend(&self, cfg: &SessionConfig) -> Result<Lent, DeviceError> {
        self.lend_with(cfg, session::open_rig)
    }

    /// [`Devices::lend`], with `open` opening a rig that is not held.
    fn lend_with(
        &self,
        cfg: &SessionConfig,
        open: impl FnOnce(&SessionConfig) -> Result<Rig, DeviceError>,
    ) -> Result<Lent, DeviceError> {
        let key = rig_key(cfg);
        let mut held = lock(&self.held);
        if let (Some(h), Some(k)) = (held.as_ref(), key.as_ref()) {
            if &h.key == k {
                if let Some(h) = held.take() {
                    info!(
                        "the session takes the held rig ({} sessions on it)",
                        h.sessions
                    );
                    return Ok(Lent {
                        rig: h.rig,
                        key,
                        sessions: h.sessions,
                    });
                }
            }
        }
        if let Some(old) = held.take() {
            info!("closing the held rig: the session names other devices");
            drop(old);
        }
        drop(held);
        let rig = open(cfg)?;
        *lock(&self.opened) += 1;
        Ok(Lent {
            rig,
            key,
            sessions: 0,
        })
    }

    /// Takes the rig back after a session that ended with `error` (if any): held for the
    /// next session unless it is simulated or a device failed.
    pub fn give_back(&self, mut lent: Lent, error: Option<&SessionError>) {
        let failed = matches!(
            error,
            Some(SessionError::Device(_) | SessionError::Capture { .. })
        );
        let Some(key) = lent.key.filter(|_| !failed) else {
            return;
        };
        // The session's operator goes with the session.
        lent.rig.operator = Box::new(NoOperator);
        *lock(&self.held) = Some(Held {
            key,
            rig: lent.rig,
            sessions: lent.sessions + 1,
        });
    }

    pub fn status(&self) -> DevicesStatus {
        let held = lock(&self.held);
        DevicesStatus {
            held: held.is_some(),
            camera: held.as_ref().map(|h| h.rig.camera.info().name),
            projector: held.as_ref().map(|h| h.rig.projector.info().name),
            sessions_on_held: held.as_ref().map_or(0, |h| h.sessions),
            opened: *lock(&self.opened),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_simulated_rig_is_opened_per_session_and_never_held() {
        let d = Devices::default();
        let cfg = SessionConfig::embedded_default().unwrap();
        for n in 1..=2 {
            let lent = d.lend(&cfg).unwrap();
            assert!(lent.rig.truth.is_some());
            d.give_back(lent, None);
            let s = d.status();
            assert!(!s.held);
            assert_eq!(s.opened, n);
        }
    }

    #[test]
    fn a_real_rig_is_keyed_by_its_whole_rig_table() {
        let mut cfg = SessionConfig::embedded_default().unwrap();
        assert_eq!(rig_key(&cfg), None);
        cfg.rig.projector = crate::rig::ProjectorBackend::Window;
        cfg.rig.camera.kind = crate::rig::CameraBackend::Screen;
        let a = rig_key(&cfg).unwrap();
        cfg.rig.window.monitor = crate::rig::projector::window::MonitorSelector::Index(1);
        assert_ne!(rig_key(&cfg).unwrap(), a);
    }

    /// A window + screen config, its rig opened as the simulated one (no X server in a unit
    /// test): the slot's bookkeeping is what is under test.
    fn real(monitor: usize) -> SessionConfig {
        let mut cfg = SessionConfig::embedded_default().unwrap();
        cfg.rig.projector = crate::rig::ProjectorBackend::Window;
        cfg.rig.camera.kind = crate::rig::CameraBackend::Screen;
        cfg.rig.window.monitor = crate::rig::projector::window::MonitorSelector::Index(monitor);
        cfg
    }

    fn open_sim(_: &SessionConfig) -> Result<Rig, DeviceError> {
        session::open_rig(&SessionConfig::embedded_default().unwrap())
    }

    #[test]
    fn the_same_rig_table_takes_the_held_rig_and_another_closes_it() {
        let d = Devices::default();
        let never = |_: &SessionConfig| -> Result<Rig, DeviceError> {
            panic!("the held rig must be reused, not a new one opened")
        };
        d.give_back(d.lend_with(&real(0), open_sim).unwrap(), None);
        d.give_back(d.lend_with(&real(0), never).unwrap(), None);
        let s = d.status();
        assert!(s.held);
        assert_eq!((s.sessions_on_held, s.opened), (2, 1));
        d.give_back(d.lend_with(&real(1), open_sim).unwrap(), None);
        let s = d.status();
        assert!(s.held);
        assert_eq!((s.sessions_on_held, s.opened), (1, 2));
    }

    #[test]
    fn a_device_error_closes_the_rig_and_a_config_error_keeps_it() {
        let d = Devices::default();
        let lent = d.lend_with(&real(0), open_sim).unwrap();
        d.give_back(
            lent,
            Some(&SessionError::Config(
                crate::session::ConfigError::Invalid {
                    source_name: "request".into(),
                    key: "session.pitch_mm_per_px".into(),
                    message: "must be > 0".into(),
                },
            )),
        );
        assert!(d.status().held, "a config error is not the rig's fault");
        let lent = d.lend_with(&real(0), open_sim).unwrap();
        let err = SessionError::Device(DeviceError::Disconnected {
            device: "camera".into(),
            reason: "unplugged".into(),
        });
        d.give_back(lent, Some(&err));
        let s = d.status();
        assert!(!s.held);
        assert_eq!(s.sessions_on_held, 0);
        d.lend_with(&real(0), open_sim).unwrap();
        assert_eq!(d.status().opened, 2, "a failed rig is opened afresh");
    }
}
