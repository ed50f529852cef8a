//! The measurements of `squeezepose bench` without building the whole CLI:
//! `cargo run -p squeezepose-model --example bench -- infer MODEL [tract|ort|auto] [THREADS] [BATCH] [ITERS]`
//! `... -- preprocess IMAGE [ITERS]` and `... -- init OUT.onnx` (224x224, seed 1). Reads `ORT_DYLIB_PATH` for the ort engine.

use squeezepose_model::bench::{bench_infer, bench_preprocess};
use squeezepose_model::{EngineKind, EngineOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or_else(|| default.to_string());
    match args.first().map(String::as_str) {
        Some("infer") => {
            let model = std::fs::read(arg(1, "model.onnx"))?;
            let kind = EngineKind::parse(&arg(2, "tract")).ok_or("engine: tract, ort or auto")?;
            let threads: usize = arg(3, "1").parse()?;
            let options = EngineOptions {
                kind,
                threads,
                workers: threads,
                ort_library: std::env::var_os("ORT_DYLIB_PATH").map(Into::into),
            };
            let r = bench_infer(&model, &options, arg(4, "1").parse()?, arg(5, "50").parse()?)?;
            println!("{}", serde_json::to_string(&r)?);
        }
        Some("init") => {
            let spec = squeezepose_model::ModelSpec::default_224();
            let weights = squeezepose_model::Weights::kaiming(&spec, 1);
            let meta = squeezepose_model::ModelMeta::default();
            squeezepose_model::onnx::write_onnx_file(arg(1, "model.onnx"), &spec, &weights, &meta)?;
        }
        Some("preprocess") => {
            let image = std::fs::read(arg(1, "image.jpg"))?;
            let r = bench_preprocess(&image, 224, 224, arg(2, "30").parse()?)?;
            println!("{}", serde_json::to_string(&r)?);
        }
        _ => return Err("usage: bench infer MODEL [ENGINE] [THREADS] [BATCH] [ITERS] | bench preprocess IMAGE [ITERS]".into()),
    }
    Ok(())
}
