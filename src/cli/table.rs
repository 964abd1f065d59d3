//! `skinrig model table`: build a transport table from the Monte Carlo, show what a table file
//! holds, and check a table against a direct Monte Carlo run of one medium (docs/transport.md).

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::json;
use skinrig::model::mc::{self, Grid, Layer, McConfig};
use skinrig::model::transport::{build, TableSettings, TransportTable};
use skinrig::num::Num;

#[derive(Debug, Args)]
pub struct TableArgs {
    #[command(subcommand)]
    pub command: TableCommand,
}

#[derive(Debug, Subcommand)]
pub enum TableCommand {
    /// Build a table (one Monte Carlo run per (σ's1·d, σ's2·d) node) and write it to --out.
    Build(BuildArgs),
    /// Print a table file's build settings, quality and size as JSON.
    Show {
        /// The table file.
        table: PathBuf,
    },
    /// Compare a table with a direct Monte Carlo run of one medium: totals and the line
    /// profile, with the Monte Carlo's standard errors.
    Check(CheckArgs),
}

#[derive(Debug, Args)]
pub struct BuildArgs {
    /// Where the table goes (a new file; an existing one is refused).
    #[arg(long)]
    pub out: PathBuf,
    /// Henyey–Greenstein g of both layers.
    #[arg(long, default_value_t = 0.9)]
    pub g: f64,
    /// Refractive index of both layers.
    #[arg(long, default_value_t = 1.4)]
    pub eta: f64,
    /// Photons per node (default: the skin grid's 100000).
    #[arg(long)]
    pub photons: Option<u64>,
    /// Seed of the first node.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// A 3 × 3 grid around one medium instead of the skin grid: σ's1·d,σ's2·d.
    #[arg(long, value_name = "TAU1,TAU2", value_delimiter = ',', num_args = 1)]
    pub around: Option<Vec<f64>>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// The table file.
    pub table: PathBuf,
    /// Thickness of the top layer, mm.
    #[arg(long)]
    pub thickness_mm: f64,
    /// Top layer: σa,σ's (1/mm).
    #[arg(long, value_delimiter = ',', num_args = 1)]
    pub top: Vec<f64>,
    /// Bottom layer: σa,σ's (1/mm).
    #[arg(long, value_delimiter = ',', num_args = 1)]
    pub bottom: Vec<f64>,
    /// Photons of the direct run.
    #[arg(long, default_value_t = 200_000)]
    pub photons: u64,
    /// Seed of the direct run (not one of the table's seeds).
    #[arg(long, default_value_t = 9_999)]
    pub seed: u64,
    /// Line profile bins of |x| (mm) and how far (mm).
    #[arg(long, default_value_t = 0.1)]
    pub bin_mm: f64,
    #[arg(long, default_value_t = 6.0)]
    pub max_mm: f64,
}

pub fn run(a: TableArgs) -> Result<()> {
    match a.command {
        TableCommand::Build(b) => build_cmd(b),
        TableCommand::Show { table } => show(&table),
        TableCommand::Check(c) => check(c),
    }
}

/// Reads a table file (at most 1 GiB).
pub fn read_table(path: &Path) -> Result<TransportTable> {
    let bytes = skinrig::io::read_bytes_limited(path, "transport table", 1 << 30)?;
    TransportTable::from_bytes(&bytes).with_context(|| format!("{}", path.display()))
}

fn build_cmd(a: BuildArgs) -> Result<()> {
    ensure!(
        !a.out.exists(),
        "{} exists: a table is written to a new file",
        a.out.display()
    );
    if let Some(t) = &a.around {
        ensure!(t.len() == 2, "--around takes σ's1·d,σ's2·d (two numbers)");
    }
    let mut s = match &a.around {
        Some(t) => TableSettings::around(a.g, a.eta, t[0], t[1], 20_000),
        None => TableSettings::skin(a.g, a.eta),
    };
    if let Some(p) = a.photons {
        s.photons_per_node = p;
    }
    s.seed = a.seed;
    s.validate()?;
    let pb = if a.quiet {
        ProgressBar::hidden()
    } else {
        let pb = ProgressBar::with_draw_target(Some(s.runs() as u64), ProgressDrawTarget::stderr());
        if let Ok(style) =
            ProgressStyle::with_template("{spinner} [{elapsed}] {bar:30} {pos}/{len} runs {msg}")
        {
            pb.set_style(style);
        }
        pb
    };
    let table = build(&s, &mut |done, total, run| {
        tracing::info!(
            "run {done}/{total}: τ1 {} τ2 {}: {:.2e} steps",
            Num(run.tau1),
            Num(run.tau2),
            run.steps as f64
        );
        pb.set_position(done as u64);
        pb.set_message(format!(
            "τ1 {} τ2 {}: {:.1e} steps",
            Num(run.tau1),
            Num(run.tau2),
            run.steps as f64
        ));
    })?;
    pb.finish_and_clear();
    let bytes = table.to_bytes();
    skinrig::io::atomic_write(&a.out, |w| w.write_all(&bytes))?;
    tracing::info!("wrote {} ({} bytes)", a.out.display(), bytes.len());
    println!(
        "{}",
        serde_json::to_string_pretty(&summary(&table, bytes.len()))?
    );
    Ok(())
}

fn summary(t: &TransportTable, bytes: usize) -> serde_json::Value {
    let s = t.settings();
    json!({
        "settings": s,
        "quality": t.quality(),
        "runs": s.runs(),
        "values": s.indirect_values() + s.tau1.len() * s.b1.len() * s.k.len(),
        "file_bytes": bytes,
        "ranges_at_0.1_mm": ranges(t, 0.1),
        "ranges_at_0.5_mm": ranges(t, 0.5),
    })
}

fn ranges(t: &TransportTable, d: f64) -> serde_json::Value {
    let [s1, s2, b1, b2] = t.ranges(d);
    json!({
        "sigma_s_prime1_per_mm": s1,
        "sigma_s_prime2_per_mm": s2,
        "sigma_a1_over_sigma_s_prime1": b1,
        "sigma_a2_over_sigma_s_prime2": b2,
    })
}

fn show(path: &Path) -> Result<()> {
    let t = read_table(path)?;
    let bytes = std::fs::metadata(path)
        .map(|m| m.len() as usize)
        .unwrap_or(0);
    println!("{}", serde_json::to_string_pretty(&summary(&t, bytes))?);
    Ok(())
}

fn check(a: CheckArgs) -> Result<()> {
    ensure!(
        a.top.len() == 2 && a.bottom.len() == 2,
        "--top and --bottom take σa,σ's (two numbers each)"
    );
    let t = read_table(&a.table)?;
    let s = t.settings();
    let d = a.thickness_mm;
    let k = t.kernel(d, a.top[1], a.top[0], a.bottom[1], a.bottom[0])?;
    let g = s.g;
    let bins = (a.max_mm / a.bin_mm).round() as usize;
    ensure!(
        (1..=10_000).contains(&bins),
        "--max-mm / --bin-mm must give 1 to 10000 bins"
    );
    let mut cfg = McConfig::new(vec![
        Layer::slab(a.top[0], a.top[1] / (1.0 - g), g, s.eta, d),
        Layer::semi_infinite(a.bottom[0], a.bottom[1] / (1.0 - g), g, s.eta),
    ]);
    cfg.n_below = s.eta;
    cfg.photons = a.photons;
    cfg.seed = a.seed;
    cfg.line_grid = Grid::Linear {
        max_mm: bins as f64 * a.bin_mm,
        bins,
    };
    let two = mc::run(&cfg).context("the direct Monte Carlo run")?;
    // R1: the top layer over an index-matched half-space that returns nothing.
    let mut top = cfg.clone();
    top.layers[1] = Layer::semi_infinite(1.0, 0.0, g, s.eta);
    let one = mc::run(&top).context("the top layer's Monte Carlo run")?;
    let lp = &two.reflectance_line;
    let table_line = k.line_profile(&lp.mid_mm, None, Some(a.bin_mm));
    println!(
        "# table {} against a direct Monte Carlo ({} photons, seed {}): d {} mm, top σa {} σ's {}, bottom σa {} σ's {} /mm, g {}, η {}",
        a.table.display(),
        a.photons,
        a.seed,
        Num(d),
        Num(a.top[0]),
        Num(a.top[1]),
        Num(a.bottom[0]),
        Num(a.bottom[1]),
        Num(g),
        Num(s.eta)
    );
    let rd = two.diffuse_reflectance;
    let r1 = one.diffuse_reflectance;
    let total = k.direct_reflectance() + k.indirect_reflectance();
    println!(
        "R total: table {:.5}, MC {:.5} ± {:.5} ({:+.2} %, z {:+.1})",
        total,
        rd.mean,
        rd.stderr,
        100.0 * (total / rd.mean - 1.0),
        (total - rd.mean) / rd.stderr
    );
    println!(
        "R1: table {:.5}, MC {:.5} ± {:.5} ({:+.2} %, z {:+.1})",
        k.direct_reflectance(),
        r1.mean,
        r1.stderr,
        100.0 * (k.direct_reflectance() / r1.mean - 1.0),
        (k.direct_reflectance() - r1.mean) / r1.stderr
    );
    println!("x_mm,mc,mc_stderr,table,rel_diff,z");
    let mut worst = (0.0f64, 0.0f64);
    for (i, &m) in table_line.iter().enumerate() {
        let (v, se) = (lp.value[i], lp.stderr[i]);
        if v <= 0.0 {
            continue;
        }
        let z = (m - v) / se.max(1e-300);
        if se < 0.02 * v {
            worst.0 = worst.0.max(((m - v) / v).abs());
        }
        worst.1 = worst.1.max(z.abs());
        println!(
            "{:.4},{:.6e},{:.2e},{:.6e},{:+.4},{:+.2}",
            lp.mid_mm[i],
            v,
            se,
            m,
            m / v - 1.0,
            z
        );
    }
    println!(
        "# worst |rel diff| where the MC's stderr < 2 %: {:.2} %; worst |z|: {:.1}",
        100.0 * worst.0,
        worst.1
    );
    Ok(())
}
