//! The one home of the training pipeline that `squeezepose train`, the service's render and train
//! jobs, the demo and `squeezepose bench accuracy` share: the default [`Recipe`], rendering views
//! from the environment's mesh and preprocessing them like real images ([`render_samples`]), the
//! camera those views are rendered with ([`render_camera`]), and photometric augmentation of real
//! and rendered images alike ([`Photometric`]).

use std::sync::Arc;

use squeezepose_geom::{Camera, Pose};
use squeezepose_model::{IMAGENET_MEAN, IMAGENET_STD, ModelSpec, Preprocessor};
use squeezepose_render::envelope::{Envelope, EnvelopeConfig};
use squeezepose_render::sampler::Sampler;
use squeezepose_render::{PhotometricConfig, PhotometricParams, RenderOptions, Renderer, Scene};

use crate::data::{Augment, AugmentContext, Sample, TrainData, tensor_to_rgb};
use crate::turn::{ViewTurn, input_intrinsics};
use crate::{TrainConfig, TrainError};

/// Validation is held out only from training sets at least this large (smaller ones train on
/// every image and never stop early: a handful of held-out images is no validation set).
pub const MIN_REAL_FOR_VALIDATION: usize = 100;

/// The default recipe: what every entry point trains with unless told otherwise. Each choice and
/// the measurement behind it is recorded in docs/training.md.
#[derive(Clone, Debug, PartialEq)]
pub struct Recipe {
    /// Network input `(width, height)`.
    pub input: (usize, usize),
    /// Share of the real training images held out for validation when the set has at least
    /// [`MIN_REAL_FOR_VALIDATION`] of them (the recipe's: none).
    pub val_fraction: f64,
    /// Photometric augmentation of every training batch (real and rendered images alike).
    pub photometric: bool,
    /// Training views turned about their centres with their labels ([`crate::turn`]; images
    /// whose camera is known).
    pub turn: Option<ViewTurn>,
    /// The descriptor FC reads the flattened last feature map instead of its global average
    /// ([`ModelSpec::with_spatial_descriptor`]).
    pub spatial_descriptor: bool,
    /// Training hyper-parameters (epochs, learning rate, weighting, mixing).
    pub train: TrainConfig,
}

impl Default for Recipe {
    fn default() -> Self {
        Self {
            input: (80, 60),
            // Every real image trains and the last epoch is kept: Atrium seeds 1–3, medium flight
            // plain, 16 of 160 images held out and the best epoch on them kept 2.46 m / 9.72°,
            // 2.31 m / 10.3°, 2.66 m / 12.5°; none held out 2.33 m / 9.62°, 2.43 m / 9.39°,
            // 2.35 m / 10.0° (docs/training.md).
            val_fraction: 0.0,
            photometric: true,
            // Atrium seeds 1–3, medium flight plain 2.37 m / 9.68° -> 2.28 m / 8.39° (it had
            // predicted the flight's pitch too level), low flight augmented 3.25 m / 8.98° ->
            // 3.00 m / 7.32°; Puzzle oblique augmented 0.078 m / 4.79° -> 0.066 m / 4.30° (docs/training.md).
            turn: Some(ViewTurn::default()),
            spatial_descriptor: false,
            train: TrainConfig {
                steps: Some(2000),
                // The Puzzle's 19 images (2 batches an epoch) take the whole budget: seed 4 (not
                // one the defaults were tuned on), plain, own training images, at the 500-epoch
                // cap 0.084 m / 0.61° (0.064 m without the turned views), at 1000 0.033 m / 0.64°.
                max_epochs: Some(1000),
                // Atrium seed 1 (160 real images), low flight, augmented: 1800 renders and 2000
                // steps (17 epochs) 4.95 m / 14.3°, with 4000 steps (32 epochs) 3.48 m / 7.87°
                // (600 renders: 2000 steps 5.30 m / 17.8°, 4000 steps 5.96 m / 14.5°): more views
                // need more passes over them (docs/training.md). Atrium seed 4 (not tuned on), `train
                // --render 1800`, low flight: 32 epochs 3.13 m / 8.01°, 48 epochs 2.43 m / 6.82°.
                min_epochs: Some(48),
                batch_size: 16,
                patience: None,
                // Real and rendered images as they come: repeating the real ones (a 25 % share)
                // pulled oblique views towards the real flight's nadir poses (docs/training.md).
                real_share: 0.0,
                // Puzzle seed 1, `train --render 479 --seed 1`, oblique test flight: 5e-4
                // 0.124 m / 7.21°, 1e-3 0.103 m / 6.14°, 2e-3 0.091 m / 4.66°, 3e-3 0.072 m /
                // 4.09°; but at 3e-3 the Atrium's medium flight went 3.19 m / 9.95° -> 3.51 m /
                // 13.1° plain (docs/training.md).
                lr: 2e-3,
                ..TrainConfig::default()
            },
        }
    }
}

impl Recipe {
    /// The network this recipe trains: SqueezePoseNet at [`Recipe::input`] with the six-output
    /// rotation head ([`squeezepose_model::RotationOutput::Columns`]: a survey that turns through
    /// every heading has no quaternion hemisphere that does not cut its labels), and the spatial
    /// descriptor when [`Recipe::spatial_descriptor`] is set.
    pub fn spec(&self) -> ModelSpec {
        let spec = ModelSpec::squeezenet11(self.input.0, self.input.1).with_rotation_columns();
        if self.spatial_descriptor {
            spec.with_spatial_descriptor()
        } else {
            spec
        }
    }

    /// The validation fraction for a set of `real` training images: [`Recipe::val_fraction`], or 0
    /// below [`MIN_REAL_FOR_VALIDATION`].
    pub fn val_fraction_for(&self, real: usize) -> f64 {
        if real >= MIN_REAL_FOR_VALIDATION {
            self.val_fraction
        } else {
            0.0
        }
    }
}

impl Recipe {
    /// The training data of a run: `real` split into training and validation (`val` when given,
    /// else [`Recipe::val_fraction_for`] held out), the `rendered` views added to training, and
    /// photometric augmentation when the recipe has it.
    pub fn data(
        &self,
        pre: &Preprocessor,
        real: Vec<Sample>,
        val: Option<Vec<Sample>>,
        rendered: Vec<Sample>,
        val_fraction: Option<f64>,
    ) -> Result<TrainData, TrainError> {
        let fraction = val_fraction.unwrap_or_else(|| self.val_fraction_for(real.len()));
        let mut data = TrainData::split(pre, real, val, fraction, self.train.seed)?;
        data.add_train(rendered);
        if self.photometric {
            data.augment = Some(Arc::new(Photometric(PhotometricConfig::default())));
        }
        data.turn = self.turn;
        Ok(data)
    }
}

/// The default sampler of rendered training views: [`squeezepose_render::envelope`] with its
/// derived envelope.
pub fn default_sampler() -> Sampler {
    Sampler::Envelope(EnvelopeConfig::default())
}

/// Draws `count` poses with `sampler` around the `training` poses (the envelope it drew in, for
/// the envelope sampler) and renders them like [`render_samples`] with [`render_camera`].
pub fn rendered_views(
    scene: &Scene,
    camera: &Camera,
    training: &[Pose],
    sampler: &Sampler,
    count: usize,
    seed: u64,
    pre: &Preprocessor,
) -> Result<(Vec<Sample>, Option<Envelope>), TrainError> {
    let camera = render_camera(camera, pre.width as usize);
    let sampling =
        |e: squeezepose_render::RenderError| TrainError::Config(format!("sampling: {e}"));
    let envelope = match sampler {
        Sampler::Envelope(c) => {
            Some(Envelope::derive_with(scene, training, c, Some(&camera)).map_err(sampling)?)
        }
        _ => None,
    };
    let poses = match (&envelope, sampler) {
        (Some(env), Sampler::Envelope(c)) => {
            squeezepose_render::envelope::sample_in(scene, &camera, env, count, c, seed)
        }
        _ => sampler.sample(scene, &camera, training, count, seed),
    }
    .map_err(sampling)?;
    Ok((
        render_samples(scene, &camera, &poses, pre, "rendered_")?,
        envelope,
    ))
}

/// The camera rendered training views use: `camera` scaled down so that its width is at most twice
/// the network input's (rendering more pixels than the network sees buys nothing); a camera with
/// lens distortion is kept as it is.
pub fn render_camera(camera: &Camera, input_width: usize) -> Camera {
    if camera.has_distortion() {
        return *camera;
    }
    let f = (2.0 * input_width as f64 / camera.width as f64).min(1.0);
    if f >= 1.0 {
        return *camera;
    }
    camera.resized(
        ((camera.width as f64 * f).round() as u32).max(1),
        ((camera.height as f64 * f).round() as u32).max(1),
    )
}

/// Renders `scene` at `poses` with `camera` (in parallel) and preprocesses each view like a real
/// image; the samples are named `{prefix}{i:05}` and marked rendered.
pub fn render_samples(
    scene: &Scene,
    camera: &Camera,
    poses: &[Pose],
    pre: &Preprocessor,
    prefix: &str,
) -> Result<Vec<Sample>, TrainError> {
    let extent = {
        let (lo, hi) = scene.bounds();
        (hi - lo).amax()
    };
    let renderer = Renderer::new(
        scene,
        camera,
        &RenderOptions {
            near: (1e-4 * extent).clamp(1e-6, RenderOptions::default().near),
            ..RenderOptions::default()
        },
    )
    .map_err(|e| TrainError::Config(format!("rendering: {e}")))?;
    let images = renderer.render_all(poses);
    let k = input_intrinsics(camera, pre);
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
            let name = format!("{prefix}{i:05}");
            let image = pre.run_rgb(&rgb).map_err(|source| TrainError::Image {
                name: name.clone(),
                source,
            })?;
            Ok(Sample {
                name,
                image,
                pose: *pose,
                rendered: true,
                intrinsics: Some(k),
            })
        })
        .collect()
}

/// Photometric augmentation of training batches (exposure, white balance, gamma, blur, noise,
/// JPEG; `crates/render`'s augmenter), applied to real and rendered images alike. It changes no
/// geometry, so labels stay valid.
#[derive(Clone, Debug, Default)]
pub struct Photometric(pub PhotometricConfig);

impl Augment for Photometric {
    fn augment(&self, batch: &mut [f32], _rendered: &[bool], ctx: &AugmentContext) {
        let plane = ctx.width * ctx.height;
        for (i, image) in batch.chunks_mut(3 * plane).enumerate().take(ctx.n) {
            let rgb = tensor_to_rgb(image, ctx.width, ctx.height);
            let Some(rgb) = squeezepose_render::RgbImage::from_raw(rgb.width, rgb.height, rgb.data)
            else {
                continue;
            };
            let out = PhotometricParams::for_view(&self.0, ctx.seed, i as u64).apply(&rgb);
            for (p, px) in out.pixels().enumerate() {
                for c in 0..3 {
                    image[c * plane + p] =
                        (px[c] as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rendered_views_are_no_wider_than_twice_the_input() {
        let c = Camera::pinhole(500.0, 500.0, 320.0, 240.0, 640, 480);
        let r = render_camera(&c, 128);
        assert_eq!((r.width, r.height), (256, 192));
        assert!((r.focal().0 - 200.0).abs() < 1e-9);
        // The field of view is unchanged.
        let fov = |c: &Camera| (c.width as f64 / 2.0 / c.focal().0).atan();
        assert!((fov(&c) - fov(&r)).abs() < 1e-9);
        assert_eq!(render_camera(&c, 400), c);
    }

    #[test]
    fn the_step_budget_stops_a_small_set_at_the_epoch_cap() {
        let t = Recipe::default().train;
        let (steps, cap, floor) = (
            t.steps.unwrap(),
            t.max_epochs.unwrap(),
            t.min_epochs.unwrap(),
        );
        // A large set (144 real images and 1800 renders: 122 batches an epoch) gets
        // more steps than the budget: the epoch floor decides.
        assert_eq!(t.batches_per_epoch(1944), 122);
        assert!(steps.div_ceil(122) < floor);
        assert_eq!(t.planned_epochs(1944), floor);
        // 19 images take 2 batches an epoch: the budget alone would be 1000 epochs.
        assert_eq!(t.batches_per_epoch(19), 2);
        assert_eq!(t.planned_epochs(19), cap);
        // 498 images (the Puzzle with 479 renders) take 32 an epoch: the budget decides.
        assert_eq!(t.planned_epochs(498), steps.div_ceil(32));
        assert!(t.planned_epochs(498) < cap);
        // Without the cap the budget is taken whole.
        let whole = TrainConfig {
            max_epochs: None,
            min_epochs: None,
            ..t.clone()
        };
        assert_eq!(whole.planned_epochs(19), steps / 2);
        // A budget given by the user (`--steps`, a job's `steps`) is taken whole too.
        let mut given = t.clone();
        given.set_length(None, Some(3000));
        assert_eq!(given.planned_epochs(19), 1500);
        assert_eq!(given.planned_epochs(1944), 3000usize.div_ceil(122));
        given.set_length(Some(7), None);
        assert_eq!(given.planned_epochs(19), 7);
        // An epoch budget ignores the cap.
        let epochs = TrainConfig {
            steps: None,
            epochs: 900,
            ..t
        };
        assert_eq!(epochs.planned_epochs(19), 900);
    }

    #[test]
    fn validation_is_held_out_only_from_large_sets() {
        // The recipe holds out none; a fraction asked for applies to large sets only.
        assert_eq!(Recipe::default().val_fraction_for(1000), 0.0);
        let r = Recipe {
            val_fraction: 0.1,
            ..Recipe::default()
        };
        assert_eq!(r.val_fraction_for(19), 0.0);
        assert_eq!(r.val_fraction_for(MIN_REAL_FOR_VALIDATION), 0.1);
    }
}
