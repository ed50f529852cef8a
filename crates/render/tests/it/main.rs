//! The integration tests of `squeezepose-render`: one test binary, one module per area (one link of
//! the crate's dependency graph instead of one per file; see docs/build.md).

mod common;

mod accuracy;
mod bad_input;
mod envelope;
mod hostile_meshes;
mod samplers;
