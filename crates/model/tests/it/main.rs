//! The integration tests of `squeezepose-model`: one test binary, one module per area (one link of
//! the crate's dependency graph instead of one per file; see docs/build.md).

mod common;

mod engines;
mod hostile_images;
mod jpeg_dc;
mod onnx_file;
mod preprocess;
