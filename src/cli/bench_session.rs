//! `skinrig bench session`: the fit's recovery on the simulated rig, as a session measures it,
//! by HDR bracket over noise seeds — bias, spread, the profile's dynamic range, and the time of
//! the capture and of the fit.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skinrig::fit::bench::ErrorStats;
use skinrig::session::config::SessionConfig;
use skinrig::session::fit_step::refit_session;
use skinrig::session::run::run_session;

use super::model::{emit, print_table};

#[derive(Debug, Args)]
pub struct BenchSessionArgs {
    /// Session config of a simulated rig with two-layer skin (its truth scores the fit).
    #[arg(long, default_value = "config/sim-phantom.toml")]
    pub config: PathBuf,
    /// Noise seeds per bracket (`sim.seed` = 1, 2, …).
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// Exposure brackets to compare, µs: comma-separated exposures, brackets separated by `;`.
    #[arg(
        long,
        default_value = "10000,40000,160000,640000;10000,40000,160000;10000,640000"
    )]
    pub brackets: String,
    /// Where the sessions are written (one folder each); default a fresh folder under the
    /// system's temporary directory, removed afterwards.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print Markdown tables.
    #[arg(long)]
    pub markdown: bool,
}

fn parse_brackets(text: &str) -> Result<Vec<Vec<f64>>> {
    let out: Vec<Vec<f64>> = text
        .split(';')
        .map(|b| {
            b.split(',')
                .map(|e| {
                    let v: f64 = e
                        .trim()
                        .parse()
                        .with_context(|| format!("--brackets: {e:?} is not a number of µs"))?;
                    ensure!(
                        v.is_finite() && v > 0.0,
                        "--brackets: every exposure must be > 0 µs, got {v}"
                    );
                    Ok(v)
                })
                .collect::<Result<Vec<f64>>>()
        })
        .collect::<Result<_>>()?;
    ensure!(!out.is_empty(), "--brackets: give at least one bracket");
    Ok(out)
}

/// One channel's results over the seeds.
#[derive(Default)]
struct Cell {
    errors: [Vec<f64>; 4],
    invalid: usize,
    decades: Vec<f64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn run(a: BenchSessionArgs) -> Result<()> {
    ensure!(a.seeds >= 1, "--seeds must be at least 1");
    let brackets = parse_brackets(&a.brackets)?;
    let base = SessionConfig::from_file(&a.config)?;
    ensure!(
        base.sim.scene.two_layer.is_some(),
        "{}: the bench scores the fit against the simulated skin's truth, which needs \
         [sim.scene.two_layer]",
        a.config.display()
    );
    let (root, remove) = match &a.out {
        Some(p) => (p.clone(), false),
        None => (
            std::env::temp_dir().join(format!("skinrig-bench-session-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&root).with_context(|| format!("cannot create {}", root.display()))?;
    let total = brackets.len() as u64 * a.seeds;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} sessions {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let mut channels: Vec<String> = Vec::new();
    // A session that fails (a bracket that saturates the line, say) is a result of its row.
    let mut failures: Vec<String> = Vec::new();
    let mut table = vec![vec![
        "bracket (ms)".to_string(),
        "channel".into(),
        "σa1".into(),
        "σ's1".into(),
        "σa2".into(),
        "σ's2".into(),
        "valid".into(),
        "decades".into(),
        "capture s".into(),
        "fit s".into(),
    ]];
    for (bi, bracket) in brackets.iter().enumerate() {
        let mut cells: Vec<Cell> = Vec::new();
        let (mut capture_s, mut fit_s) = (Vec::new(), Vec::new());
        let mut failed = 0usize;
        for seed in 1..=a.seeds {
            let mut cfg = base.clone();
            cfg.sim.seed = seed;
            cfg.profile.exposures_us = bracket.clone();
            cfg.fit.enabled = false;
            let dir = root.join(format!("b{bi}-s{seed}"));
            bar.set_message(format!("bracket {bi}, seed {seed}"));
            let t0 = Instant::now();
            let report = match run_session(&cfg, &dir, &ProgressBar::hidden()) {
                Ok(r) => r,
                Err(e) => {
                    failed += 1;
                    if failed == 1 {
                        failures.push(format!("bracket {bracket:?} µs, seed {seed}: {e}"));
                    }
                    bar.inc(1);
                    continue;
                }
            };
            capture_s.push(t0.elapsed().as_secs_f64());
            let t1 = Instant::now();
            let fit = refit_session(&dir, &dir, |f| f.enabled = true)
                .with_context(|| format!("fit of {}", dir.display()))?;
            fit_s.push(t1.elapsed().as_secs_f64());
            let region = fit
                .regions
                .first()
                .context("the session measured no profile region")?;
            let profile = report
                .manifest
                .measurement
                .as_ref()
                .and_then(|m| m.regions.first())
                .and_then(|r| r.profile.as_ref());
            if cells.is_empty() {
                cells.resize_with(region.channels.len(), Cell::default);
                channels = region.channels.iter().map(|c| c.channel.clone()).collect();
            }
            for (c, ch) in region.channels.iter().enumerate() {
                let Some(cell) = cells.get_mut(c) else {
                    continue;
                };
                match ch.relative_error {
                    Some(e) => {
                        let v = [
                            e.top_sigma_a,
                            e.top_sigma_s_prime,
                            e.bottom_sigma_a,
                            e.bottom_sigma_s_prime,
                        ];
                        for (k, x) in v.into_iter().enumerate() {
                            cell.errors[k].push(x);
                        }
                    }
                    None if ch.truth.is_none() => {
                        bail!(
                            "{}: channel {} has no truth to score",
                            dir.display(),
                            ch.channel
                        )
                    }
                    None => cell.invalid += 1,
                }
                if let Some(d) = profile
                    .and_then(|p| p.channels.get(c))
                    .and_then(|p| p.dynamic_range_decades)
                {
                    cell.decades.push(d);
                }
            }
            bar.inc(1);
        }
        let label = bracket
            .iter()
            .map(|e| format!("{}", e / 1000.0))
            .collect::<Vec<_>>()
            .join(", ");
        if cells.is_empty() {
            let mut row = vec![label.clone(), "all".into()];
            row.extend(std::iter::repeat_n("session failed".to_string(), 4));
            row.extend([format!("0/{failed}"), "-".into(), "-".into(), "-".into()]);
            table.push(row);
        }
        let (capture_med, fit_med) = (median(capture_s), median(fit_s));
        for (c, cell) in cells.iter().enumerate() {
            let stat = |k: usize| -> String {
                if cell.errors[k].is_empty() {
                    return "no valid fit".into();
                }
                let s = ErrorStats::of(&cell.errors[k]);
                format!("{:+.2}% ±{:.2}", 100.0 * s.bias, 100.0 * s.spread)
            };
            let valid = cell.errors[0].len();
            let dec = if cell.decades.is_empty() {
                "-".to_string()
            } else {
                format!(
                    "{:.2}",
                    cell.decades.iter().sum::<f64>() / cell.decades.len() as f64
                )
            };
            table.push(vec![
                if c == 0 { label.clone() } else { String::new() },
                channels.get(c).cloned().unwrap_or_default(),
                stat(0),
                stat(1),
                stat(2),
                stat(3),
                if failed > 0 {
                    format!(
                        "{valid}/{} ({failed} sessions failed)",
                        valid + cell.invalid + failed
                    )
                } else {
                    format!("{valid}/{}", valid + cell.invalid)
                },
                dec,
                format!("{capture_med:.1}"),
                format!("{fit_med:.2}"),
            ]);
        }
    }
    bar.finish_and_clear();
    if remove {
        if let Err(e) = std::fs::remove_dir_all(&root) {
            tracing::warn!("cannot remove {}: {e}", root.display());
        }
    }
    let mut o = String::new();
    writeln!(
        o,
        "# skinrig bench session: {} — the session's fit against the simulated skin's truth, {} noise seeds per bracket, {:.0} s",
        a.config.display(),
        a.seeds,
        started.elapsed().as_secs_f64()
    )?;
    writeln!(
        o,
        "# cells: relative error (recovered − true)/true, bias ± spread (mean ± standard deviation over the seeds) of the refined fit; decades: the profile's dynamic range at SNR ≥ 3 (mean); capture s: one session without the fit (median); fit s: `skinrig fit --session` on it, all channels (median)"
    )?;
    print_table(&mut o, &table, a.markdown)?;
    for f in &failures {
        writeln!(o, "# failed: {f}")?;
    }
    emit(&o)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brackets_parse_and_bad_ones_say_why() {
        assert_eq!(
            parse_brackets("10000,40000;640000").unwrap(),
            vec![vec![10_000.0, 40_000.0], vec![640_000.0]]
        );
        for (bad, why) in [("10,x", "not a number"), ("10;-5", "> 0 µs")] {
            let e = format!("{:#}", parse_brackets(bad).unwrap_err());
            assert!(e.contains(why), "{bad}: {e}");
        }
    }
}
