//! Training and evaluation of SqueezePoseNet on candle (DESIGN §5): the network built from the
//! shared [`squeezepose_model::ModelSpec`] ([`net`]), the PoseNet loss ([`loss`]), Adam/AdamW with a
//! learning-rate schedule ([`optim`]), head-only and full training with validation, early stopping,
//! resumable checkpoints and a progress bar ([`train()`]), export through the model crate's ONNX
//! writer ([`TrainOutcome::to_onnx`]), and evaluation with JSON reports and plots ([`eval`],
//! [`plots`]).
//!
//! ```no_run
//! use squeezepose_model::{ModelSpec, Preprocessor, ResizePolicy};
//! use squeezepose_train::{Init, TrainConfig, TrainData, load_samples, train};
//! let spec = ModelSpec::squeezenet11(160, 120);
//! let pre = Preprocessor::new(160, 120, ResizePolicy::CoverCenterCrop);
//! let ds = squeezepose_dataset::load("data/train".as_ref(), &Default::default()).unwrap();
//! let samples = load_samples(&ds, &pre).unwrap();
//! let data = TrainData::split(&pre, samples, None, 0.1, 42).unwrap();
//! let outcome = train(&spec, &TrainConfig::default(), &data, &Init::Scratch).unwrap();
//! std::fs::write("model.onnx", outcome.to_onnx().unwrap()).unwrap();
//! ```
//!
//! Reproducibility: the same seed and data give bit-identical weights on CPU (candle's CPU kernels
//! do not split reductions across threads; the test suite checks it). Threads: candle follows
//! `RAYON_NUM_THREADS` (default: all cores).

pub mod bench;
pub mod checkpoint;
pub mod data;
pub mod eval;
pub mod loss;
pub mod native;
pub mod net;
pub mod optim;
pub mod pipeline;
pub mod plots;
pub mod train;
pub mod turn;

pub use data::{Augment, AugmentContext, Sample, TrainData, load_samples};
pub use eval::{EvalReport, ImageResult, evaluate_file, evaluate_model};
pub use loss::{LearnedWeighting, LossWeights, posenet_loss};
pub use net::{BnMode, Net};
pub use optim::{AdamConfig, LrSchedule};
pub use pipeline::{Photometric, Recipe, render_camera, render_samples};
pub use train::{
    EpochRecord, Init, Mode, StopReason, TrainConfig, TrainEngine, TrainOutcome, ValMetrics,
    load_init, train, train_observed,
};

use std::path::PathBuf;

/// Errors of training and evaluation.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A dataset (or split) has no images.
    #[error("the {0} set is empty")]
    EmptyDataset(&'static str),
    /// An image file is missing or unreadable.
    #[error("image {name:?}: file {path} cannot be read: {message}")]
    MissingImage {
        /// The image's name in the dataset.
        name: String,
        /// Where it was looked for.
        path: String,
        /// Why it failed.
        message: String,
    },
    /// An image file could not be decoded / preprocessed.
    #[error("image {name:?}: {source}")]
    Image {
        /// The image's name.
        name: String,
        /// The cause.
        #[source]
        source: squeezepose_model::ImageError,
    },
    /// Too few images to hold out a validation split.
    #[error(
        "{images} training images are too few to hold out a validation split (need at least {needed}; pass --val or add images)"
    )]
    TooSmallForValidation {
        /// Real training images available.
        images: usize,
        /// Images needed.
        needed: usize,
    },
    /// The loss became NaN or infinite.
    #[error(
        "the training loss became {value} in epoch {epoch} (batch {batch}); stopped{}",
        match checkpoint { Some(p) => format!(", the last good checkpoint (epoch {}) is {}", epoch - 1, p.display()), None => String::new() }
    )]
    NonFinite {
        /// Epoch (1-based).
        epoch: usize,
        /// Batch within the epoch (1-based).
        batch: usize,
        /// The loss value.
        value: f32,
        /// The checkpoint kept from the previous epoch, if checkpointing.
        checkpoint: Option<PathBuf>,
    },
    /// Invalid configuration or inconsistent inputs.
    #[error("{0}")]
    Config(String),
    /// A checkpoint cannot be written, read or does not fit this run.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// The model crate refused a spec, weights or file.
    #[error(transparent)]
    Model(#[from] squeezepose_model::ModelError),
    /// The inference engine failed (evaluation).
    #[error(transparent)]
    TrainEngine(#[from] squeezepose_model::EngineError),
    /// Writing a report or plot failed.
    #[error("{path}: {message}")]
    Output {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}
