//! End-to-end tests of `skinrig calibrate latency` on a small simulated rig: the simulator's
//! input lag comes back in the printed table and the JSON report; bad settings and a lag beyond
//! the search bound fail cleanly, naming the key or flag.

use std::path::Path;

mod common;
use common::*;

/// A 160x120 projector seen by a 128x96 camera (a plain 0.8 scale): frames cost little, so a
/// whole calibration runs in about a second.
const SMALL_RIG: &str = r#"
[profile]
enabled = false

[sim.projector]
width = 160
height = 120
input_lag_ms = 42

[sim.scene]
pitch_mm_per_px = 0.4

[sim.camera]
width = 128
height = 96

[sim.geometry]
camera_from_projector = [[0.8, 0.0, 0.0], [0.0, 0.8, 0.0], [0.0, 0.0, 1.0]]
"#;

fn write_config(dir: &Path, extra: &str) -> String {
    let p = dir.join("rig.toml");
    std::fs::write(&p, format!("{SMALL_RIG}\n{extra}")).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn recovers_the_simulated_input_lag_in_the_table_and_the_json() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_config(dir.path(), "");
    let json = dir.path().join("latency.json");
    let o = run(&[
        "calibrate",
        "latency",
        "--config",
        &cfg,
        "--trials",
        "3",
        "--resolution-ms",
        "0.25",
        "--margin-ms",
        "5",
        "--json",
        json.to_str().unwrap(),
        "--quiet",
    ]);
    let out = stdout(&o);
    assert!(o.status.success(), "{out}\n{}", stderr(&o));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    let median = f(&r["median_ms"]);
    assert!((median - 42.0).abs() <= 0.25, "median {median}\n{out}");
    let trials = r["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 3);
    for t in trials {
        assert!((f(&t["delay_ms"]) - 42.0).abs() <= 0.125 + 1e-9, "{t}");
        assert_eq!(t["at_floor"], false);
    }
    assert_eq!(f(&r["settings"]["resolution_ms"]), 0.25);
    let settle = f(&r["recommended_settle_ms"]);
    assert!(
        settle >= f(&r["max_ms"]) + 5.0 && settle <= f(&r["max_ms"]) + 5.1,
        "{settle}"
    );
    // The printed median and the lines to paste agree with the report.
    let line = out
        .lines()
        .find(|l| l.starts_with("median"))
        .expect("a median line");
    let printed: f64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!((printed - median).abs() < 1e-3, "{line}");
    assert!(
        out.contains(&format!("[capture]\nsettle_ms = {settle:.1}\n")),
        "{out}"
    );
    assert_eq!(
        out.lines()
            .filter(|l| l.trim_start().starts_with(char::is_numeric))
            .count(),
        3,
        "one table row per trial:\n{out}"
    );
}

#[test]
fn bad_flag_values_fail_naming_the_setting() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_config(dir.path(), "");
    let o = run(&[
        "calibrate",
        "latency",
        "--config",
        &cfg,
        "--resolution-ms",
        "0",
    ]);
    assert_clean_failure(&o, &["latency.resolution_ms = 0", "flags"]);
    let o = run(&["calibrate", "latency", "--config", &cfg, "--max-lag-ms=-3"]);
    assert_clean_failure(&o, &["latency.max_lag_ms = -3"]);
    let o = run(&["calibrate", "latency", "--config", &cfg, "--trials", "many"]);
    assert_clean_failure(&o, &["--trials", "many"]);
}

#[test]
fn a_bad_latency_table_names_the_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_config(dir.path(), "[latency]\nmargin_ms = -1\n");
    let o = run(&["calibrate", "latency", "--config", &cfg]);
    assert_clean_failure(&o, &["rig.toml", "latency.margin_ms"]);
}

#[test]
fn a_lag_beyond_the_search_bound_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_config(dir.path(), "");
    let o = run(&[
        "calibrate",
        "latency",
        "--config",
        &cfg,
        "--max-lag-ms",
        "30",
        "--quiet",
    ]);
    assert_clean_failure(&o, &["exceeds latency.max_lag_ms = 30"]);
}
