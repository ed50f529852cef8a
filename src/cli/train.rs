//! `squeezepose train`: train SqueezePoseNet on a posed dataset (DESIGN §5, §9), write the ONNX
//! model, and optionally evaluate it on a test set (JSON report and plots).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use squeezepose_dataset::LoadOptions;
use squeezepose_model::{ModelSpec, Preprocessor, ResizePolicy};
use squeezepose_train::{Init, Mode, TrainConfig, TrainData, load_init, load_samples};

/// Flags of `squeezepose train`.
#[derive(Debug, Args)]
pub(crate) struct TrainArgs {
    /// Training dataset (COLMAP folder, Cambridge dataset_*.txt or 7-Scenes sequence).
    #[arg(long = "train", env = "SQUEEZEPOSE_TRAIN_SET")]
    train: PathBuf,
    /// Validation dataset; without it, --val-fraction of the training images are held out.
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
    /// Pose sampler of the rendered views: perturb (around the training poses), volume (above the
    /// mesh) or trajectory (the training poses).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_SAMPLER", default_value = "perturb", value_parser = ["perturb", "volume", "trajectory"])]
    sampler: String,
    /// Camera of the rendered views, `fx,fy,cx,cy,width,height` or a DATASET (default: the training
    /// set's first camera).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_CAMERA")]
    camera: Option<String>,
    /// Photometric augmentation (exposure, white balance, gamma, blur, noise, JPEG) of every training
    /// batch, on the fly (full mode).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_AUGMENT")]
    augment: bool,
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
    /// Maximum number of epochs.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_EPOCHS", default_value_t = 60)]
    epochs: usize,
    /// β of the PoseNet loss (metres per unit of quaternion distance).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_BETA", default_value_t = 500.0)]
    beta: f64,
    /// Network input size WxH.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_INPUT", default_value = "160x120", value_parser = parse_size)]
    input: (usize, usize),
    /// Seed of initialization, validation split and batch order.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_SEED", default_value_t = 42)]
    seed: u64,
    /// Images per mini-batch.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_BATCH_SIZE", default_value_t = 32)]
    batch_size: usize,
    /// Base learning rate (Adam; cosine schedule with one warm-up epoch).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_LR", default_value_t = 1e-3)]
    lr: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_WEIGHT_DECAY", default_value_t = 0.0)]
    weight_decay: f64,
    /// Share of the training images held out for validation when --val is not given (0: none).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_VAL_FRACTION", default_value_t = 0.1)]
    val_fraction: f64,
    /// Early stopping: epochs without a better validation score (0: never stop early).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN_PATIENCE", default_value_t = 20)]
    patience: usize,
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
    let (w, h) = args.input;
    let spec = ModelSpec::squeezenet11(w, h);
    spec.validate()
        .map_err(anyhow::Error::msg)
        .context("--input")?;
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
    let mut data = TrainData::split(&pre, train_samples, val, args.val_fraction, args.seed)?;
    for path in &args.rendered {
        let (_, samples) = load(path, "rendered")?;
        data.add_train(samples.into_iter().map(|s| squeezepose_train::Sample {
            rendered: true,
            ..s
        }));
    }
    if let (Some(scene), Some(count)) = (&args.scene, args.render) {
        let samples = render_views(&args, scene, count, &train_ds, &pre)?;
        eprintln!("rendered {} views from {}", samples.len(), scene.display());
        data.add_train(samples);
    }
    if args.augment {
        if args.mode == Mode::Head {
            anyhow::bail!(
                "--augment needs --mode full (head mode caches trunk features once per image)"
            );
        }
        data.augment = Some(std::sync::Arc::new(Photometric {
            config: squeezepose_render::PhotometricConfig::default(),
            pre,
        }));
    }
    eprintln!(
        "training on {} images ({} validation), {}x{}, mode {}",
        data.train.len(),
        data.val.len(),
        w,
        h,
        args.mode.as_str()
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
    let config = TrainConfig {
        mode: args.mode,
        epochs: args.epochs,
        batch_size: args.batch_size,
        beta: args.beta,
        lr: args.lr,
        adam: squeezepose_train::AdamConfig {
            weight_decay: args.weight_decay,
            ..Default::default()
        },
        seed: args.seed,
        patience: (args.patience > 0).then_some(args.patience),
        checkpoint: Some(
            args.checkpoint
                .clone()
                .unwrap_or_else(|| args.out.with_extension("ckpt")),
        ),
        resume: !args.no_resume,
        progress: !args.quiet,
        environment: args.environment.clone(),
        version: args.model_version.clone(),
        ..TrainConfig::default()
    };
    let outcome = squeezepose_train::train(&spec, &config, &data, &init)?;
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

/// Renders `count` views of the scene at poses drawn by `--sampler`, preprocessed like the real
/// images and marked rendered.
fn render_views(
    args: &TrainArgs,
    scene_path: &std::path::Path,
    count: usize,
    train: &squeezepose_dataset::Dataset,
    pre: &Preprocessor,
) -> anyhow::Result<Vec<squeezepose_train::Sample>> {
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
    // Render no larger than twice the network input (distortion-free cameras only).
    let camera = if camera.has_distortion() {
        camera
    } else {
        let f = (2.0 * pre.width as f64 / camera.width as f64).min(1.0);
        let (fx, fy) = camera.focal();
        let (cx, cy) = camera.principal_point();
        squeezepose_geom::Camera::pinhole(
            fx * f,
            fy * f,
            cx * f,
            cy * f,
            ((camera.width as f64 * f).round() as u32).max(1),
            ((camera.height as f64 * f).round() as u32).max(1),
        )
    };
    let sampler = match args.sampler.as_str() {
        "volume" => Sampler::Volume(VolumeConfig::default()),
        "trajectory" => Sampler::Trajectory,
        _ => Sampler::Perturb(PerturbConfig::default()),
    };
    let training: Vec<_> = train.images.iter().map(|i| i.pose).collect();
    let poses = sampler.sample(&scene, &camera, &training, count, args.seed)?;
    let renderer = squeezepose_render::Renderer::new(
        &scene,
        &camera,
        &squeezepose_render::RenderOptions::default(),
    )?;
    let images = renderer.render_all(&poses);
    poses
        .iter()
        .zip(images)
        .enumerate()
        .map(|(i, (pose, img))| {
            let (width, height) = img.dimensions();
            let rgb = squeezepose_model::RgbImage {
                width,
                height,
                data: img.into_raw(),
            };
            Ok::<_, anyhow::Error>(squeezepose_train::Sample {
                name: format!("rendered_{i:05}"),
                image: pre.run_rgb(&rgb)?,
                pose: *pose,
                rendered: true,
            })
        })
        .collect()
}

/// Photometric augmentation of training batches with `crates/render`'s augmenter.
struct Photometric {
    config: squeezepose_render::PhotometricConfig,
    pre: Preprocessor,
}

impl squeezepose_train::Augment for Photometric {
    fn augment(
        &self,
        batch: &mut [f32],
        _rendered: &[bool],
        ctx: &squeezepose_train::AugmentContext,
    ) {
        let len = 3 * ctx.width * ctx.height;
        for (i, slot) in batch.chunks_exact_mut(len).enumerate() {
            let rgb = squeezepose_train::data::tensor_to_rgb(slot, ctx.width, ctx.height);
            let Some(img) = squeezepose_render::RgbImage::from_raw(rgb.width, rgb.height, rgb.data)
            else {
                continue;
            };
            let params =
                squeezepose_render::PhotometricParams::for_view(&self.config, ctx.seed, i as u64);
            let out = params.apply(&img);
            let rgb = squeezepose_model::RgbImage {
                width: out.width(),
                height: out.height(),
                data: out.into_raw(),
            };
            if let Ok(t) = self.pre.run_rgb(&rgb) {
                slot.copy_from_slice(&t);
            }
        }
    }
}
