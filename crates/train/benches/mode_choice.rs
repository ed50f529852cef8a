//! Accuracy per minute of `--mode head` vs `--mode full` from scratch, on the generated
//! textured-plane dataset of the tests (6×6 training grid, 16 held-out interpolated views):
//! `cargo bench -p squeezepose-train --bench mode_choice [-- EPOCHS_FULL EPOCHS_HEAD]`.
//! Prints one JSON line per mode with training seconds and held-out errors.

#[path = "../tests/it/common/mod.rs"]
mod common;

use squeezepose_geom::{ErrorSummary, PoseError};
use squeezepose_model::{EngineOptions, PoseModel, Preprocessor, ResizePolicy};
use squeezepose_train::{Init, Mode, TrainConfig, TrainData, load_samples, train};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let full_epochs = args.first().copied().unwrap_or(150);
    let head_epochs = args.get(1).copied().unwrap_or(300);
    let dir = tempfile::tempdir().unwrap();
    let (train_poses, test_poses) = common::grid_poses(6);
    let pre = Preprocessor::new(
        common::W as u32,
        common::H as u32,
        ResizePolicy::CoverCenterCrop,
    );
    let train_ds = common::make_dataset(dir.path(), "train", &train_poses);
    let test_ds = common::make_dataset(dir.path(), "test", &test_poses);
    let samples = load_samples(&train_ds, &pre).unwrap();
    let data = TrainData::split(&pre, samples, None, 0.0, 7).unwrap();
    let spec = squeezepose_model::ModelSpec::squeezenet11(common::W, common::H);
    for (mode, epochs, lr) in [
        (Mode::Head, head_epochs, 3e-3),
        (Mode::Full, full_epochs, 2e-3),
    ] {
        let config = TrainConfig {
            mode,
            epochs,
            batch_size: 12,
            lr,
            patience: None,
            seed: 7,
            ..TrainConfig::default()
        };
        let out = train(&spec, &config, &data, &Init::Scratch).unwrap();
        let model = PoseModel::load(&out.to_onnx().unwrap(), &EngineOptions::default()).unwrap();
        let report = squeezepose_train::evaluate_model(&model, &test_ds).unwrap();
        let errors: Vec<PoseError> = report
            .per_image
            .iter()
            .map(|r| PoseError {
                position_m: r.position_error_m,
                rotation_deg: r.rotation_error_deg,
            })
            .collect();
        let s = ErrorSummary::of(&errors);
        println!(
            "{}",
            serde_json::json!({"bench": "mode_choice", "mode": mode.as_str(), "epochs": epochs,
                "train_seconds": out.seconds, "final_loss": out.history.last().map(|r| r.loss),
                "held_out_position_mean_m": s.position_error_m.mean,
                "held_out_rotation_mean_deg": s.rotation_error_deg.mean})
        );
    }
}
