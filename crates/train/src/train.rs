//! The training loop: head-only or full training with Adam/AdamW, a learning-rate schedule, seeded
//! shuffled mini-batches, validation with early stopping, resumable checkpoints and a progress bar.
//!
//! - **Head mode** ([`Mode::Head`]): the trunk is frozen; its features (global-average-pooled,
//!   `[N, 512]`) are computed once per image with BatchNorm in inference mode and cached, and only
//!   the descriptor FC and the two heads are trained: an epoch costs milliseconds.
//! - **Full mode** ([`Mode::Full`]): every layer is trained, BatchNorm in training mode (batch
//!   statistics), running statistics updated with momentum and, at the end, recomputed over the
//!   training set with the final weights ("precise BN") for export.
//!
//! Positions are regressed normalized by the training split's centre and scale (recorded in the
//! exported [`ModelMeta`], whose graph outputs world metres again); continuing from one of our
//! models keeps that model's normalization.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use squeezepose_geom::{ErrorSummary, PoseError};
use squeezepose_model::{
    LoadedModel, ModelError, ModelMeta, ModelSpec, RotationOutput, TrunkImport, Weights, write_onnx,
};

use crate::TrainError;
use crate::checkpoint::{self, Checkpoint, Fingerprint};
use crate::data::{AugmentContext, Sample, TrainData};
use crate::loss::{LearnedWeighting, LossWeights, posenet_loss_one, posenet_terms};
use crate::native;
use crate::net::{BatchStat, BnMode, Net};
use crate::optim::{Adam, AdamConfig, LrSchedule};

/// Which parameters are trained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Trunk frozen, features cached; only the descriptor FC and the heads are trained.
    Head,
    /// Everything trained, BatchNorm in training mode.
    Full,
}

impl Mode {
    /// `head` or `full`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Head => "head",
            Self::Full => "full",
        }
    }

    /// Parses [`Mode::as_str`]'s names.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "head" => Some(Self::Head),
            "full" => Some(Self::Full),
            _ => None,
        }
    }
}

/// Which implementation computes the forward and backward passes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainEngine {
    /// The native CPU engine ([`crate::native`]): hand-written kernels and one matrix product per
    /// convolution and direction. Runs on the CPU only (a GPU run uses candle).
    #[default]
    Native,
    /// The candle graph of [`Net`] with candle's autograd (any device).
    Candle,
}

impl TrainEngine {
    /// `native` or `candle`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Native => "native",
            Self::Candle => "candle",
        }
    }

    /// Parses [`TrainEngine::as_str`]'s names.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "native" => Some(Self::Native),
            "candle" => Some(Self::Candle),
            _ => None,
        }
    }
}

/// Everything that controls a run (the data and initialization are passed beside it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Head-only or full training.
    pub mode: Mode,
    /// Maximum number of epochs (when [`TrainConfig::steps`] is `None`).
    pub epochs: usize,
    /// A budget of optimizer steps instead of epochs: the run takes as many epochs as it needs
    /// for this many mini-batches (so a run costs the same on 19 images and on 1000; a small set
    /// gets many epochs, a large one few). `None`: [`TrainConfig::epochs`].
    #[serde(default)]
    pub steps: Option<usize>,
    /// With a step budget, at most this many epochs (`None`: the budget alone): a small set fits
    /// long before it has taken the budget's steps (19 images at 16 a batch take 2 steps an
    /// epoch, so 2000 steps would be 1000 epochs).
    #[serde(default)]
    pub max_epochs: Option<usize>,
    /// With a step budget, at least this many epochs (`None`: the budget alone): a large set
    /// (hundreds of renders beside the real images) gets more steps than the budget, so that
    /// each image is seen this many times.
    #[serde(default)]
    pub min_epochs: Option<usize>,
    /// Images per mini-batch (capped at the training set's size).
    pub batch_size: usize,
    /// β of the paper's fixed PoseNet weighting, metres per unit of quaternion distance; `None`
    /// (the default) learns the balance instead ([`LearnedWeighting`], Kendall & Cipolla 2017),
    /// which needs no knowledge of the scene's size.
    #[serde(default)]
    pub beta: Option<f64>,
    /// Base learning rate.
    pub lr: f64,
    /// Adam / AdamW hyper-parameters.
    pub adam: AdamConfig,
    /// Learning-rate schedule.
    pub schedule: LrSchedule,
    /// Seed of the initialization, the split and the batch order.
    pub seed: u64,
    /// Stop when the validation score has not improved for this many epochs (`None`: never).
    pub patience: Option<usize>,
    /// BatchNorm running-statistics momentum (full mode).
    pub bn_momentum: f64,
    /// Recompute BatchNorm statistics over the training set at the end (full mode).
    pub precise_bn: bool,
    /// Checkpoint file written after every good epoch (`None`: no checkpoints).
    pub checkpoint: Option<PathBuf>,
    /// Continue from [`TrainConfig::checkpoint`] when it exists.
    pub resume: bool,
    /// Draw a progress bar on stderr (hidden when stderr is not a terminal).
    pub progress: bool,
    /// Environment name recorded in the model.
    pub environment: String,
    /// Model version label recorded in the model.
    pub version: String,
    /// CUDA device ordinal (needs the `cuda` feature); `None` trains on the CPU.
    pub gpu: Option<usize>,
    /// Forward/backward implementation (the native engine on the CPU; candle on a GPU whatever
    /// this says).
    #[serde(default)]
    pub engine: TrainEngine,
    /// Least share of real images among each epoch's samples when rendered views are mixed in:
    /// real images are drawn repeatedly (and rendered ones left out) until they make up this
    /// share; `0` mixes them as they come. An epoch keeps its length.
    #[serde(default)]
    pub real_share: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Full,
            epochs: 60,
            steps: None,
            max_epochs: None,
            min_epochs: None,
            batch_size: 32,
            beta: None,
            lr: 1e-3,
            adam: AdamConfig::default(),
            schedule: LrSchedule::default(),
            seed: 42,
            patience: Some(20),
            bn_momentum: 0.1,
            precise_bn: true,
            checkpoint: None,
            resume: true,
            progress: false,
            environment: String::new(),
            version: "1".into(),
            gpu: None,
            engine: TrainEngine::Native,
            real_share: 0.0,
        }
    }
}

impl TrainConfig {
    /// Mini-batches per epoch over `n` training images (full mode drops a trailing batch of one:
    /// batch statistics need two images).
    pub fn batches_per_epoch(&self, n: usize) -> usize {
        let batch = self.batch_size.min(n).max(1);
        if self.mode == Mode::Full && n % batch == 1 && n > 1 {
            n / batch
        } else {
            n.div_ceil(batch)
        }
    }

    /// Applies a run length a user gave (`--epochs` / `--steps`, a job's `epochs` / `steps`):
    /// epochs replace the step budget; a step budget given explicitly is taken whole (no
    /// [`TrainConfig::max_epochs`] cap, no [`TrainConfig::min_epochs`] floor).
    pub fn set_length(&mut self, epochs: Option<usize>, steps: Option<usize>) {
        if let Some(e) = epochs {
            self.epochs = e;
            self.steps = None;
        }
        if let Some(s) = steps {
            self.steps = Some(s);
            self.max_epochs = None;
            self.min_epochs = None;
        }
    }

    /// The checkpoint a run continues from: [`TrainConfig::checkpoint`] when resuming is on and
    /// the file exists.
    pub fn resume_from(&self) -> Option<&Path> {
        self.checkpoint
            .as_deref()
            .filter(|p| self.resume && p.exists())
    }

    /// Epochs a run over `n` training images takes: [`TrainConfig::epochs`], or as many as the
    /// step budget needs, at least [`TrainConfig::min_epochs`] and at most
    /// [`TrainConfig::max_epochs`].
    pub fn planned_epochs(&self, n: usize) -> usize {
        match self.steps {
            Some(steps) => {
                let epochs = steps.div_ceil(self.batches_per_epoch(n).max(1));
                let epochs = self.min_epochs.map_or(epochs, |m| epochs.max(m));
                self.max_epochs.map_or(epochs, |m| epochs.min(m.max(1)))
            }
            None => self.epochs,
        }
    }
}

/// Where the initial weights come from.
#[derive(Clone, Debug)]
pub enum Init {
    /// Kaiming initialization from the run's seed.
    Scratch,
    /// One of our models: all weights and its position normalization (continue training).
    Model(LoadedModel),
    /// A SqueezeNet classification model's convolutions (BatchNorm identity, fresh heads).
    Trunk(TrunkImport),
}

/// Reads `--init FILE` bytes: one of our models, or else a SqueezeNet classification ONNX whose
/// convolutions are mapped into the trunk of `spec`.
///
/// A model of ours whose rotation head differs from `spec`'s (a quaternion model trained before
/// the columns head was the default) hands on everything else; that head starts fresh (Kaiming,
/// seed 0), so a service retrains its environments' old versions without a step back to scratch.
pub fn load_init(bytes: &[u8], spec: &ModelSpec) -> Result<Init, TrainError> {
    match squeezepose_model::read_model(bytes) {
        Ok(mut m) => {
            if m.spec.rotation_head != spec.rotation_head
                && m.spec.rotation_head.in_features == spec.rotation_head.in_features
            {
                m.spec.rotation_head = spec.rotation_head.clone();
                let fresh = Weights::kaiming(&m.spec, 0);
                for suffix in ["weight", "bias"] {
                    let name = format!("{}.{suffix}", spec.rotation_head.name);
                    let t = fresh.get(&name).expect("the spec's parameter").clone();
                    m.weights.insert(name, t);
                }
            }
            Ok(Init::Model(m))
        }
        Err(ModelError::NotOurs(_)) => Ok(Init::Trunk(squeezepose_model::read_squeezenet_trunk(
            bytes, spec,
        )?)),
        Err(e) => Err(e.into()),
    }
}

/// Validation errors after one epoch (world units).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValMetrics {
    /// Mean position error, metres.
    pub position_m: f64,
    /// Median position error, metres.
    pub position_median_m: f64,
    /// Mean rotation error, degrees.
    pub rotation_deg: f64,
    /// Median rotation error, degrees.
    pub rotation_median_deg: f64,
    /// The PoseNet loss in metres averaged over the validation set: the early-stopping score.
    pub score: f64,
}

/// What happened in one epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Epoch, 1-based.
    pub epoch: usize,
    /// Mean training loss (normalized units, see [`crate::loss`]).
    pub loss: f64,
    /// Learning rate at the epoch's end.
    pub lr: f64,
    /// Validation errors, when there is a validation split.
    pub val: Option<ValMetrics>,
    /// Wall time of the epoch (training steps and validation), seconds.
    pub seconds: f64,
    /// Training images per second (forward + backward + step).
    pub images_per_s: f64,
}

/// Why training ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// All epochs ran.
    Completed,
    /// The validation score stopped improving.
    EarlyStopped,
    /// The observer asked to stop.
    Cancelled,
}

/// The result of a run: the chosen weights (best validation epoch, or the last), the metadata to
/// export them with, and the history.
#[derive(Clone, Debug)]
pub struct TrainOutcome {
    /// The architecture (input size included).
    pub spec: ModelSpec,
    /// Trained weights.
    pub weights: Weights,
    /// Normalization, resize policy, environment, version and training summary.
    pub meta: ModelMeta,
    /// One record per epoch run (a resumed run includes the earlier epochs).
    pub history: Vec<EpochRecord>,
    /// Epoch whose weights were kept (the best validation score), if validating.
    pub best_epoch: Option<usize>,
    /// Why the run ended.
    pub stop: StopReason,
    /// Seconds spent in this call (feature caching, epochs, precise BN).
    pub seconds: f64,
}

impl TrainOutcome {
    /// The ONNX file of the trained model (the model crate's writer).
    pub fn to_onnx(&self) -> Result<Vec<u8>, TrainError> {
        Ok(write_onnx(&self.spec, &self.weights, &self.meta)?)
    }

    /// The validation errors of the kept epoch.
    pub fn best_val(&self) -> Option<ValMetrics> {
        let best = self.best_epoch?;
        self.history
            .iter()
            .find(|r| r.epoch == best)
            .and_then(|r| r.val)
    }
}

/// The training split's position centre (mean) and scale (RMS distance to the centre; 1 when the
/// positions coincide).
pub fn position_normalization(samples: &[Sample]) -> ([f32; 3], f32) {
    let n = samples.len().max(1) as f64;
    let mut c = [0f64; 3];
    for s in samples {
        for (i, ci) in c.iter_mut().enumerate() {
            *ci += s.pose.position[i] / n;
        }
    }
    let ms: f64 = samples
        .iter()
        .map(|s| {
            (0..3)
                .map(|i| (s.pose.position[i] - c[i]).powi(2))
                .sum::<f64>()
        })
        .sum::<f64>()
        / n;
    let scale = if ms.sqrt() > 1e-6 { ms.sqrt() } else { 1.0 };
    ([c[0] as f32, c[1] as f32, c[2] as f32], scale as f32)
}

/// [`train_observed`] without an observer.
pub fn train(
    spec: &ModelSpec,
    config: &TrainConfig,
    data: &TrainData,
    init: &Init,
) -> Result<TrainOutcome, TrainError> {
    train_observed(spec, config, data, init, &mut |_| ControlFlow::Continue(()))
}

fn device(config: &TrainConfig) -> Result<Device, TrainError> {
    match config.gpu {
        None => Ok(Device::Cpu),
        Some(i) => {
            let d = Device::new_cuda(i)?;
            Ok(d)
        }
    }
}

/// Per-split label tensors (normalized positions and canonical quaternions) and, in head mode, the
/// cached trunk features.
struct Split {
    positions: Tensor,
    rotations: Tensor,
    features: Option<Tensor>,
}

/// Trains a model of `spec` on `data` from `init`. `observer` sees every epoch's record and may
/// stop the run ([`StopReason::Cancelled`]; the best weights so far are returned).
pub fn train_observed(
    spec: &ModelSpec,
    config: &TrainConfig,
    data: &TrainData,
    init: &Init,
    observer: &mut dyn FnMut(&EpochRecord) -> ControlFlow<()>,
) -> Result<TrainOutcome, TrainError> {
    let started = Instant::now();
    spec.validate().map_err(TrainError::Config)?;
    if data.train.is_empty() {
        return Err(TrainError::EmptyDataset("training"));
    }
    if (data.width, data.height) != (spec.input_width, spec.input_height) {
        return Err(TrainError::Config(format!(
            "the data was preprocessed at {}x{}, the model takes {}x{}",
            data.width, data.height, spec.input_width, spec.input_height
        )));
    }
    if config.epochs == 0 || config.batch_size == 0 || config.steps == Some(0) {
        return Err(TrainError::Config(
            "epochs and batch size must be at least 1".into(),
        ));
    }
    if config.beta.is_some_and(|b| !(b.is_finite() && b >= 0.0))
        || !(config.lr.is_finite() && config.lr > 0.0)
    {
        return Err(TrainError::Config(format!(
            "beta ({:?}) must be >= 0 and the learning rate ({}) > 0",
            config.beta, config.lr
        )));
    }
    let dev = device(config)?;
    let native = config.engine == TrainEngine::Native && dev.is_cpu();

    // Initial weights and the position normalization.
    let (weights, (centre, scale)) = match init {
        Init::Scratch => (
            Weights::kaiming(spec, config.seed),
            position_normalization(&data.train),
        ),
        Init::Model(m) => {
            let mut same = m.spec.clone();
            same.input_width = spec.input_width;
            same.input_height = spec.input_height;
            if &same != spec {
                return Err(TrainError::Config(
                    "the --init model has a different architecture than the one being trained"
                        .into(),
                ));
            }
            (
                m.weights.clone(),
                (m.meta.position_centre, m.meta.position_scale),
            )
        }
        Init::Trunk(t) => {
            let mut w = Weights::kaiming(spec, config.seed);
            t.apply(spec, &mut w)?;
            (w, position_normalization(&data.train))
        }
    };
    let mut net = Net::new(spec, &weights, &dev, DType::F32)?;
    let head_only = config.mode == Mode::Head;
    let vars = net.trainable(head_only);

    let labels = |samples: &[Sample]| -> Result<(Tensor, Tensor), TrainError> {
        let mut p = Vec::with_capacity(samples.len() * 3);
        let mut q = Vec::with_capacity(samples.len() * 4);
        for s in samples {
            for (x, c) in s.pose.position.iter().zip(centre) {
                p.push(((x - c as f64) / scale as f64) as f32);
            }
            // The w ≥ 0 hemisphere. A quaternion head compares it as it is (a sign-invariant
            // loss and the hemisphere of the mean rotation both did worse on the Atrium); the
            // columns head's loss compares matrices, the same for q and −q (README, "rotation
            // head").
            q.extend(quaternion_label(&s.pose.orientation));
        }
        Ok((
            Tensor::from_vec(p, (samples.len(), 3), &dev)?,
            Tensor::from_vec(q, (samples.len(), 4), &dev)?,
        ))
    };
    let (train_p, train_q) = labels(&data.train)?;
    let (val_p, val_q) = labels(&data.val)?;
    let (train_f, val_f) = if head_only {
        (
            Some(features(&net, &data.train, config.batch_size, native)?),
            if data.val.is_empty() {
                None
            } else {
                Some(features(&net, &data.val, config.batch_size, native)?)
            },
        )
    } else {
        (None, None)
    };
    let train_split = Split {
        positions: train_p,
        rotations: train_q,
        features: train_f,
    };
    let val_split = Split {
        positions: val_p,
        rotations: val_q,
        features: val_f,
    };

    let n = data.train.len();
    let batch_size = config.batch_size.min(n);
    let batches_per_epoch = config.batches_per_epoch(n);
    let rendered = data.train.iter().filter(|s| s.rendered).count();
    let fingerprint = Fingerprint {
        mode: config.mode,
        input: [spec.input_width, spec.input_height],
        seed: config.seed,
        train_images: n,
        val_images: data.val.len(),
        position_centre: centre,
        position_scale: scale,
        spatial_descriptor: spec.spatial_descriptor(),
        rotation_outputs: spec.rotation_head.out_features,
        augment: data.augment.is_some() && !head_only,
        turn: data.turn.is_some() && !head_only,
        real_share: config.real_share,
        beta: config.beta,
    };

    let mut adam = Adam::new(config.adam);
    // The loss weighting: the paper's fixed β (metres, so β / scale on normalized positions), or
    // learned log-variances.
    let mut learned = config.beta.is_none().then(LearnedWeighting::default);
    let mut history: Vec<EpochRecord> = Vec::new();
    let mut best: Option<(usize, f64, Weights)> = None;
    let mut start_epoch = 1;
    if let Some(path) = config.resume_from() {
        let ck = checkpoint::load(path, &dev)?;
        if ck.fingerprint != fingerprint {
            return Err(TrainError::Checkpoint {
                path: path.to_path_buf(),
                message: format!(
                    "was written by a different run ({:?}), this run is {:?}; delete it or pass another path",
                    ck.fingerprint, fingerprint
                ),
            });
        }
        net.load_weights(&ck.weights)?;
        adam.t = ck.adam_t;
        adam.m = ck.adam_m;
        adam.v = ck.adam_v;
        history = ck.history;
        best = ck.best;
        if learned.is_some() {
            learned = ck.weighting.or(learned);
        }
        start_epoch = ck.epoch + 1;
        tracing::info!(path = %path.display(), epoch = ck.epoch, "resumed from checkpoint");
    }

    let epochs = config.planned_epochs(n);
    let bar = progress_bar(
        config,
        epochs,
        (epochs.saturating_sub(start_epoch - 1)) * batches_per_epoch,
    );
    let mut stop = StopReason::Completed;
    let mut lr = config.lr;
    // The native engine's buffers, reused by every step.
    let mut workspace = native::Workspace::<f32>::new();
    for epoch in start_epoch..=epochs {
        if let Some((best_epoch, _, _)) = &best
            && config.patience.is_some_and(|p| epoch - 1 - best_epoch >= p)
        {
            stop = StopReason::EarlyStopped;
            break;
        }
        let t0 = Instant::now();
        let order = epoch_order(
            &data.train,
            n,
            config.real_share,
            epoch_seed(config.seed, epoch),
        );
        let mut loss_sum = 0.0;
        // Full mode: the next batches are copied and augmented on their own thread while this
        // one trains (the engine leaves part of the cores idle); the same buffers, in the same
        // order, as computing them in the loop.
        std::thread::scope(|scope| -> Result<(), TrainError> {
            let batch_idx = |b: usize| &order[b * batch_size..((b + 1) * batch_size).min(n)];
            let (tx, prefetched) = std::sync::mpsc::sync_channel::<Batch>(1);
            if train_split.features.is_none() {
                scope.spawn(move || {
                    for b in 0..batches_per_epoch {
                        let x = batch_buffer(data, batch_idx(b), epoch, b + 1, config.seed);
                        if tx.send(x).is_err() {
                            break;
                        }
                    }
                });
            }
            // The steps run on a rayon worker thread: the engine's parallel loops then start
            // inside the pool, where the worker runs its share at once instead of handing each
            // loop to a sleeping worker and waiting to be woken, and two trainings of one
            // process (the protocols' plain and augmented models) each keep a worker busy,
            // the idle one stealing the other's loops once its own training is done.
            rayon::scope(|_| -> Result<(), TrainError> {
                let prefetched = prefetched;
                let next_batch = || {
                    prefetched.recv().map_err(|_| {
                        TrainError::Config("the batch preparation thread stopped".into())
                    })
                };
                for b in 0..batches_per_epoch {
                    let idx = batch_idx(b);
                    let progress = (epoch - 1) as f64 + b as f64 / batches_per_epoch as f64;
                    lr = config.schedule.rate(config.lr, progress, epochs);
                    let ids = Tensor::from_vec(
                        idx.iter().map(|&i| i as u32).collect::<Vec<_>>(),
                        idx.len(),
                        &dev,
                    )?;
                    let pos_gt = train_split.positions.index_select(&ids, 0)?;
                    // Full mode: the prepared batch, whose turned views bring their turned labels.
                    let (images, turned) = match train_split.features {
                        Some(_) => (Vec::new(), None),
                        None => {
                            let b = next_batch()?;
                            (b.images, b.rotations)
                        }
                    };
                    let rot_gt = match turned {
                        Some(r) => Tensor::from_vec(r, (idx.len(), 4), &dev)?,
                        None => train_split.rotations.index_select(&ids, 0)?,
                    };
                    let weights = match (&learned, config.beta) {
                        (Some(l), _) => l.weights(),
                        (None, beta) => LossWeights::from(beta.unwrap_or_default() / scale as f64),
                    };
                    let (value, terms, grads, stats) = if native {
                        let pg = pos_gt.flatten_all()?.to_vec1::<f32>()?;
                        let rg = rot_gt.flatten_all()?.to_vec1::<f32>()?;
                        let step = match &train_split.features {
                            Some(f) => {
                                let fb =
                                    f.index_select(&ids, 0)?.flatten_all()?.to_vec1::<f32>()?;
                                native::head_step(&net, &fb, idx.len(), &pg, &rg, weights)?
                            }
                            None => native::train_step_with(
                                &mut workspace,
                                &net,
                                &images,
                                idx.len(),
                                &pg,
                                &rg,
                                weights,
                            )?,
                        };
                        (
                            step.loss as f32,
                            step.terms,
                            StepGrads::Named(step.grads),
                            step.batch_stats,
                        )
                    } else {
                        let (pos, rot, stats) = match &train_split.features {
                            Some(f) => {
                                let (p, r) = net.head(&f.index_select(&ids, 0)?)?;
                                (p, r, Vec::new())
                            }
                            None => {
                                let x = Tensor::from_vec(
                                    images,
                                    (idx.len(), 3, data.height, data.width),
                                    &dev,
                                )?;
                                let fw = net.forward(&x, BnMode::Train)?;
                                (fw.position, fw.rotation, fw.batch_stats)
                            }
                        };
                        let (lp, lq) = posenet_terms(&pos, &rot, &pos_gt, &rot_gt)?;
                        let loss = (lp.affine(weights.position, 0.0)?
                            + lq.affine(weights.rotation, 0.0)?)?;
                        let value = loss.to_dtype(DType::F32)?.to_scalar::<f32>()?;
                        let terms = [
                            lp.to_dtype(DType::F64)?.to_scalar::<f64>()?,
                            lq.to_dtype(DType::F64)?.to_scalar::<f64>()?,
                        ];
                        (value, terms, StepGrads::Candle(loss), stats)
                    };
                    if !value.is_finite() {
                        bar.abandon_with_message(format!("epoch {epoch}: loss is {value}"));
                        return Err(TrainError::NonFinite {
                            epoch,
                            batch: b + 1,
                            value,
                            checkpoint: config.checkpoint.clone().filter(|p| p.exists()),
                        });
                    }
                    loss_sum += match &learned {
                        Some(l) => l.loss(terms[0], terms[1]),
                        None => value as f64,
                    };
                    if let Some(l) = &mut learned {
                        l.step(terms[0], terms[1], WEIGHTING_LR_FACTOR * lr);
                    }
                    match grads {
                        StepGrads::Named(g) => adam.step_named(&vars, &g, lr)?,
                        StepGrads::Candle(loss) => adam.step(&vars, &loss.backward()?, lr)?,
                    }
                    if !stats.is_empty() {
                        net.update_running_stats(&stats, config.bn_momentum)?;
                    }
                    bar.inc(1);
                }
                Ok(())
            })
        })?;
        let train_seconds = t0.elapsed().as_secs_f64();
        let val = if data.val.is_empty() {
            None
        } else {
            Some(validate(
                &net, data, &val_split, centre, scale, config, native,
            )?)
        };
        let record = EpochRecord {
            epoch,
            loss: loss_sum / batches_per_epoch as f64,
            lr,
            val,
            seconds: t0.elapsed().as_secs_f64(),
            images_per_s: (batches_per_epoch * batch_size).min(n) as f64 / train_seconds.max(1e-9),
        };
        bar.set_message(describe(&record, epochs));
        if let Some(v) = &record.val
            && best.as_ref().is_none_or(|(_, s, _)| v.score < *s)
        {
            best = Some((epoch, v.score, net.to_weights()?));
        }
        history.push(record.clone());
        if let Some(path) = &config.checkpoint {
            checkpoint::save(
                path,
                &Checkpoint {
                    fingerprint: fingerprint.clone(),
                    epoch,
                    weights: net.to_weights()?,
                    adam_t: adam.t,
                    adam_m: adam.m.clone(),
                    adam_v: adam.v.clone(),
                    history: history.clone(),
                    best: best.clone(),
                    weighting: learned,
                },
            )?;
        }
        if observer(&record).is_break() {
            stop = StopReason::Cancelled;
            break;
        }
    }
    bar.finish_and_clear();

    let best_epoch = best.as_ref().map(|(e, _, _)| *e);
    if let Some((_, _, w)) = best {
        net.load_weights(&w)?;
    }
    if !head_only && config.precise_bn {
        precise_bn(&mut net, data, batch_size, config.seed, &dev, native)?;
    }
    let weights = net.to_weights()?;
    let last = history.last();
    let kept = best_epoch.and_then(|e| history.iter().find(|r| r.epoch == e));
    let summary = serde_json::json!({
        "trainer": "squeezepose-train",
        "mode": config.mode.as_str(),
        "input": format!("{}x{}", spec.input_width, spec.input_height),
        "epochs_run": last.map_or(0, |r| r.epoch),
        "best_epoch": best_epoch,
        "stop": stop,
        "train_images": n,
        "rendered_images": rendered,
        "val_images": data.val.len(),
        "beta": config.beta,
        "weighting": match &learned {
            Some(l) => serde_json::json!({
                "kind": "learned",
                "s_position": l.s_position,
                "s_rotation": l.s_rotation,
            }),
            None => serde_json::json!({"kind": "fixed", "beta": config.beta}),
        },
        "lr": config.lr,
        "batch_size": batch_size,
        "seed": config.seed,
        "final_loss": last.map(|r| r.loss),
        "val": kept.and_then(|r| r.val),
        "engine": if native { TrainEngine::Native } else { TrainEngine::Candle }.as_str(),
        "init": match init { Init::Scratch => "scratch", Init::Model(_) => "model", Init::Trunk(_) => "squeezenet" },
    });
    let meta = ModelMeta {
        resize: data.resize,
        position_centre: centre,
        position_scale: scale,
        environment: config.environment.clone(),
        version: config.version.clone(),
        training_summary: summary.to_string(),
    };
    Ok(TrainOutcome {
        spec: spec.clone(),
        weights,
        meta,
        history,
        best_epoch,
        stop,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The learned weighting's log-variances move at this multiple of the network's learning rate (they
/// must travel a few units within a run of a few hundred steps).
const WEIGHTING_LR_FACTOR: f64 = 10.0;

/// The samples of one epoch, shuffled: every sample once, or (with `real_share` above the real
/// images' own share) real images repeated in place of rendered ones until they make up
/// `real_share` of the `n` slots.
fn epoch_order(samples: &[Sample], n: usize, real_share: f64, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let real: Vec<usize> = (0..n).filter(|&i| !samples[i].rendered).collect();
    let mut order: Vec<usize> = (0..n).collect();
    let share = real_share.clamp(0.0, 1.0);
    let want = (share * n as f64).round() as usize;
    if real.is_empty() || real.len() >= want {
        order.shuffle(&mut rng);
        return order;
    }
    let mut rendered: Vec<usize> = (0..n).filter(|&i| samples[i].rendered).collect();
    rendered.shuffle(&mut rng);
    let mut picked: Vec<usize> = (0..want).map(|k| real[k % real.len()]).collect();
    picked.extend_from_slice(&rendered[..n - want]);
    picked.shuffle(&mut rng);
    picked
}

fn epoch_seed(seed: u64, epoch: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(epoch as u64)
}

fn progress_bar(config: &TrainConfig, epochs: usize, steps: usize) -> ProgressBar {
    if !config.progress {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::with_draw_target(Some(steps as u64), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {percent:>3}% ETA {eta} {msg}",
        )
        .expect("valid template"),
    );
    bar.set_message(format!("epoch 1/{epochs}"));
    bar
}

fn describe(r: &EpochRecord, epochs: usize) -> String {
    let mut s = format!("epoch {}/{epochs} loss {:.4}", r.epoch, r.loss);
    if let Some(v) = &r.val {
        s += &format!(" val {:.3} m {:.2}°", v.position_m, v.rotation_deg);
    }
    s
}

/// The gradients of one step: by name (native engine) or through candle's autograd from the loss.
enum StepGrads {
    Named(native::Grads),
    Candle(Tensor),
}

/// One prepared training batch: the images, and the rotation labels when views were turned.
struct Batch {
    /// `[n, 3, H, W]`, augmented.
    images: Vec<f32>,
    /// `[n, 4]` canonical quaternions (w, x, y, z) of the turned batch; `None` when nothing was
    /// turned (the labels are the samples').
    rotations: Option<Vec<f32>>,
}

/// The samples `idx` as one batch: turned ([`TrainData::turn`], labels with them), then augmented.
fn batch_buffer(data: &TrainData, idx: &[usize], epoch: usize, batch: usize, seed: u64) -> Batch {
    let len = 3 * data.width * data.height;
    let mut buf = vec![0.0f32; idx.len() * len];
    // One seed per batch for its turns and its photometric augmentation.
    let batch_seed = epoch_seed(seed, epoch)
        .wrapping_mul(31)
        .wrapping_add(batch as u64);
    let mut labels = Vec::with_capacity(4 * idx.len());
    let mut turned_any = false;
    for (k, (&i, out)) in idx.iter().zip(buf.chunks_mut(len)).enumerate() {
        let s = &data.train[i];
        let turn = match (&data.turn, &s.intrinsics) {
            (Some(t), Some(ki)) => t
                .draw(ki, data.height, batch_seed, k as u64)
                .map(|r| (r, ki)),
            _ => None,
        };
        let q = match turn {
            Some((r, ki)) => {
                crate::turn::warp(&s.image, out, data.width, data.height, ki, &r);
                turned_any = true;
                crate::turn::turned_orientation(&s.pose.orientation, &r)
            }
            None => {
                out.copy_from_slice(&s.image);
                s.pose.orientation
            }
        };
        labels.extend(quaternion_label(&q));
    }
    if let Some(aug) = &data.augment {
        let rendered: Vec<bool> = idx.iter().map(|&i| data.train[i].rendered).collect();
        let ctx = AugmentContext {
            n: idx.len(),
            width: data.width,
            height: data.height,
            epoch,
            batch,
            seed: batch_seed,
        };
        aug.augment(&mut buf, &rendered, &ctx);
    }
    Batch {
        images: buf,
        rotations: turned_any.then_some(labels),
    }
}

/// A rotation label as the training split stores them: canonical (w ≥ 0) `[w, x, y, z]`.
fn quaternion_label(q: &nalgebra::UnitQuaternion<f64>) -> [f32; 4] {
    let o = squeezepose_geom::pose::canonical(*q);
    [o.w as f32, o.i as f32, o.j as f32, o.k as f32]
}

fn images_buffer(samples: &[Sample]) -> Vec<f32> {
    let mut buf = Vec::with_capacity(samples.iter().map(|s| s.image.len()).sum());
    for s in samples {
        buf.extend_from_slice(&s.image);
    }
    buf
}

fn images_tensor(
    samples: &[Sample],
    dev: &Device,
    width: usize,
    height: usize,
) -> Result<Tensor, TrainError> {
    Ok(Tensor::from_vec(
        images_buffer(samples),
        (samples.len(), 3, height, width),
        dev,
    )?)
}

/// Cached trunk features `[N, C]` of `samples` (inference-mode BatchNorm), by the native engine or
/// candle.
fn features(
    net: &Net,
    samples: &[Sample],
    chunk: usize,
    native: bool,
) -> Result<Tensor, TrainError> {
    let (w, h) = (net.spec().input_width, net.spec().input_height);
    let mut parts = Vec::new();
    let mut ws = native::Workspace::new();
    for c in samples.chunks(chunk.max(1)) {
        parts.push(if native {
            native::trunk_features_with(&mut ws, net, &images_buffer(c), c.len())?
                .to_device(net.device())?
        } else {
            net.trunk_features(&images_tensor(c, net.device(), w, h)?)?
        });
    }
    Ok(Tensor::cat(&parts, 0)?)
}

/// One network output in world units: a position and a unit quaternion (w, x, y, z).
pub(crate) type WorldPose = ([f64; 3], [f64; 4]);

/// Network outputs in world units for `samples` (inference mode): positions and unit quaternions.
pub(crate) fn predict_world(
    net: &Net,
    samples: &[Sample],
    cached: Option<&Tensor>,
    centre: [f32; 3],
    scale: f32,
    chunk: usize,
    native: bool,
) -> Result<Vec<WorldPose>, TrainError> {
    let (w, h) = (net.spec().input_width, net.spec().input_height);
    let output = net.spec().rotation_output();
    let width = output.width();
    let mut out = Vec::with_capacity(samples.len());
    let mut ws = native::Workspace::new();
    for (k, c) in samples.chunks(chunk.max(1)).enumerate() {
        let (p, r) = match cached {
            Some(f) if native => {
                let fb = f
                    .narrow(0, k * chunk, c.len())?
                    .flatten_all()?
                    .to_vec1::<f32>()?;
                let (p, r) = native::head_forward(net, &fb, c.len())?;
                (
                    Tensor::from_vec(p, (c.len(), 3), &Device::Cpu)?,
                    Tensor::from_vec(r, (c.len(), width), &Device::Cpu)?,
                )
            }
            Some(f) => net.head(&f.narrow(0, k * chunk, c.len())?)?,
            None if native => {
                let fw = native::forward_with(
                    &mut ws,
                    net,
                    &images_buffer(c),
                    c.len(),
                    BnMode::Inference,
                )?;
                (
                    Tensor::from_vec(fw.position, (c.len(), 3), &Device::Cpu)?,
                    Tensor::from_vec(fw.rotation, (c.len(), width), &Device::Cpu)?,
                )
            }
            None => {
                let fw = net.forward(&images_tensor(c, net.device(), w, h)?, BnMode::Inference)?;
                (fw.position, fw.rotation)
            }
        };
        let p = p.to_dtype(DType::F64)?.to_vec2::<f64>()?;
        let r = r.to_dtype(DType::F64)?.to_vec2::<f64>()?;
        for (p, r) in p.into_iter().zip(r) {
            let pos = [0, 1, 2].map(|i| centre[i] as f64 + scale as f64 * p[i]);
            out.push((pos, rotation_of(output, &r)));
        }
    }
    Ok(out)
}

/// The unit quaternion (w, x, y, z) the rotation head's raw outputs `r` give, as the ONNX graph
/// computes it (identity for degenerate columns, which the graph cannot give a rotation either).
fn rotation_of(output: RotationOutput, r: &[f64]) -> [f64; 4] {
    match output {
        RotationOutput::Quaternion => {
            let norm = r.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            [r[0] / norm, r[1] / norm, r[2] / norm, r[3] / norm]
        }
        RotationOutput::Columns => {
            squeezepose_geom::rotation_from_columns([r[0], r[1], r[2]], [r[3], r[4], r[5]])
                .map_or([1.0, 0.0, 0.0, 0.0], |q| [q.w, q.i, q.j, q.k])
        }
    }
}

fn validate(
    net: &Net,
    data: &TrainData,
    split: &Split,
    centre: [f32; 3],
    scale: f32,
    config: &TrainConfig,
    native: bool,
) -> Result<ValMetrics, TrainError> {
    let preds = predict_world(
        net,
        &data.val,
        split.features.as_ref(),
        centre,
        scale,
        config.batch_size,
        native,
    )?;
    let mut errors = Vec::with_capacity(preds.len());
    let mut score = 0.0;
    for (s, (p, q)) in data.val.iter().zip(&preds) {
        let est = crate::eval::pose_from(*p, *q);
        errors.push(PoseError::between(&est, &s.pose));
        let t = s.pose.position;
        let o = s.pose.orientation;
        // The columns head has no hemisphere: compare its rotation in the label's sign.
        let q = &match net.spec().rotation_output() {
            RotationOutput::Columns if q[0] * o.w + q[1] * o.i + q[2] * o.j + q[3] * o.k < 0.0 => {
                q.map(|v| -v)
            }
            _ => *q,
        };
        score += match config.beta {
            Some(beta) => posenet_loss_one(*p, *q, [t.x, t.y, t.z], [o.w, o.i, o.j, o.k], beta),
            // Scale-free: positions in units of the training split's scale, β = 1.
            None => {
                let n = |v: [f64; 3]| [0, 1, 2].map(|i| (v[i] - centre[i] as f64) / scale as f64);
                posenet_loss_one(n(*p), *q, n([t.x, t.y, t.z]), [o.w, o.i, o.j, o.k], 1.0)
            }
        };
    }
    let summary = ErrorSummary::of(&errors);
    Ok(ValMetrics {
        position_m: summary.position_error_m.mean,
        position_median_m: summary.position_error_m.median,
        rotation_deg: summary.rotation_error_deg.mean,
        rotation_median_deg: summary.rotation_error_deg.median,
        score: score / preds.len().max(1) as f64,
    })
}

/// Recomputes the BatchNorm statistics as the average of batch statistics over the training set
/// (training-mode forward passes with the final weights, no augmentation).
fn precise_bn(
    net: &mut Net,
    data: &TrainData,
    batch_size: usize,
    seed: u64,
    dev: &Device,
    native: bool,
) -> Result<(), TrainError> {
    let mut sums: Vec<BatchStat> = Vec::new();
    let mut ws = native::Workspace::new();
    let mut count = 0usize;
    // Batches drawn in a shuffled order, as training draws them: a survey's images come in flight
    // order, so consecutive ones see one part of the scene, and averaging their batches' variances
    // would leave out the variance between parts (Atrium seed 1: plain model 2.62 m / 10.8° on
    // its own training flight with batches in file order; README).
    let mut order: Vec<usize> = (0..data.train.len()).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15));
    for ids in order.chunks(batch_size.max(2)) {
        if ids.len() < 2 {
            continue;
        }
        let chunk: Vec<Sample> = ids.iter().map(|&i| data.train[i].clone()).collect();
        let chunk = chunk.as_slice();
        let batch_stats = if native {
            native::forward_with(
                &mut ws,
                net,
                &images_buffer(chunk),
                chunk.len(),
                BnMode::Train,
            )?
            .batch_stats
        } else {
            let x = images_tensor(chunk, dev, data.width, data.height)?;
            net.forward(&x, BnMode::Train)?.batch_stats
        };
        if sums.is_empty() {
            sums = batch_stats;
        } else {
            for (acc, s) in sums.iter_mut().zip(batch_stats) {
                acc.mean = (&acc.mean + &s.mean)?;
                acc.var = (&acc.var + &s.var)?;
            }
        }
        count += 1;
    }
    if count == 0 {
        return Ok(());
    }
    for s in &mut sums {
        s.mean = s.mean.affine(1.0 / count as f64, 0.0)?;
        s.var = s.var.affine(1.0 / count as f64, 0.0)?;
    }
    net.set_running_stats(&sums)
}

#[cfg(test)]
mod tests {
    use squeezepose_geom::Pose;
    use squeezepose_model::{Preprocessor, ResizePolicy};

    use super::*;
    use crate::turn::ViewTurn;

    fn data(turn: Option<ViewTurn>) -> TrainData {
        let pre = Preprocessor::new(16, 12, ResizePolicy::CoverCenterCrop);
        let mut samples = crate::bench::synthetic_samples(16, 12, 8, 3);
        // Half the images have a camera, half none (those are never turned).
        for s in samples.iter_mut().step_by(2) {
            s.intrinsics = Some([14.0, 14.0, 8.0, 6.0]);
        }
        let mut d = TrainData::split(&pre, samples, None, 0.0, 1).unwrap();
        d.turn = turn;
        d
    }

    #[test]
    fn turned_batches_bring_turned_labels_and_the_rest_stays() {
        let idx: Vec<usize> = (0..8).collect();
        let plain = batch_buffer(&data(None), &idx, 1, 1, 5);
        assert!(plain.rotations.is_none());
        let d = data(Some(ViewTurn {
            probability: 1.0,
            ..ViewTurn::default()
        }));
        let turned = batch_buffer(&d, &idx, 1, 1, 5);
        assert_eq!(plain.images.len(), turned.images.len());
        let labels = turned.rotations.expect("turned labels");
        let len = d.train[0].image.len();
        let fov = 2.0 * (12.0f64 / 28.0).atan();
        for (k, s) in d.train.iter().enumerate() {
            let q = &labels[4 * k..4 * k + 4];
            let label = Pose::new(
                s.pose.position,
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    q[0] as f64,
                    q[1] as f64,
                    q[2] as f64,
                    q[3] as f64,
                )),
            );
            let angle = label.orientation.angle_to(&s.pose.orientation);
            let same_image = turned.images[k * len..(k + 1) * len] == s.image[..];
            if s.intrinsics.is_some() {
                assert!(
                    angle > 1e-4 && angle <= 3f64.sqrt() * fov / 6.0 + 1e-4,
                    "{angle}"
                );
                assert!(!same_image, "image {k} was turned");
            } else {
                assert!(angle < 1e-5, "{angle}");
                assert!(same_image, "image {k} has no camera and stays");
            }
        }
    }
}
