//! `squeezepose train`: train SqueezePoseNet on a posed dataset (DESIGN §5, §9), write the ONNX
//! model, and optionally evaluate it on a test set (JSON report and plots).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use squeezepose_dataset::LoadOptions;
use squeezepose_model::{Preprocessor, ResizePolicy};
use squeezepose_train::pipeline::rendered_views;
use squeezepose_train::{Init, Mode, Recipe, load_init, load_samples};

/// What the descriptor FC reads (`--descriptor`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum Descriptor {
    /// The last feature map's global average.
    Global,
    /// The last feature map, flattened.
    Spatial,
}

/// Flags of `squeezepose train`.
#[derive(Debug, Args)]
pub(crate) struct TrainArgs {
    /// Training dataset (COLMAP folder, Cambridge dataset_*.txt or 7-Scenes sequence).
    #[arg(long = "train", env = "SQUEEZEPOSE_TRAIN_SET")]
    train: PathBuf,
    /// Validation dataset; without it, --val-fraction of the training images are held out (by
    /// default only from sets of at least 100 images).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_VAL")]
    val: Option<PathBuf>,
    /// Datasets of rendered views (e.g. the output of `squeezepose render`), added to the training
    /// split marked as rendered (never used for validation). Repeatable.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_RENDERED", value_delimiter = ',')]
    rendered: Vec<PathBuf>,
    /// Textured mesh of the environment (.obj, .gltf, .glb, .ply) to render extra training views
    /// from (with --render).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_SCENE", requires = "render")]
    scene: Option<PathBuf>,
    /// Number of views to render from --scene and add to the training split (marked rendered).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_RENDER", requires = "scene")]
    render: Option<usize>,
    /// Pose sampler of the rendered views: envelope (where the training set has no coverage:
    /// closer, higher and oblique views inside an envelope derived from the training poses and the
    /// mesh; printed), perturb (around the training poses), volume (above the mesh) or trajectory
    /// (the training poses).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_SAMPLER", default_value = "envelope", value_parser = ["envelope", "perturb", "volume", "trajectory"])]
    sampler: String,
    /// envelope: altitude above the surface `MIN,MAX` in metres (default: from 0.4 × the lowest
    /// training altitude to near the mesh's top, or for an open scene to the highest training
    /// altitude plus half the scene's extent).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_ALTITUDE", value_parser = super::render::parse_range)]
    altitude: Option<(f64, f64)>,
    /// envelope: tilt of the optical axis from nadir `MIN,MAX` in degrees (0 nadir, 90
    /// horizontal; default: the training flight's range widened by 50° each way).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_TILT", value_parser = super::render::parse_range)]
    tilt: Option<(f64, f64)>,
    /// envelope: largest heading offset from the heading of the training camera nearest to the
    /// view (where it looks or stands), degrees (180: any heading).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_HEADING_SPREAD", default_value_t = 45.0)]
    heading_spread: f64,
    /// Camera of the rendered views, `fx,fy,cx,cy,width,height` or a DATASET (default: the training
    /// set's first camera).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_CAMERA")]
    camera: Option<String>,
    /// Photometric augmentation (exposure, white balance, gamma, blur, noise, JPEG) of every training
    /// batch, real and rendered images alike, on the fly (full mode). On by default; kept for
    /// scripts that pass it.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_AUGMENT", conflicts_with = "no_augment")]
    augment: bool,
    /// Turn the photometric augmentation off.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_NO_AUGMENT")]
    no_augment: bool,
    /// Do not turn training views about their centres. By default half the images of each batch
    /// whose camera is known are pitched, yawed and rolled by up to a sixth of the vertical field
    /// of view each (the image warped by the homography of that turn, the label turned with it),
    /// so the model sees orientations a little beyond the survey's.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_NO_TURN")]
    no_turn: bool,
    /// Test dataset, evaluated with the exported model after training.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_TEST")]
    test: Option<PathBuf>,
    /// Output ONNX model file.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_OUT")]
    out: PathBuf,
    /// Initial weights: a squeezepose model (continue training) or a SqueezeNet 1.0/1.1
    /// classification ONNX (trunk mapped, BatchNorm identity, fresh heads).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_INIT")]
    init: Option<PathBuf>,
    /// `full` trains every layer (BatchNorm in training mode); `head` freezes the trunk and trains
    /// the FC layers on cached features (fast; good with --init from a pretrained SqueezeNet).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_MODE", default_value = "full", value_parser = parse_mode)]
    mode: Mode,
    /// Number of epochs, instead of the recipe's budget of optimizer steps.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_EPOCHS", conflicts_with = "steps")]
    epochs: Option<usize>,
    /// Budget of optimizer steps (mini-batches): as many epochs as that takes (default: the
    /// recipe's 2000, but at least 48 epochs, so that a large set such as many renders beside the
    /// real images is seen often enough, and at most 1000, by which a small set has fit; a budget
    /// given here is taken whole).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_STEPS")]
    steps: Option<usize>,
    /// The paper's fixed β of the PoseNet loss (metres per unit of quaternion distance, e.g. 500;
    /// the rotation head's matrix term equals that distance for small errors). Without it the position/rotation balance is learned from the data (Kendall & Cipolla's
    /// homoscedastic weighting), which suits a scene of any size.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_BETA")]
    beta: Option<f64>,
    /// What the descriptor FC reads: `global` (the last feature map averaged over the image, as
    /// SqueezeNet pools) or `spatial` (the whole map flattened: keeps where features are; its FC
    /// is tied to the input size). Default: the recipe's.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_DESCRIPTOR", value_enum)]
    descriptor: Option<Descriptor>,
    /// Network input size WxH (default: the recipe's).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_INPUT", value_parser = parse_size)]
    input: Option<(usize, usize)>,
    /// Seed of initialization, validation split and batch order.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_SEED", default_value_t = 42)]
    seed: u64,
    /// Images per mini-batch (default: the recipe's).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_BATCH_SIZE")]
    batch_size: Option<usize>,
    /// Base learning rate (Adam; cosine schedule with one warm-up epoch; default: the recipe's).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_LR")]
    lr: Option<f64>,
    /// Decoupled weight decay (AdamW); 0 is plain Adam (default: the recipe's).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_WEIGHT_DECAY")]
    weight_decay: Option<f64>,
    /// Share of the training images held out for validation when --val is not given, from sets of
    /// at least 100 images (default 0: every image trains and the last epoch is kept).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_VAL_FRACTION")]
    val_fraction: Option<f64>,
    /// Early stopping: epochs without a better validation score (0: never stop early; default:
    /// the recipe's).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_PATIENCE")]
    patience: Option<usize>,
    /// Least share of real images among each epoch's samples when rendered views are mixed in
    /// (real images are repeated in place of rendered ones until they make up this share; 0 mixes
    /// them as they come; default: the recipe's).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_REAL_SHARE")]
    real_share: Option<f64>,
    /// How images are brought to the input size.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_RESIZE", default_value = "cover_center_crop", value_parser = parse_policy)]
    resize: ResizePolicy,
    /// Checkpoint file, written after every epoch and resumed from when it exists
    /// (default: OUT with the extension `.ckpt`).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_CHECKPOINT")]
    checkpoint: Option<PathBuf>,
    /// Start afresh even when the checkpoint exists (it is overwritten).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_NO_RESUME")]
    no_resume: bool,
    /// Environment name recorded in the model.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_ENVIRONMENT", default_value = "")]
    environment: String,
    /// Model version label recorded in the model.
    #[arg(
        long = "model-version",
        env = "SQUEEZEPOSE_TRAIN_MODEL_VERSION",
        default_value = "1"
    )]
    model_version: String,
    /// With --test: write the evaluation JSON here.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_JSON", requires = "test")]
    json: Option<PathBuf>,
    /// With --test: write plots (PNG and SVG) into this folder.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_PLOTS", requires = "test")]
    plots: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_QUIET")]
    quiet: bool,
}

pub(crate) fn parse_mode(s: &str) -> Result<Mode, String> {
    Mode::parse(s).ok_or_else(|| format!("unknown mode {s:?} (head or full)"))
}

pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{s:?} is not WxH"))?;
    let w = w
        .trim()
        .parse()
        .map_err(|_| format!("bad width in {s:?}"))?;
    let h = h
        .trim()
        .parse()
        .map_err(|_| format!("bad height in {s:?}"))?;
    Ok((w, h))
}

fn parse_policy(s: &str) -> Result<ResizePolicy, String> {
    ResizePolicy::parse(s)
        .ok_or_else(|| format!("unknown resize policy {s:?} (cover_center_crop or stretch)"))
}

pub(crate) fn run(args: TrainArgs) -> anyhow::Result<()> {
    let mut recipe = Recipe::default();
    let (w, h) = args.input.unwrap_or(recipe.input);
    recipe.input = (w, h);
    recipe.photometric = !args.no_augment;
    if args.no_turn {
        recipe.turn = None;
    }
    if let Some(d) = args.descriptor {
        recipe.spatial_descriptor = d == Descriptor::Spatial;
    }
    let spec = recipe.spec();
    spec.validate()
        .map_err(anyhow::Error::msg)
        .context("--input")?;
    if recipe.photometric && args.mode == Mode::Head {
        if args.augment {
            anyhow::bail!(
                "--augment needs --mode full (head mode caches trunk features once per image)"
            );
        }
        recipe.photometric = false;
    }
    let pre = Preprocessor::new(w as u32, h as u32, args.resize);
    let opts = LoadOptions::default();
    let load = |path: &PathBuf, what: &str| -> anyhow::Result<_> {
        let ds = squeezepose_dataset::load(path, &opts)
            .with_context(|| format!("loading the {what} set {}", path.display()))?;
        for warning in &ds.warnings {
            tracing::warn!(dataset = %path.display(), "{warning}");
        }
        let samples =
            load_samples(&ds, &pre).with_context(|| format!("reading the {what} images"))?;
        Ok((ds, samples))
    };
    let (train_ds, train_samples) = load(&args.train, "training")?;
    let val = match &args.val {
        Some(p) => Some(load(p, "validation")?.1),
        None => None,
    };
    let t = &mut recipe.train;
    t.mode = args.mode;
    t.set_length(args.epochs, args.steps);
    t.batch_size = args.batch_size.unwrap_or(t.batch_size);
    t.beta = args.beta;
    t.lr = args.lr.unwrap_or(t.lr);
    t.adam.weight_decay = args.weight_decay.unwrap_or(t.adam.weight_decay);
    t.seed = args.seed;
    t.real_share = args.real_share.unwrap_or(t.real_share);
    anyhow::ensure!(
        (0.0..=1.0).contains(&t.real_share),
        "--real-share must be within 0–1"
    );
    if let Some(p) = args.patience {
        t.patience = (p > 0).then_some(p);
    }
    t.checkpoint = Some(
        args.checkpoint
            .clone()
            .unwrap_or_else(|| args.out.with_extension("ckpt")),
    );
    t.resume = !args.no_resume;
    t.progress = !args.quiet;
    t.environment = args.environment.clone();
    t.version = args.model_version.clone();
    let mut rendered = Vec::new();
    for path in &args.rendered {
        let (_, samples) = load(path, "rendered")?;
        rendered.extend(samples.into_iter().map(|s| squeezepose_train::Sample {
            rendered: true,
            ..s
        }));
    }
    if let (Some(scene), Some(count)) = (&args.scene, args.render) {
        let samples = render_views(&args, scene, count, &train_ds, &pre)?;
        eprintln!("rendered {} views from {}", samples.len(), scene.display());
        rendered.extend(samples);
    }
    let data = recipe.data(&pre, train_samples, val, rendered, args.val_fraction)?;
    eprintln!(
        "training on {} images ({} validation), {}x{}, mode {}, {}",
        data.train.len(),
        data.val.len(),
        w,
        h,
        args.mode.as_str(),
        match args.beta {
            Some(b) => format!("fixed β {b}"),
            None => "learned weighting".into(),
        }
    );
    let init = match &args.init {
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            let init =
                load_init(&bytes, &spec).with_context(|| format!("--init {}", p.display()))?;
            if let Init::Trunk(t) = &init {
                eprintln!(
                    "initialized {} trunk convolutions from {} ({} unmapped)",
                    t.mapped.len(),
                    p.display(),
                    t.unmapped.len()
                );
            }
            init
        }
        None => Init::Scratch,
    };
    if let Some(ck) = recipe.train.resume_from() {
        eprintln!(
            "resuming from the checkpoint {} (--no-resume starts afresh)",
            ck.display()
        );
    }
    let outcome = squeezepose_train::train(&spec, &recipe.train, &data, &init)?;
    let bytes = outcome.to_onnx()?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, &bytes).with_context(|| format!("writing {}", args.out.display()))?;
    let last = outcome.history.last();
    eprintln!(
        "{} epochs in {:.1} s ({:?}); wrote {}",
        last.map_or(0, |r| r.epoch),
        outcome.seconds,
        outcome.stop,
        args.out.display()
    );
    if let Some(v) = outcome.best_val() {
        eprintln!(
            "validation (epoch {}): position {:.3} m mean / {:.3} m median, rotation {:.2}° mean / {:.2}° median",
            outcome.best_epoch.unwrap_or(0),
            v.position_m,
            v.position_median_m,
            v.rotation_deg,
            v.rotation_median_deg
        );
    }
    if let Some(test) = &args.test {
        let train_positions: Vec<_> = train_ds.images.iter().map(|i| i.pose.position).collect();
        super::eval::evaluate_and_report(
            &args.out,
            test,
            args.json.as_deref(),
            args.plots.as_deref(),
            &train_positions,
        )?;
    }
    Ok(())
}

/// Renders `count` views of the scene at poses drawn by `--sampler` (the envelope it used is
/// printed), preprocessed like the real images and marked rendered.
fn render_views(
    args: &TrainArgs,
    scene_path: &std::path::Path,
    count: usize,
    train: &squeezepose_dataset::Dataset,
    pre: &Preprocessor,
) -> anyhow::Result<Vec<squeezepose_train::Sample>> {
    use squeezepose_render::envelope::EnvelopeConfig;
    use squeezepose_render::sampler::{PerturbConfig, Sampler, VolumeConfig};
    let scene = squeezepose_render::load_scene(scene_path, &Default::default())
        .with_context(|| format!("loading {}", scene_path.display()))?;
    let camera = match &args.camera {
        Some(arg) => match squeezepose_dataset::load(
            arg.as_ref(),
            &LoadOptions {
                require_images: false,
                ..Default::default()
            },
        ) {
            Ok(ds) => *ds
                .cameras
                .values()
                .next()
                .context("--camera dataset has no cameras")?,
            Err(_) => squeezepose_dataset::camera_from_arg(arg).context("--camera")?,
        },
        None => *train.cameras.values().next().context(
            "the training set has no camera intrinsics; pass --camera fx,fy,cx,cy,width,height",
        )?,
    };
    let sampler = match args.sampler.as_str() {
        "volume" => Sampler::Volume(VolumeConfig::default()),
        "trajectory" => Sampler::Trajectory,
        "perturb" => Sampler::Perturb(PerturbConfig::default()),
        _ => Sampler::Envelope(EnvelopeConfig {
            altitude: args.altitude,
            tilt_deg: args.tilt,
            heading_spread_deg: args.heading_spread,
            ..EnvelopeConfig::default()
        }),
    };
    let training: Vec<_> = train.images.iter().map(|i| i.pose).collect();
    let (samples, envelope) =
        rendered_views(&scene, &camera, &training, &sampler, count, args.seed, pre)?;
    if let Some(e) = envelope {
        eprintln!("envelope: {e}");
    }
    Ok(samples)
}
