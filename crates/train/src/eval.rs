//! Evaluation of a model file on a posed test set: per-image errors and the DESIGN §9 summary
//! (`eval --json`: `count`, `position_error_m`, `rotation_error_deg`, `within`, `per_image`).
//!
//! The exported file itself is evaluated, through the model crate's engine and preprocessing, so the
//! numbers are what serving will give.

use std::path::Path;

use serde::{Deserialize, Serialize};
use squeezepose_dataset::Dataset;
use squeezepose_geom::{ErrorSummary, Pose, PoseError, Quaternion, UnitQuaternion, Vector3};
use squeezepose_model::{EngineOptions, PoseModel};

use crate::TrainError;

/// One test image's estimate and errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageResult {
    /// The image's name in the dataset.
    pub name: String,
    /// Ground-truth pose.
    pub truth: Pose,
    /// Estimated pose.
    pub estimate: Pose,
    /// Position error, metres.
    pub position_error_m: f64,
    /// Rotation error, degrees.
    pub rotation_error_deg: f64,
}

/// An evaluation: the summary fields at the top level, then `per_image`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Count, statistics and threshold shares.
    #[serde(flatten)]
    pub summary: ErrorSummary,
    /// Per-image results in dataset order.
    pub per_image: Vec<ImageResult>,
}

impl EvalReport {
    /// Builds the report (and its summary) from per-image results.
    pub fn from_results(per_image: Vec<ImageResult>) -> Self {
        let errors: Vec<PoseError> = per_image
            .iter()
            .map(|r| PoseError {
                position_m: r.position_error_m,
                rotation_deg: r.rotation_error_deg,
            })
            .collect();
        Self {
            summary: ErrorSummary::of(&errors),
            per_image,
        }
    }

    /// A short human-readable summary (several lines).
    pub fn describe(&self) -> String {
        let s = &self.summary;
        format!(
            "images: {}\nposition error (m): mean {:.3}  median {:.3}  p90 {:.3}\nrotation error (deg): mean {:.2}  median {:.2}  p90 {:.2}\nwithin 0.25 m/2°: {:.1} %  0.5 m/5°: {:.1} %  5 m/10°: {:.1} %",
            s.count,
            s.position_error_m.mean,
            s.position_error_m.median,
            s.position_error_m.p90,
            s.rotation_error_deg.mean,
            s.rotation_error_deg.median,
            s.rotation_error_deg.p90,
            100.0 * s.within.m025_deg2,
            100.0 * s.within.m05_deg5,
            100.0 * s.within.m5_deg10
        )
    }
}

/// A pose from a predicted position and a (unit) quaternion w, x, y, z.
pub fn pose_from(position: [f64; 3], q: [f64; 4]) -> Pose {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    Pose::new(Vector3::new(position[0], position[1], position[2]), q)
}

/// Runs `model` on every image of `dataset` (files read from the resolved paths) and compares with
/// the dataset's poses. Fails on an empty dataset and on a missing or unreadable image.
pub fn evaluate_model(model: &PoseModel, dataset: &Dataset) -> Result<EvalReport, TrainError> {
    if dataset.images.is_empty() {
        return Err(TrainError::EmptyDataset("test"));
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = dataset.images.len().div_ceil(threads);
    let parts: Vec<Result<Vec<ImageResult>, TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = dataset
            .images
            .chunks(chunk)
            .map(|imgs| {
                scope.spawn(move || {
                    imgs.iter()
                        .map(|img| {
                            let bytes = crate::data::read_image_bytes(img)?;
                            let p = model.predict(&bytes)?;
                            let estimate =
                                pose_from(p.position.map(f64::from), p.orientation.map(f64::from));
                            let e = PoseError::between(&estimate, &img.pose);
                            Ok(ImageResult {
                                name: img.name.clone(),
                                truth: img.pose,
                                estimate,
                                position_error_m: e.position_m,
                                rotation_error_deg: e.rotation_deg,
                            })
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("evaluation thread panicked"))
            .collect()
    });
    let mut results = Vec::with_capacity(dataset.images.len());
    for p in parts {
        results.extend(p?);
    }
    Ok(EvalReport::from_results(results))
}

/// [`evaluate_model`] on the model file at `path` with the default (tract) engine.
pub fn evaluate_file(path: &Path, dataset: &Dataset) -> Result<EvalReport, TrainError> {
    let options = EngineOptions::default();
    let model = PoseModel::load_file(path, &options)?;
    evaluate_model(&model, dataset)
}

/// Writes the report as pretty JSON.
pub fn write_json(report: &EvalReport, path: &Path) -> Result<(), TrainError> {
    let json = serde_json::to_string_pretty(report).expect("report serializes");
    std::fs::write(path, json).map_err(|e| TrainError::Output {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}
