//! The `[fit]` table and the fitter settings it resolves to.

use serde::{Deserialize, Serialize};

use crate::fit::seed::{FarRegion, SeedSettings};
use crate::fit::FitError;
use crate::model::Boundary;
use crate::sim::skin::TwoLayerTruth;

/// What `fit.split` accepts.
pub const SPLIT_CHOICES: &str = "expected \"pattern\", \"pattern-ideal\" or \"total\"";

/// The `[fit]` table: the session's fit step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitConfig {
    /// Run the fit after the profile is measured.
    pub enabled: bool,
    /// Relative refractive index of both layers against air; default: the simulated skin's
    /// when the rig is simulated in two-layer mode, else 1.4.
    pub eta: Option<f64>,
    /// Top-layer thickness, mm; default: the simulated skin's, else 0.5.
    pub thickness_mm: Option<f64>,
    /// "classical" or "partial-current"; default: the simulated skin's, else classical.
    pub boundary: Option<String>,
    /// The seed's far region (`outer:F`, `below-peak:F`, `decades:F`, `beyond-mm:X`); default
    /// the fitter's (`docs/fit.md`).
    pub far_region: Option<String>,
    /// Run the joint refinement after the seed.
    pub refine: bool,
    /// Convolve the refinement's model with the line spread function measured on the white
    /// target (`lsf-<C>.csv`) when the session has one.
    pub lsf: bool,
    /// How the refinement uses the separated totals: `"pattern"` constrains the model's own
    /// direct/global split as this session's separation makes it (the pattern's period, the
    /// set's shifts and the optics' blur from the LSF; falls back to `"total"` where the pattern
    /// has no modelled split); `"pattern-ideal"` the split of an ideal separation at that
    /// period (continuous shifts, no blur); `"total"` takes R1 = R_direct.
    pub split: String,
    /// Correct the totals for the expected max/min bias of the separation's noisy frames
    /// (`split = "pattern"` with a max/min separation and a noise model only; `docs/fit.md`,
    /// "The noise's max/min bias").
    pub noise_correction: bool,
    /// After the refinement, fit the Monte Carlo transport model of the built-in table
    /// (g = 0.9, η = 1.4: `docs/transport.md`); where it converges its layers are the result.
    pub transport: bool,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            eta: None,
            thickness_mm: None,
            boundary: None,
            far_region: None,
            refine: true,
            lsf: true,
            split: "pattern".into(),
            noise_correction: true,
            transport: false,
        }
    }
}

impl FitConfig {
    /// The fitter's settings, filling unset values from the simulated skin (if any).
    pub fn resolve(
        &self,
        truth: Option<&TwoLayerTruth>,
        period_mm: Option<f64>,
    ) -> Result<SeedSettings, FitError> {
        let mut s = SeedSettings {
            period_mm,
            ..SeedSettings::default()
        };
        s.eta = self.eta.or(truth.map(|t| t.eta)).unwrap_or(s.eta);
        s.thickness_mm = self
            .thickness_mm
            .or(truth.map(|t| t.thickness_mm))
            .unwrap_or(s.thickness_mm);
        s.boundary = match self.boundary.as_deref() {
            Some("classical") => Boundary::Classical,
            Some("partial-current") => Boundary::PartialCurrent,
            Some(other) => {
                return Err(FitError::BadSetting {
                    name: "fit.boundary",
                    text: other.to_string(),
                    why: "expected \"classical\" or \"partial-current\"".into(),
                })
            }
            None => truth.map_or(s.boundary, |t| t.boundary.model()),
        };
        if let Some(f) = &self.far_region {
            s.far_region = f.parse::<FarRegion>()?;
        }
        s.validate()?;
        Ok(s)
    }
}
