//! Subcommands.

pub mod alloc;
mod bench;
mod bench_daemon;
mod bench_fit;
mod bench_line;
mod bench_maps;
mod bench_models;
mod bench_sep;
mod bench_session;
mod bench_transport;
mod bench_window;
mod calibrate;
mod camera;
mod daemon;
mod fit;
mod model;
mod patterns;
mod separate;
mod session;
mod table;
mod trigger;
mod window;

use clap::{Parser, Subcommand};

/// skinrig — acquisition controller for projector–camera skin-scattering rigs.
#[derive(Debug, Parser)]
#[command(name = "skinrig", version, about, long_about = None)]
pub struct Cli {
    /// More log output on stderr (-v info, -vv debug). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Largest image any command reads, in pixels (default 100000000, or
    /// $SKINRIG_MAX_IMAGE_PIXELS): a file whose header declares more is refused before
    /// anything is allocated for it.
    #[arg(long, global = true, value_name = "PIXELS")]
    pub max_image_pixels: Option<u64>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a whole session: capture every pattern, separate, export. With no --config it runs
    /// the embedded simulated rig.
    Session(session::SessionArgs),
    /// Separate frames captured anywhere (EXR, 16-bit PNG/TIFF), or re-separate a session folder.
    Separate(separate::SeparateArgs),
    /// List, render and check pattern sets.
    Patterns(patterns::PatternsArgs),
    /// Print configs: the embedded default, or a file as resolved.
    Config(session::ConfigArgs),
    /// Benchmarks that print tables: run time against error, throughput against bandwidth.
    Bench(bench::BenchArgs),
    /// Diffusion models and the Monte Carlo: profiles, totals, inversions, stress, comparison.
    Model(model::ModelArgs),
    /// Fit a two-layer model to one measured profile (`--profile`): the seed procedure step by
    /// step, then the joint refinement; prints fit.json, writes fit.json and fit.svg.
    ///
    /// Exit status: 0 when fit.json holds an estimate (`layers_from` "refined" or "seed"; with
    /// --session, for at least one channel), 2 when it was written but holds none (every
    /// `layers_from` is "none": fit.json's stages say why), 1 on an error (nothing written).
    Fit(fit::FitArgs),
    /// List the monitors the window system reports: index, name, position, size, refresh rate.
    Monitors(window::MonitorsArgs),
    /// Show a pattern set full-screen on a monitor, rasterised at its resolution exactly as
    /// `skinrig patterns render` writes it; step with the keys or at a rate (focusing, aiming).
    Project(window::ProjectArgs),
    /// Rig calibrations: `calibrate latency` measures the display-to-capture delay and prints
    /// the `[capture] settle_ms` to use.
    Calibrate(calibrate::CalibrateArgs),
    /// List every camera this build can open: V4L2 nodes (driver, formats, controls) and
    /// GenICam devices (vendor, model, address).
    Cameras(camera::CamerasArgs),
    /// Try a camera on its own: `camera test CAMERA` opens, configures and captures N frames,
    /// and reports what the device accepted and every dropped, stale or repeated frame.
    Camera(camera::CameraArgs),
    /// The serial trigger box: `trigger test serial:PORT` identifies a box and sends it
    /// pulses; `trigger simulate` runs a simulated box on a new pseudo-terminal.
    #[command(subcommand)]
    Trigger(trigger::TriggerCommand),
    /// Run sessions for clients of a control API (HTTP + JSON on a Unix socket,
    /// docs/daemon.md): status, start, abort, resume, operator steps, events, previews.
    Daemon(daemon::DaemonArgs),
    /// Talk to a running daemon: `ctl status`, `ctl start NAME --wait`, `ctl events`, ...
    Ctl(daemon::CtlArgs),
}

pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// A command that ran and wrote its output but without the result it exists for (a fit with no
/// estimate): exit status 2, where an error is 1, so that scripts can tell the two apart.
#[derive(Debug)]
pub struct NoResult(pub String);

impl std::fmt::Display for NoResult {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for NoResult {}

/// The error and its causes, joined by ": ", skipping a cause that an outer message already
/// quotes (library errors say what and where, often with the cause's text in their message).
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(p) = cli.max_image_pixels {
        skinrig::io::set_max_image_pixels(p)
            .map_err(|e| anyhow::anyhow!("--max-image-pixels: {e}"))?;
    }
    match cli.command {
        Command::Session(a) => session::run(a),
        Command::Separate(a) => separate::run(a),
        Command::Patterns(a) => patterns::run(a),
        Command::Config(a) => session::config(a),
        Command::Bench(a) => bench::run(a),
        Command::Model(a) => model::run(a),
        Command::Fit(a) => fit::run(a),
        Command::Monitors(a) => window::monitors(a),
        Command::Project(a) => window::project(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Cameras(a) => camera::cameras(a),
        Command::Camera(a) => camera::run(a),
        Command::Trigger(c) => trigger::run(c),
        Command::Daemon(a) => daemon::daemon(a),
        Command::Ctl(a) => daemon::ctl(a),
    }
}
