//! Training throughput: `cargo bench -p squeezepose-train --bench train_throughput [-- SIZES]`
//! (sizes like `160x120 224x224`; default `112x112 160x120 224x224`). Prints one JSON object per
//! measurement: full-mode images/s (forward + backward + Adam step, batch 32) and head-mode epoch
//! time (trunk features cached), with inference images/s and forward multiply-adds.
//! Limit estimate to compare with: 3 × forward FLOPs at onnxruntime's measured FLOP rate
//! (`../shared/bench/README.md`: ~180 GFLOP/s on 2 cores).

use squeezepose_train::Mode;
use squeezepose_train::bench::measure;

fn main() {
    let mut sizes: Vec<(usize, usize)> = std::env::args()
        .skip(1)
        .filter_map(|a| {
            let (w, h) = a.split_once('x')?;
            Some((w.parse().ok()?, h.parse().ok()?))
        })
        .collect();
    if sizes.is_empty() {
        sizes = vec![(112, 112), (160, 120), (224, 224)];
    }
    for (w, h) in sizes {
        for (mode, images, epochs) in [(Mode::Full, 64, 3), (Mode::Head, 256, 4)] {
            match measure(mode, w, h, 32, images, epochs) {
                Ok(r) => {
                    let flops = 2.0 * r.forward_macs as f64;
                    let limit = 180e9 / (3.0 * flops);
                    println!(
                        "{}",
                        serde_json::json!({"bench": "train", "result": r, "limit_images_per_s_at_180_gflops": limit})
                    );
                }
                Err(e) => eprintln!("{w}x{h} {}: {e}", mode.as_str()),
            }
        }
    }
}
