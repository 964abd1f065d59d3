//! The separation step's settings and record, and re-separating a session folder from its
//! frames.

use std::path::Path;

use super::config::SessionConfig;
use super::error::SessionError;
use super::manifest::{read_manifest, Manifest, RecordedRole, SeparationRecord};
use super::plan::frame_role;
use crate::io;
use crate::separate::{NoiseModel, Separation, Separator};

/// The separator's settings: the config's, with the noise model the simulated camera knows
/// where the config gives none.
pub(crate) fn separation_settings(
    cfg: &SessionConfig,
    sim: Option<&crate::sim::SimRig>,
) -> crate::separate::SeparationSettings {
    let mut separation = cfg.separation.clone();
    if separation.noise.is_none() {
        if let Some(sim) = sim {
            let cam = &sim.config().camera;
            if !cam.noise_free {
                separation.noise = Some(NoiseModel {
                    gain_dn_per_electron: cam.gain_dn_per_e,
                    read_noise_dn: cam.read_noise_e * cam.gain_dn_per_e,
                });
            }
        }
    }
    separation
}

pub(crate) fn separation_record(
    dir: &Path,
    sep: &Separation,
    files: Vec<String>,
) -> Result<SeparationRecord, SessionError> {
    Ok(SeparationRecord {
        estimator: sep.estimator.to_string(),
        black_level: sep.black_level,
        black_level_source: format!("{:?}", sep.black_level_source),
        files,
        stats: serde_json::to_value(&sep.stats).map_err(|e| SessionError::Manifest {
            dir: dir.to_path_buf(),
            message: e.to_string(),
        })?,
    })
}

/// Re-separates a session folder from its manifest, with the recorded separation settings
/// changed by `adjust` (pass `|_| {}` to keep them).
pub fn reseparate(
    dir: &Path,
    adjust: impl FnOnce(&mut crate::separate::SeparationSettings),
) -> Result<(Separation, Manifest), SessionError> {
    let manifest = read_manifest(dir)?;
    let mut settings = manifest.config.separation.clone();
    adjust(&mut settings);
    settings.validate()?;
    let c = &manifest.camera;
    let mut sep = Separator::new(c.width, c.height, c.channels, settings)?;
    for f in &manifest.frames {
        let path = dir.join(&f.file);
        let image = io::read_image(&path)?;
        match f.role {
            RecordedRole::Dark => sep.set_dark(&image)?,
            ref role => {
                if let Some(fr) = frame_role(role) {
                    sep.push(&image, fr, &f.file)?;
                }
            }
        }
    }
    Ok((sep.finish()?, manifest))
}
