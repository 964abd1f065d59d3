//! What every end-to-end test of the binary needs: run it, read its output, and check that a
//! failure is clean (non-zero exit that is not a panic, a message naming what is wrong).
// Each test file uses its own subset.
#![allow(dead_code)]

use std::process::{Command, Output};

pub const BIN: &str = env!("CARGO_BIN_EXE_skinrig");

/// Exit status of a Rust program that panicked in `main`'s thread.
pub const PANIC_EXIT_CODE: i32 = 101;

pub fn run(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        // RUST_LOG from the developer's shell must not change what stderr holds.
        .env_remove("RUST_LOG")
        .output()
        .expect("the skinrig binary runs")
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

pub fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Asserts a clean failure: non-zero exit that is not a panic, no panic message, and every
/// `needle` somewhere in stderr (so the message names what is wrong and where).
pub fn assert_clean_failure(out: &Output, needles: &[&str]) {
    let err = stderr(out);
    assert!(
        !out.status.success(),
        "expected failure, got success; stdout:\n{}\nstderr:\n{err}",
        stdout(out)
    );
    assert_ne!(
        out.status.code(),
        Some(PANIC_EXIT_CODE),
        "exit code 101 (panic); stderr:\n{err}"
    );
    assert!(
        !err.contains("panicked"),
        "the binary panicked; stderr:\n{err}"
    );
    for n in needles {
        assert!(
            err.contains(n),
            "stderr does not mention {n:?}; stderr:\n{err}"
        );
    }
}

/// The embedded simulated rig without the line profile and fit, separated by max-min: the
/// quickest whole session (the white reference and its operator step stay).
pub fn quick_session_config() -> String {
    let base = skinrig::session::config::DEFAULT_CONFIG_TOML;
    let text = base
        .replace("[profile]\nenabled = true", "[profile]\nenabled = false")
        .replace("[fit]\nenabled = true", "[fit]\nenabled = false");
    assert_eq!(
        text.matches("enabled = false").count(),
        base.matches("enabled = false").count() + 2,
        "config/sim.toml's [profile] or [fit] table changed shape"
    );
    assert!(text.contains("estimator = \"max-min\""));
    text
}

/// Every file under `dir`: relative path → bytes.
pub fn folder_files(dir: &std::path::Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(
        root: &std::path::Path,
        d: &std::path::Path,
        out: &mut std::collections::BTreeMap<String, Vec<u8>>,
    ) {
        for e in std::fs::read_dir(d).expect("readable folder").flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).expect("readable file"));
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Merges `from` into `into` table by table: a key of `from` replaces the same key of `into`,
/// a table is merged key by key (TOML refuses a table written twice, so configs are combined
/// this way rather than by appending text).
pub fn merge_toml(into: &mut toml::Table, from: toml::Table) {
    for (k, v) in from {
        match (into.get_mut(&k), v) {
            (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge_toml(a, b),
            (_, v) => {
                into.insert(k, v);
            }
        }
    }
}
