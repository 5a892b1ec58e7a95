//! Helpers shared by the CLI integration tests (each test file includes this module).

// Test helpers outside #[test] functions panic on failure by design.
#![allow(clippy::unwrap_used, dead_code)]

use std::path::Path;
use std::process::Command;

/// Runs `gvla args` in `cwd`, asserts it succeeded, and returns its stdout then stderr.
pub fn gvla_ok(args: &[&str], cwd: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "gvla {args:?} failed:\n{text}");
    text
}
