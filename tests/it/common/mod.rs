//! Helpers shared by the end-to-end tests of the `squeezepose` binary. (Each test binary that
//! includes it uses a part of it.)
#![allow(dead_code)]

pub(crate) mod environment;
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

/// A plane of `n` × `n` quads as OBJ text (2n² triangles).
pub(crate) fn grid_obj(n: usize) -> String {
    use std::fmt::Write;
    let mut obj = String::new();
    for y in 0..=n {
        for x in 0..=n {
            writeln!(obj, "v {x} {y} 0").unwrap();
        }
    }
    for y in 0..n {
        for x in 0..n {
            let a = y * (n + 1) + x + 1;
            let (b, c, d) = (a + 1, a + n + 2, a + n + 1);
            writeln!(obj, "f {a} {b} {c}\nf {a} {c} {d}").unwrap();
        }
    }
    obj
}
