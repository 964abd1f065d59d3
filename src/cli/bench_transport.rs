//! `skinrig bench transport`: the built-in transport table against direct Monte Carlo runs of
//! two-layer skin (totals and line profile), and the fit's recovery on those Monte Carlo
//! profiles stage by stage: seed, diffusion refinement, transport stage (docs/transport.md).

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use skinrig::fit::refine::{refine_with, RefineInputs};
use skinrig::fit::seed::{seed, SeedSettings, Totals, TwoLayerEstimate};
use skinrig::fit::transport::{refine_transport, TransportInputs};
use skinrig::fit::{Geometry, Profile, ProfileSample};
use skinrig::model::mc::{self, Grid, Layer, McConfig};
use skinrig::model::transport::skin_table;
use skinrig::model::Boundary;

#[derive(Debug, Args)]
pub struct BenchTransportArgs {
    /// Photons of each direct Monte Carlo run (two a medium: the two layers, and the top over a
    /// half-space that returns nothing, for R1).
    #[arg(long, default_value_t = 200_000)]
    pub photons: u64,
    /// Seed of the direct runs (the table's runs used seeds 1–81).
    #[arg(long, default_value_t = 1_000)]
    pub seed: u64,
    /// Line profile bins (mm) and extent (mm).
    #[arg(long, default_value_t = 0.1)]
    pub bin_mm: f64,
    #[arg(long, default_value_t = 8.0)]
    pub max_mm: f64,
    /// Only the first N media.
    #[arg(long)]
    pub media: Option<usize>,
}

/// (name, d, σa1, σ's1, σa2, σ's2): skin-like media off the table's nodes.
const MEDIA: [(&str, f64, f64, f64, f64, f64); 6] = [
    ("epi/Skin1 R", 0.5, 0.3, 4.0, 0.032, 0.74),
    ("epi/Skin1 G", 0.5, 0.3, 4.0, 0.17, 0.88),
    ("epi/Skin1 B", 0.5, 0.3, 4.0, 0.48, 1.01),
    ("thin dark top", 0.1, 0.8, 3.0, 0.02, 1.2),
    ("0.2 mm, clear", 0.2, 0.05, 2.0, 0.1, 2.0),
    ("0.3 mm, pale", 0.3, 0.1, 1.5, 0.3, 2.5),
];

struct Medium {
    name: &'static str,
    d: f64,
    truth: [f64; 4],
}

pub fn run(a: BenchTransportArgs) -> Result<()> {
    let table = skin_table()?;
    let g = table.settings().g;
    let eta = table.settings().eta;
    let n = a.media.unwrap_or(MEDIA.len()).min(MEDIA.len());
    let bins = (a.max_mm / a.bin_mm).round() as usize;
    anyhow::ensure!(
        (6..=10_000).contains(&bins),
        "--max-mm / --bin-mm must give 6 to 10000 bins"
    );
    println!(
        "# skinrig bench transport: built-in table (g {g}, η {eta}, {} photons a node) against direct Monte Carlo runs of {} photons (seed {}), line profile in {} mm bins to {} mm",
        table.settings().photons_per_node,
        a.photons,
        a.seed,
        a.bin_mm,
        bins as f64 * a.bin_mm
    );
    println!("# fits: MC profile with its stderr, R_direct = MC R1 (top over a non-returning half-space), R_indirect = MC R − R1, partial-current boundary, d and η given; cells (fit − truth)/truth");
    println!();
    println!("| medium | table R vs MC | table R1 vs MC | profile worst \\|z\\| | stage | σa1 | σ's1 | σa2 | σ's2 | χ²/n | time |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let start = Instant::now();
    for &(name, d, a1, s1, a2, s2) in &MEDIA[..n] {
        let m = Medium {
            name,
            d,
            truth: [a1, s1, a2, s2],
        };
        bench_medium(&m, &a, g, eta, bins).with_context(|| format!("medium {name}"))?;
    }
    println!();
    println!("# {:.0} s", start.elapsed().as_secs_f64());
    Ok(())
}

fn bench_medium(m: &Medium, a: &BenchTransportArgs, g: f64, eta: f64, bins: usize) -> Result<()> {
    let table = skin_table()?;
    let [a1, s1, a2, s2] = m.truth;
    let d = m.d;
    let mut cfg = McConfig::new(vec![
        Layer::slab(a1, s1 / (1.0 - g), g, eta, d),
        Layer::semi_infinite(a2, s2 / (1.0 - g), g, eta),
    ]);
    cfg.n_below = eta;
    cfg.photons = a.photons;
    cfg.seed = a.seed;
    cfg.max_steps = 50_000_000_000;
    cfg.line_grid = Grid::Linear {
        max_mm: bins as f64 * a.bin_mm,
        bins,
    };
    let two = mc::run(&cfg)?;
    let mut top = cfg.clone();
    top.layers[1] = Layer::semi_infinite(1.0, 0.0, g, eta);
    top.seed = a.seed + 1;
    let one = mc::run(&top)?;
    let k = table.kernel(d, s1, a1, s2, a2)?;
    let lp = &two.reflectance_line;
    let model = k.line_profile(&lp.mid_mm, None, Some(a.bin_mm));
    let worst_z = lp
        .value
        .iter()
        .zip(&lp.stderr)
        .zip(&model)
        .filter(|((v, _), _)| **v > 0.0)
        .map(|((v, se), m)| ((m - v) / se.max(1e-300)).abs())
        .fold(0.0f64, f64::max);
    let rd = two.diffuse_reflectance;
    let r1 = one.diffuse_reflectance;
    let rel = |t: f64, e: &mc::Estimate| {
        format!(
            "{:+.2} % ({:+.1}σ)",
            100.0 * (t / e.mean - 1.0),
            (t - e.mean) / e.stderr
        )
    };
    let tab_r = rel(k.direct_reflectance() + k.indirect_reflectance(), &rd);
    let tab_r1 = rel(k.direct_reflectance(), &r1);
    // The MC profile as a measurement.
    let samples: Vec<ProfileSample> = lp
        .mid_mm
        .iter()
        .zip(&lp.value)
        .zip(&lp.stderr)
        .map(|((&x, &v), &se)| ProfileSample {
            pos_mm: x,
            value: v,
            stderr: Some(se.max(1e-12)),
        })
        .collect();
    let profile = Profile::new(Geometry::Line, samples, "MC line profile")?;
    let totals = Totals::new(r1.mean, rd.mean - r1.mean)?;
    let settings = SeedSettings {
        eta,
        thickness_mm: d,
        boundary: Boundary::PartialCurrent,
        ..SeedSettings::default()
    };
    let t0 = Instant::now();
    let sd = seed(&profile, totals, &settings)?;
    let t_seed = t0.elapsed().as_secs_f64();
    let rf = refine_with(&profile, totals, &sd, &settings, &RefineInputs::default())?;
    let t_ref = t0.elapsed().as_secs_f64() - t_seed;
    let start = rf
        .estimate
        .or(sd.estimate)
        .map(|e| (e.top.sigma_s_prime_per_mm, e.bottom.sigma_s_prime_per_mm))
        .unwrap_or_else(|| {
            let [(a, b), (c, e), ..] = table.ranges(d);
            ((a * b).sqrt(), (c * e).sqrt())
        });
    let t1 = Instant::now();
    let tr = refine_transport(
        &profile,
        totals,
        start,
        &settings,
        &RefineInputs::default(),
        TransportInputs {
            table,
            g,
            bin_mm: Some(a.bin_mm),
        },
    )?;
    let t_tr = t1.elapsed().as_secs_f64();
    let cells = |e: Option<TwoLayerEstimate>| -> String {
        match e {
            Some(e) => {
                let v = [
                    e.top.sigma_a_per_mm,
                    e.top.sigma_s_prime_per_mm,
                    e.bottom.sigma_a_per_mm,
                    e.bottom.sigma_s_prime_per_mm,
                ];
                v.iter()
                    .zip(m.truth)
                    .map(|(x, t)| format!("{:+.1} %", 100.0 * (x / t - 1.0)))
                    .collect::<Vec<_>>()
                    .join(" | ")
            }
            None => "- | - | - | -".into(),
        }
    };
    let valid = |v: bool| if v { "" } else { " (invalid)" };
    println!(
        "| {} (d {} mm) | {tab_r} | {tab_r1} | {worst_z:.1} | seed{} | {} | {:.1} | {:.3} s |",
        m.name,
        d,
        valid(sd.valid),
        cells(sd.estimate),
        sd.far_dipole.fit.outcome.reduced_chi2,
        t_seed
    );
    println!(
        "| | | | | diffusion{} | {} | {:.1} | {:.3} s |",
        valid(rf.valid),
        cells(rf.estimate),
        rf.fit.outcome.reduced_chi2,
        t_ref
    );
    println!(
        "| | | | | transport{} | {} | {:.2} | {:.3} s |",
        valid(tr.valid),
        cells(tr.estimate),
        tr.fit.outcome.reduced_chi2,
        t_tr
    );
    if !tr.valid {
        println!(
            "| | | | | | transport: {} | | | | | |",
            tr.problems.join("; ").replace('|', "/")
        );
    }
    Ok(())
}
