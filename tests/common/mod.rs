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
