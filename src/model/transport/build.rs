//! Building a table: one path-resolved Monte Carlo run per (τ1, τ2) node, every exit reweighted
//! onto the absorption grid and Hankel-transformed on the k grid.

use std::time::Instant;

use super::{TableQuality, TableSettings, TransportError, TransportTable};
use crate::model::mc::{run_exits, ExitSink, Layer, McConfig};
use crate::model::special::bessel_j0;

/// What one (τ1, τ2) run gives: R̂1 on `[b1][k]` and Î on `[b1][b2][k]`, with the relative standard
/// error of each total R̂(0) on `[b1][b2]`.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeRun {
    /// τ1 = σ's1·d.
    pub tau1: f64,
    /// τ2 = σ's2·d.
    pub tau2: f64,
    /// R̂1 per photon launched, `[b1][k]`.
    pub direct: Vec<f64>,
    /// Î per photon launched, `[b1][b2][k]`.
    pub indirect: Vec<f64>,
    /// Relative standard error of R̂1(0) + Î(0), `[b1][b2]`.
    pub relative_stderr_total: Vec<f64>,
    /// Transport steps.
    pub steps: u64,
    /// Weight dropped by the step cap (0 in a sane run).
    pub lost: f64,
}

/// Progress of a build: called after each run with (runs done, runs in all, the run).
pub type BuildProgress<'a> = &'a mut dyn FnMut(usize, usize, &NodeRun);

/// One batch's sums.
struct NodeSink<'a> {
    s: &'a TableSettings,
    /// σa1·d per b1 node.
    a1: &'a [f64],
    /// (b2 − b2₀)·σ's2·d per b2 node: the runs already absorb b2₀·σ's2 below the top layer.
    a2_excess: &'a [f64],
    direct: Vec<f64>,
    indirect: Vec<f64>,
    j0: Vec<f64>,
    e1: Vec<f64>,
    e2: Vec<f64>,
}

impl<'a> NodeSink<'a> {
    fn new(s: &'a TableSettings, a1: &'a [f64], a2_excess: &'a [f64]) -> Self {
        let (n1, n2, nk) = (s.b1.len(), s.b2.len(), s.k.len());
        Self {
            s,
            a1,
            a2_excess,
            direct: vec![0.0; n1 * nk],
            indirect: vec![0.0; n1 * n2 * nk],
            j0: vec![0.0; nk],
            e1: vec![0.0; n1],
            e2: vec![0.0; n2],
        }
    }
}

impl ExitSink for NodeSink<'_> {
    fn exit(&mut self, up: bool, x_mm: f64, y_mm: f64, w: f64, path_top: f64, path_below: f64) {
        if !up {
            return;
        }
        let r = x_mm.hypot(y_mm);
        for (j, &k) in self.j0.iter_mut().zip(&self.s.k) {
            *j = if k == 0.0 { 1.0 } else { bessel_j0(k * r) };
        }
        for (e, &a) in self.e1.iter_mut().zip(self.a1) {
            *e = w * (-a * path_top).exp();
        }
        let nk = self.j0.len();
        if path_below == 0.0 {
            for (row, &e) in self.direct.chunks_exact_mut(nk).zip(&self.e1) {
                for (v, &j) in row.iter_mut().zip(&self.j0) {
                    *v += e * j;
                }
            }
            return;
        }
        for (e, &a) in self.e2.iter_mut().zip(self.a2_excess) {
            *e = (-a * path_below).exp();
        }
        let n2 = self.e2.len();
        for (block, &e1) in self.indirect.chunks_exact_mut(n2 * nk).zip(&self.e1) {
            for (row, &e2) in block.chunks_exact_mut(nk).zip(&self.e2) {
                let c = e1 * e2;
                for (v, &j) in row.iter_mut().zip(&self.j0) {
                    *v += c * j;
                }
            }
        }
    }
}

/// The Monte Carlo of node (τ1, τ2): lengths in units of d (d = 1), top white, bottom at b2₀.
fn node_config(s: &TableSettings, tau1: f64, tau2: f64, seed: u64) -> McConfig {
    let mut cfg = McConfig::new(vec![
        Layer::slab(0.0, tau1 / (1.0 - s.g), s.g, s.eta, 1.0),
        Layer::semi_infinite(s.b2[0] * tau2, tau2 / (1.0 - s.g), s.g, s.eta),
    ]);
    cfg.n_above = 1.0;
    cfg.n_below = s.eta;
    cfg.photons = s.photons_per_node;
    cfg.seed = seed;
    cfg.batches = s.batches;
    cfg.max_steps = s.max_steps_per_node;
    cfg
}

/// Runs node (τ1, τ2) with `seed`.
pub fn build_node(
    s: &TableSettings,
    tau1: f64,
    tau2: f64,
    seed: u64,
) -> Result<NodeRun, TransportError> {
    s.validate()?;
    let cfg = node_config(s, tau1, tau2, seed);
    let a1: Vec<f64> = s.b1.iter().map(|b| b * tau1).collect();
    let a2_excess: Vec<f64> = s.b2.iter().map(|b| (b - s.b2[0]) * tau2).collect();
    let batches = run_exits(&cfg, |_| NodeSink::new(s, &a1, &a2_excess))
        .map_err(|source| TransportError::Mc { tau1, tau2, source })?;
    let (n1, n2, nk) = (s.b1.len(), s.b2.len(), s.k.len());
    let n = s.photons_per_node as f64;
    let mut direct = vec![0.0; n1 * nk];
    let mut indirect = vec![0.0; n1 * n2 * nk];
    let (mut steps, mut lost) = (0u64, 0.0);
    for b in &batches {
        for (d, v) in direct.iter_mut().zip(&b.sink.direct) {
            *d += v / n;
        }
        for (d, v) in indirect.iter_mut().zip(&b.sink.indirect) {
            *d += v / n;
        }
        steps += b.steps;
        lost += b.lost;
    }
    // Standard error of the photon-weighted mean of the batch totals (docs/mc.md).
    let nb = batches.len() as f64;
    let mut relative_stderr_total = vec![0.0; n1 * n2];
    for i1 in 0..n1 {
        for i2 in 0..n2 {
            let mean = direct[i1 * nk] + indirect[(i1 * n2 + i2) * nk];
            let ss: f64 = batches
                .iter()
                .map(|b| {
                    let sum = b.sink.direct[i1 * nk] + b.sink.indirect[(i1 * n2 + i2) * nk];
                    let dev = sum - b.photons as f64 * mean;
                    dev * dev
                })
                .sum();
            let se = (nb / (nb - 1.0) * ss).sqrt() / n;
            relative_stderr_total[i1 * n2 + i2] = se / mean.max(f64::MIN_POSITIVE);
        }
    }
    Ok(NodeRun {
        tau1,
        tau2,
        direct,
        indirect,
        relative_stderr_total,
        steps,
        lost: lost / n,
    })
}

/// Builds the table of `s`: every (τ1, τ2) run in order (each on the whole rayon pool),
/// R̂1 pooled over the τ2 runs of its τ1. Deterministic for given settings.
pub fn build(
    s: &TableSettings,
    progress: BuildProgress<'_>,
) -> Result<TransportTable, TransportError> {
    s.validate()?;
    let start = Instant::now();
    let (nt1, nt2, n1, n2, nk) = (
        s.tau1.len(),
        s.tau2.len(),
        s.b1.len(),
        s.b2.len(),
        s.k.len(),
    );
    let mut direct = vec![0.0; nt1 * n1 * nk];
    let mut indirect = Vec::with_capacity(s.indirect_values());
    let mut stderrs = Vec::with_capacity(s.runs() * n1 * n2);
    let mut steps = 0u64;
    let total = s.runs();
    for (t1, &tau1) in s.tau1.iter().enumerate() {
        for (t2, &tau2) in s.tau2.iter().enumerate() {
            let i = t1 * nt2 + t2;
            let run = build_node(s, tau1, tau2, s.seed.wrapping_add(i as u64))?;
            for (d, v) in direct[t1 * n1 * nk..(t1 + 1) * n1 * nk]
                .iter_mut()
                .zip(&run.direct)
            {
                *d += v / nt2 as f64;
            }
            indirect.extend_from_slice(&run.indirect);
            stderrs.extend_from_slice(&run.relative_stderr_total);
            steps += run.steps;
            progress(i + 1, total, &run);
        }
    }
    let mut sorted = stderrs.clone();
    sorted.sort_by(f64::total_cmp);
    let quality = TableQuality {
        max_relative_stderr_total: sorted.last().copied().unwrap_or(0.0),
        median_relative_stderr_total: sorted.get(sorted.len() / 2).copied().unwrap_or(0.0),
        steps,
        build_seconds: start.elapsed().as_secs_f64(),
        threads: rayon::current_num_threads(),
    };
    TransportTable::from_parts(s.clone(), quality, direct, indirect)
}
