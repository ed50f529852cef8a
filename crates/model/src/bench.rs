//! Latency measurements behind `squeezepose bench infer` and `squeezepose bench preprocess` (and the
//! `bench` example of this crate), printed as one JSON line each for side by side comparison with
//! `../shared/bench/ort_bench.py` and OpenCV.

use std::time::Instant;

use crate::engine::{EngineError, EngineOptions, load_engine};
use crate::preprocess::{ImageError, PreprocessInfo, Preprocessor};
use crate::weights::ResizePolicy;

/// Result of [`bench_infer`]; serializes to the JSON line of `bench infer`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct InferBench {
    /// `tract` or `onnxruntime`.
    pub engine: String,
    /// Threads per inference.
    pub threads: usize,
    /// Images per call.
    pub batch: usize,
    /// Median latency of one call (ms).
    pub median_ms: f64,
    /// `median_ms / batch`.
    pub ms_per_image: f64,
}

/// Result of [`bench_preprocess`]; serializes to the JSON line of `bench preprocess`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PreprocessBench {
    /// Always `preprocess`.
    pub bench: &'static str,
    /// Size from the header.
    pub original: [u32; 2],
    /// Size after (possibly DCT-reduced) decoding.
    pub decoded: [u32; 2],
    /// Target size.
    pub input: [u32; 2],
    /// Threads used (1).
    pub threads: usize,
    /// Median latency of decode + preprocess (ms).
    pub median_ms: f64,
}

fn median_ms(mut samples: Vec<f64>) -> f64 {
    samples.sort_by(f64::total_cmp);
    let n = samples.len();
    let m = if n % 2 == 1 {
        samples[n / 2]
    } else {
        (samples[n / 2 - 1] + samples[n / 2]) / 2.0
    };
    (m * 1e6).round() / 1e3
}

/// Loads `model` with `options` and times `iters` calls of `batch` images (after 5 warm-up calls),
/// on deterministic pseudo-random input.
pub fn bench_infer(
    model: &[u8],
    options: &EngineOptions,
    batch: usize,
    iters: usize,
) -> Result<InferBench, EngineError> {
    let engine = load_engine(model, options)?;
    let (w, h) = engine.input_size();
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let input: Vec<f32> = (0..batch.max(1) * 3 * w * h)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect();
    let batch = batch.max(1);
    for _ in 0..5 {
        engine.infer(&input, batch)?;
    }
    let mut samples = Vec::with_capacity(iters.max(1));
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        engine.infer(&input, batch)?;
        samples.push(t.elapsed().as_secs_f64());
    }
    let m = median_ms(samples);
    Ok(InferBench {
        engine: engine.name().into(),
        threads: options.threads,
        batch,
        median_ms: m,
        ms_per_image: (m / batch as f64 * 1e3).round() / 1e3,
    })
}

/// Times decode + preprocess of `image` to `width`×`height` (cover + centre crop) on the calling
/// thread, `iters` times after 3 warm-up runs.
pub fn bench_preprocess(
    image: &[u8],
    width: u32,
    height: u32,
    iters: usize,
) -> Result<PreprocessBench, ImageError> {
    let pre = Preprocessor::new(width, height, ResizePolicy::CoverCenterCrop);
    let mut out = vec![0f32; pre.tensor_len()];
    let mut info: PreprocessInfo = pre.run_into(image, &mut out)?;
    for _ in 0..2 {
        info = pre.run_into(image, &mut out)?;
    }
    let mut samples = Vec::with_capacity(iters.max(1));
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        pre.run_into(image, &mut out)?;
        samples.push(t.elapsed().as_secs_f64());
    }
    Ok(PreprocessBench {
        bench: "preprocess",
        original: [info.original.0, info.original.1],
        decoded: [info.decoded.0, info.decoded.1],
        input: [width, height],
        threads: 1,
        median_ms: median_ms(samples),
    })
}
