//! `skinrig bench models`: cost of the diffusion models (per profile sample, per total, by
//! multipole tolerance, two-layer, inverse tables with their measured error) and Monte Carlo
//! photons per second per core.

use std::fmt::Write as _;

use anyhow::{ensure, Result};
use clap::Args;
use skinrig::model::bench::bench_models;
use skinrig::model::mc::{skin_like, throughput};

use super::model::{emit, print_table};

#[derive(Debug, Args)]
pub struct BenchModelsArgs {
    /// Calls per timed row.
    #[arg(long, default_value_t = 5000)]
    pub samples: usize,
    /// Monte Carlo photons per throughput run (skin-like medium, Skin1 red, g = 0.9, n = 1.4).
    #[arg(long, default_value_t = 20_000)]
    pub photons: u64,
    /// Monte Carlo seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print Markdown tables.
    #[arg(long)]
    pub markdown: bool,
}

fn fmt_ns(ns: f64) -> String {
    if ns >= 1e6 {
        format!("{:.2} ms", ns / 1e6)
    } else if ns >= 1e3 {
        format!("{:.2} µs", ns / 1e3)
    } else {
        format!("{ns:.0} ns")
    }
}

pub fn run(a: BenchModelsArgs) -> Result<()> {
    ensure!(a.samples >= 1, "--samples must be at least 1");
    ensure!(
        a.photons >= 1000,
        "--photons = {} must be at least 1000",
        a.photons
    );
    let rows = bench_models(a.samples)?;
    let mut o = String::new();
    writeln!(
        o,
        "# skinrig bench models: {} calls per row (table builds: one call), skin-like media \
         (0.5 mm slab σa = 0.3, σ's = 4 /mm over σa = 0.02, σ's = 1.5 /mm), η = 1.4",
        a.samples
    )?;
    let mut t = vec![vec![
        "operation".to_string(),
        "time per call".into(),
        "detail".into(),
    ]];
    t.extend(
        rows.iter()
            .map(|r| vec![r.name.clone(), fmt_ns(r.ns_per_call), r.detail.clone()]),
    );
    print_table(&mut o, &t, a.markdown)?;

    let all = rayon::current_num_threads();
    writeln!(o)?;
    writeln!(
        o,
        "# Monte Carlo throughput: skin_like medium (semi-infinite, σa = 0.032, σs = 7.4 /mm, \
         g = 0.9, n = 1.4), {} photons, seed {}",
        a.photons, a.seed
    )?;
    let mut t = vec![vec![
        "threads".to_string(),
        "wall s".into(),
        "photons/s per thread".into(),
        "steps/s per thread".into(),
        "steps/photon".into(),
        "R ± SE".into(),
    ]];
    let mut threads = vec![1];
    if all > 1 {
        threads.push(all);
    }
    for th in threads {
        let tp = throughput(&skin_like(a.photons, a.seed), th)?;
        t.push(vec![
            th.to_string(),
            format!("{:.2}", tp.seconds),
            format!("{:.3e}", tp.photons_per_second_per_thread),
            format!("{:.3e}", tp.steps_per_second_per_thread),
            format!("{:.0}", tp.steps as f64 / tp.photons.max(1) as f64),
            format!(
                "{:.4} ±{:.4}",
                tp.result.diffuse_reflectance.mean, tp.result.diffuse_reflectance.stderr
            ),
        ]);
    }
    print_table(&mut o, &t, a.markdown)?;
    writeln!(
        o,
        "# per-thread rates equal per-core rates only when each thread has a core to itself"
    )?;
    emit(&o)
}
