//! "Real" images of the generated environments: views rendered supersampled (not through the
//! augmentation's single-sample path), then degraded by a camera model (motion blur, vignetting,
//! defocus, exposure and white-balance shifts, sensor noise, JPEG), so that a domain gap separates
//! them from rendered training views as it separates photos from renders. Stored as COLMAP
//! datasets.

use std::path::Path;

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use squeezepose_dataset::{Dataset, PosedImage, colmap};
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::{
    PhotometricConfig, PhotometricParams, RenderOptions, Renderer, RgbImage, Scene, save_image,
};

/// The demo's camera: 320 × 240 pixels, about 63° horizontal field of view.
pub fn demo_camera() -> Camera {
    Camera::pinhole(260.0, 260.0, 160.0, 120.0, 320, 240)
}

/// How "real" photos differ from renders.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraEffects {
    /// Supersampling of the render per axis (anti-aliased, unlike the augmentation's renders).
    pub supersample: u32,
    /// Exposure, white balance, gamma, defocus (Gaussian blur) and sensor noise.
    pub photometric: PhotometricConfig,
    /// Largest vignetting: brightness falls by up to this share at the image corners.
    pub vignetting_max: f32,
    /// Probability of motion blur.
    pub motion_blur_probability: f32,
    /// Longest motion-blur streak, pixels (random direction).
    pub motion_blur_max_px: f32,
    /// JPEG quality range of the saved photo.
    pub jpeg_quality: (u8, u8),
}

/// Camera effects of the "real" flights: milder than training augmentation, but always present.
pub fn camera_effects() -> CameraEffects {
    CameraEffects {
        supersample: 3,
        photometric: PhotometricConfig {
            exposure_stops: 0.35,
            white_balance: 0.06,
            gamma_max: 1.1,
            blur_probability: 0.4,
            blur_sigma_max: 0.9,
            noise_sigma_max: 3.0,
            jpeg_probability: 0.0,
            jpeg_quality: (90, 95),
        },
        vignetting_max: 0.3,
        motion_blur_probability: 0.3,
        motion_blur_max_px: 3.0,
        jpeg_quality: (80, 95),
    }
}

impl CameraEffects {
    /// Applies the effects drawn for view `index` of a run seeded with `seed`.
    pub fn apply(&self, image: &RgbImage, seed: u64, index: u64) -> RgbImage {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xca3e_0ff5);
        rng.set_stream(index + 1);
        let mut img = image.clone();
        if rng.random::<f32>() < self.motion_blur_probability && self.motion_blur_max_px > 0.0 {
            let len = rng.random_range(0.0..=self.motion_blur_max_px);
            let angle = rng.random_range(0.0..std::f32::consts::PI);
            img = motion_blur(&img, len, angle);
        }
        let k = rng.random_range(0.0..=self.vignetting_max.max(0.0));
        let (w, h) = img.dimensions();
        let (cx, cy, r2) = (w as f32 / 2.0, h as f32 / 2.0, (w * w + h * h) as f32 / 4.0);
        for (x, y, p) in img.enumerate_pixels_mut() {
            let d2 = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)) / r2;
            let g = 1.0 - k * d2;
            p.0 = p.0.map(|v| (v as f32 * g).round().clamp(0.0, 255.0) as u8);
        }
        PhotometricParams::for_view(&self.photometric, seed, index).apply(&img)
    }

    /// The JPEG quality of view `index`.
    pub fn quality(&self, seed: u64, index: u64) -> u8 {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x09a1_1e7f);
        rng.set_stream(index + 1);
        let (lo, hi) = self.jpeg_quality;
        rng.random_range(lo.min(hi)..=hi.max(lo)).clamp(1, 100)
    }
}

/// A linear motion blur of `len` pixels at `angle` (radians): the mean of samples along the streak
/// (bilinear, clamped at the borders).
fn motion_blur(img: &RgbImage, len: f32, angle: f32) -> RgbImage {
    let taps = (len.ceil() as usize * 2 + 1).max(1);
    if taps <= 1 {
        return img.clone();
    }
    let (w, h) = img.dimensions();
    let (dx, dy) = (angle.cos() * len, angle.sin() * len);
    let sample = |x: f32, y: f32, c: usize| -> f32 {
        let x = x.clamp(0.0, (w - 1) as f32);
        let y = y.clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (tx, ty) = (x - x0 as f32, y - y0 as f32);
        let g = |x, y| img.get_pixel(x, y)[c] as f32;
        let a = g(x0, y0) * (1.0 - tx) + g(x1, y0) * tx;
        let b = g(x0, y1) * (1.0 - tx) + g(x1, y1) * tx;
        a * (1.0 - ty) + b * ty
    };
    RgbImage::from_fn(w, h, |x, y| {
        let mut acc = [0f32; 3];
        for t in 0..taps {
            let s = t as f32 / (taps - 1) as f32 - 0.5;
            for (c, a) in acc.iter_mut().enumerate() {
                *a += sample(x as f32 + s * dx, y as f32 + s * dy, c);
            }
        }
        image::Rgb(acc.map(|v| (v / taps as f32).round().clamp(0.0, 255.0) as u8))
    })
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

/// Renders `poses` of `scene` into `dir` (images under `dir/images`) and writes the COLMAP model
/// there: with `effects`, supersampled and degraded as photos are, saved at the effects' JPEG
/// quality; without, as the renderer gives them (JPEG quality 92). Returns the dataset (with
/// resolved image paths).
pub fn capture(
    scene: &Scene,
    camera: &Camera,
    poses: &[Pose],
    dir: &Path,
    seed: u64,
    effects: Option<&CameraEffects>,
    what: &str,
) -> anyhow::Result<Dataset> {
    let images_dir = dir.join("images");
    std::fs::create_dir_all(&images_dir)?;
    let extent = {
        let (lo, hi) = scene.bounds();
        (hi - lo).amax()
    };
    let options = RenderOptions {
        supersample: effects.map_or(1, |e| e.supersample),
        near: (1e-4 * extent).min(RenderOptions::default().near),
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(scene, camera, &options)?;
    let pb = bar(poses.len() as u64, what);
    let images: Vec<PosedImage> = poses
        .par_iter()
        .enumerate()
        .map(|(i, pose)| -> anyhow::Result<PosedImage> {
            let mut image = renderer.render(pose);
            let mut quality = 92;
            if let Some(e) = effects {
                image = e.apply(&image, seed, i as u64);
                quality = e.quality(seed, i as u64);
            }
            let name = format!("frame-{i:05}.jpg");
            let path = images_dir.join(&name);
            save_image(&image, &path, quality)?;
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
