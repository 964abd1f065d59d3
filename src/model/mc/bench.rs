//! Throughput measurement, for `skinrig bench models` and docs/mc.md.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::config::{Grid, Layer, McConfig};
use super::error::McError;
use super::{run_with_threads, McResult};

/// How fast a run went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Throughput {
    /// Threads of the pool the run used.
    pub threads: usize,
    /// Photons launched.
    pub photons: u64,
    /// Transport steps taken (moves to an interaction or a boundary).
    pub steps: u64,
    /// Wall-clock time of the run, s.
    pub seconds: f64,
    /// `photons / seconds / threads`.
    pub photons_per_second_per_thread: f64,
    /// `steps / seconds / threads`.
    pub steps_per_second_per_thread: f64,
    /// The run itself, for a sanity check of what was timed.
    pub result: McResult,
}

/// Runs `config` on a pool of `threads` threads and times it. Per-thread rates equal per-core
/// rates only when the threads have a core each.
pub fn throughput(config: &McConfig, threads: usize) -> Result<Throughput, McError> {
    let start = Instant::now();
    let result = run_with_threads(config, threads)?;
    let seconds = start.elapsed().as_secs_f64().max(1e-9);
    let per = seconds * threads.max(1) as f64;
    Ok(Throughput {
        threads,
        photons: result.photons,
        steps: result.steps,
        seconds,
        photons_per_second_per_thread: result.photons as f64 / per,
        steps_per_second_per_thread: result.steps as f64 / per,
        result,
    })
}

/// The benchmark medium: semi-infinite skin under air, the red-channel "Skin1" coefficients of
/// Jensen et al. 2001 (σ's = 0.74/mm, σa = 0.032/mm) with g = 0.9 (σs = 7.4/mm) and n = 1.4;
/// 64 batches, R(r) on 100 log bins from 0.01 mm to 20 mm.
pub fn skin_like(photons: u64, seed: u64) -> McConfig {
    let grid = Grid::Log {
        first_edge_mm: 0.01,
        max_mm: 20.0,
        bins: 100,
    };
    McConfig {
        layers: vec![Layer::semi_infinite(0.032, 7.4, 0.9, 1.4)],
        n_above: 1.0,
        n_below: 1.0,
        photons,
        seed,
        batches: 64,
        radial_grid: grid,
        line_grid: grid,
        max_steps: super::config::DEFAULT_MAX_STEPS,
    }
}
