//! What a Monte Carlo run simulates: the layer stack, the ambient media, the photon budget and
//! the tally grids, with validation that names the offending field.

use serde::{Deserialize, Serialize};

use super::error::McError;

/// Fewest batches a run may be split into: the standard errors come from the spread of batch
/// means, and with fewer than 16 the spread itself is too noisy to trust.
pub const MIN_BATCHES: u32 = 16;

/// One homogeneous layer of the stack. Depth `z` grows into the medium from the top surface.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Layer {
    /// Absorption coefficient σa, 1/mm.
    pub sigma_a_per_mm: f64,
    /// Scattering coefficient σs (not reduced), 1/mm.
    pub sigma_s_per_mm: f64,
    /// Henyey–Greenstein anisotropy g = ⟨cos θ⟩, in (−1, 1).
    pub g: f64,
    /// Refractive index of the layer.
    pub n: f64,
    /// Thickness in mm; `None` makes the layer semi-infinite (allowed for the last layer only).
    pub thickness_mm: Option<f64>,
}

impl Layer {
    /// A slab of finite thickness.
    pub fn slab(
        sigma_a_per_mm: f64,
        sigma_s_per_mm: f64,
        g: f64,
        n: f64,
        thickness_mm: f64,
    ) -> Self {
        Self {
            sigma_a_per_mm,
            sigma_s_per_mm,
            g,
            n,
            thickness_mm: Some(thickness_mm),
        }
    }

    /// A semi-infinite layer (the bottom of a stack).
    pub fn semi_infinite(sigma_a_per_mm: f64, sigma_s_per_mm: f64, g: f64, n: f64) -> Self {
        Self {
            sigma_a_per_mm,
            sigma_s_per_mm,
            g,
            n,
            thickness_mm: None,
        }
    }

    /// A layer given by its reduced scattering coefficient σ's = (1 − g)σs, as the diffusion
    /// models are; σs = σ's/(1 − g). Fails when `g` is not in (−1, 1).
    pub fn from_reduced(
        sigma_a_per_mm: f64,
        sigma_s_prime_per_mm: f64,
        g: f64,
        n: f64,
        thickness_mm: Option<f64>,
    ) -> Result<Self, McError> {
        if !(g > -1.0 && g < 1.0) {
            return Err(McError::config("g", g, "must be in (-1, 1)"));
        }
        Ok(Self {
            sigma_a_per_mm,
            sigma_s_per_mm: sigma_s_prime_per_mm / (1.0 - g),
            g,
            n,
            thickness_mm,
        })
    }

    /// Reduced scattering coefficient σ's = (1 − g)σs, 1/mm.
    pub fn sigma_s_prime_per_mm(&self) -> f64 {
        (1.0 - self.g) * self.sigma_s_per_mm
    }

    /// Extinction coefficient σt = σa + σs, 1/mm.
    pub fn sigma_t_per_mm(&self) -> f64 {
        self.sigma_a_per_mm + self.sigma_s_per_mm
    }
}

/// Bin edges of a radial (`r`) or lateral (`|x|`) tally. Exits beyond the last edge still count
/// in the totals and are reported as the profile's `beyond` share.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Grid {
    /// `bins` equal bins on `[0, max_mm]`.
    Linear {
        /// Outer edge of the last bin, mm.
        max_mm: f64,
        /// Number of bins (≥ 1).
        bins: usize,
    },
    /// A first bin `[0, first_edge_mm]`, then `bins − 1` logarithmically spaced bins up to
    /// `max_mm`: fine near the source where profiles are steep, coarse far out where they are
    /// noisy.
    Log {
        /// Outer edge of the first bin, mm (> 0, < `max_mm`).
        first_edge_mm: f64,
        /// Outer edge of the last bin, mm.
        max_mm: f64,
        /// Number of bins (≥ 2).
        bins: usize,
    },
}

impl Grid {
    /// Number of bins.
    pub fn bins(&self) -> usize {
        match *self {
            Grid::Linear { bins, .. } | Grid::Log { bins, .. } => bins,
        }
    }

    /// The `bins + 1` bin edges in mm, starting at 0.
    pub fn edges_mm(&self) -> Vec<f64> {
        match *self {
            Grid::Linear { max_mm, bins } => (0..=bins)
                .map(|i| max_mm * i as f64 / bins as f64)
                .collect(),
            Grid::Log {
                first_edge_mm,
                max_mm,
                bins,
            } => {
                let mut e = Vec::with_capacity(bins + 1);
                e.push(0.0);
                let ratio = max_mm / first_edge_mm;
                let steps = (bins - 1) as f64;
                for i in 0..bins {
                    e.push(first_edge_mm * ratio.powf(i as f64 / steps));
                }
                // Exact outer edge, so `max_mm` itself is never lost to powf rounding.
                if let Some(last) = e.last_mut() {
                    *last = max_mm;
                }
                e
            }
        }
    }

    fn validate(&self, name: &str) -> Result<(), McError> {
        let finite_pos = |v: f64, field: &str| -> Result<(), McError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(McError::config(
                    format!("{name}.{field}"),
                    v,
                    "must be finite and > 0",
                ))
            }
        };
        match *self {
            Grid::Linear { max_mm, bins } => {
                finite_pos(max_mm, "max_mm")?;
                if bins == 0 || bins > MAX_BINS {
                    return Err(McError::config(
                        format!("{name}.bins"),
                        bins,
                        format!("must be in 1..={MAX_BINS}"),
                    ));
                }
            }
            Grid::Log {
                first_edge_mm,
                max_mm,
                bins,
            } => {
                finite_pos(first_edge_mm, "first_edge_mm")?;
                finite_pos(max_mm, "max_mm")?;
                if first_edge_mm >= max_mm {
                    return Err(McError::config(
                        format!("{name}.first_edge_mm"),
                        first_edge_mm,
                        format!("must be below max_mm = {max_mm}"),
                    ));
                }
                if !(2..=MAX_BINS).contains(&bins) {
                    return Err(McError::config(
                        format!("{name}.bins"),
                        bins,
                        format!("must be in 2..={MAX_BINS} for a log grid"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Most photons a run may launch: 10¹⁰ is hours of work on a workstation for any medium.
pub const MAX_PHOTONS: u64 = 10_000_000_000;

/// Default transport-step budget of a run ([`McConfig::max_steps`]): 2·10⁹ steps, about two
/// minutes on one core at the 1.5·10⁷ steps/s of `skinrig bench models` (docs/bench.md); 10⁶
/// photons of the skin-like medium (≈1100 steps a photon) fit it.
pub const DEFAULT_MAX_STEPS: u64 = 2_000_000_000;

fn default_max_steps() -> u64 {
    DEFAULT_MAX_STEPS
}

/// More bins than this is a typo, and would cost `batches × bins` memory per tally.
const MAX_BINS: usize = 1 << 20;

/// A Monte Carlo run: a normally incident pencil beam of unit power at `r = 0` on top of the
/// stack. The same photons also give the response to an infinitely long line source along `y`
/// (unit power per mm), tallied by `|x|` of the exit points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McConfig {
    /// Layers from the top surface down; only the last may be semi-infinite.
    pub layers: Vec<Layer>,
    /// Refractive index of the ambient medium above the stack (1 for air).
    pub n_above: f64,
    /// Refractive index of the ambient medium below the stack (unused when the last layer is
    /// semi-infinite).
    pub n_below: f64,
    /// Photon packets launched in total.
    pub photons: u64,
    /// Seed of the run; with the same seed and configuration a run is bit-identical whatever
    /// the number of threads.
    pub seed: u64,
    /// Independent batches the photons are split into (≥ [`MIN_BATCHES`]); each has its own
    /// random stream, and the standard errors are those of the batch means.
    pub batches: u32,
    /// Bins of R(r) and T(r).
    pub radial_grid: Grid,
    /// Bins of the line-source profiles L_R(x), L_T(x) over `|x|`.
    pub line_grid: Grid,
    /// Transport steps the run may take in all. [`super::plan`] estimates the run's steps
    /// from a pilot before any work, and a run estimated above this budget is refused with
    /// the estimate (a near-forward `g` multiplies the steps by `1/(1 − g)`).
    #[serde(default = "default_max_steps")]
    pub max_steps: u64,
}

impl McConfig {
    /// A configuration for `layers` with defaults: air above and below, 100 000 photons, seed 1,
    /// 64 batches, 200 linear bins out to 10 mm for both profiles.
    pub fn new(layers: Vec<Layer>) -> Self {
        let grid = Grid::Linear {
            max_mm: 10.0,
            bins: 200,
        };
        Self {
            layers,
            n_above: 1.0,
            n_below: 1.0,
            photons: 100_000,
            seed: 1,
            batches: 64,
            radial_grid: grid,
            line_grid: grid,
            max_steps: DEFAULT_MAX_STEPS,
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), McError> {
        if self.layers.is_empty() {
            return Err(McError::config("layers", 0usize, "need at least one layer"));
        }
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let f = |name: &str| format!("layers[{i}].{name}");
            if !(l.sigma_a_per_mm.is_finite() && l.sigma_a_per_mm >= 0.0) {
                return Err(McError::config(
                    f("sigma_a_per_mm"),
                    l.sigma_a_per_mm,
                    "must be finite and >= 0",
                ));
            }
            if !(l.sigma_s_per_mm.is_finite() && l.sigma_s_per_mm >= 0.0) {
                return Err(McError::config(
                    f("sigma_s_per_mm"),
                    l.sigma_s_per_mm,
                    "must be finite and >= 0",
                ));
            }
            if !(l.g > -1.0 && l.g < 1.0) {
                return Err(McError::config(f("g"), l.g, "must be in (-1, 1)"));
            }
            if !(l.n.is_finite() && l.n > 0.0) {
                return Err(McError::config(f("n"), l.n, "must be finite and > 0"));
            }
            match l.thickness_mm {
                Some(t) if !(t.is_finite() && t > 0.0) => {
                    return Err(McError::config(
                        f("thickness_mm"),
                        t,
                        "must be finite and > 0 (None for a semi-infinite last layer)",
                    ));
                }
                None if i != last => {
                    return Err(McError::config(
                        f("thickness_mm"),
                        "None",
                        "only the last layer may be semi-infinite",
                    ));
                }
                None if l.sigma_a_per_mm <= 0.0 => {
                    // Without absorption a random walk in a half-space returns to the surface
                    // with probability 1 but after an infinite mean number of steps.
                    return Err(McError::config(
                        f("sigma_a_per_mm"),
                        l.sigma_a_per_mm,
                        "a semi-infinite layer needs absorption > 0",
                    ));
                }
                _ => {}
            }
        }
        for (name, n) in [("n_above", self.n_above), ("n_below", self.n_below)] {
            if !(n.is_finite() && n > 0.0) {
                return Err(McError::config(name, n, "must be finite and > 0"));
            }
        }
        if self.batches < MIN_BATCHES {
            return Err(McError::config(
                "batches",
                self.batches,
                format!("must be >= {MIN_BATCHES} for batch standard errors"),
            ));
        }
        if self.photons > MAX_PHOTONS {
            return Err(McError::config(
                "photons",
                self.photons,
                format!("must be <= {MAX_PHOTONS}"),
            ));
        }
        if self.max_steps == 0 {
            return Err(McError::config("max_steps", self.max_steps, "must be > 0"));
        }
        if self.photons < u64::from(self.batches) {
            return Err(McError::config(
                "photons",
                self.photons,
                format!("must be >= batches = {}", self.batches),
            ));
        }
        self.radial_grid.validate("radial_grid")?;
        self.line_grid.validate("line_grid")?;
        Ok(())
    }
}
