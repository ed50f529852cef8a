//! Training throughput measurements (for the `train_throughput` bench and a CLI `bench train`):
//! full-mode images per second (forward + backward + Adam step) and head-mode epoch time, on
//! synthetic images so they need no dataset.

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use squeezepose_geom::{Pose, UnitQuaternion, Vector3};
use squeezepose_model::{ModelSpec, Preprocessor, ResizePolicy, Weights};

use crate::TrainError;
use crate::data::{Sample, TrainData};
use crate::native;
use crate::net::{BnMode, Net};
use crate::train::{Init, Mode, TrainConfig, TrainEngine, train};

/// What one measurement gave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainBench {
    /// `head` or `full`.
    pub mode: String,
    /// `native` or `candle`.
    pub engine: String,
    /// Input `WxH`.
    pub input: String,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Images per epoch.
    pub images: usize,
    /// Forward multiply-adds per image.
    pub forward_macs: u64,
    /// Training images per second (forward + backward + step), after a warm-up epoch.
    pub images_per_s: f64,
    /// Seconds per epoch, after the warm-up.
    pub epoch_seconds: f64,
    /// Seconds of the whole call (head mode: includes computing the cached features).
    pub total_seconds: f64,
    /// Inference images per second at the same batch size (forward only, inference BatchNorm).
    pub forward_images_per_s: f64,
}

/// Synthetic samples: random pixels (already normalized) and random poses.
pub fn synthetic_samples(width: usize, height: usize, n: usize, seed: u64) -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| Sample {
            name: format!("synthetic_{i:04}"),
            image: (0..3 * width * height)
                .map(|_| rng.random_range(-2.0f32..2.0))
                .collect(),
            pose: Pose::new(
                Vector3::new(
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-5.0..5.0),
                    rng.random_range(0.0..3.0),
                ),
                UnitQuaternion::from_euler_angles(
                    rng.random_range(-0.5..0.5),
                    rng.random_range(-0.5..0.5),
                    rng.random_range(-3.0..3.0),
                ),
            ),
            rendered: false,
            intrinsics: None,
        })
        .collect()
}

/// [`measure_engine`] with the default (native) engine.
pub fn measure(
    mode: Mode,
    width: usize,
    height: usize,
    batch_size: usize,
    images: usize,
    epochs: usize,
) -> Result<TrainBench, TrainError> {
    measure_engine(
        TrainEngine::Native,
        mode,
        width,
        height,
        batch_size,
        images,
        epochs,
    )
}

/// Trains `epochs` epochs (the first is a warm-up and not counted) of `images` synthetic images at
/// `width`×`height` in `mode` with `engine`, and measures that engine's inference speed at the same
/// batch size.
pub fn measure_engine(
    engine: TrainEngine,
    mode: Mode,
    width: usize,
    height: usize,
    batch_size: usize,
    images: usize,
    epochs: usize,
) -> Result<TrainBench, TrainError> {
    let spec = ModelSpec::squeezenet11(width, height);
    let pre = Preprocessor::new(width as u32, height as u32, ResizePolicy::CoverCenterCrop);
    let data = TrainData::split(
        &pre,
        synthetic_samples(width, height, images, 1),
        None,
        0.0,
        1,
    )?;
    let config = TrainConfig {
        mode,
        epochs: epochs.max(2),
        batch_size,
        patience: None,
        precise_bn: false,
        engine,
        ..TrainConfig::default()
    };
    let out = train(&spec, &config, &data, &Init::Scratch)?;
    let timed = &out.history[1..];
    let epoch_seconds = timed.iter().map(|r| r.seconds).sum::<f64>() / timed.len() as f64;
    let images_per_s = timed.iter().map(|r| r.images_per_s).sum::<f64>() / timed.len() as f64;

    let net = Net::new(&spec, &Weights::kaiming(&spec, 1), &Device::Cpu, DType::F32)?;
    let b = batch_size.min(images);
    let mut buf = Vec::with_capacity(b * 3 * width * height);
    for s in data.train.iter().take(b) {
        buf.extend_from_slice(&s.image);
    }
    let ws = std::cell::RefCell::new(native::Workspace::new());
    let run = |buf: &[f32]| -> Result<(), TrainError> {
        match engine {
            TrainEngine::Native => {
                native::forward_with(&mut ws.borrow_mut(), &net, buf, b, BnMode::Inference)?;
            }
            TrainEngine::Candle => {
                let x = Tensor::from_slice(buf, (b, 3, height, width), &Device::Cpu)?;
                net.forward(&x, BnMode::Inference)?;
            }
        }
        Ok(())
    };
    run(&buf)?; // warm-up
    let reps = 3;
    let t0 = std::time::Instant::now();
    for _ in 0..reps {
        run(&buf)?;
    }
    let forward_images_per_s = (reps * b) as f64 / t0.elapsed().as_secs_f64();
    Ok(TrainBench {
        mode: mode.as_str().into(),
        engine: engine.as_str().into(),
        input: format!("{width}x{height}"),
        batch_size: b,
        images,
        forward_macs: spec.multiply_adds(),
        images_per_s,
        epoch_seconds,
        total_seconds: out.seconds,
        forward_images_per_s,
    })
}
