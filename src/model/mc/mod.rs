//! Monte Carlo reference for light transport in layered media (MCML-style), the ground truth the
//! diffusion models are checked against. Pure math: no I/O; deterministic for a given seed.
//!
//! What is simulated (details, units and validation in `docs/mc.md`):
//! - a normally incident pencil beam of unit power at `r = 0` on a stack of homogeneous layers
//!   (σa, σs, Henyey–Greenstein g, refractive index n, thickness; the last may be
//!   semi-infinite) between ambient media of index `n_above` and `n_below`;
//! - photon packets with weight: step `s = −ln ξ / σt` (spent across layers exactly), weight
//!   deposition `σa/σt` at each interaction (implicit capture), HG scattering, exact unpolarised
//!   Fresnel reflection (total internal reflection included) at every index step, Russian
//!   roulette below weight 10⁻⁴ with survival 1/10;
//! - tallies: specular reflectance (first surface, exact), diffuse reflectance R, transmittance
//!   T (unscattered parts also reported), absorption per layer, R(r) and T(r) in 1/mm², and the
//!   line-source profiles L_R(x), L_T(x) in 1/mm from the same photons, each with a standard
//!   error from ≥ 16 independent batches.
//!
//! [`run`] uses the current rayon pool; the result does not depend on its size, because every
//! batch has its own stream keyed by `(seed, batch)` and batches are reduced in index order.

mod bench;
mod config;
mod error;
mod fresnel;
mod photon;
mod rng;
mod tally;

#[cfg(test)]
mod tests;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use bench::{skin_like, throughput, Throughput};
pub use config::{Grid, Layer, McConfig, DEFAULT_MAX_STEPS, MAX_PHOTONS, MIN_BATCHES};
pub use error::McError;
pub use photon::{MAX_STEPS_PER_PHOTON, ROULETTE_CHANCE, ROULETTE_THRESHOLD};
pub use tally::{Estimate, Profile};

use photon::{Medium, Sink};
use rng::Xoshiro256pp;
use tally::{BatchTally, Binner, Binners, Reducer};

/// Everything a run measured. Totals are fractions of the incident power; every estimate
/// carries its standard error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct McResult {
    /// Photons launched.
    pub photons: u64,
    /// Batches the photons were split into.
    pub batches: u32,
    /// The run's seed.
    pub seed: u64,
    /// Specular reflectance at the first surface, `((n_above − n₁)/(n_above + n₁))²`; exact, not
    /// part of [`McResult::diffuse_reflectance`].
    pub specular: f64,
    /// Total diffuse reflectance R: all weight that re-emerges through the top surface.
    pub diffuse_reflectance: Estimate,
    /// The part of R that never scattered (reflected at a deeper index step only).
    pub unscattered_reflectance: Estimate,
    /// Total transmittance T through the bottom surface (unscattered part included).
    pub transmittance: Estimate,
    /// The part of T that never scattered (the collimated, ballistic transmission).
    pub unscattered_transmittance: Estimate,
    /// Absorbed fraction A, all layers.
    pub absorbed: Estimate,
    /// Absorbed fraction per layer, top first.
    pub absorbed_by_layer: Vec<Estimate>,
    /// Weight dropped by [`MAX_STEPS_PER_PHOTON`] (0 in any sane configuration).
    pub lost: Estimate,
    /// `specular + R + T + A + lost`: 1 in expectation (Russian roulette makes it fluctuate).
    pub balance: Estimate,
    /// R(r), 1/mm²: reflected power per unit area at distance `r` from the beam, per unit
    /// incident power. `∫R(r) 2πr dr = R` ([`Profile::integral`]).
    pub reflectance_profile: Profile,
    /// T(r), 1/mm², likewise through the bottom surface.
    pub transmittance_profile: Profile,
    /// L_R(x), 1/mm: reflected power per mm of `|x|` for an infinitely long line source along
    /// `y` of unit power per mm; `∫L_R dx` over all x `= R`.
    pub reflectance_line: Profile,
    /// L_T(x), 1/mm, likewise through the bottom surface.
    pub transmittance_line: Profile,
    /// Transport steps taken (moves to an interaction or to a boundary), for throughput.
    pub steps: u64,
}

/// Photons of the pilot that [`plan`] traces to estimate a run's cost.
const PILOT_PHOTONS: u64 = 64;
/// Steps the pilot may take (about a second at most): a medium where the pilot's photons take
/// more than this gets a lower bound of its cost (a photon cut short counts its steps so
/// far), and the run itself then stops at its budget.
const PILOT_STEPS: u64 = 20_000_000;

/// What a run will cost, estimated before it starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct McPlan {
    /// Mean transport steps per photon in the pilot (a lower bound when the pilot's budget
    /// ran out before its photons ended).
    pub steps_per_photon: f64,
    /// `steps_per_photon × photons`.
    pub estimated_steps: f64,
    /// Estimated run time on one thread, seconds, at the pilot's speed.
    pub estimated_s_one_thread: f64,
}

/// Validates `config` and estimates its cost with a pilot of up to 64 photons on a stream of
/// its own (the run's results do not depend on it); a run estimated over `config.max_steps`
/// is [`McError::Budget`]. The estimate can be low (a heavy tail of long photons), so
/// [`run`] also stops at the budget: each batch gets its share of `max_steps`.
pub fn plan(config: &McConfig) -> Result<McPlan, McError> {
    config.validate()?;
    let medium = Medium::new(config);
    let binners = binners(config);
    let mut t = BatchTally::new(
        config.layers.len(),
        config.radial_grid.bins(),
        config.line_grid.bins(),
    );
    let mut rng = Xoshiro256pp::for_batch(config.seed ^ 0x9e37_79b9_7f4a_7c15, u64::MAX);
    let start = std::time::Instant::now();
    let (mut steps, mut photons) = (0u64, 0u64);
    // The pilot's share of the run's budget, so a pilot never costs more than the run could.
    let share = (config.max_steps as f64 * PILOT_PHOTONS as f64 / config.photons as f64) as u64;
    let pilot_steps = PILOT_STEPS.min(share.max(1_000));
    while photons < PILOT_PHOTONS.min(config.photons) && steps < pilot_steps {
        let (n, _) = medium.trace_capped(&mut rng, &binners, &mut t, pilot_steps - steps);
        steps += n;
        photons += 1;
    }
    let seconds = start.elapsed().as_secs_f64();
    let steps_per_photon = steps as f64 / photons.max(1) as f64;
    let estimated_steps = steps_per_photon * config.photons as f64;
    let estimated_s_one_thread = seconds / steps.max(1) as f64 * estimated_steps;
    if estimated_steps > config.max_steps as f64 {
        return Err(McError::Budget {
            estimated_steps,
            steps_per_photon,
            estimated_s: estimated_s_one_thread / rayon::current_num_threads().max(1) as f64,
            max_steps: config.max_steps as f64,
        });
    }
    Ok(McPlan {
        steps_per_photon,
        estimated_steps,
        estimated_s_one_thread,
    })
}

/// Runs the simulation on the current rayon pool. Bit-identical for a given configuration,
/// whatever the pool's size. [`plan`] checks the run's cost first.
pub fn run(config: &McConfig) -> Result<McResult, McError> {
    let p = plan(config)?;
    let threads = rayon::current_num_threads().max(1);
    tracing::info!(
        "Monte Carlo: {} photons, about {:.2e} transport steps, about {:.1} s on {threads} threads",
        config.photons,
        p.estimated_steps,
        p.estimated_s_one_thread / threads as f64,
    );
    run_planned(config)
}

fn binners(config: &McConfig) -> Binners {
    Binners {
        radial: Binner::new(&config.radial_grid),
        line: Binner::new(&config.line_grid),
    }
}

/// The run itself, on a validated configuration, stopping at its step budget.
fn run_planned(config: &McConfig) -> Result<McResult, McError> {
    let medium = Medium::new(config);
    let binners = binners(config);
    let nb = u64::from(config.batches);
    let per = config.photons / nb;
    let extra = config.photons % nb;
    let layers = config.layers.len();
    let (rb, lb) = (config.radial_grid.bins(), config.line_grid.bins());
    // Each batch has its share of the step budget, so a run over budget stops at the same
    // point whatever the number of threads.
    let budget_per_batch = (config.max_steps / nb).max(1);
    // `collect` into a Vec keeps batch order, so the reduction below is sequential and fixed.
    let batches: Vec<(BatchTally, bool)> = (0..nb)
        .into_par_iter()
        .map(|b| {
            let n = per + u64::from(b < extra);
            let mut rng = Xoshiro256pp::for_batch(config.seed, b);
            let mut t = BatchTally::new(layers, rb, lb);
            let mut left = budget_per_batch;
            for _ in 0..n {
                let cap = left.min(MAX_STEPS_PER_PHOTON);
                let (steps, ended) = medium.trace_capped(&mut rng, &binners, &mut t, cap);
                left = left.saturating_sub(steps);
                if !ended && cap < MAX_STEPS_PER_PHOTON {
                    return (t, true);
                }
            }
            (t, false)
        })
        .collect();
    if batches.iter().any(|(_, over)| *over) {
        let steps: u64 = batches.iter().map(|(t, _)| t.steps).sum();
        let done: u64 = batches.iter().map(|(t, _)| t.photons).sum();
        return Err(over_budget(config, steps, done));
    }
    let batches: Vec<BatchTally> = batches.into_iter().map(|(t, _)| t).collect();
    Ok(reduce(config, &medium, &batches))
}

/// The error of a run that reached its step budget after `steps` steps of `done` photons.
fn over_budget(config: &McConfig, steps: u64, done: u64) -> McError {
    let steps_per_photon = steps as f64 / done.max(1) as f64;
    McError::Budget {
        estimated_steps: steps_per_photon * config.photons as f64,
        steps_per_photon,
        estimated_s: f64::INFINITY,
        max_steps: config.max_steps as f64,
    }
}

/// Runs the simulation on a dedicated pool of `threads` threads (the result is the same as
/// [`run`]'s; only the time differs).
pub fn run_with_threads(config: &McConfig, threads: usize) -> Result<McResult, McError> {
    config.validate()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| McError::ThreadPool {
            threads,
            message: e.to_string(),
        })?;
    pool.install(|| run(config))
}

fn reduce(config: &McConfig, medium: &Medium, batches: &[BatchTally]) -> McResult {
    let red = Reducer::new(batches);
    let spec = medium.specular;
    let absorbed_by_layer = (0..config.layers.len())
        .map(|i| red.estimate(|b| b.absorbed[i]))
        .collect();
    let absorbed_sum = |b: &BatchTally| b.absorbed.iter().sum::<f64>();
    McResult {
        photons: config.photons,
        batches: config.batches,
        seed: config.seed,
        specular: spec,
        diffuse_reflectance: red.estimate(|b| b.reflected),
        unscattered_reflectance: red.estimate(|b| b.reflected_unscattered),
        transmittance: red.estimate(|b| b.transmitted),
        unscattered_transmittance: red.estimate(|b| b.transmitted_unscattered),
        absorbed: red.estimate(absorbed_sum),
        absorbed_by_layer,
        lost: red.estimate(|b| b.lost),
        balance: red.estimate(|b| {
            spec * b.photons as f64 + b.reflected + b.transmitted + absorbed_sum(b) + b.lost
        }),
        reflectance_profile: red.profile(&config.radial_grid, true, |b| &b.r_radial),
        transmittance_profile: red.profile(&config.radial_grid, true, |b| &b.t_radial),
        reflectance_line: red.profile(&config.line_grid, false, |b| &b.r_line),
        transmittance_line: red.profile(&config.line_grid, false, |b| &b.t_line),
        steps: batches.iter().map(|b| b.steps).sum(),
    }
}

/// Receives every exit of a path-resolved run ([`run_exits`]): the transport tables reweight
/// each exit by the absorption of the path it took.
pub trait ExitSink: Send {
    /// Weight `w` left through the top surface (`up`) or the bottom at (`x_mm`, `y_mm`), after
    /// `path_top_mm` of path in the top layer and `path_below_mm` in the layers below it.
    fn exit(
        &mut self,
        up: bool,
        x_mm: f64,
        y_mm: f64,
        w: f64,
        path_top_mm: f64,
        path_below_mm: f64,
    );
}

/// One batch of a path-resolved run.
#[derive(Debug, Clone)]
pub struct ExitBatch<S> {
    /// The batch's sink.
    pub sink: S,
    /// Photons the batch launched.
    pub photons: u64,
    /// Transport steps it took.
    pub steps: u64,
    /// Weight dropped by the step cap.
    pub lost: f64,
}

struct ExitAdapter<S> {
    sink: S,
    photons: u64,
    steps: u64,
    lost: f64,
}

impl<S: ExitSink> Sink for ExitAdapter<S> {
    #[inline]
    fn absorb(&mut self, _layer: usize, _dw: f64) {}

    #[inline]
    fn exit(&mut self, up: bool, x: f64, y: f64, w: f64, _scattered: bool, path_mm: [f64; 2]) {
        self.sink.exit(up, x, y, w, path_mm[0], path_mm[1]);
    }

    #[inline]
    fn lose(&mut self, w: f64) {
        self.lost += w;
    }

    #[inline]
    fn photon_done(&mut self, steps: u64) {
        self.steps += steps;
        self.photons += 1;
    }
}

/// Runs `config` (checked and planned like [`run`]) with every exit handed to a sink of its
/// batch, made by `make(batch)`; returns the batches in order. Deterministic like [`run`]:
/// batch `b` has the stream `(seed, b)` and the same photons, whatever the pool's size. The
/// grids of `config` are not used.
pub fn run_exits<S: ExitSink>(
    config: &McConfig,
    make: impl Fn(u64) -> S + Sync,
) -> Result<Vec<ExitBatch<S>>, McError> {
    plan(config)?;
    let medium = Medium::new(config);
    let nb = u64::from(config.batches);
    let per = config.photons / nb;
    let extra = config.photons % nb;
    let budget_per_batch = (config.max_steps / nb).max(1);
    let batches: Vec<(ExitBatch<S>, bool)> = (0..nb)
        .into_par_iter()
        .map(|b| {
            let n = per + u64::from(b < extra);
            let mut rng = Xoshiro256pp::for_batch(config.seed, b);
            let mut a = ExitAdapter {
                sink: make(b),
                photons: 0,
                steps: 0,
                lost: 0.0,
            };
            let mut left = budget_per_batch;
            let mut over = false;
            for _ in 0..n {
                let cap = left.min(MAX_STEPS_PER_PHOTON);
                let (steps, ended) = medium.trace_into(&mut rng, &mut a, cap);
                left = left.saturating_sub(steps);
                if !ended && cap < MAX_STEPS_PER_PHOTON {
                    over = true;
                    break;
                }
            }
            let batch = ExitBatch {
                sink: a.sink,
                photons: a.photons,
                steps: a.steps,
                lost: a.lost,
            };
            (batch, over)
        })
        .collect();
    if batches.iter().any(|(_, over)| *over) {
        let steps: u64 = batches.iter().map(|(b, _)| b.steps).sum();
        let done: u64 = batches.iter().map(|(b, _)| b.photons).sum();
        return Err(over_budget(config, steps, done));
    }
    Ok(batches.into_iter().map(|(b, _)| b).collect())
}
