//! Training throughput of both engines side by side:
//! `cargo bench -p squeezepose-train --bench train_throughput [-- SIZES] [--engines native,candle]`
//! (sizes like `160x120 224x224`; default `112x112 160x120 224x224`). Prints one JSON object per
//! measurement — full-mode images/s (forward + backward + Adam step, batch 32) and head-mode epoch
//! time (trunk features cached), with inference images/s and forward multiply-adds — then a table.
//! Limit estimate to compare with: 3 × forward FLOPs at onnxruntime's measured FLOP rate
//! (`../shared/bench/README.md`: ~180 GFLOP/s on 2 cores).

use squeezepose_train::bench::{TrainBench, measure_engine};
use squeezepose_train::{Mode, TrainEngine};

/// Input size, engine, full-mode and head-mode results, the limit estimate (images/s).
type Row = (
    (usize, usize),
    TrainEngine,
    Option<TrainBench>,
    Option<TrainBench>,
    f64,
);

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut sizes: Vec<(usize, usize)> = args
        .iter()
        .filter_map(|a| {
            let (w, h) = a.split_once('x')?;
            Some((w.parse().ok()?, h.parse().ok()?))
        })
        .collect();
    if sizes.is_empty() {
        sizes = vec![(112, 112), (160, 120), (224, 224)];
    }
    let engines: Vec<TrainEngine> = args
        .iter()
        .position(|a| a == "--engines")
        .and_then(|i| args.get(i + 1))
        .map(|list| list.split(',').filter_map(TrainEngine::parse).collect())
        .unwrap_or_else(|| vec![TrainEngine::Native, TrainEngine::Candle]);
    let mut rows: Vec<Row> = Vec::new();
    for &(w, h) in &sizes {
        for &engine in &engines {
            let mut got = [None, None];
            let mut limit = 0.0;
            for (k, (mode, images, epochs)) in [(Mode::Full, 64, 3), (Mode::Head, 256, 4)]
                .into_iter()
                .enumerate()
            {
                match measure_engine(engine, mode, w, h, 32, images, epochs) {
                    Ok(r) => {
                        let flops = 2.0 * r.forward_macs as f64;
                        limit = 180e9 / (3.0 * flops);
                        println!(
                            "{}",
                            serde_json::json!({"bench": "train", "result": r, "limit_images_per_s_at_180_gflops": limit})
                        );
                        got[k] = Some(r);
                    }
                    Err(e) => eprintln!("{w}x{h} {} {}: {e}", engine.as_str(), mode.as_str()),
                }
            }
            let [full, head] = got;
            rows.push(((w, h), engine, full, head, limit));
        }
    }
    println!(
        "\n{:>9} {:>7} {:>12} {:>12} {:>11} {:>12} {:>9}",
        "input", "engine", "full img/s", "infer img/s", "head ep. s", "head total s", "limit"
    );
    for ((w, h), engine, full, head, limit) in rows {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        println!(
            "{:>9} {:>7} {:>12} {:>12} {:>11} {:>12} {:>9.1}",
            format!("{w}x{h}"),
            engine.as_str(),
            f(full.as_ref().map(|r| r.images_per_s)),
            f(full.as_ref().map(|r| r.forward_images_per_s)),
            f(head.as_ref().map(|r| r.epoch_seconds)),
            f(head.as_ref().map(|r| r.total_seconds)),
            limit
        );
    }
}
