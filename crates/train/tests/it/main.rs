//! The integration tests of `squeezepose-train`: one test binary, one module per area (one link of
//! the crate's dependency graph instead of one per file; see docs/build.md).

mod common;

mod gradients_and_init;
mod native_engine;
mod training;
