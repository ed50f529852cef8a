//! `squeezepose render`: render views of a textured mesh at given or sampled poses, writing the
//! images and a COLMAP text model of them (`cameras.txt`, `images.txt`, `points3D.txt`) into
//! `--out`, so the result is itself a DATASET.
//!
//! ```text
//! squeezepose render --scene mesh.obj --camera data/colmap --poses data/colmap --out renders
//! squeezepose render --scene mesh.glb --camera 300,300,160,120,320,240 \
//!     --sampler volume --count 500 --train data/colmap --out renders
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use squeezepose_dataset::{Dataset, LoadOptions as DatasetOptions, PosedImage, colmap};
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::envelope::EnvelopeConfig;
use squeezepose_render::sampler::{PerturbConfig, Sampler, VolumeConfig};
use squeezepose_render::{
    LoadOptions, PhotometricConfig, PhotometricParams, RenderOptions, Renderer, load_scene,
    save_image,
};

/// Arguments of `squeezepose render`.
#[derive(Debug, Args)]
pub(crate) struct RenderArgs {
    /// Textured mesh: .obj (with .mtl and textures beside it), .gltf, .glb or .ply.
    #[arg(long, env = "SQUEEZEPOSE_SCENE")]
    scene: PathBuf,
    /// Camera: `fx,fy,cx,cy,width,height` (pinhole), or a DATASET whose first camera is used
    /// (COLMAP models, distortion included).
    #[arg(long, env = "SQUEEZEPOSE_CAMERA")]
    camera: String,
    /// Render at the poses of this DATASET, keeping each image's name.
    #[arg(long, env = "SQUEEZEPOSE_POSES", conflicts_with = "sampler")]
    poses: Option<PathBuf>,
    /// Sample poses instead: envelope (where the --train flight has no coverage: closer, higher,
    /// oblique), perturb (around --train poses), volume (above the mesh) or trajectory (the --train
    /// poses themselves).
    #[arg(long, value_enum, env = "SQUEEZEPOSE_SAMPLER", requires = "count")]
    sampler: Option<SamplerKind>,
    /// Number of views to sample.
    #[arg(long, env = "SQUEEZEPOSE_COUNT")]
    count: Option<usize>,
    /// Training DATASET whose poses the samplers start from (perturb, trajectory) or derive their
    /// default ranges from (volume).
    #[arg(long, env = "SQUEEZEPOSE_TRAIN")]
    train: Option<PathBuf>,
    /// perturb: standard deviation of the position offset per axis, metres (default: 3 % of the
    /// mesh's largest extent).
    #[arg(long, env = "SQUEEZEPOSE_SIGMA_POSITION")]
    sigma_position: Option<f64>,
    /// perturb: standard deviation of the rotation per axis, degrees.
    #[arg(long, default_value_t = 5.0, env = "SQUEEZEPOSE_SIGMA_ANGLE")]
    sigma_angle: f64,
    /// volume: world x range of camera centres `MIN,MAX` (default: mesh and training extent).
    #[arg(long, value_parser = parse_range, env = "SQUEEZEPOSE_VOLUME_X")]
    x_range: Option<(f64, f64)>,
    /// volume: world y range `MIN,MAX` (default: mesh and training extent).
    #[arg(long, value_parser = parse_range, env = "SQUEEZEPOSE_VOLUME_Y")]
    y_range: Option<(f64, f64)>,
    /// volume: altitude (world z, z up) range `MIN,MAX` (default: training minimum to well above
    /// the training maximum); envelope: altitude above the surface under the camera (default:
    /// derived from the training flight and the mesh).
    #[arg(long, value_parser = parse_range, env = "SQUEEZEPOSE_ALTITUDE")]
    altitude: Option<(f64, f64)>,
    /// volume: pitch below the horizon `MIN,MAX` in degrees (0 horizontal, 90 nadir).
    #[arg(long, value_parser = parse_range, default_value = "0,90", env = "SQUEEZEPOSE_PITCH")]
    pitch: (f64, f64),
    /// envelope: tilt of the optical axis from nadir `MIN,MAX` in degrees (0 nadir, 90 horizontal;
    /// default: the training flight's widened by 50°).
    #[arg(long, value_parser = parse_range, env = "SQUEEZEPOSE_TILT")]
    tilt: Option<(f64, f64)>,
    /// envelope: largest heading offset from the heading of the training camera nearest to the
    /// view (where it looks or stands), degrees (180: any).
    #[arg(long, default_value_t = 45.0, env = "SQUEEZEPOSE_HEADING_SPREAD")]
    heading_spread: f64,
    /// volume, envelope: least share of the image that must show the mesh (volume: default 0.5;
    /// envelope: 0.5, or less when the training views themselves see less).
    #[arg(long, env = "SQUEEZEPOSE_MIN_COVERAGE")]
    min_coverage: Option<f64>,
    /// Seed of the samplers and of --augment.
    #[arg(long, default_value_t = 0, env = "SQUEEZEPOSE_SEED")]
    seed: u64,
    /// Output folder: images under `images/`, the COLMAP model at its top.
    #[arg(long, env = "SQUEEZEPOSE_OUT")]
    out: PathBuf,
    /// Image format of sampled views (with --poses, a name's own .png/.jpg extension wins).
    #[arg(long, value_enum, default_value_t = ImageFormat::Png, env = "SQUEEZEPOSE_IMAGE_FORMAT")]
    format: ImageFormat,
    /// JPEG quality, 1–100.
    #[arg(long, default_value_t = 92, env = "SQUEEZEPOSE_JPEG_QUALITY")]
    jpeg_quality: u8,
    /// Render missing textures (and material libraries) grey instead of failing.
    #[arg(long, env = "SQUEEZEPOSE_ALLOW_MISSING_TEXTURES")]
    allow_missing_textures: bool,
    /// Background colour `R,G,B` (0–255).
    #[arg(long, value_parser = parse_rgb, default_value = "0,0,0", env = "SQUEEZEPOSE_BACKGROUND")]
    background: [u8; 3],
    /// Supersampling factor per axis (1 = off).
    #[arg(long, default_value_t = 1, env = "SQUEEZEPOSE_SUPERSAMPLE")]
    supersample: u32,
    /// Apply seeded photometric augmentation (exposure, white balance, gamma, blur, noise, JPEG).
    #[arg(long, env = "SQUEEZEPOSE_AUGMENT")]
    augment: bool,
    /// Hide the progress bar.
    #[arg(long, env = "SQUEEZEPOSE_QUIET")]
    quiet: bool,
}

/// `--sampler` values.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum SamplerKind {
    /// Where the training flight has no coverage (closer, higher, oblique).
    Envelope,
    /// Jitter around the training poses.
    Perturb,
    /// Cameras in a box above the mesh, aimed at it.
    Volume,
    /// The training poses themselves.
    Trajectory,
}

/// `--format` values.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum ImageFormat {
    /// Lossless PNG.
    Png,
    /// JPEG at --jpeg-quality.
    Jpeg,
}

pub(crate) fn parse_range(text: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [a, b] = parts.as_slice() else {
        return Err(format!("expected MIN,MAX, got {text:?}"));
    };
    let a: f64 = a.parse().map_err(|_| format!("{a:?} is not a number"))?;
    let b: f64 = b.parse().map_err(|_| format!("{b:?} is not a number"))?;
    if !(a.is_finite() && b.is_finite() && a <= b) {
        return Err(format!("expected finite MIN <= MAX, got {text:?}"));
    }
    Ok((a, b))
}

fn parse_rgb(text: &str) -> Result<[u8; 3], String> {
    let parts: Vec<Result<u8, _>> = text.split(',').map(|p| p.trim().parse::<u8>()).collect();
    match parts.as_slice() {
        [Ok(r), Ok(g), Ok(b)] => Ok([*r, *g, *b]),
        _ => Err(format!("expected R,G,B with values 0-255, got {text:?}")),
    }
}

/// Reads a dataset's poses (image files need not exist); `camera` stands in for missing
/// intrinsics (a Cambridge file alone).
fn load_dataset(path: &Path, camera: Option<Camera>) -> anyhow::Result<Dataset> {
    let opts = DatasetOptions {
        camera,
        require_images: false,
        ..DatasetOptions::default()
    };
    squeezepose_dataset::load(path, &opts)
        .with_context(|| format!("reading dataset {}", path.display()))
}

/// Runs `squeezepose render`.
pub(crate) fn run(args: RenderArgs) -> anyhow::Result<()> {
    let camera = squeezepose_dataset::camera_from_arg(&args.camera).with_context(|| {
        format!(
            "--camera {:?}: an existing dataset or fx,fy,cx,cy,width,height",
            args.camera
        )
    })?;
    let scene = load_scene(
        &args.scene,
        &LoadOptions {
            allow_missing_textures: args.allow_missing_textures,
        },
    )
    .with_context(|| format!("loading scene {}", args.scene.display()))?;
    eprintln!("scene {}: {}", args.scene.display(), scene.stats());

    let ext = match args.format {
        ImageFormat::Png => "png",
        ImageFormat::Jpeg => "jpg",
    };
    // (name, pose) of every view.
    let views: Vec<(String, Pose)> = match (&args.poses, args.sampler) {
        (Some(poses), None) => load_dataset(poses, Some(camera))?
            .images
            .into_iter()
            .map(|im| {
                let lower = im.name.to_ascii_lowercase();
                let name = if [".png", ".jpg", ".jpeg"].iter().any(|e| lower.ends_with(e)) {
                    im.name
                } else {
                    format!("{}.{ext}", im.name)
                };
                (name, im.pose)
            })
            .collect(),
        (None, Some(kind)) => {
            let count = args.count.context("--sampler needs --count")?;
            let training: Vec<Pose> = match &args.train {
                Some(path) => load_dataset(path, Some(camera))?
                    .images
                    .iter()
                    .map(|im| im.pose)
                    .collect(),
                None => Vec::new(),
            };
            let sampler = match kind {
                SamplerKind::Envelope => Sampler::Envelope(EnvelopeConfig {
                    altitude: args.altitude,
                    tilt_deg: args.tilt,
                    heading_spread_deg: args.heading_spread,
                    min_coverage: args.min_coverage,
                    ..EnvelopeConfig::default()
                }),
                SamplerKind::Perturb => Sampler::Perturb(PerturbConfig {
                    sigma_position: args.sigma_position,
                    sigma_angle_deg: args.sigma_angle,
                }),
                SamplerKind::Volume => Sampler::Volume(VolumeConfig {
                    x: args.x_range,
                    y: args.y_range,
                    altitude: args.altitude,
                    pitch_deg: args.pitch,
                    min_coverage: args.min_coverage.unwrap_or(0.5),
                    ..VolumeConfig::default()
                }),
                SamplerKind::Trajectory => Sampler::Trajectory,
            };
            if training.is_empty() && !matches!(kind, SamplerKind::Volume) {
                let name = match kind {
                    SamplerKind::Envelope => "envelope",
                    SamplerKind::Perturb => "perturb",
                    _ => "trajectory",
                };
                bail!("--sampler {name} needs the training poses: pass --train DATASET");
            }
            sampler
                .sample(&scene, &camera, &training, count, args.seed)
                .context("sampling poses")?
                .into_iter()
                .enumerate()
                .map(|(i, pose)| (format!("render_{i:06}.{ext}"), pose))
                .collect()
        }
        (None, None) => bail!("pass --poses DATASET or --sampler S --count N"),
        (Some(_), Some(_)) => bail!("--poses and --sampler exclude each other"),
    };
    if views.is_empty() {
        bail!("no poses to render");
    }
    for (name, _) in &views {
        if !squeezepose_dataset::is_safe_relative_name(name) {
            bail!("image name {name:?} would escape the output folder");
        }
    }

    let images_dir = args.out.join("images");
    std::fs::create_dir_all(&images_dir)
        .with_context(|| format!("creating {}", images_dir.display()))?;
    let options = RenderOptions {
        background: args.background,
        supersample: args.supersample,
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(&scene, &camera, &options)?;
    let poses: Vec<Pose> = views.iter().map(|(_, p)| *p).collect();
    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(views.len() as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} views ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let written = AtomicUsize::new(0);
    let photometric = PhotometricConfig::default();
    renderer.render_each(&poses, |i, image| -> anyhow::Result<()> {
        let image = if args.augment {
            PhotometricParams::for_view(&photometric, args.seed, i as u64).apply(&image)
        } else {
            image
        };
        let path = images_dir.join(&views[i].0);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        save_image(&image, &path, args.jpeg_quality)?;
        written.fetch_add(1, Ordering::Relaxed);
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();

    let dataset = Dataset {
        cameras: [(1, camera)].into_iter().collect(),
        images: views
            .iter()
            .map(|(name, pose)| PosedImage {
                name: name.clone(),
                camera_id: 1,
                pose: *pose,
                path: Some(images_dir.join(name)),
            })
            .collect(),
        ..Dataset::default()
    };
    colmap::write(&args.out, &dataset)
        .with_context(|| format!("writing the COLMAP model to {}", args.out.display()))?;
    println!(
        "rendered {} views ({}x{}) into {}",
        written.load(Ordering::Relaxed),
        camera.width,
        camera.height,
        images_dir.display()
    );
    Ok(())
}
