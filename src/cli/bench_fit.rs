//! `skinrig bench fit`: parameter recovery of the seed procedure and the refined two-layer fit
//! on noisy forward-model profiles (bias, spread, time per profile by far region and sample
//! count) and, with --mc, on Monte Carlo profiles of the epi/Skin1 case.

use std::fmt::Write as _;

use anyhow::{ensure, Context, Result};
use clap::Args;
use skinrig::fit::bench::{
    bench_forward, bench_mc, bench_refine_inputs, line_spread_rms_mm, ErrorStats,
    ForwardBenchConfig, McBenchConfig,
};
use skinrig::fit::report::boundary_name;
use skinrig::fit::seed::FarRegion;
use skinrig::model::Boundary;

use super::fit::{GeometryArg, PatternArg};
use super::model::{emit, print_table, BoundaryArg};

#[derive(Debug, Args)]
pub struct BenchFitArgs {
    /// Noisy profiles per row.
    #[arg(long, default_value_t = 20)]
    pub seeds: usize,
    /// Sample counts, comma-separated.
    #[arg(long, default_value = "32,64,128", value_delimiter = ',')]
    pub samples: Vec<usize>,
    /// Far regions, semicolon-separated (outer:F, below-peak:F, decades:F, beyond-mm:X).
    #[arg(long, default_value = "outer:0.6667;below-peak:0.05;decades:0.6667")]
    pub far_regions: String,
    /// Relative noise per sample.
    #[arg(long, default_value_t = 0.01)]
    pub noise: f64,
    /// Noise floor relative to the profile's peak.
    #[arg(long, default_value_t = 1e-4)]
    pub floor: f64,
    /// Profile extent, mm.
    #[arg(long, default_value_t = 8.0)]
    pub extent_mm: f64,
    /// Boundary model of the forward model and the fit.
    #[arg(long, value_enum, default_value_t = BoundaryArg::Classical)]
    pub boundary: BoundaryArg,
    /// Profile geometry.
    #[arg(long, value_enum, default_value_t = GeometryArg::Line)]
    pub geometry: GeometryArg,
    /// Extra fixed-point passes of seed steps 2–5.
    #[arg(long)]
    pub fixed_point_iterations: Option<usize>,
    /// Seed only (no refinement).
    #[arg(long)]
    pub no_refine: bool,
    /// RMS width (mm) of a Gaussian line spread function: the profiles are the forward model
    /// convolved with it and the refinement convolves with it too (line geometry only).
    #[arg(long, value_name = "W")]
    pub lsf_rms_mm: Option<f64>,
    /// The separation pattern whose split at --period-mm gives the synthetic totals; the
    /// refinement is told the response (total: R1 = R_direct, as without the flag).
    #[arg(long, value_enum)]
    pub pattern: Option<PatternArg>,
    /// The period of --pattern on the subject, mm.
    #[arg(long, value_name = "P", requires = "pattern")]
    pub period_mm: Option<f64>,
    /// Also fit Monte Carlo profiles of epi/Skin1 (about a minute; the seed uses the first
    /// --far-regions entry).
    #[arg(long)]
    pub mc: bool,
    /// With --mc: fit the Monte Carlo medium as the session measures it: its line profile
    /// through a Gaussian LSF of 0.1 mm RMS, and the totals a max/min separation makes with a
    /// 1.6 mm checker over 5 × 5 shifts (blurred by that LSF); the refinement models both.
    #[arg(long, requires = "mc")]
    pub mc_measured: bool,
    /// Monte Carlo photons per run (--mc).
    #[arg(long, default_value_t = 200_000)]
    pub photons: u64,
    /// Monte Carlo seed (--mc).
    #[arg(long, default_value_t = 1)]
    pub mc_seed: u64,
    /// Print Markdown tables.
    #[arg(long)]
    pub markdown: bool,
}

fn pct(s: &ErrorStats) -> String {
    format!("{:+.2}% ±{:.2}", 100.0 * s.bias, 100.0 * s.spread)
}

/// A width in mm to 4 decimals, trailing zeros dropped (the windowed LSF's RMS is the asked one
/// to rounding).
fn fmt_mm(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0');
    s.trim_end_matches('.').to_string()
}

fn pct1(v: f64) -> String {
    format!("{:+.1}%", 100.0 * v)
}

pub fn run(a: BenchFitArgs) -> Result<()> {
    ensure!(a.seeds >= 1, "--seeds must be at least 1");
    ensure!(
        a.samples.iter().all(|&n| n >= 8),
        "--samples: every count must be at least 8"
    );
    ensure!(
        a.noise >= 0.0 && a.floor >= 0.0,
        "--noise and --floor must be at least 0"
    );
    let far_regions = a
        .far_regions
        .split(';')
        .map(|s| s.trim().parse::<FarRegion>())
        .collect::<Result<Vec<_>, _>>()
        .context("--far-regions")?;
    let mut cfg = ForwardBenchConfig {
        boundary: Boundary::from(a.boundary),
        geometry: a.geometry.into(),
        extent_mm: a.extent_mm,
        seeds: a.seeds,
        sample_counts: a.samples.clone(),
        far_regions,
        noise_relative: a.noise,
        noise_floor: a.floor,
        refine: !a.no_refine,
        ..ForwardBenchConfig::default()
    };
    if let Some(n) = a.fixed_point_iterations {
        cfg.max_fixed_point_iterations = n;
    }
    if let Some(w) = a.lsf_rms_mm {
        ensure!(
            w > 0.0 && w.is_finite(),
            "--lsf-rms-mm must be a finite width > 0 (mm), got {w}"
        );
        ensure!(
            cfg.geometry == skinrig::fit::Geometry::Line,
            "--lsf-rms-mm applies to line profiles only (--geometry line), not --geometry point"
        );
        cfg.lsf_rms_mm = Some(w);
    }
    match (a.pattern.and_then(PatternArg::kind), a.period_mm) {
        (Some(k), Some(p)) => cfg.split = Some((k, p)),
        (Some(k), None) => anyhow::bail!("--pattern {} needs --period-mm", k.name()),
        (None, _) => {}
    }
    // Built here too so that a bad period is refused before the run, and for the header.
    let inputs = bench_refine_inputs(&cfg).context("--lsf-rms-mm / --pattern / --period-mm")?;
    let t = cfg.truth;
    let t0 = std::time::Instant::now();
    let rows = bench_forward(&cfg)?;
    let secs = t0.elapsed().as_secs_f64();
    let mut o = String::new();
    writeln!(
        o,
        "# skinrig bench fit: forward two-layer model ({} boundary, {} profile on [0, {}] mm), top σa = {}, σ's = {} /mm, d = {} mm over σa = {}, σ's = {} /mm, η = {}",
        boundary_name(cfg.boundary),
        cfg.geometry.name(),
        cfg.extent_mm,
        t.top_sigma_a_per_mm,
        t.top_sigma_s_prime_per_mm,
        t.thickness_mm,
        t.bottom_sigma_a_per_mm,
        t.bottom_sigma_s_prime_per_mm,
        t.eta
    )?;
    writeln!(
        o,
        "# noise: {}% of the value + a floor of {:e} × peak (Gaussian, given as stderr); {} seeds per row; {} fixed-point passes at most; {:.1} s",
        100.0 * cfg.noise_relative,
        cfg.noise_floor,
        cfg.seeds,
        1 + cfg.max_fixed_point_iterations,
        secs
    )?;
    if a.lsf_rms_mm.is_some() || a.pattern.is_some() {
        let lsf = match &inputs.lsf {
            Some(l) => format!(
                "LSF: Gaussian, RMS {} mm as windowed ({} samples), profiles = forward model ∗ LSF, the refinement convolves with it (no source exclusion)",
                fmt_mm(line_spread_rms_mm(l)),
                l.samples().0.len()
            ),
            None => "LSF: none".to_string(),
        };
        let split = match (&inputs.response, a.period_mm) {
            (Some(r), _) => format!(
                "totals: the model's {} split at P = {} mm (R_direct = its direct part, R_indirect = the rest), the refinement constrains that split",
                r.kind().name(),
                r.period_mm()
            ),
            (None, Some(p)) => format!("totals: total (R1 = R_direct; --period-mm {p} unused)"),
            (None, None) => "totals: total (R1 = R_direct)".to_string(),
        };
        writeln!(o, "# inputs: {lsf}; {split}")?;
    }
    writeln!(
        o,
        "# cells: relative error bias ± spread (mean ± standard deviation over the seeds); times per profile on one core"
    )?;
    let mut table = vec![vec![
        "far region".to_string(),
        "N".into(),
        "fit".into(),
        "σa1".into(),
        "σ's1".into(),
        "σa2".into(),
        "σ's2".into(),
        "valid".into(),
        "ms (median / max)".into(),
    ]];
    for r in &rows {
        let mut seed_row = vec![
            r.far_region.to_string(),
            r.samples.to_string(),
            "seed".into(),
        ];
        // No valid fit leaves the statistics empty: say so rather than print zeros.
        let cells = |stats: &[ErrorStats; 4], valid: usize| -> Vec<String> {
            if valid == 0 {
                vec!["no valid fit".to_string(); 4]
            } else {
                stats.iter().map(pct).collect()
            }
        };
        seed_row.extend(cells(&r.seed, r.seed_valid));
        seed_row.push(format!("{}/{}", r.seed_valid, r.fits));
        seed_row.push(format!("{:.1} / {:.1}", r.seed_ms_median, r.seed_ms_max));
        table.push(seed_row);
        if cfg.refine {
            let mut ref_row = vec![
                r.far_region.to_string(),
                r.samples.to_string(),
                "refined".into(),
            ];
            ref_row.extend(cells(&r.refined, r.refined_valid));
            ref_row.push(format!("{}/{}", r.refined_valid, r.fits));
            ref_row.push(format!("+{:.1} (median)", r.refine_ms_median));
            table.push(ref_row);
        }
    }
    print_table(&mut o, &table, a.markdown)?;

    if a.mc {
        ensure!(a.photons >= 1000, "--photons must be at least 1000");
        let mcfg = McBenchConfig {
            photons: a.photons,
            seed: a.mc_seed,
            far_region: cfg.far_regions.first().copied().unwrap_or_default(),
            max_fixed_point_iterations: cfg.max_fixed_point_iterations,
            measured: a.mc_measured.then(skinrig::fit::bench::McMeasured::default),
            ..McBenchConfig::default()
        };
        let t1 = std::time::Instant::now();
        let rows = bench_mc(&mcfg)?;
        writeln!(o)?;
        writeln!(
            o,
            "# Monte Carlo epi/Skin1 (0.5 mm top σa = 0.3, σ's = 4.0 /mm over Skin1 per channel), n = {} both layers, HG g = {}, {} photons per run, seed {}, {}; {:.1} s",
            mcfg.eta,
            mcfg.g,
            mcfg.photons,
            mcfg.seed,
            if mcfg.measured.is_some() {
                "profiles in log bins from 5 µm to 10 mm"
            } else {
                "line profile in 0.1 mm bins to 10 mm"
            },
            t1.elapsed().as_secs_f64()
        )?;
        match &mcfg.measured {
            None => writeln!(
                o,
                "# R_direct: MC of the top layer alone over an index-matched, non-returning half-space; R_indirect = MC two-layer total − R_direct. Cells: (recovered − MC)/MC"
            )?,
            Some(m) => writeln!(
                o,
                "# measured: line profile = MC line profile (log bins 5 µm to 10 mm) ∗ Gaussian LSF of {} mm RMS, 100 samples on [0.05, 9.95] mm; R_direct/R_indirect = the max/min split of a {} at P = {} mm over {} × {} shifts of the MC's own transfer function, blurred by the LSF; the refinement models the same split and LSF. R1 = the top layer alone (MC); model R_direct = the refinement's split of the true parameters (this boundary). Cells: (recovered − MC)/MC",
                m.lsf_rms_mm, m.pattern.name(), m.period_mm, m.shifts, m.shifts
            )?,
        }
        let mut table = vec![vec![
            "ch".to_string(),
            "boundary".into(),
            "R_direct".into(),
            "R_indirect".into(),
            "R1".into(),
            "model R_direct".into(),
            "fit".into(),
            "σa1".into(),
            "σ's1".into(),
            "σa2".into(),
            "σ's2".into(),
        ]];
        for r in &rows {
            for (label, e) in [("seed", r.seed), ("refined", r.refined)] {
                let mut row = vec![
                    r.channel.to_string(),
                    boundary_name(r.boundary).to_string(),
                    format!("{:.4}", r.r_direct),
                    format!("{:.4}", r.r_indirect),
                    format!("{:.4}", r.top_alone_reflectance),
                    r.model_r_direct
                        .map_or("-".to_string(), |d| format!("{d:.4}")),
                    label.to_string(),
                ];
                match e {
                    Some(v) => row.extend(v.iter().map(|&x| pct1(x))),
                    None => row.extend(std::iter::repeat_n("invalid".to_string(), 4)),
                }
                table.push(row);
            }
        }
        print_table(&mut o, &table, a.markdown)?;
        for r in &rows {
            for p in &r.problems {
                writeln!(o, "# {} {}: {p}", r.channel, boundary_name(r.boundary))?;
            }
        }
    }
    emit(&o)
}
