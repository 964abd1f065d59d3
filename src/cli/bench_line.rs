//! `skinrig bench line`: the line-profile evaluator by sample count — the stored weight table
//! against the spectral sum (build + one evaluation: time, heap, agreement), and the whole
//! two-layer fit (seed + refinement) of a noisy profile of that length: time, peak heap, error.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{ensure, Result};
use clap::Args;
use skinrig::fit::bench::{synthetic_profile, uniform_positions, Noise, Truth};
use skinrig::fit::refine::{refine_with, RefineInputs};
use skinrig::fit::seed::{seed, SeedSettings};
use skinrig::fit::Geometry;
use skinrig::model::convolved::{ConvolvedLine, LineGrid, LineMethod};
use skinrig::model::Boundary;

use super::alloc;
use super::model::{emit, print_table};

#[derive(Debug, Args)]
pub struct BenchLineArgs {
    /// Sample counts, comma-separated.
    #[arg(long, default_value = "1001,10001,100001", value_delimiter = ',')]
    pub samples: Vec<usize>,
    /// Profile extent, mm (samples on [0, extent]).
    #[arg(long, default_value_t = 8.0)]
    pub extent_mm: f64,
    /// The largest weight table built for the comparison (MiB); longer profiles show only the
    /// spectral sum.
    #[arg(long, default_value_t = 1024)]
    pub table_max_mib: usize,
    /// Relative noise per sample of the fitted profile.
    #[arg(long, default_value_t = 0.01)]
    pub noise: f64,
    /// Print Markdown tables.
    #[arg(long)]
    pub markdown: bool,
}

const MIB: f64 = 1024.0 * 1024.0;

/// Time (ms) and peak heap above the start (MiB) of `f`.
fn measured<T>(f: impl FnOnce() -> T) -> (T, f64, f64) {
    let base = alloc::reset_peak();
    let t = Instant::now();
    let v = f();
    let ms = t.elapsed().as_secs_f64() * 1e3;
    (v, ms, alloc::peak().saturating_sub(base) as f64 / MIB)
}

pub fn run(a: BenchLineArgs) -> Result<()> {
    ensure!(
        a.samples.iter().all(|&n| n >= 8),
        "--samples: every count must be at least 8"
    );
    ensure!(
        a.extent_mm > 0.0 && a.extent_mm.is_finite(),
        "--extent-mm must be a finite length > 0"
    );
    let truth = Truth::skin();
    let boundary = Boundary::Classical;
    let model = truth.model(boundary)?;
    let grid = LineGrid::for_model(&model, a.extent_mm, 0.0);
    let nodes = grid.nodes();
    let settings = SeedSettings {
        eta: truth.eta,
        thickness_mm: truth.thickness_mm,
        boundary,
        ..SeedSettings::default()
    };
    let mut o = String::new();
    writeln!(
        o,
        "# skinrig bench line: the epidermis/dermis two-layer model (bench fit's truth, classical boundary), line profile on [0, {}] mm, k grid of {nodes} nodes",
        a.extent_mm
    )?;
    writeln!(
        o,
        "# evaluator: build + one evaluation, heap above the start; diff = max |table − spectral| / peak; fit: seed + refinement of a profile with {}% noise, one core",
        100.0 * a.noise
    )?;
    let mut table = vec![vec![
        "N".to_string(),
        "table ms".into(),
        "table MiB".into(),
        "spectral ms".into(),
        "spectral MiB".into(),
        "diff / peak".into(),
        "fit s".into(),
        "fit peak MiB".into(),
        "refined σa1 σ's1 σa2 σ's2".into(),
    ]];
    for &n in &a.samples {
        let pos = uniform_positions(a.extent_mm, n);
        let eval = |method| {
            let ev = ConvolvedLine::with_method(&pos, None, grid, method);
            let mut out = vec![0.0; n];
            ev.two_layer(&model, &mut out);
            out
        };
        let (spectral, s_ms, s_mib) = measured(|| eval(LineMethod::Spectral));
        let table_mib = (n * nodes * 8) as f64 / MIB;
        let (t_ms, t_mib, diff) = if table_mib <= a.table_max_mib as f64 {
            let (t, ms, mib) = measured(|| eval(LineMethod::Table));
            let peak = t.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let d = t
                .iter()
                .zip(&spectral)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            (
                format!("{ms:.1}"),
                format!("{mib:.1}"),
                format!("{:.1e}", d / peak),
            )
        } else {
            (
                "—".to_string(),
                format!("({table_mib:.0})"),
                "—".to_string(),
            )
        };
        let noise = Noise {
            relative: a.noise,
            floor_relative_to_peak: 1e-4,
            seed: 1000,
        };
        let (p, totals) = synthetic_profile(&truth, boundary, Geometry::Line, &pos, Some(noise))?;
        let (fit, fit_ms, fit_mib) = measured(|| -> Result<_> {
            let sd = seed(&p, totals, &settings)?;
            Ok(refine_with(
                &p,
                totals,
                &sd,
                &settings,
                &RefineInputs::default(),
            )?)
        });
        let fit = fit?;
        let errors = match (&fit.estimate, fit.valid) {
            (Some(e), true) => truth
                .errors(e)
                .iter()
                .map(|v| format!("{:+.2}%", 100.0 * v))
                .collect::<Vec<_>>()
                .join(" "),
            _ => "no valid fit".to_string(),
        };
        table.push(vec![
            n.to_string(),
            t_ms,
            t_mib,
            format!("{s_ms:.1}"),
            format!("{s_mib:.1}"),
            diff,
            format!("{:.2}", fit_ms / 1e3),
            format!("{fit_mib:.1}"),
            errors,
        ]);
    }
    print_table(&mut o, &table, a.markdown)?;
    writeln!(
        o,
        "# a table that was not built shows its size in parentheses (over --table-max-mib)"
    )?;
    emit(&o)
}
