use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use skinrig::rig::{DeviceError, Operator, OperatorAction};
use skinrig::session::{
    resume_session, run_session_opts, RunOptions, SessionConfig, SessionObserver, SessionPhase,
    SessionReport,
};

#[derive(Debug, Args)]
pub struct SessionArgs {
    /// Session config (TOML). Default: the embedded simulated rig (print it with `skinrig config`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Session folder to create. Default: sessions/session-<unix time>.
    #[arg(long, conflicts_with = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the interrupted session in this folder from the first frame its journal
    /// lacks, with the config it recorded (`--config`, if given, must be that config).
    #[arg(long, value_name = "DIR")]
    pub resume: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// A config file to print as resolved (every default filled in). Default: the embedded one.
    pub file: Option<PathBuf>,
}

fn load(config: Option<&PathBuf>) -> anyhow::Result<SessionConfig> {
    Ok(match config {
        Some(p) => SessionConfig::from_file(p)?,
        None => SessionConfig::embedded_default()?,
    })
}

pub fn config(a: ConfigArgs) -> anyhow::Result<()> {
    match &a.file {
        None => print!("{}", skinrig::session::config::DEFAULT_CONFIG_TOML),
        Some(_) => {
            let cfg = load(a.file.as_ref())?;
            skinrig::session::plan::check_before_devices(&cfg)?;
            print!(
                "{}",
                toml::to_string_pretty(&cfg).context("cannot print the resolved config")?
            );
        }
    }
    Ok(())
}

/// The person at a real rig, asked on the terminal: the step is printed on stderr and done
/// when they press Enter.
struct TerminalOperator {
    progress: ProgressBar,
}

impl Operator for TerminalOperator {
    fn perform(&mut self, action: OperatorAction, message: &str) -> Result<(), DeviceError> {
        let what = match action {
            OperatorAction::PlaceWhiteReference { reflectance } => format!(
                "place the white reference target (reflectance {reflectance}) where the subject was"
            ),
            OperatorAction::RemoveWhiteReference => "take the white reference target away".into(),
        };
        let mut line = String::new();
        let read = self.progress.suspend(|| {
            eprintln!("\n>>> {what}\n    ({message})\n    press Enter when done, Ctrl-C to stop");
            std::io::stdin().read_line(&mut line)
        });
        match read {
            Ok(n) if n > 0 => Ok(()),
            Ok(_) => Err(DeviceError::Failed {
                device: "operator".into(),
                reason: "the terminal closed before the step was confirmed".into(),
            }),
            Err(e) => Err(DeviceError::Failed {
                device: "operator".into(),
                reason: format!("cannot read the terminal: {e}"),
            }),
        }
    }
}

/// `SKINRIG_CRASH_AT`: the process aborts (as if killed) at a named point, so that tests and
/// users can check what an interrupted session folder resumes to. `frame:N` after frame N is
/// journaled, `written:N` after frame N's file is in place but before its journal line,
/// `phase:NAME` when phase NAME begins (`capturing`, `separating`, `exporting`, `measuring`,
/// `fitting`, `finishing`).
struct CrashAt(String);

impl CrashAt {
    fn from_env() -> Option<Self> {
        std::env::var("SKINRIG_CRASH_AT")
            .ok()
            .filter(|v| !v.is_empty())
            .map(Self)
    }
    fn check(&self, point: String) {
        if self.0 == point {
            eprintln!("SKINRIG_CRASH_AT={point}: aborting");
            std::process::abort();
        }
    }
}

impl SessionObserver for CrashAt {
    fn phase(&mut self, phase: SessionPhase) {
        self.check(format!("phase:{}", phase.name()));
    }
    fn frame_written(&mut self, order: usize, _file: &str) {
        self.check(format!("written:{order}"));
    }
    fn frame_stored(&mut self, entry: &skinrig::session::FrameEntry, replayed: bool) {
        if !replayed {
            self.check(format!("frame:{}", entry.order));
        }
    }
}

pub fn run(a: SessionArgs) -> anyhow::Result<()> {
    if let Some(dir) = a.resume.clone() {
        return resume(a, dir);
    }
    let cfg = load(a.config.as_ref())?;
    let dir = a.out.clone().unwrap_or_else(|| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from(format!("sessions/session-{t}"))
    });
    let pb = progress_bar(a.quiet);
    let needs_window = skinrig::rig::needs_window_host(&cfg.rig);
    let report = {
        let (dir, pb) = (dir.clone(), pb.clone());
        super::window::with_host(needs_window, move || {
            run_session_opts(&cfg, &dir, &pb, options(&pb))
                .with_context(|| format!("session into {} failed", dir.display()))
        })?
    };
    pb.finish_and_clear();
    print_report(&report);
    Ok(())
}

fn progress_bar(quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr());
    if let Ok(style) =
        ProgressStyle::with_template("{spinner} [{elapsed}] {bar:30} {pos}/{len} {msg}")
    {
        pb.set_style(style);
    }
    pb
}

/// The operator on a terminal (if stdin is one) and the crash point, if one is set.
fn options(pb: &ProgressBar) -> RunOptions {
    let operator: Option<Box<dyn Operator>> = std::io::IsTerminal::is_terminal(&std::io::stdin())
        .then(|| {
            Box::new(TerminalOperator {
                progress: pb.clone(),
            }) as Box<dyn Operator>
        });
    RunOptions {
        operator,
        observer: CrashAt::from_env().map(|c| Box::new(c) as Box<dyn SessionObserver>),
    }
}

fn resume(a: SessionArgs, dir: PathBuf) -> anyhow::Result<()> {
    let user_cfg = match &a.config {
        Some(p) => Some(SessionConfig::from_file(p)?),
        None => None,
    };
    // The window host is needed if the recorded rig has the window projector.
    let recorded = skinrig::session::read_manifest(&dir)
        .with_context(|| format!("cannot resume {}", dir.display()))?;
    let needs_window = skinrig::rig::needs_window_host(&recorded.config.rig);
    let pb = progress_bar(a.quiet);
    let report = {
        let (dir, pb) = (dir.clone(), pb.clone());
        super::window::with_host(needs_window, move || {
            resume_session(&dir, user_cfg.as_ref(), &pb, options(&pb))
                .with_context(|| format!("resuming the session in {} failed", dir.display()))
        })?
    };
    pb.finish_and_clear();
    print_report(&report);
    Ok(())
}

fn print_report(report: &SessionReport) {
    println!("session     {}", report.dir.display());
    println!(
        "frames      {} captured ({} retries, {} stale, {} dropped)",
        report.frames, report.retries, report.stale_frames, report.dropped_frames
    );
    if report.duplicate_frames > 0 || report.lost_frames > 0 {
        println!(
            "            {} repeated buffers drained, {} frames lost in the camera",
            report.duplicate_frames, report.lost_frames
        );
    }
    println!("time        {:.2} s", report.wall_s);
    println!(
        "separation  {} (black level b = {:.4})",
        report.estimator, report.black_level
    );
    if let Some(e) = report.truth_error {
        println!(
            "vs truth    direct rel. RMSE {:.3}% (bias {:+.3}%), global rel. RMSE {:.3}% (bias {:+.3}%) over {} px",
            100.0 * e.direct_rel_rmse,
            100.0 * e.direct_rel_bias,
            100.0 * e.global_rel_rmse,
            100.0 * e.global_rel_bias,
            e.pixels
        );
        if let Some(b) = e.blocks {
            println!(
                "  blocks    of {0}×{0} px (the finest pattern's period): direct rel. RMSE {1:.3}%, global {2:.3}% (the rest is per pixel: noise, and the max/min's dependence on where a pixel sits in the shifts)",
                b.block_px,
                100.0 * b.direct_rel_rmse,
                100.0 * b.global_rel_rmse
            );
        }
    }
    let fit_regions = report.fit.as_ref().map(|f| f.regions.as_slice());
    if let Some(m) = &report.measurement {
        let several = m.regions.len() > 1;
        for (i, reg) in m.regions.iter().enumerate() {
            let fit = fit_regions.and_then(|f| f.iter().find(|r| r.name == reg.name));
            print_region(reg, fit, several, i == 0);
        }
    }
    if let Some(c) = report.fit.as_ref().and_then(|f| f.split_caveat.as_ref()) {
        println!("note        {c}");
    }
    let mut extra = String::new();
    if report.measurement.is_some() {
        extra.push_str(" r_direct.exr r_indirect.exr profile.csv");
    }
    if let Some(f) = &report.fit {
        extra.push_str(" fit.json fit-*.svg");
        if f.maps.is_some() {
            extra.push_str(" maps.exr");
        }
    }
    println!(
        "outputs     direct.exr global.exr qa.exr{extra} previews/ frames/ manifest.json in {}",
        report.dir.display()
    );
    if !report.manifest.resumed.is_empty() {
        let r: Vec<String> = report
            .manifest
            .resumed
            .iter()
            .map(|r| format!("at frame {}", r.frames_kept))
            .collect();
        println!("resumed     {}", r.join(", "));
    }
}

/// One profile region's lines of the summary: its totals, profiles and fits.
fn print_region(
    reg: &skinrig::session::measure::RegionMeasurement,
    fit: Option<&skinrig::session::fit_step::RegionFit>,
    several: bool,
    first: bool,
) {
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if several {
        let r = &reg.region;
        println!(
            "region      {} (camera px [{}, {}, {}, {}])",
            reg.name, r.x0, r.y0, r.x1, r.y1
        );
    }
    println!(
        "reflectance region mean R_direct [{}], R_indirect [{}] (white reference)",
        fmt(&reg.mean_direct),
        fmt(&reg.mean_indirect)
    );
    for p in &reg.profiles {
        println!(
            "profile     channel {}: {} samples, {:.2} decades, ∫L dx = {:.3}",
            p.channel,
            p.profile.samples().len(),
            p.dynamic_range_decades.unwrap_or(0.0),
            p.total_reflectance
        );
    }
    let Some(f) = fit else {
        return;
    };
    // On two-layer skin the truth images are the layers' light as this pattern's split divides
    // it, so the RMSE above is the separation's own error; the top layer's whole light R1 is
    // another quantity, which the separation only partly calls direct: say how much, once.
    let shares: Vec<String> = f
        .channels
        .iter()
        .filter_map(|ch| {
            let t = ch.truth.as_ref().filter(|t| t.direct_reflectance > 0.0)?;
            let c = skinrig::session::fit_step::CHANNEL_NAMES
                .iter()
                .position(|n| *n == ch.channel)?;
            let rd = reg.mean_direct.get(c)?;
            Some(format!("{:.0}%", 100.0 * rd / t.direct_reflectance))
        })
        .collect();
    if !shares.is_empty() && first {
        println!(
            "note        two-layer skin: truth direct is the layers' light the pattern's split \
             calls direct (truth/direct.exr); of the top layer's whole R1 (truth/layer1.exr) \
             the separation calls [{}] direct",
            shares.join(", ")
        );
    }
    let expected: Vec<String> = f
        .channels
        .iter()
        .filter_map(|ch| ch.truth_split.map(|t| format!("{:.4}", t.r_direct)))
        .collect();
    let r1: Vec<String> = f
        .channels
        .iter()
        .filter_map(|ch| {
            ch.truth
                .as_ref()
                .map(|t| format!("{:.4}", t.direct_reflectance))
        })
        .collect();
    if !expected.is_empty() {
        println!(
            "split model R_direct of the true layers [{}], R1 [{}] (fit.json truth_split, truth; measured above)",
            expected.join(", "),
            r1.join(", ")
        );
    }
    for ch in &f.channels {
        match (&ch.fit, &ch.error) {
            (Some(r), _) => {
                let layer = |l: &Option<skinrig::fit::report::LayerReport>| {
                    l.as_ref().map_or("-".to_string(), |l| {
                        format!(
                            "σa {:.4} σ's {:.3} /mm",
                            l.sigma_a_per_mm, l.sigma_s_prime_per_mm
                        )
                    })
                };
                println!(
                    "fit         {}: layer 1 {}, layer 2 {} ({})",
                    ch.channel,
                    layer(&r.layer1),
                    layer(&r.layer2),
                    r.layers_from
                );
                if r.layer1.is_none() {
                    // Say why: the refinement's last word, else the seed's.
                    let why = r
                        .refined
                        .as_ref()
                        .and_then(|f| f.problems.iter().find(|p| p.contains("reproduces")))
                        .or(r.seed.problems.first());
                    if let Some(why) = why {
                        println!("  no valid estimate: {why}");
                    }
                }
                if let Some(e) = ch.relative_error {
                    println!(
                        "  vs truth  layer 1 σa {:+.1}% σ's {:+.1}%, layer 2 σa {:+.1}% σ's {:+.1}%",
                        100.0 * e.top_sigma_a,
                        100.0 * e.top_sigma_s_prime,
                        100.0 * e.bottom_sigma_a,
                        100.0 * e.bottom_sigma_s_prime
                    );
                }
            }
            (None, Some(e)) => println!("fit         {}: failed: {e}", ch.channel),
            (None, None) => {}
        }
    }
}
