//! Training data: preprocessed images cached in memory with their poses, the validation split, and
//! the plug-in points for rendered views and on-the-fly augmentation.
//!
//! A [`Sample`] is one preprocessed image tensor (the model crate's [`Preprocessor`], so training sees
//! exactly what serving sees), its camera-to-world pose and whether it was rendered. Rendered samples
//! (from `crates/render`) are added to [`TrainData::train`] with `rendered = true` and are never put
//! in the validation split. An [`Augment`] applied per batch (photometric augmentation) modifies
//! the batch tensor in place; [`tensor_to_rgb`] and [`Preprocessor::run_rgb`] convert between the
//! tensor and 8-bit RGB for augmenters that work on pixels. The one geometric change, views turned
//! about their centres ([`TrainData::turn`], [`crate::turn`]), happens before it and turns the
//! labels too; it needs each sample's [`Sample::intrinsics`].

use std::sync::Arc;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use squeezepose_dataset::Dataset;
use squeezepose_geom::Pose;
use squeezepose_model::{IMAGENET_MEAN, IMAGENET_STD, Preprocessor, ResizePolicy, RgbImage};

use crate::TrainError;
use crate::turn::{InputIntrinsics, ViewTurn, input_intrinsics};

/// One training or validation example.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Name (the dataset's image name, or a generated one for rendered views).
    pub name: String,
    /// Preprocessed image `[3, H, W]`, planar, ImageNet-normalized.
    pub image: Vec<f32>,
    /// Camera-to-world pose (canonical, w ≥ 0).
    pub pose: Pose,
    /// Whether the image was rendered from the scene's mesh (never used for validation or tests).
    pub rendered: bool,
    /// The camera's intrinsics at the input's resolution ([`crate::turn::input_intrinsics`]);
    /// `None` when the dataset has no camera (such images are never turned).
    pub intrinsics: Option<InputIntrinsics>,
}

/// What an [`Augment`] is told about the batch it modifies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AugmentContext {
    /// Images in the batch.
    pub n: usize,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Epoch (1-based).
    pub epoch: usize,
    /// Batch within the epoch (1-based).
    pub batch: usize,
    /// A seed derived from the run's seed, the epoch and the batch (deterministic augmentation).
    pub seed: u64,
}

/// On-the-fly augmentation of training batches (full mode only: head mode caches trunk features
/// once per image, so per-batch pixel changes cannot reach it).
pub trait Augment: Send + Sync {
    /// Modifies `batch` (`ctx.n` images `[3, H, W]` back to back, ImageNet-normalized) in place.
    /// `rendered[i]` tells whether image `i` is a rendered view. Must not change what the label
    /// describes (no geometric changes).
    fn augment(&self, batch: &mut [f32], rendered: &[bool], ctx: &AugmentContext);
}

/// Reads the file of a dataset image, naming the image and the file when it cannot.
pub(crate) fn read_image_bytes(
    img: &squeezepose_dataset::PosedImage,
) -> Result<Vec<u8>, TrainError> {
    let path = img.path.as_ref().ok_or_else(|| TrainError::MissingImage {
        name: img.name.clone(),
        path: "(not resolved)".into(),
        message: "the dataset was loaded without resolving image files".into(),
    })?;
    std::fs::read(path).map_err(|e| TrainError::MissingImage {
        name: img.name.clone(),
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// Inverts the ImageNet normalization of one `[3, H, W]` tensor back to 8-bit interleaved RGB (exact
/// for tensors made by the preprocessor, which started from 8-bit pixels).
pub fn tensor_to_rgb(tensor: &[f32], width: usize, height: usize) -> RgbImage {
    let plane = width * height;
    let mut data = vec![0u8; plane * 3];
    for c in 0..3 {
        for i in 0..plane {
            let v = (tensor[c * plane + i] * IMAGENET_STD[c] + IMAGENET_MEAN[c]) * 255.0;
            data[i * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    RgbImage {
        width: width as u32,
        height: height as u32,
        data,
    }
}

/// Reads and preprocesses every image of `dataset` into memory (in parallel). A missing or
/// unreadable file, or an image the preprocessor refuses, is an error naming the image.
pub fn load_samples(dataset: &Dataset, pre: &Preprocessor) -> Result<Vec<Sample>, TrainError> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .max(1);
    let chunk = dataset.images.len().div_ceil(threads).max(1);
    let results: Vec<Result<Vec<Sample>, TrainError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = dataset
            .images
            .chunks(chunk)
            .map(|images| {
                scope.spawn(move || {
                    images
                        .iter()
                        .map(|img| {
                            let bytes = crate::data::read_image_bytes(img)?;
                            let image = pre.run(&bytes).map_err(|source| TrainError::Image {
                                name: img.name.clone(),
                                source,
                            })?;
                            Ok(Sample {
                                name: img.name.clone(),
                                image,
                                pose: img.pose,
                                rendered: false,
                                intrinsics: dataset
                                    .cameras
                                    .get(&img.camera_id)
                                    .map(|c| input_intrinsics(c, pre)),
                            })
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("preprocessing thread panicked"))
            .collect()
    });
    let mut out = Vec::with_capacity(dataset.images.len());
    for r in results {
        out.extend(r?);
    }
    Ok(out)
}

/// The training and validation samples of one run, with how they were preprocessed.
#[derive(Clone)]
pub struct TrainData {
    /// Input width the tensors have.
    pub width: usize,
    /// Input height the tensors have.
    pub height: usize,
    /// Resize policy the tensors were made with (recorded in the exported model).
    pub resize: ResizePolicy,
    /// Training samples (real and rendered).
    pub train: Vec<Sample>,
    /// Validation samples (real only); empty disables validation and early stopping.
    pub val: Vec<Sample>,
    /// Per-batch augmentation (full mode).
    pub augment: Option<Arc<dyn Augment>>,
    /// Views turned about their centres, labels turned with them (full mode; before `augment`).
    pub turn: Option<ViewTurn>,
}

impl std::fmt::Debug for TrainData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainData")
            .field("size", &(self.width, self.height))
            .field("train", &self.train.len())
            .field("val", &self.val.len())
            .field("augment", &self.augment.is_some())
            .field("turn", &self.turn)
            .finish()
    }
}

/// Fewest real training images left after holding out a validation split.
pub const MIN_TRAIN_AFTER_SPLIT: usize = 4;

impl TrainData {
    /// Builds the split: `val` when given, otherwise `round(fraction · real)` (at least 1) real
    /// training images held out by a seeded shuffle (`fraction = 0` disables validation). Rendered
    /// samples always stay in training. Fails on an empty training set, and when holding out would
    /// leave fewer than [`MIN_TRAIN_AFTER_SPLIT`] real training images.
    pub fn split(
        pre: &Preprocessor,
        train: Vec<Sample>,
        val: Option<Vec<Sample>>,
        fraction: f64,
        seed: u64,
    ) -> Result<Self, TrainError> {
        if train.iter().all(|s| s.rendered) {
            return Err(TrainError::EmptyDataset("training"));
        }
        let expected = pre.tensor_len();
        for s in train.iter().chain(val.iter().flatten()) {
            if s.image.len() != expected {
                return Err(TrainError::Config(format!(
                    "sample {:?} has {} floats, the {}x{} input needs {expected}",
                    s.name,
                    s.image.len(),
                    pre.width,
                    pre.height
                )));
            }
        }
        if val.as_ref().is_some_and(|v| v.iter().any(|s| s.rendered)) {
            return Err(TrainError::Config(
                "rendered views cannot be validation images".into(),
            ));
        }
        let (train, val) = match val {
            Some(v) if v.is_empty() => return Err(TrainError::EmptyDataset("validation")),
            Some(v) => (train, v),
            None if fraction <= 0.0 => (train, Vec::new()),
            None => {
                if fraction.is_nan() || fraction >= 1.0 {
                    return Err(TrainError::Config(format!(
                        "validation fraction {fraction} must be below 1"
                    )));
                }
                let real: Vec<usize> = (0..train.len()).filter(|&i| !train[i].rendered).collect();
                let n_val = ((real.len() as f64 * fraction).round() as usize).max(1);
                if real.len() < n_val + MIN_TRAIN_AFTER_SPLIT {
                    return Err(TrainError::TooSmallForValidation {
                        images: real.len(),
                        needed: n_val + MIN_TRAIN_AFTER_SPLIT,
                    });
                }
                let mut order = real;
                order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ SPLIT_SALT));
                let mut held = vec![false; train.len()];
                for &i in &order[..n_val] {
                    held[i] = true;
                }
                let (mut t, mut v) = (Vec::new(), Vec::new());
                for (s, h) in train.into_iter().zip(held) {
                    if h { v.push(s) } else { t.push(s) }
                }
                (t, v)
            }
        };
        Ok(Self {
            width: pre.width as usize,
            height: pre.height as usize,
            resize: pre.policy,
            train,
            val,
            augment: None,
            turn: None,
        })
    }

    /// Adds samples (rendered views) to the training split.
    pub fn add_train(&mut self, samples: impl IntoIterator<Item = Sample>) {
        self.train.extend(samples);
    }
}

/// A fixed salt so the split's shuffle differs from the batch shuffles of the same seed.
const SPLIT_SALT: u64 = 0x5eed_0005_0117;
