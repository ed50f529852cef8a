//! The integration tests of `squeezepose-store`: one test binary, one module per area (one link of
//! the crate's dependency graph instead of one per file; see docs/build.md).

mod blobs;
mod conformance;
mod crash;
mod import_crash;

/// The name libtest knows `test_name` of the module at `module_path` by: the path without the
/// crate's name (the crash tests re-run this binary on one of their own tests as the child).
fn libtest_path(module_path: &str, test_name: &str) -> String {
    match module_path.split_once("::") {
        Some((_, module)) => format!("{module}::{test_name}"),
        None => test_name.to_string(),
    }
}
