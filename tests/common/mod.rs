//! Helpers shared by the end-to-end tests of the `squeezepose` binary.

pub(crate) mod server;

use std::path::Path;
use std::process::{Command, Output};

/// Runs the binary with `args` and collects its output.
pub(crate) fn squeezepose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_squeezepose"))
        .args(args)
        .output()
        .unwrap()
}

/// Runs the binary, asserts that it succeeded, and answers its stdout.
pub(crate) fn ok(args: &[&str]) -> String {
    let out = squeezepose(args);
    assert!(
        out.status.success(),
        "squeezepose {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A path as the `&str` argument it becomes.
pub(crate) fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}
