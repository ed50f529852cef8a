//! Full-mode training images/s for a few input sizes and batch sizes, with and without the
//! recipe's photometric augmentation:
//! `cargo run -p squeezepose-train --example speed -- WxH:BATCH[:aug] ...`.

use std::sync::Arc;

use squeezepose_model::{ModelSpec, Preprocessor, ResizePolicy};
use squeezepose_train::bench::synthetic_samples;
use squeezepose_train::{Init, Photometric, TrainConfig, TrainData, train};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for arg in std::env::args().skip(1) {
        let parts: Vec<&str> = arg.split(':').collect();
        let (w, h) = parts[0].split_once('x').unwrap();
        let (w, h): (usize, usize) = (w.parse()?, h.parse()?);
        let b: usize = parts[1].parse()?;
        let aug = parts.get(2) == Some(&"aug");
        let pre = Preprocessor::new(w as u32, h as u32, ResizePolicy::CoverCenterCrop);
        let mut data = TrainData::split(&pre, synthetic_samples(w, h, 4 * b, 1), None, 0.0, 1)?;
        if aug {
            data.augment = Some(Arc::new(Photometric::default()));
        }
        let config = TrainConfig {
            epochs: 3,
            batch_size: b,
            patience: None,
            precise_bn: false,
            ..TrainConfig::default()
        };
        let out = train(
            &ModelSpec::squeezenet11(w, h),
            &config,
            &data,
            &Init::Scratch,
        )?;
        let ips: f64 = out.history[1..].iter().map(|r| r.images_per_s).sum::<f64>() / 2.0;
        println!("{w}x{h} batch {b} aug {aug}: {ips:.1} images/s");
    }
    Ok(())
}
