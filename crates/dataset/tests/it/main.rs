//! The integration tests of `squeezepose-dataset`: one test binary, one module per area (one link of
//! the crate's dependency graph instead of one per file; see docs/build.md).

mod formats;
mod hostile;
