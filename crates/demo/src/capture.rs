//! "Real" images of the generated environment: rendered views with camera effects (exposure, white
//! balance, blur, noise, JPEG), stored as COLMAP datasets.

use std::path::Path;

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use squeezepose_dataset::{Dataset, PosedImage, colmap};
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::{
    PhotometricConfig, PhotometricParams, RenderOptions, Renderer, Scene, save_image,
};

/// The demo's camera: 320 × 240 pixels, about 63° horizontal field of view.
pub fn demo_camera() -> Camera {
    Camera::pinhole(260.0, 260.0, 160.0, 120.0, 320, 240)
}

/// Camera effects of the "real" flights: milder than training augmentation, but always present.
pub fn camera_effects() -> PhotometricConfig {
    PhotometricConfig {
        exposure_stops: 0.35,
        white_balance: 0.06,
        gamma_max: 1.1,
        blur_probability: 0.4,
        blur_sigma_max: 0.9,
        noise_sigma_max: 3.0,
        jpeg_probability: 0.0,
        jpeg_quality: (90, 95),
    }
}

/// A progress bar in the demo's style.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>28} [{bar:30}] {pos}/{len} {elapsed_precise} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Renders `poses` of `scene` with camera effects into `dir` (images under `dir/images`, JPEG quality
/// 92) and writes the COLMAP model there. Returns the dataset (with resolved image paths).
pub fn capture(
    scene: &Scene,
    camera: &Camera,
    poses: &[Pose],
    dir: &Path,
    seed: u64,
    effects: Option<&PhotometricConfig>,
    what: &str,
) -> anyhow::Result<Dataset> {
    let images_dir = dir.join("images");
    std::fs::create_dir_all(&images_dir)?;
    let renderer = Renderer::new(scene, camera, &RenderOptions::default())?;
    let pb = bar(poses.len() as u64, what);
    let images: Vec<PosedImage> = poses
        .par_iter()
        .enumerate()
        .map(|(i, pose)| -> anyhow::Result<PosedImage> {
            let mut image = renderer.render(pose);
            if let Some(config) = effects {
                image = PhotometricParams::for_view(config, seed, i as u64).apply(&image);
            }
            let name = format!("frame-{i:05}.jpg");
            let path = images_dir.join(&name);
            save_image(&image, &path, 92)?;
            pb.inc(1);
            Ok(PosedImage {
                name,
                camera_id: 1,
                pose: *pose,
                path: Some(path),
            })
        })
        .collect::<anyhow::Result<_>>()?;
    pb.finish();
    let dataset = Dataset {
        cameras: [(1, *camera)].into_iter().collect(),
        images,
        ..Dataset::default()
    };
    colmap::write(dir, &dataset)?;
    Ok(dataset)
}
