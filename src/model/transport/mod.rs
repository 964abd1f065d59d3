//! Transport tables: the reflectance of two-layer skin from the Monte Carlo, tabulated so that a
//! fit can evaluate it in microseconds (`docs/transport.md`).
//!
//! The medium is a top layer of thickness d over a semi-infinite layer, both of index η and
//! Henyey–Greenstein anisotropy g, air above, index-matched between them; a normally incident
//! pencil beam. Lengths are measured in units of d, so a table is a grid over the two optical
//! thicknesses τ1 = σ's1·d, τ2 = σ's2·d (one Monte Carlo run per node) and every d: a medium and
//! its copy scaled by s (lengths × s, coefficients / s) have the same exits at scaled positions.
//!
//! Absorption is not a grid of runs but of weights, in each layer's ratio b = σa/σ's: each run
//! is white in the top layer and absorbs b2₀·σ's2 below it (b2₀ the lowest tabulated b2, so a
//! photon's cost does not grow with τ2); an exit that spent L1 in the top and L2 below is
//! reweighted by exp(−b1·σ's1·L1 − (b2 − b2₀)·σ's2·L2) for every (b1, b2) of the table's grid
//! (exact, the same photons for every absorption: the table is smooth in b1 and b2).
//!
//! What is tabulated is the Hankel transform R̂(k) = Σ w·J0(k·r)/N of the exits (exact per
//! exit, no radial binning), split into the light that never entered the bottom layer (R̂1: the
//! top layer over a non-returning half-space, the "direct" light of the separation's split,
//! pooled over the τ2 runs since it does not depend on the bottom) and the rest (Î). R̂(0) is the
//! total diffuse reflectance; the line profile is (1/π)∫R̂(k)cos(kx)dk, which the fitter's
//! line evaluator (`model::convolved`) takes from R̂ with any LSF.
//!
//! Between nodes the table is interpolated by four-point Lagrange polynomials in the logarithm
//! of each parameter, on ln R̂ where all sixteen (R̂1) or 256 (Î) values are positive and on R̂
//! otherwise; in k likewise, with R̂ ∝ 1/k beyond the last node (single scattering).

mod build;
mod eval;
mod file;

#[cfg(test)]
pub(crate) mod test_table;
#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::mc::McError;
use crate::num::Num;

pub use build::{build, build_node, BuildProgress, NodeRun};
pub use eval::TransportKernel;
pub use file::{FORMAT_VERSION, MAGIC};

/// Most nodes of any one axis.
pub const MAX_AXIS_NODES: usize = 64;
/// Most values a table may hold (τ1·τ2·a1·a2·k), 2²⁶ (512 MiB of f64): a header that asks for
/// more is refused before anything is allocated.
pub const MAX_TABLE_VALUES: usize = 1 << 26;

/// What can go wrong building, reading or evaluating a table.
#[derive(Debug, Error)]
pub enum TransportError {
    /// A build setting is out of range.
    #[error("transport table setting `{field}` = {value}: {why}")]
    Settings {
        field: &'static str,
        value: String,
        why: String,
    },
    /// A parameter lies outside the table's grid.
    #[error(
        "{name} = {} is outside the transport table's range [{}, {}]{hint}",
        Num(*.value),
        Num(*.lo),
        Num(*.hi)
    )]
    OutOfTable {
        name: &'static str,
        value: f64,
        lo: f64,
        hi: f64,
        hint: &'static str,
    },
    /// The medium does not match the table's (g, η).
    #[error("the transport table is for {what} = {}, not {}", Num(*.table), Num(*.asked))]
    Mismatch {
        what: &'static str,
        table: f64,
        asked: f64,
    },
    /// A table file that cannot be read.
    #[error("transport table: {0}")]
    Format(String),
    /// The Monte Carlo of a node failed.
    #[error("transport table node τ1 = {}, τ2 = {}: {source}", Num(*.tau1), Num(*.tau2))]
    Mc {
        tau1: f64,
        tau2: f64,
        #[source]
        source: McError,
    },
    /// No absorption meets a total at the given scattering.
    #[error(
        "{name} = {} is not attainable at these scattering coefficients: the table spans [{}, {}]",
        Num(*.value),
        Num(*.lo),
        Num(*.hi)
    )]
    Unattainable {
        name: &'static str,
        value: f64,
        lo: f64,
        hi: f64,
    },
}

/// How a table is built: the medium, the grids and the Monte Carlo per node. Recorded in the
/// table file, so a table says how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableSettings {
    /// Henyey–Greenstein anisotropy of both layers.
    pub g: f64,
    /// Refractive index of both layers (air above; index-matched between the layers).
    pub eta: f64,
    /// τ1 = σ's1·d nodes, ascending.
    pub tau1: Vec<f64>,
    /// τ2 = σ's2·d nodes, ascending.
    pub tau2: Vec<f64>,
    /// b1 = σa1/σ's1 nodes, ascending, > 0.
    pub b1: Vec<f64>,
    /// b2 = σa2/σ's2 nodes, ascending, > 0; the first is the runs' own bottom absorption.
    pub b2: Vec<f64>,
    /// k·d nodes: 0, then ascending.
    pub k: Vec<f64>,
    /// Photons per (τ1, τ2) run.
    pub photons_per_node: u64,
    /// Seed of the first run; node i runs with `seed + i`.
    pub seed: u64,
    /// Batches per run (standard errors).
    pub batches: u32,
    /// Step budget per run.
    pub max_steps_per_node: u64,
}

/// `n` values from `lo` to `hi`, equally spaced in the logarithm.
pub fn log_nodes(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n < 2 {
        return vec![lo];
    }
    let (a, b) = (lo.ln(), hi.ln());
    (0..n)
        .map(|i| (a + (b - a) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

impl Default for TableSettings {
    /// The skin table: g = 0.9, η = 1.4, for σ's1 1–5 /mm, σ's2 0.5–3 /mm, σa1 0.02–1 /mm,
    /// σa2 0.005–0.5 /mm at d 0.1–0.5 mm (docs/transport.md), with margins.
    fn default() -> Self {
        Self::skin(0.9, 1.4)
    }
}

impl TableSettings {
    /// The skin grid at (g, η).
    pub fn skin(g: f64, eta: f64) -> Self {
        Self {
            g,
            eta,
            tau1: log_nodes(0.08, 3.0, 9),
            tau2: log_nodes(0.04, 1.8, 9),
            b1: log_nodes(0.003, 1.2, 12),
            b2: log_nodes(0.0015, 1.2, 12),
            k: k_nodes(1e-3, 400.0, 60),
            photons_per_node: 100_000,
            seed: 1,
            batches: 32,
            max_steps_per_node: 20_000_000_000,
        }
    }

    /// A small grid around one medium (tests, quick checks): 3 × 3 runs.
    pub fn around(g: f64, eta: f64, tau1: f64, tau2: f64, photons: u64) -> Self {
        Self {
            g,
            eta,
            tau1: log_nodes(tau1 / 1.6, tau1 * 1.6, 3),
            tau2: log_nodes(tau2 / 1.6, tau2 * 1.6, 3),
            b1: log_nodes(0.01, 1.0, 8),
            b2: log_nodes(0.005, 0.5, 8),
            k: k_nodes(1e-3, 300.0, 50),
            photons_per_node: photons,
            seed: 1,
            batches: 16,
            max_steps_per_node: 5_000_000_000,
        }
    }

    /// Number of (τ1, τ2) runs.
    pub fn runs(&self) -> usize {
        self.tau1.len() * self.tau2.len()
    }

    /// Values of the indirect table.
    pub fn indirect_values(&self) -> usize {
        self.tau1
            .len()
            .saturating_mul(self.tau2.len())
            .saturating_mul(self.b1.len())
            .saturating_mul(self.b2.len())
            .saturating_mul(self.k.len())
    }

    /// Checks every grid and the Monte Carlo settings.
    pub fn validate(&self) -> Result<(), TransportError> {
        let bad = |field: &'static str, value: String, why: &str| {
            Err(TransportError::Settings {
                field,
                value,
                why: why.into(),
            })
        };
        if !(self.g.is_finite() && self.g > -1.0 && self.g < 1.0) {
            return bad("g", Num(self.g).to_string(), "must be in (-1, 1)");
        }
        if !(self.eta.is_finite() && (1.0..=3.0).contains(&self.eta)) {
            return bad("eta", Num(self.eta).to_string(), "must be in [1, 3]");
        }
        let axes: [(&'static str, &Vec<f64>, usize); 4] = [
            ("tau1", &self.tau1, 1),
            ("tau2", &self.tau2, 1),
            ("b1", &self.b1, 4),
            ("b2", &self.b2, 4),
        ];
        for (name, v, min) in axes {
            if v.len() < min || v.len() > MAX_AXIS_NODES {
                return bad(
                    name,
                    format!("{} nodes", v.len()),
                    &format!("needs {min} to {MAX_AXIS_NODES} nodes"),
                );
            }
            if !v.iter().all(|x| x.is_finite() && *x > 0.0) || v.windows(2).any(|w| w[1] <= w[0]) {
                return bad(name, format!("{v:?}"), "must be finite, > 0 and ascending");
            }
        }
        if self.k.len() < 5 || self.k.len() > 4 * MAX_AXIS_NODES {
            return bad(
                "k",
                format!("{} nodes", self.k.len()),
                "needs 5 to 256 nodes",
            );
        }
        if self.k[0] != 0.0
            || !self.k.iter().all(|x| x.is_finite())
            || self.k.windows(2).any(|w| w[1] <= w[0])
        {
            return bad("k", format!("{:?}", self.k), "must start at 0 and ascend");
        }
        if self.indirect_values() > MAX_TABLE_VALUES {
            return bad(
                "grid",
                self.indirect_values().to_string(),
                &format!("at most {MAX_TABLE_VALUES} values"),
            );
        }
        if self.photons_per_node == 0 || self.photons_per_node > super::mc::MAX_PHOTONS {
            return bad(
                "photons_per_node",
                self.photons_per_node.to_string(),
                "must be in 1..=1e10",
            );
        }
        if self.batches < super::mc::MIN_BATCHES {
            return bad(
                "batches",
                self.batches.to_string(),
                &format!("must be at least {}", super::mc::MIN_BATCHES),
            );
        }
        Ok(())
    }
}

/// 0 and `n − 1` log-spaced nodes from `lo` to `hi`.
pub fn k_nodes(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let mut k = vec![0.0];
    k.extend(log_nodes(lo, hi, n.saturating_sub(1).max(2)));
    k
}

/// How good a built table is: Monte Carlo noise and cost, per run and overall.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableQuality {
    /// Largest relative standard error of the total R̂(0) over every (node, absorption).
    pub max_relative_stderr_total: f64,
    /// Median of the same.
    pub median_relative_stderr_total: f64,
    /// Transport steps of every run together.
    pub steps: u64,
    /// Seconds the build took (wall clock).
    pub build_seconds: f64,
    /// Threads it ran on.
    pub threads: usize,
}

/// A transport table: the settings it was built with and R̂1, Î on its grids (k in units of
/// 1/d, values dimensionless).
#[derive(Debug, Clone, PartialEq)]
pub struct TransportTable {
    settings: TableSettings,
    quality: TableQuality,
    /// `[τ1][b1][k]`.
    direct: Vec<f64>,
    /// `[τ1][τ2][b1][b2][k]`.
    indirect: Vec<f64>,
}

impl TransportTable {
    /// A table from its parts (checked for size).
    pub fn from_parts(
        settings: TableSettings,
        quality: TableQuality,
        direct: Vec<f64>,
        indirect: Vec<f64>,
    ) -> Result<Self, TransportError> {
        settings.validate()?;
        let nd = settings.tau1.len() * settings.b1.len() * settings.k.len();
        if direct.len() != nd || indirect.len() != settings.indirect_values() {
            return Err(TransportError::Format(format!(
                "{} direct and {} indirect values for a grid of {nd} and {}",
                direct.len(),
                indirect.len(),
                settings.indirect_values()
            )));
        }
        if !direct.iter().chain(&indirect).all(|v| v.is_finite()) {
            return Err(TransportError::Format("a value is not finite".into()));
        }
        Ok(Self {
            settings,
            quality,
            direct,
            indirect,
        })
    }

    /// The build settings.
    pub fn settings(&self) -> &TableSettings {
        &self.settings
    }

    /// Noise and cost of the build.
    pub fn quality(&self) -> &TableQuality {
        &self.quality
    }

    fn indirect_row(&self, t1: usize, t2: usize, i1: usize, i2: usize) -> &[f64] {
        let s = &self.settings;
        let nk = s.k.len();
        let idx = (((t1 * s.tau2.len() + t2) * s.b1.len() + i1) * s.b2.len() + i2) * nk;
        &self.indirect[idx..idx + nk]
    }

    fn direct_row(&self, t1: usize, i1: usize) -> &[f64] {
        let s = &self.settings;
        let nk = s.k.len();
        let idx = (t1 * s.b1.len() + i1) * nk;
        &self.direct[idx..idx + nk]
    }

    /// The ranges of σ's1 and σ's2 (1/mm) at thickness `d_mm`, and of σa1/σ's1 and σa2/σ's2.
    pub fn ranges(&self, d_mm: f64) -> [(f64, f64); 4] {
        let s = &self.settings;
        let ends = |v: &[f64]| (v[0], v[v.len() - 1]);
        let per_mm = |v: &[f64]| (v[0] / d_mm, v[v.len() - 1] / d_mm);
        [per_mm(&s.tau1), per_mm(&s.tau2), ends(&s.b1), ends(&s.b2)]
    }

    /// Checks that the medium's g and η are the table's (to 1e-9).
    pub fn check_medium(&self, g: f64, eta: f64) -> Result<(), TransportError> {
        if (g - self.settings.g).abs() > 1e-9 {
            return Err(TransportError::Mismatch {
                what: "g",
                table: self.settings.g,
                asked: g,
            });
        }
        if (eta - self.settings.eta).abs() > 1e-9 {
            return Err(TransportError::Mismatch {
                what: "eta",
                table: self.settings.eta,
                asked: eta,
            });
        }
        Ok(())
    }
}

/// The table built into skinrig: `data/transport/skin-g0.9-eta1.4.bin`, the skin grid
/// ([`TableSettings::skin`]) at g = 0.9, η = 1.4, 40000 photons a node, made by
/// `skinrig model table build --out data/transport/skin-g0.9-eta1.4.bin --photons 40000`
/// (docs/transport.md).
pub fn skin_table() -> Result<&'static TransportTable, TransportError> {
    static TABLE: std::sync::OnceLock<Result<TransportTable, String>> = std::sync::OnceLock::new();
    TABLE
        .get_or_init(|| {
            TransportTable::from_bytes(include_bytes!(
                "../../../data/transport/skin-g0.9-eta1.4.bin"
            ))
            .map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| TransportError::Format(format!("the built-in skin table: {e}")))
}
