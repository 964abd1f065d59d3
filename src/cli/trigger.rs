//! `skinrig trigger …`: the serial trigger box (docs/trigger.md). `trigger test serial:PORT`
//! identifies a box and sends it pulses; `trigger simulate` runs a simulated box on a new
//! pseudo-terminal, so that `trigger test` (and a session) can be tried without hardware.

use anyhow::Result;
use clap::{Args, Subcommand, ValueEnum};

#[derive(Debug, Subcommand)]
pub enum TriggerCommand {
    /// Identify the trigger box on PORT and send it pulses: prints its identity, its counter
    /// and the command round trip (PULSE sent → OK received, the pulse width included).
    Test {
        /// `serial:PORT` or the port's path (`/dev/ttyACM0`, `/dev/skinrig-trigger`).
        port: String,
        /// Pulses to send (0: identify only).
        #[arg(long, default_value_t = 10)]
        pulses: u64,
        /// Pulse width, µs (default: the [rig.trigger] default, 100).
        #[arg(long)]
        width_us: Option<u32>,
        /// Wait between pulses, ms (give a wired camera time to expose and read out).
        #[arg(long, default_value_t = 0.0)]
        interval_ms: f64,
        #[arg(long, default_value_t = 115_200)]
        baud: u32,
        /// How long to wait for each reply, ms.
        #[arg(long, default_value_t = 1000.0)]
        reply_timeout_ms: f64,
        /// How long to wait for the box's READY after opening the port, ms.
        #[arg(long, default_value_t = 3000.0)]
        ready_timeout_ms: f64,
        /// Print a JSON report on stdout instead of the table (printed on failure too).
        #[arg(long)]
        json: bool,
    },
    /// Run a simulated trigger box on a new pseudo-terminal: prints its port path on stdout,
    /// then runs until stdin closes (Ctrl-D) or it is killed.
    Simulate(SimulateArgs),
}

/// `trigger simulate`'s options.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Reset after every N pulses (counter back to 0, READY again).
    #[arg(long, value_name = "N")]
    pub reset_after: Option<u64>,
    /// Such resets send no READY (only the counter shows them).
    #[arg(long)]
    pub quiet_reset: bool,
    /// Opening the port does not reset the box: no READY, the counter carries on across
    /// opens (a board without DTR reset).
    #[arg(long)]
    pub no_ready_on_open: bool,
    /// From a reset to READY, ms (a bootloader's wait).
    #[arg(long, default_value_t = 0.0)]
    pub boot_delay_ms: f64,
    /// Added before every OK, ms (a slow box).
    #[arg(long, default_value_t = 0.0)]
    pub reply_delay_ms: f64,
    /// Never answer (commands are still carried out).
    #[arg(long)]
    pub silent: bool,
    /// Noise on the line.
    #[arg(long, value_enum, default_value_t = GarbageArg::None)]
    pub garbage: GarbageArg,
    /// Period of the simulated sync input (projector vsync) for SYNC 1, ms; without it
    /// synced pulses end in `ERR sync timeout`.
    #[arg(long)]
    pub sync_period_ms: Option<f64>,
    /// Protocol version to report.
    #[arg(long, default_value = "1.0")]
    pub box_version: String,
    /// Keep running when stdin closes (stop it with a signal).
    #[arg(long)]
    pub until_killed: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GarbageArg {
    None,
    /// Noise lines before every reply.
    Interleaved,
    /// Endless noise lines from the first pulse on.
    Endless,
    /// Endless noise without a newline from the first pulse on.
    EndlessLine,
}

pub fn run(cmd: TriggerCommand) -> Result<()> {
    imp::run(cmd)
}

#[cfg(not(feature = "serial"))]
mod imp {
    use super::TriggerCommand;

    pub fn run(_: TriggerCommand) -> anyhow::Result<()> {
        Err(skinrig::rig::DeviceError::Unsupported {
            backend: "serial trigger box".into(),
            feature: "serial".into(),
        }
        .into())
    }
}

#[cfg(feature = "serial")]
mod imp {
    use std::io::Write;
    use std::time::{Duration, Instant};

    use anyhow::{bail, Context, Result};
    use serde::Serialize;
    use skinrig::rig::clock::{ms_to_ns, Clock, SystemClock};
    use skinrig::rig::trigger::serial::SerialTrigger;
    use skinrig::rig::{TriggerKind, TriggerSettings};

    use super::{GarbageArg, SimulateArgs, TriggerCommand};

    pub fn run(cmd: TriggerCommand) -> Result<()> {
        match cmd {
            TriggerCommand::Test {
                port,
                pulses,
                width_us,
                interval_ms,
                baud,
                reply_timeout_ms,
                ready_timeout_ms,
                json,
            } => {
                let port = port_path(&port)?;
                let mut settings = TriggerSettings {
                    kind: TriggerKind::Serial,
                    port: Some(port.clone()),
                    baud,
                    reply_timeout_ms,
                    ready_timeout_ms,
                    ..TriggerSettings::default()
                };
                if let Some(w) = width_us {
                    settings.pulse_width_us = w;
                }
                settings
                    .validate()
                    .map_err(anyhow::Error::msg)
                    .context("invalid trigger settings (from the command-line flags)")?;
                if !interval_ms.is_finite() || interval_ms < 0.0 {
                    bail!(
                        "--interval-ms must be ≥ 0, got {}",
                        skinrig::num::Num(interval_ms)
                    );
                }
                test(&settings, pulses, interval_ms, json)
            }
            TriggerCommand::Simulate(a) => simulate(a),
        }
    }

    /// `serial:PORT` or a path.
    fn port_path(arg: &str) -> Result<String> {
        let path = match arg.split_once(':') {
            Some(("serial", p)) => p,
            // A one-letter prefix is a Windows drive, not a kind.
            Some((kind, _)) if kind.len() > 1 && !kind.contains(['/', '\\']) => {
                bail!("`{arg}`: only serial trigger boxes can be tested (serial:PORT)")
            }
            _ => arg,
        };
        if path.trim().is_empty() {
            bail!("`{arg}` names no port: serial:/dev/ttyACM0, or the path alone");
        }
        Ok(path.to_string())
    }

    #[derive(Debug, Default, Serialize)]
    struct RoundTrip {
        median: f64,
        min: f64,
        max: f64,
    }

    #[derive(Debug, Default, Serialize)]
    struct TestReport {
        port: String,
        identified: bool,
        identity: Option<String>,
        version: Option<String>,
        /// The box announced itself with READY after the port opened (it was reset).
        ready_on_open: Option<bool>,
        count_at_open: Option<u64>,
        pulse_width_us: u32,
        pulses_requested: u64,
        pulses_acked: u64,
        first_count: Option<u64>,
        last_count: Option<u64>,
        /// PULSE written → OK read, µs (includes the pulse width: the box answers after the
        /// pulse's trailing edge).
        round_trip_us: Option<RoundTrip>,
        error: Option<String>,
    }

    fn test(settings: &TriggerSettings, pulses: u64, interval_ms: f64, json: bool) -> Result<()> {
        let mut report = TestReport {
            port: settings.port.clone().unwrap_or_default(),
            pulse_width_us: settings.pulse_width_us,
            pulses_requested: pulses,
            ..TestReport::default()
        };
        let outcome = drive(settings, pulses, interval_ms, &mut report);
        if let Err(e) = &outcome {
            report.error = Some(super::super::error_chain(e));
        }
        if json {
            let text = serde_json::to_string_pretty(&report).context("cannot format the report")?;
            println!("{text}");
        } else {
            print!("{}", render(&report));
        }
        outcome
    }

    fn drive(
        settings: &TriggerSettings,
        pulses: u64,
        interval_ms: f64,
        report: &mut TestReport,
    ) -> Result<()> {
        let mut trigger = SerialTrigger::open(settings)?;
        let id = trigger.identity().clone();
        report.identified = true;
        report.identity = Some(id.identity.clone());
        report.version = Some(id.version.clone());
        report.ready_on_open = Some(id.ready_on_open);
        report.count_at_open = Some(id.count_at_open);
        let clock = SystemClock::new();
        let mut round_trips_us = Vec::new();
        let interval_ns = ms_to_ns(interval_ms);
        let mut outcome = Ok(());
        for i in 0..pulses {
            if i > 0 && interval_ns > 0 {
                clock.sleep_ns(interval_ns);
            }
            let sent = Instant::now();
            match trigger.pulse(&clock) {
                Ok(fired) => {
                    round_trips_us.push(sent.elapsed().as_secs_f64() * 1e6);
                    report.pulses_acked += 1;
                    report.first_count.get_or_insert(fired.count);
                    report.last_count = Some(fired.count);
                }
                Err(e) => {
                    outcome = Err(anyhow::Error::new(e)
                        .context(format!("pulse {} of {pulses} failed", i + 1)));
                    break;
                }
            }
        }
        if !round_trips_us.is_empty() {
            round_trips_us.sort_by(f64::total_cmp);
            let n = round_trips_us.len();
            let median = if n % 2 == 1 {
                round_trips_us[n / 2]
            } else {
                (round_trips_us[n / 2 - 1] + round_trips_us[n / 2]) / 2.0
            };
            let round = |v: f64| (v * 10.0).round() / 10.0;
            report.round_trip_us = Some(RoundTrip {
                median: round(median),
                min: round(round_trips_us[0]),
                max: round(round_trips_us[n - 1]),
            });
        }
        outcome
    }

    fn render(r: &TestReport) -> String {
        use std::fmt::Write;
        let mut o = String::new();
        let _ = writeln!(o, "trigger box  {}", r.port);
        if !r.identified {
            let _ = writeln!(o, "identified   no");
            return o;
        }
        let _ = writeln!(
            o,
            "identity     {}",
            r.identity.as_deref().unwrap_or_default()
        );
        let _ = writeln!(
            o,
            "version      {}",
            r.version.as_deref().unwrap_or_default()
        );
        let how = if r.ready_on_open == Some(true) {
            "by READY: opening the port reset it"
        } else {
            "by ID?: opening the port did not reset it"
        };
        let _ = writeln!(o, "identified   {how}");
        let _ = writeln!(
            o,
            "counter      {} when opened",
            r.count_at_open.unwrap_or_default()
        );
        let counters = match (r.first_count, r.last_count) {
            (Some(a), Some(b)) => format!(", counter {a} → {b}"),
            _ => String::new(),
        };
        let _ = writeln!(
            o,
            "pulses       {} of {} acknowledged, {} µs wide{counters}",
            r.pulses_acked, r.pulses_requested, r.pulse_width_us
        );
        if let Some(rt) = &r.round_trip_us {
            let _ = writeln!(
                o,
                "round trip   median {:.1} µs, min {:.1} µs, max {:.1} µs (PULSE sent → OK read)",
                rt.median, rt.min, rt.max
            );
        }
        o
    }

    #[cfg(not(target_os = "linux"))]
    fn simulate(_: SimulateArgs) -> Result<()> {
        bail!("the simulated trigger box runs on Linux only (it watches its pseudo-terminal with inotify)")
    }

    #[cfg(target_os = "linux")]
    fn simulate(s: SimulateArgs) -> Result<()> {
        use skinrig::rig::trigger::boxsim::{BoxSim, BoxSimConfig, Garbage};
        use std::io::Read;

        let ms = |flag: &str, v: f64| -> Result<Duration> {
            if !v.is_finite() || !(0.0..=600_000.0).contains(&v) {
                bail!(
                    "--{flag} must be in 0..=600000 ms, got {}",
                    skinrig::num::Num(v)
                );
            }
            Ok(Duration::from_nanos(ms_to_ns(v)))
        };
        if s.box_version.split_whitespace().count() != 1 {
            bail!(
                "--box-version must be one word (`1.0`), got {:?}",
                s.box_version
            );
        }
        let sync_period = match s.sync_period_ms {
            Some(v) if v > 0.0 => Some(ms("sync-period-ms", v)?),
            Some(v) => bail!("--sync-period-ms must be > 0, got {}", skinrig::num::Num(v)),
            None => None,
        };
        if s.reset_after == Some(0) {
            bail!("--reset-after must be ≥ 1");
        }
        let config = BoxSimConfig {
            version: s.box_version,
            ready_on_open: !s.no_ready_on_open,
            boot_delay: ms("boot-delay-ms", s.boot_delay_ms)?,
            reset_after: s.reset_after,
            announce_reset: !s.quiet_reset,
            silent: s.silent,
            garbage: match s.garbage {
                GarbageArg::None => Garbage::None,
                GarbageArg::Interleaved => Garbage::Interleaved,
                GarbageArg::Endless => Garbage::Endless,
                GarbageArg::EndlessLine => Garbage::EndlessLine,
            },
            reply_delay: ms("reply-delay-ms", s.reply_delay_ms)?,
            sync_period,
            on_pulse: Some(Box::new(|n| tracing::info!(count = n, "pulse"))),
            ..BoxSimConfig::default()
        };
        let sim = BoxSim::start(config).context("cannot start the simulated trigger box")?;
        {
            let mut out = std::io::stdout().lock();
            writeln!(out, "{}", sim.path()).context("cannot write to stdout")?;
            out.flush().context("cannot write to stdout")?;
        }
        if s.until_killed {
            eprintln!(
                "simulated skinrig-trigger box on {}: try `skinrig trigger test serial:{}`; \
                 stop it with Ctrl-C",
                sim.path(),
                sim.path()
            );
            loop {
                std::thread::park();
            }
        }
        eprintln!(
            "simulated skinrig-trigger box on {}: try `skinrig trigger test serial:{}`; \
             Ctrl-D (stdin closed) or Ctrl-C stops it",
            sim.path(),
            sim.path()
        );
        let mut stdin = std::io::stdin().lock();
        let mut buf = [0u8; 256];
        loop {
            match stdin.read(&mut buf) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    tracing::debug!("stdin: {e}; stopping");
                    break;
                }
            }
        }
        tracing::info!(
            pulses = sim.pulses(),
            opens = sim.opens(),
            "simulated trigger box stops"
        );
        drop(sim);
        Ok(())
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn ports_are_serial_urls_or_paths() {
            assert_eq!(
                port_path("serial:/dev/ttyACM0").ok(),
                Some("/dev/ttyACM0".into())
            );
            assert_eq!(port_path("/dev/pts/3").ok(), Some("/dev/pts/3".into()));
            assert!(port_path("serial:").is_err());
            assert!(port_path("software:x").is_err());
        }
    }
}
