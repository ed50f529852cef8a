//! End-to-end tests of the `squeezepose` binary, of the two workers together, of `deploy/` and of
//! the manifests' multi-replica topology: one test binary, one module per area, so the whole
//! dependency graph is linked once rather than once per file (docs/build.md).

mod common;

mod bounded_work;
mod cli_dataset;
mod cli_demo;
mod cli_migrate;
mod cli_pipeline;
mod console;
mod deploy;
mod multi_replica;
mod serve_e2e;
mod serve_publish;
mod workers;
