//! The serial trigger box end to end: `SerialTrigger` (the controller) against the simulated
//! box on a real pseudo-terminal pair, every misbehaviour the simulator models, the CLI's
//! `trigger simulate` / `trigger test`, and a check that the protocol strings of the code, the
//! reference firmware and docs/trigger.md agree.
//!
//! Timeouts here are short (a few hundred ms) so that the failure cases finish fast; the
//! success cases never wait on them.
#![cfg(all(feature = "serial", target_os = "linux"))]

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use skinrig::rig::camera::TriggerMode;
use skinrig::rig::clock::SystemClock;
use skinrig::rig::trigger::boxsim::{BoxSim, BoxSimConfig, Garbage};
use skinrig::rig::trigger::serial::{self, SerialTrigger, PROTOCOL_VERSION};
use skinrig::rig::{DeviceError, Trigger, TriggerKind, TriggerSettings};

fn sim(config: BoxSimConfig) -> BoxSim {
    match BoxSim::start(config) {
        Ok(s) => s,
        Err(e) => {
            panic!("the simulated trigger box cannot start here (needs PTYs and inotify): {e}")
        }
    }
}

fn settings(port: &str) -> TriggerSettings {
    TriggerSettings {
        kind: TriggerKind::Serial,
        port: Some(port.to_string()),
        reply_timeout_ms: 1000.0,
        ready_timeout_ms: 1000.0,
        ..TriggerSettings::default()
    }
}

fn open(s: &TriggerSettings) -> SerialTrigger {
    match SerialTrigger::open(s) {
        Ok(t) => t,
        Err(e) => panic!("opening {:?}: {e}", s.port),
    }
}

fn pulse_ok(t: &mut SerialTrigger, clock: &SystemClock) -> u64 {
    match t.pulse(clock) {
        Ok(f) => f.count,
        Err(e) => panic!("pulse failed: {e}"),
    }
}

fn pulse_err(t: &mut SerialTrigger, clock: &SystemClock) -> DeviceError {
    match t.pulse(clock) {
        Ok(f) => panic!("expected the pulse to fail, got OK {}", f.count),
        Err(e) => e,
    }
}

#[test]
fn a_box_reset_by_the_open_announces_itself_and_counts_from_one() {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let record = seen.clone();
    let sim = sim(BoxSimConfig {
        on_pulse: Some(Box::new(move |n| {
            if let Ok(mut v) = record.lock() {
                v.push(n);
            }
        })),
        ..BoxSimConfig::default()
    });
    let started = Instant::now();
    let mut t = open(&settings(sim.path()));
    let id = t.identity().clone();
    assert!(id.ready_on_open, "{id:?}");
    assert_eq!(
        id.identity,
        format!("skinrig-trigger {PROTOCOL_VERSION} boxsim")
    );
    assert_eq!(id.version, PROTOCOL_VERSION);
    assert_eq!(id.count_at_open, 0);
    assert_eq!(id.line, "READY skinrig-trigger 1.0 boxsim");
    // READY came at once: the open did not wait out the ready timeout.
    assert!(
        started.elapsed() < Duration::from_millis(900),
        "{:?}",
        started.elapsed()
    );

    let info = t.info();
    assert_eq!(info.kind, TriggerKind::Serial);
    assert_eq!(info.identity.as_deref(), Some("skinrig-trigger 1.0 boxsim"));
    assert_eq!(
        t.camera_mode(),
        TriggerMode::External {
            line: "Line1".into()
        }
    );

    let clock = SystemClock::new();
    let mut last_ns = 0;
    for want in 1..=50 {
        let before = skinrig::rig::Clock::now_ns(&clock);
        let fired = t
            .pulse(&clock)
            .unwrap_or_else(|e| panic!("pulse {want}: {e}"));
        assert_eq!(fired.count, want);
        assert!(fired.fired_ns >= before && fired.fired_ns >= last_ns);
        last_ns = fired.fired_ns;
    }
    assert_eq!(t.pulses_acknowledged(), 50);
    assert_eq!(sim.pulses(), 50);
    // The callback ran at each pulse, before its OK was read.
    assert_eq!(*seen.lock().unwrap(), (1..=50).collect::<Vec<u64>>());
    assert_eq!(t.query_count().unwrap(), 50);
}

#[test]
fn a_box_not_reset_by_the_open_is_asked_id_and_keeps_its_counter() {
    let sim = sim(BoxSimConfig {
        ready_on_open: false,
        ..BoxSimConfig::default()
    });
    let s = TriggerSettings {
        ready_timeout_ms: 200.0,
        ..settings(sim.path())
    };
    let clock = SystemClock::new();
    {
        let mut t = open(&s);
        assert!(!t.identity().ready_on_open);
        assert_eq!(t.identity().line, "ID skinrig-trigger 1.0 boxsim");
        assert_eq!(t.identity().count_at_open, 0);
        for want in 1..=3 {
            assert_eq!(pulse_ok(&mut t, &clock), want);
        }
    }
    // Opened again: no reset, so the counter carries on.
    let mut t = open(&s);
    assert_eq!(t.identity().count_at_open, 3);
    assert_eq!(pulse_ok(&mut t, &clock), 4);
    assert_eq!(sim.opens(), 2);
}

#[test]
fn a_slow_bootloader_is_waited_for() {
    let sim = sim(BoxSimConfig {
        boot_delay: Duration::from_millis(150),
        ..BoxSimConfig::default()
    });
    let mut t = open(&settings(sim.path()));
    assert!(t.identity().ready_on_open);
    assert_eq!(pulse_ok(&mut t, &SystemClock::new()), 1);
}

#[test]
fn a_box_that_resets_mid_session_fails_the_pulse_and_every_later_one() {
    let sim = sim(BoxSimConfig {
        reset_after: Some(17),
        ..BoxSimConfig::default()
    });
    let port = sim.path().to_string();
    let mut t = open(&settings(&port));
    let clock = SystemClock::new();
    for want in 1..=17 {
        assert_eq!(pulse_ok(&mut t, &clock), want);
    }
    let e = pulse_err(&mut t, &clock).to_string();
    assert!(e.contains(&format!("trigger box on {port}")), "{e}");
    assert!(e.contains("reset mid-session"), "{e}");
    assert!(e.contains("after 17 pulses"), "{e}");
    assert!(e.contains("the last exposure is not trusted"), "{e}");
    let again = pulse_err(&mut t, &clock).to_string();
    assert!(
        again.contains("reset mid-session") && again.contains("reopen"),
        "{again}"
    );
    assert_eq!(sim.resets(), 1);
}

#[test]
fn a_reset_without_ready_is_caught_by_the_counter() {
    let sim = sim(BoxSimConfig {
        reset_after: Some(5),
        announce_reset: false,
        ..BoxSimConfig::default()
    });
    let mut t = open(&settings(sim.path()));
    let clock = SystemClock::new();
    for want in 1..=5 {
        assert_eq!(pulse_ok(&mut t, &clock), want);
    }
    let e = pulse_err(&mut t, &clock);
    assert!(matches!(e, DeviceError::Failed { .. }), "{e:?}");
    let e = e.to_string();
    assert!(
        e.contains("reset mid-session: counter back to 1 after 5 pulses"),
        "{e}"
    );
}

#[test]
fn a_box_that_never_answers_times_out_within_the_bound() {
    let sim = sim(BoxSimConfig {
        silent: true,
        ..BoxSimConfig::default()
    });
    let port = sim.path().to_string();
    let s = TriggerSettings {
        ready_timeout_ms: 150.0,
        reply_timeout_ms: 150.0,
        ..settings(&port)
    };
    let started = Instant::now();
    let e = SerialTrigger::open(&s).expect_err("a silent box cannot be opened");
    let waited = started.elapsed();
    assert!(matches!(e, DeviceError::Timeout { .. }), "{e:?}");
    let e = e.to_string();
    assert!(e.contains(&port) && e.contains("`ID?`"), "{e}");
    assert!(waited >= Duration::from_millis(300), "{waited:?}");
    assert!(waited < Duration::from_secs(3), "{waited:?}");
}

#[test]
fn a_box_that_stops_answering_mid_session_times_out_naming_the_command() {
    let sim = sim(BoxSimConfig::default());
    let port = sim.path().to_string();
    let s = TriggerSettings {
        reply_timeout_ms: 150.0,
        ..settings(&port)
    };
    let mut t = open(&s);
    let clock = SystemClock::new();
    for want in 1..=3 {
        assert_eq!(pulse_ok(&mut t, &clock), want);
    }
    sim.set_silent(true);
    let started = Instant::now();
    let e = pulse_err(&mut t, &clock);
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
    match &e {
        DeviceError::Timeout { device, what, .. } => {
            assert!(device.contains(&port), "{e}");
            assert!(what.contains("`PULSE 100`") && what.contains("OK 4"), "{e}");
        }
        other => panic!("expected a timeout, got {other:?}"),
    }
    // Still silent: the counter cannot be read back either.
    assert!(matches!(
        pulse_err(&mut t, &clock),
        DeviceError::Timeout { .. }
    ));
    // Answering again: the pulses sent while it was silent are found through COUNT?.
    sim.set_silent(false);
    let n = t.query_count().expect("the counter is read again");
    assert_eq!(n, sim.pulses());
    assert_eq!(pulse_ok(&mut t, &clock), n + 1);
}

#[test]
fn a_late_reply_is_accounted_for_not_taken_for_the_next_pulse() {
    let sim = sim(BoxSimConfig {
        reply_delay: Duration::from_millis(300),
        ..BoxSimConfig::default()
    });
    let s = TriggerSettings {
        reply_timeout_ms: 200.0,
        ..settings(sim.path())
    };
    let mut t = open(&s);
    let clock = SystemClock::new();
    assert!(matches!(
        pulse_err(&mut t, &clock),
        DeviceError::Timeout { .. }
    ));
    // The box did pulse; its OK arrives late and COUNT? (answered after it) shows it.
    assert_eq!(t.query_count().expect("COUNT? after the late OK"), 1);
    assert_eq!(t.count(), 1);
    assert_eq!(t.pulses_acknowledged(), 1);
}

#[test]
fn garbage_lines_are_skipped() {
    let sim = sim(BoxSimConfig {
        garbage: Garbage::Interleaved,
        ..BoxSimConfig::default()
    });
    let mut t = open(&settings(sim.path()));
    assert!(t.identity().ready_on_open);
    let clock = SystemClock::new();
    for want in 1..=20 {
        assert_eq!(pulse_ok(&mut t, &clock), want);
    }
}

#[test]
fn endless_garbage_is_an_error_not_a_hang() {
    for garbage in [Garbage::Endless, Garbage::EndlessLine] {
        let sim = sim(BoxSimConfig {
            garbage,
            ..BoxSimConfig::default()
        });
        let port = sim.path().to_string();
        let mut t = open(&settings(&port));
        let started = Instant::now();
        let e = pulse_err(&mut t, &SystemClock::new());
        // Well within the 1 s reply timeout: the noise bound ends the wait.
        assert!(
            started.elapsed() < Duration::from_millis(900),
            "{garbage:?}: {:?}",
            started.elapsed()
        );
        assert!(
            matches!(e, DeviceError::Failed { .. }),
            "{garbage:?}: {e:?}"
        );
        let e = e.to_string();
        assert!(
            e.contains(&port) && e.contains("not `OK 1`") && e.contains("baud"),
            "{e}"
        );
    }
}

#[test]
fn err_replies_fail_with_the_boxs_reason_and_leave_it_usable() {
    let sim = sim(BoxSimConfig::default());
    let mut t = open(&settings(sim.path()));
    let clock = SystemClock::new();
    // Nothing is wired to the sync input: the box gives up after its sync timeout.
    t.set_sync(true).expect("SYNC 1");
    let e = pulse_err(&mut t, &clock).to_string();
    assert!(
        e.contains("`ERR sync timeout`") && e.contains("nothing was pulsed"),
        "{e}"
    );
    t.set_sync(false).expect("SYNC 0");
    let e = t
        .set_delay_us(2_000_000)
        .expect_err("out of range")
        .to_string();
    assert!(
        e.contains("refused `DELAY 2000000`: `ERR out of range`"),
        "{e}"
    );
    assert_eq!(pulse_ok(&mut t, &clock), 1);
}

#[test]
fn delay_sync_and_trains() {
    let sim = sim(BoxSimConfig {
        sync_period: Some(Duration::from_millis(5)),
        ..BoxSimConfig::default()
    });
    let mut t = open(&settings(sim.path()));
    let clock = SystemClock::new();
    t.set_delay_us(300).expect("DELAY 300");
    t.set_sync(true).expect("SYNC 1");
    assert_eq!(pulse_ok(&mut t, &clock), 1);
    let last = t.train(5, 400, &clock).expect("TRAIN 5 400 100");
    assert_eq!(last.count, 6);
    assert_eq!(sim.pulses(), 6);
    t.set_sync(false).expect("SYNC 0");
    assert_eq!(pulse_ok(&mut t, &clock), 7);
    assert!(
        t.train(3, 50, &clock).is_err(),
        "a period shorter than the width is refused"
    );
}

#[test]
fn a_port_that_goes_away_mid_session_is_disconnected() {
    let sim = sim(BoxSimConfig::default());
    let mut t = open(&settings(sim.path()));
    let clock = SystemClock::new();
    assert_eq!(pulse_ok(&mut t, &clock), 1);
    drop(sim);
    let e = pulse_err(&mut t, &clock);
    assert!(matches!(e, DeviceError::Disconnected { .. }), "{e:?}");
    assert!(matches!(
        pulse_err(&mut t, &clock),
        DeviceError::Disconnected { .. }
    ));
}

#[test]
fn a_box_of_another_protocol_version_is_refused() {
    let sim = sim(BoxSimConfig {
        version: "2.0".into(),
        ..BoxSimConfig::default()
    });
    let e = SerialTrigger::open(&settings(sim.path()))
        .expect_err("protocol 2.0 is refused")
        .to_string();
    assert!(
        e.contains("protocol version 2.0") && e.contains("1.x"),
        "{e}"
    );
}

#[test]
fn a_port_is_opened_by_one_controller_only() {
    let sim = sim(BoxSimConfig::default());
    let _first = open(&settings(sim.path()));
    let e = SerialTrigger::open(&settings(sim.path()))
        .expect_err("a second open is refused")
        .to_string();
    assert!(e.contains("busy"), "{e}");
}

#[test]
fn a_missing_port_says_so() {
    let e = SerialTrigger::open(&settings("/dev/skinrig-no-such-port"))
        .expect_err("no such port")
        .to_string();
    assert!(
        e.contains("no such port") && e.contains("/dev/skinrig-no-such-port"),
        "{e}"
    );
    let probed = serial::probe(&settings("/dev/skinrig-no-such-port"));
    assert!(probed.is_err());
}

#[test]
fn open_through_the_trigger_module_and_probe() {
    let sim = sim(BoxSimConfig::default());
    let probed = serial::probe(&settings(sim.path())).expect("probe");
    assert_eq!(probed.identity, "skinrig-trigger 1.0 boxsim");
    let t = skinrig::rig::trigger::open(&settings(sim.path())).expect("trigger::open");
    assert_eq!(
        t.info().identity.as_deref(),
        Some("skinrig-trigger 1.0 boxsim")
    );
}

/// Prints the PULSE → OK round trip over the PTY (`--nocapture`); asserts nothing about
/// speed, which depends on the machine's load.
#[test]
fn round_trip_over_the_pty() {
    let sim = sim(BoxSimConfig::default());
    let mut t = open(&settings(sim.path()));
    t.set_pulse_width_us(1).expect("1 µs pulses");
    let clock = SystemClock::new();
    let mut us: Vec<f64> = (1..=200)
        .map(|want| {
            let sent = Instant::now();
            assert_eq!(pulse_ok(&mut t, &clock), want);
            sent.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    us.sort_by(f64::total_cmp);
    println!(
        "PULSE 1 → OK round trip over a PTY, 200 pulses: median {:.1} µs, p90 {:.1} µs, max {:.1} µs",
        us[100],
        us[180],
        us[199]
    );
}

/// Reads one line (without `\r\n`) or gives up at `deadline`.
fn raw_line(port: &mut dyn serialport::SerialPort, deadline: Instant) -> Option<String> {
    let mut line = Vec::new();
    let mut b = [0u8; 1];
    while Instant::now() < deadline {
        match std::io::Read::read(port, &mut b) {
            Ok(1) if b[0] == b'\n' => {
                let text = String::from_utf8_lossy(&line).into_owned();
                return Some(text.strip_suffix('\r').unwrap_or(&text).to_string());
            }
            Ok(1) => line.push(b[0]),
            _ => {}
        }
    }
    None
}

/// Every kind of line a box must answer, and the exact answer, sent raw (not through the
/// controller): the simulator and the reference firmware must both pass it. `count`: the box's
/// counter before.
fn raw_conversation(port: &str, id_line: &str, count: u64) {
    let mut p = serialport::new(port, 115_200)
        .timeout(Duration::from_millis(50))
        .open()
        .unwrap_or_else(|e| panic!("opening {port}: {e}"));
    let x63 = "X".repeat(63);
    let x64 = "X".repeat(64);
    let x300 = "X".repeat(300);
    let ok = |n: u64| format!("OK {}", count + n);
    let table: Vec<(&str, String)> = vec![
        // The empty line first ends any partial line and gets no reply.
        ("\nID?", id_line.to_string()),
        ("COUNT?", format!("COUNT {count}")),
        ("PULSE 10", ok(1)),
        ("  PULSE \t 10  ", ok(2)),
        ("PULSE 10\r", ok(3)),
        ("", String::new()),
        ("   ", String::new()),
        ("PULSE", "ERR bad argument".into()),
        ("PULSE 0", "ERR out of range".into()),
        ("PULSE 1000001", "ERR out of range".into()),
        ("PULSE 99999999999", "ERR bad argument".into()),
        ("PULSE -5", "ERR bad argument".into()),
        ("PULSE +5", "ERR bad argument".into()),
        ("PULSE 10 20", "ERR bad argument".into()),
        ("ID? now", "ERR bad argument".into()),
        ("pulse 10", "ERR unknown command".into()),
        ("HELLO", "ERR unknown command".into()),
        ("\x01\x7f", "ERR unknown command".into()),
        ("TRAIN 3 200 50", ok(6)),
        ("TRAIN 3 50 50", "ERR out of range".into()),
        ("TRAIN 0 200 50", "ERR out of range".into()),
        ("TRAIN 10001 2000 50", "ERR out of range".into()),
        ("TRAIN 3 200", "ERR bad argument".into()),
        ("TRAIN 3 200 50 7", "ERR bad argument".into()),
        ("DELAY?", "DELAY 0".into()),
        ("DELAY 20", "DELAY 20".into()),
        ("DELAY?", "DELAY 20".into()),
        ("DELAY 1000001", "ERR out of range".into()),
        ("DELAY 0", "DELAY 0".into()),
        ("SYNC 2", "ERR bad argument".into()),
        ("SYNC?", "SYNC 0".into()),
        ("SYNC 0", "SYNC 0".into()),
        (&x63, "ERR unknown command".into()),
        (&x64, "ERR line too long".into()),
        (&x300, "ERR line too long".into()),
        ("COUNT?", format!("COUNT {}", count + 6)),
    ];
    let deadline = Instant::now() + Duration::from_secs(10);
    for (cmd, want) in &table {
        p.write_all(format!("{cmd}\n").as_bytes())
            .unwrap_or_else(|e| panic!("writing to {port}: {e}"));
        if want.is_empty() {
            continue;
        }
        let got = raw_line(p.as_mut(), deadline);
        assert_eq!(
            got.as_deref(),
            Some(want.as_str()),
            "{port}: reply to {cmd:?}"
        );
    }
}

#[test]
fn the_simulator_answers_every_line_as_specified() {
    let sim = sim(BoxSimConfig {
        ready_on_open: false,
        ..BoxSimConfig::default()
    });
    raw_conversation(sim.path(), "ID skinrig-trigger 1.0 boxsim", 0);
    // Bytes that are not text at all get an answer too, and no pulse.
    assert_eq!(sim.pulses(), 6);
}

const SKETCH: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/firmware/skinrig-trigger/skinrig-trigger.ino"
);
const DOC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/trigger.md");

fn read(path: &str) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("cannot read {path}: {e}"))
}

#[test]
fn firmware_docs_and_code_speak_the_same_protocol() {
    let sketch = read(SKETCH);
    let doc = read(DOC);
    for s in [
        "\"READY skinrig-trigger \"",
        "\"ID skinrig-trigger \"",
        "\"OK \"",
        "\"ERR ",
        "\"COUNT \"",
        "\"DELAY \"",
        "\"SYNC \"",
        "\"ID?\"",
        "\"COUNT?\"",
        "\"PULSE\"",
        "\"TRAIN\"",
        "\"DELAY?\"",
        "\"SYNC?\"",
        "unknown command",
        "bad argument",
        "out of range",
        "line too long",
        "sync timeout",
        "115200",
    ] {
        assert!(sketch.contains(s), "the sketch lacks {s}");
    }
    let define = |name: &str| -> String {
        sketch
            .lines()
            .find_map(|l| l.trim().strip_prefix(&format!("#define {name} ")))
            .and_then(|v| v.split_whitespace().next())
            .map(|v| v.trim_matches('"').trim_end_matches("UL").to_string())
            .unwrap_or_else(|| panic!("the sketch has no #define {name}"))
    };
    assert_eq!(define("PROTOCOL_VERSION"), PROTOCOL_VERSION);
    assert_eq!(define("MAX_LINE"), serial::BOX_MAX_LINE_BYTES.to_string());
    assert_eq!(
        define("MAX_WIDTH_US"),
        serial::MAX_PULSE_WIDTH_US.to_string()
    );
    assert_eq!(define("MAX_DELAY_US"), serial::MAX_DELAY_US.to_string());
    assert_eq!(
        define("SYNC_TIMEOUT_MS"),
        serial::SYNC_TIMEOUT_MS.to_string()
    );
    assert_eq!(
        define("MAX_TRAIN_PULSES"),
        serial::MAX_TRAIN_PULSES.to_string()
    );
    assert_eq!(
        define("MAX_TRAIN_US"),
        serial::MAX_TRAIN_DURATION_US.to_string()
    );

    for s in [
        "READY skinrig-trigger <version>",
        "ID skinrig-trigger <version>",
        "`ID?`",
        "`COUNT?`",
        "`PULSE <width_us>`",
        "`OK <n>`",
        "`TRAIN <n> <period_us> <width_us>`",
        "`DELAY <us>`",
        // A `|` in a Markdown table cell is written `\|`.
        "`SYNC <0\\|1>`",
        "`ERR <reason>`",
        "ERR sync timeout",
        "ERR unknown command",
        "ERR bad argument",
        "ERR out of range",
        "ERR line too long",
        "115200",
        "dialout",
        "arduino-cli",
        "udev",
        "/dev/skinrig-trigger",
    ] {
        assert!(doc.contains(s), "docs/trigger.md lacks {s}");
    }
}

/// `skinrig trigger simulate` prints its port; `skinrig trigger test` drives it.
#[test]
fn cli_simulate_and_test() {
    let bin = env!("CARGO_BIN_EXE_skinrig");
    let spawn = |extra: &[&str]| {
        let mut child = Command::new(bin)
            .args(["trigger", "simulate"])
            .args(extra)
            .env_remove("RUST_LOG")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("skinrig runs");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut line = String::new();
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("reads the port line");
        let port = line.trim().to_string();
        assert!(
            port.starts_with("/dev/"),
            "`trigger simulate` printed {line:?} (is `skinrig trigger` wired into src/cli/mod.rs?)"
        );
        (child, port)
    };
    let test = |port: &str, pulses: &str| {
        Command::new(bin)
            .args([
                "trigger",
                "test",
                &format!("serial:{port}"),
                "--pulses",
                pulses,
                "--json",
            ])
            .args(["--ready-timeout-ms", "1000", "--reply-timeout-ms", "1000"])
            .env_remove("RUST_LOG")
            .output()
            .expect("skinrig runs")
    };
    let stop = |mut child: std::process::Child| {
        drop(child.stdin.take());
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            match child.try_wait() {
                Ok(Some(status)) => {
                    assert!(status.success(), "`trigger simulate` exited {status}");
                    return;
                }
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10));
                }
                _ => {
                    let _ = child.kill();
                    panic!("`trigger simulate` did not stop within 5 s of stdin closing");
                }
            }
        }
    };

    let (child, port) = spawn(&[]);
    let out = test(&port, "5");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "stdout:\n{stdout}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(&stdout).expect("JSON report");
    assert_eq!(report["port"], port.as_str());
    assert_eq!(report["identified"], true);
    assert_eq!(report["identity"], "skinrig-trigger 1.0 boxsim");
    assert_eq!(report["version"], "1.0");
    assert_eq!(report["pulses_requested"], 5);
    assert_eq!(report["pulses_acked"], 5);
    assert_eq!(report["first_count"], 1);
    assert_eq!(report["last_count"], 5);
    assert!(
        report["round_trip_us"]["median"]
            .as_f64()
            .is_some_and(|v| v > 0.0),
        "{report}"
    );
    assert!(report["round_trip_us"]["max"].is_number(), "{report}");
    assert!(report["error"].is_null(), "{report}");
    stop(child);

    let (child, port) = spawn(&["--reset-after", "3"]);
    let out = test(&port, "5");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        !out.status.success(),
        "a reset must fail the test: {stdout}"
    );
    assert_ne!(
        out.status.code(),
        Some(101),
        "panicked: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(&stdout).expect("JSON report on failure");
    assert_eq!(report["pulses_acked"], 3);
    assert_eq!(report["last_count"], 3);
    let error = report["error"].as_str().unwrap_or_default();
    assert!(error.contains("reset mid-session"), "{report}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("reset mid-session"));
    stop(child);
}

/// A shim that lets the reference firmware run on this machine: the Arduino calls it uses
/// (`Serial`, `digitalWrite`, `micros`, …) over a PTY, so the controller drives the sketch's
/// own protocol code. Output pin changes are counted as pulses.
const ARDUINO_SHIM: &str = r#"
#pragma once
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <fcntl.h>
#include <poll.h>
#include <unistd.h>
#define F(s) (s)
#define HIGH 1
#define LOW 0
#define OUTPUT 1
#define INPUT 0
#define INPUT_PULLUP 2
#define RISING 3
#define FALLING 4
#define LED_BUILTIN 13
typedef uint8_t byte;
static int shim_fd = -1;
static unsigned long shim_rises = 0;
static int shim_level = 0;
static inline unsigned long micros() {
  timespec t; clock_gettime(CLOCK_MONOTONIC, &t);
  return (unsigned long)((uint64_t)t.tv_sec * 1000000u + t.tv_nsec / 1000);
}
static inline unsigned long millis() { return micros() / 1000; }
static inline void delayMicroseconds(unsigned int us) {
  unsigned long s = micros(); while (micros() - s < us) {}
}
static inline void delay(unsigned long ms) { usleep(ms * 1000); }
static inline void pinMode(int, int) {}
static inline int digitalRead(int) { return LOW; }
static inline void digitalWrite(int pin, int v) {
  (void)pin; if (v && !shim_level) shim_rises++; shim_level = v;
}
static inline int digitalPinToInterrupt(int p) { return p; }
static inline void attachInterrupt(int, void (*)(), int) {}
static inline void noInterrupts() {}
static inline void interrupts() {}
struct ShimSerial {
  int pending = -1;
  void begin(long) {}
  operator bool() const { return true; }
  int available() {
    if (pending >= 0) return 1;
    pollfd p{shim_fd, POLLIN, 0};
    if (poll(&p, 1, 0) <= 0 || !(p.revents & POLLIN)) return 0;
    unsigned char c; if (::read(shim_fd, &c, 1) != 1) return 0;
    pending = c; return 1;
  }
  int read() { if (!available()) return -1; int c = pending; pending = -1; return c; }
  void out(const char *s) { size_t n = strlen(s); while (n) { ssize_t w = ::write(shim_fd, s, n); if (w <= 0) return; s += w; n -= (size_t)w; } }
  void print(const char *s) { out(s); }
  void print(unsigned long v) { char b[24]; snprintf(b, sizeof b, "%lu", v); out(b); }
  void print(long v) { char b[24]; snprintf(b, sizeof b, "%ld", v); out(b); }
  void print(unsigned int v) { print((unsigned long)v); }
  void print(int v) { print((long)v); }
  void println() { out("\r\n"); }
  template <typename T> void println(T v) { print(v); println(); }
  void flush() {}
};
static ShimSerial Serial;
"#;

const SHIM_MAIN: &str = r#"
#include "Arduino.h"
#include "sketch.cpp"
#include <stdlib.h>
int main() {
  int m = posix_openpt(O_RDWR | O_NOCTTY);
  if (m < 0 || grantpt(m) || unlockpt(m)) { perror("pty"); return 2; }
  const char *name = ptsname(m);
  // Held open so that the master never sees a hang-up between the controller's opens.
  int keep = open(name, O_RDWR | O_NOCTTY);
  if (keep < 0) { perror("open slave"); return 2; }
  struct termios t; tcgetattr(keep, &t); cfmakeraw(&t); tcsetattr(keep, TCSANOW, &t);
  shim_fd = m;
  setup();
  printf("%s\n", name); fflush(stdout);
  for (;;) {
    loop();
    pollfd p{m, POLLIN, 0};
    if (Serial.pending < 0) poll(&p, 1, 5);
    pollfd s{0, POLLIN, 0};
    if (poll(&s, 1, 0) > 0) { char c; if (::read(0, &c, 1) <= 0) break; }
  }
  return 0;
}
"#;

/// The reference firmware itself, built for this machine against a small Arduino shim and
/// driven by the controller over a PTY: the sketch implements what the controller expects.
#[test]
fn the_reference_firmware_speaks_the_protocol() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let sketch = read(SKETCH);
    std::fs::write(dir.path().join("Arduino.h"), ARDUINO_SHIM).expect("writes the shim");
    std::fs::write(dir.path().join("sketch.cpp"), &sketch).expect("writes the sketch");
    std::fs::write(
        dir.path().join("main.cpp"),
        SHIM_MAIN.replace(
            "#include <stdlib.h>",
            "#include <stdlib.h>\n#include <termios.h>",
        ),
    )
    .expect("writes main");
    let exe = dir.path().join("firmware");
    let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
    let built = Command::new(&cxx)
        .args(["-std=c++17", "-O1", "-Wall", "-Werror", "-Wno-unused-function", "-o"])
        .arg(&exe)
        .arg(dir.path().join("main.cpp"))
        .arg(format!("-I{}", dir.path().display()))
        .output()
        .unwrap_or_else(|e| {
            panic!("this test builds the firmware for this machine and needs a C++ compiler ({cxx}): {e}")
        });
    assert!(
        built.status.success(),
        "the sketch does not build against the Arduino shim:\n{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let mut child = Command::new(&exe)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("the firmware runs");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("piped"))
        .read_line(&mut line)
        .expect("the firmware prints its PTY");
    let port = line.trim().to_string();
    let result = std::panic::catch_unwind(|| {
        // setup() printed READY before the path was known: the first open finds it, as after
        // a DTR reset.
        let mut t = open(&settings(&port));
        assert!(t.identity().ready_on_open);
        assert_eq!(
            t.identity().line,
            format!("READY skinrig-trigger {PROTOCOL_VERSION}")
        );
        assert_eq!(t.identity().count_at_open, 0);
        let clock = SystemClock::new();
        for want in 1..=20 {
            assert_eq!(pulse_ok(&mut t, &clock), want);
        }
        t.set_pulse_width_us(1000).expect("width");
        assert_eq!(pulse_ok(&mut t, &clock), 21);
        assert_eq!(t.train(4, 2000, &clock).expect("TRAIN").count, 25);
        t.set_delay_us(500).expect("DELAY 500");
        assert_eq!(pulse_ok(&mut t, &clock), 26);
        let e = t
            .set_delay_us(5_000_000)
            .expect_err("out of range")
            .to_string();
        assert!(e.contains("ERR out of range"), "{e}");
        t.set_delay_us(0).expect("DELAY 0");
        t.set_sync(true).expect("SYNC 1");
        // Nothing drives the shim's sync input: the firmware's own sync timeout answers.
        let e = pulse_err(&mut t, &clock).to_string();
        assert!(e.contains("ERR sync timeout"), "{e}");
        t.set_sync(false).expect("SYNC 0");
        assert_eq!(t.query_count().expect("COUNT?"), 26);
        drop(t);
        // The same lines the simulator is checked with, sent raw.
        raw_conversation(&port, &format!("ID skinrig-trigger {PROTOCOL_VERSION}"), 26);
        // Opened again without a reset: identified through ID?, the counter carried on.
        let t = open(&TriggerSettings {
            ready_timeout_ms: 200.0,
            ..settings(&port)
        });
        assert!(!t.identity().ready_on_open);
        assert_eq!(t.identity().count_at_open, 32);
    });
    let _ = child.kill();
    let _ = child.wait();
    if let Err(p) = result {
        std::panic::resume_unwind(p);
    }
}
