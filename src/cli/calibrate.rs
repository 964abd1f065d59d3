//! `skinrig calibrate …`: rig calibrations. `calibrate latency` measures the display-to-capture
//! delay and prints the `[capture] settle_ms` to use.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use skinrig::rig::{measure_latency, LatencyReport, Rig};
use skinrig::session::SessionConfig;

#[derive(Debug, Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    pub what: Calibration,
}

#[derive(Debug, Subcommand)]
pub enum Calibration {
    /// Measure the delay from "presented" until the camera sees a new pattern (bisection on the
    /// trigger offset, black → white), and print the `[capture] settle_ms` to paste.
    Latency(LatencyArgs),
}

#[derive(Debug, Args)]
pub struct LatencyArgs {
    /// Session config (TOML): its [rig], [sim] and [latency] tables are used. Default: the
    /// embedded simulated rig.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Trials (independent bisections); overrides latency.trials.
    #[arg(long, value_name = "N")]
    pub trials: Option<u32>,
    /// Final bracket width, ms; overrides latency.resolution_ms.
    #[arg(long, value_name = "R")]
    pub resolution_ms: Option<f64>,
    /// Search upper bound of the delay, ms; overrides latency.max_lag_ms.
    #[arg(long, value_name = "M")]
    pub max_lag_ms: Option<f64>,
    /// Added to the slowest trial in the recommendation, ms; overrides latency.margin_ms.
    #[arg(long, value_name = "X")]
    pub margin_ms: Option<f64>,
    /// Write the full report (every trial and probe) as JSON, atomically.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(a: CalibrateArgs) -> Result<()> {
    match a.what {
        Calibration::Latency(l) => latency(l),
    }
}

/// The one place that opens the rig for calibration (backends that need more than the config,
/// such as a window, are opened here).
fn open_rig(cfg: &SessionConfig) -> Result<Rig> {
    skinrig::session::open_rig(cfg).context("cannot open the rig")
}

fn latency(a: LatencyArgs) -> Result<()> {
    let cfg = match &a.config {
        Some(p) => SessionConfig::from_file(p)?,
        None => SessionConfig::embedded_default()?,
    };
    let mut s = cfg.latency.clone();
    s.trials = a.trials.unwrap_or(s.trials);
    s.resolution_ms = a.resolution_ms.unwrap_or(s.resolution_ms);
    s.max_lag_ms = a.max_lag_ms.unwrap_or(s.max_lag_ms);
    s.margin_ms = a.margin_ms.unwrap_or(s.margin_ms);
    s.validate()
        .context("invalid latency settings (from [latency] and the command-line flags)")?;
    let needs_window = skinrig::rig::needs_window_host(&cfg.rig);
    let quiet = a.quiet;
    let report = super::window::with_host(needs_window, move || -> Result<LatencyReport> {
        // The rig is opened on the worker thread: a window rig needs the host running.
        let mut rig = open_rig(&cfg)?;
        let pb = if quiet {
            ProgressBar::hidden()
        } else {
            let pb =
                ProgressBar::with_draw_target(Some(s.trials as u64), ProgressDrawTarget::stderr());
            if let Ok(style) =
                ProgressStyle::with_template("{spinner} [{elapsed}] {bar:30} {pos}/{len} {msg}")
            {
                pb.set_style(style);
            }
            pb.set_message("trials");
            pb
        };
        let report = measure_latency(&mut rig, &s, &mut |t| {
            pb.set_message(format!("trial {} delay {:.2} ms", t.index, t.delay_ms));
            pb.inc(1);
        })
        .context("latency calibration failed")?;
        pb.finish_and_clear();
        Ok(report)
    })?;
    print!("{}", render(&report));
    if let Some(path) = &a.json {
        skinrig::io::write_json(path, &report)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("report written to {}", path.display());
    }
    Ok(())
}

fn render(r: &LatencyReport) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let refresh = r
        .refresh_hz
        .map_or("no refresh rate".to_string(), |hz| format!("{hz:.2} Hz"));
    let _ = writeln!(o, "projector   {} ({refresh})", r.projector);
    let _ = writeln!(
        o,
        "camera      {}, exposure {:.0} µs",
        r.camera, r.exposure_us
    );
    let _ = writeln!(
        o,
        "levels      black {:.2} DN, white {:.2} DN (frame-to-frame σ {:.3} DN)",
        r.black_level_dn, r.white_level_dn, r.level_noise_dn
    );
    let _ = writeln!(
        o,
        "{:>5}  {:>9}  {:>10}  {:>6}  {:>7}  {:>8}  note",
        "trial", "delay_ms", "bracket_ms", "probes", "retries", "phase_ms"
    );
    for t in &r.trials {
        let note = if t.at_floor {
            "≤ (white on the first exposure; shorten latency.exposure_us)"
        } else if !t.converged {
            "bracket wider than the resolution (timing jitter?)"
        } else {
            ""
        };
        let _ = writeln!(
            o,
            "{:>5}  {:>9.3}  {:>10.3}  {:>6}  {:>7}  {:>8.3}  {note}",
            t.index,
            t.delay_ms,
            t.bracket_ms,
            t.probes.len(),
            t.retries,
            t.phase_ms
        );
    }
    let _ = writeln!(
        o,
        "median      {:.3} ms (min {:.3}, max {:.3}, MAD {:.3} ms; resolution {} ms)",
        r.median_ms, r.min_ms, r.max_ms, r.mad_ms, r.settings.resolution_ms
    );
    let _ = writeln!(
        o,
        "recommended settle_ms = {:.1} (max {:.3} + margin {} ms); paste into the session config:",
        r.recommended_settle_ms, r.max_ms, r.settings.margin_ms
    );
    let _ = writeln!(o);
    o.push_str(&r.toml_snippet());
    o
}
