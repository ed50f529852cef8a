//! View samplers, all seeded and reproducible: [`envelope`](crate::envelope) (the default) places
//! views where the training flight has no coverage, [`perturb`] jitters real training poses,
//! [`volume`] draws cameras in a box above the mesh aimed at points of it, [`trajectory`] takes
//! given poses. No default is in metres: each is relative to the scene's size.
//!
//! The world is z-up for "altitude" (camera centre z) and "pitch" (angle of the optical axis below
//! the horizontal plane: 0° horizontal, 90° nadir), as in ENU environments (DESIGN §3).

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use squeezepose_geom::{Camera, Pose};

use crate::RenderError;
use crate::envelope::{EnvelopeConfig, envelope};
use crate::raster::{RenderOptions, Renderer};
use crate::scene::Scene;

/// Jitter of [`perturb`].
#[derive(Clone, Debug, PartialEq)]
pub struct PerturbConfig {
    /// Standard deviation of the position offset per axis, metres. `None`: 3 % of the scene's size
    /// (the mesh's largest extent through [`Sampler::sample`], else the poses' bounding box
    /// diagonal).
    pub sigma_position: Option<f64>,
    /// Standard deviation of the rotation per camera axis, degrees (a rotation vector with
    /// independent N(0, σ) components, applied in the camera frame).
    pub sigma_angle_deg: f64,
}

impl Default for PerturbConfig {
    fn default() -> Self {
        Self {
            sigma_position: None,
            sigma_angle_deg: 5.0,
        }
    }
}

/// [`PerturbConfig::sigma_position`]'s default as a share of the scene's size.
pub const RELATIVE_SIGMA: f64 = 0.03;

/// `count` poses around `poses`: pose `i` jitters `poses[i % poses.len()]` (round robin, so every
/// training pose gets its share) by a Gaussian position offset and a Gaussian rotation.
pub fn perturb(
    poses: &[Pose],
    count: usize,
    config: &PerturbConfig,
    seed: u64,
) -> Result<Vec<Pose>, RenderError> {
    if poses.is_empty() {
        return Err(RenderError::Sampler(
            "perturb needs at least one pose".into(),
        ));
    }
    let sigma_position = match config.sigma_position {
        Some(s) => s,
        None => {
            let (lo, hi) = poses.iter().filter(|p| p.is_finite()).fold(
                (
                    Vector3::repeat(f64::INFINITY),
                    Vector3::repeat(f64::NEG_INFINITY),
                ),
                |(lo, hi), p| (lo.inf(&p.position), hi.sup(&p.position)),
            );
            let diagonal = (hi - lo).norm();
            if !(diagonal.is_finite() && diagonal > 0.0) {
                return Err(RenderError::Sampler(
                    "perturb: the poses do not span a size to scale the jitter by; give sigma_position".into(),
                ));
            }
            RELATIVE_SIGMA * diagonal
        }
    };
    if !(sigma_position >= 0.0 && config.sigma_angle_deg >= 0.0) {
        return Err(RenderError::Sampler(
            "perturb sigmas must be non-negative".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let sa = config.sigma_angle_deg.to_radians();
    Ok((0..count)
        .map(|i| {
            let base = &poses[i % poses.len()];
            let dp = Vector3::from_fn(|_, _| normal(&mut rng)) * sigma_position;
            let w = Vector3::from_fn(|_, _| normal(&mut rng)) * sa;
            let q = base.orientation * UnitQuaternion::from_scaled_axis(w);
            Pose::new(base.position + dp, q)
        })
        .collect())
}

/// The given poses, as they are (the first `count` when given).
pub fn trajectory(poses: &[Pose], count: Option<usize>) -> Vec<Pose> {
    let n = count.unwrap_or(poses.len()).min(poses.len());
    poses[..n].to_vec()
}

/// Ranges of [`volume`]; `None` ranges are derived from the mesh bounds and the training poses by
/// [`VolumeConfig::resolve`].
#[derive(Clone, Debug, PartialEq)]
pub struct VolumeConfig {
    /// World x range of camera centres; default: the mesh's x extent (and the training poses').
    pub x: Option<(f64, f64)>,
    /// World y range of camera centres; default: as for x.
    pub y: Option<(f64, f64)>,
    /// Altitude (world z) range of camera centres. Default with training poses: from their lowest
    /// altitude to their highest plus max(half their altitude spread, a quarter of the mesh's
    /// horizontal extent); without: from the mesh top plus 5 % of its extent to the top plus 50 %.
    pub altitude: Option<(f64, f64)>,
    /// Pitch range of the optical axis below the horizon in degrees; default 0 (horizontal) to 90
    /// (nadir).
    pub pitch_deg: (f64, f64),
    /// Least share of the image that must see the front of the mesh (default 0.5).
    pub min_coverage: f64,
    /// Count pixels that see back faces as covered too (for meshes without a consistent winding).
    /// Off by default, so a camera inside a closed mesh, which sees only back faces, is rejected.
    pub count_back_faces: bool,
    /// Width in pixels of the low-resolution render used to measure coverage.
    pub coverage_width: u32,
    /// Attempts per accepted view before giving up.
    pub max_attempts: usize,
}

impl Default for VolumeConfig {
    fn default() -> Self {
        Self {
            x: None,
            y: None,
            altitude: None,
            pitch_deg: (0.0, 90.0),
            min_coverage: 0.5,
            count_back_faces: false,
            coverage_width: 80,
            max_attempts: 500,
        }
    }
}

/// The box [`volume`] samples in, with every range resolved.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VolumeBox {
    /// x range.
    pub x: (f64, f64),
    /// y range.
    pub y: (f64, f64),
    /// Altitude range.
    pub altitude: (f64, f64),
    /// Pitch range, degrees.
    pub pitch_deg: (f64, f64),
}

impl VolumeConfig {
    /// Resolves the default ranges from the mesh bounds and the training poses.
    pub fn resolve(&self, scene: &Scene, training: &[Pose]) -> VolumeBox {
        let (lo, hi) = scene.bounds();
        let extent = (hi.x - lo.x).max(hi.y - lo.y).max(1e-6);
        let finite: Vec<&Pose> = training.iter().filter(|p| p.is_finite()).collect();
        let span = |axis: usize, mesh: (f64, f64)| {
            finite.iter().fold(mesh, |(a, b), p| {
                (a.min(p.position[axis]), b.max(p.position[axis]))
            })
        };
        let altitude = self.altitude.unwrap_or_else(|| {
            if finite.is_empty() {
                (hi.z + 0.05 * extent, hi.z + 0.5 * extent)
            } else {
                let zmin = finite
                    .iter()
                    .map(|p| p.position.z)
                    .fold(f64::INFINITY, f64::min);
                let zmax = finite
                    .iter()
                    .map(|p| p.position.z)
                    .fold(f64::NEG_INFINITY, f64::max);
                (zmin, zmax + (0.5 * (zmax - zmin)).max(0.25 * extent))
            }
        });
        VolumeBox {
            x: self.x.unwrap_or_else(|| span(0, (lo.x, hi.x))),
            y: self.y.unwrap_or_else(|| span(1, (lo.y, hi.y))),
            altitude,
            pitch_deg: self.pitch_deg,
        }
    }
}

/// Whether a view from `pose` sees enough of the mesh for [`volume`]'s rule.
pub fn accepts(renderer: &Renderer<'_>, pose: &Pose, config: &VolumeConfig) -> bool {
    let c = renderer.coverage(pose);
    let share = if config.count_back_faces {
        c.fraction()
    } else {
        c.front_fraction()
    };
    share >= config.min_coverage
}

/// `count` cameras in the box of `config` (resolved against `scene` and the training poses): each
/// centre uniform in the box, aimed at a point drawn uniformly on the mesh surface with no roll
/// (image up towards world +z), kept only when its pitch lies in the range and at least
/// `min_coverage` of its pixels see the mesh (see [`VolumeConfig::count_back_faces`]). View `i`
/// uses its own random stream, so results do not depend on the thread count.
pub fn volume(
    scene: &Scene,
    camera: &Camera,
    training: &[Pose],
    count: usize,
    config: &VolumeConfig,
    seed: u64,
) -> Result<Vec<Pose>, RenderError> {
    let bx = config.resolve(scene, training);
    let ordered = |r: (f64, f64)| r.0.is_finite() && r.1.is_finite() && r.0 <= r.1;
    if !(ordered(bx.x) && ordered(bx.y) && ordered(bx.altitude) && ordered(bx.pitch_deg)) {
        return Err(RenderError::Sampler(format!("invalid volume box {bx:?}")));
    }
    let small = {
        let w = config.coverage_width.clamp(8, camera.width.max(8));
        let h = ((camera.height as f64 * w as f64 / camera.width as f64).round() as u32).max(1);
        camera.resized(w.min(camera.width), h.min(camera.height))
    };
    let renderer = Renderer::new(scene, &small, &RenderOptions::default())?;
    (0..count)
        .into_par_iter()
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i as u64 + 1);
            for _ in 0..config.max_attempts {
                let eye = Vector3::new(
                    uniform(&mut rng, bx.x),
                    uniform(&mut rng, bx.y),
                    uniform(&mut rng, bx.altitude),
                );
                let target = scene.sample_surface_point(&mut rng);
                let dir = target - eye;
                let Some(dir) = dir.try_normalize(1e-9) else {
                    continue;
                };
                let pitch = (-dir.z).clamp(-1.0, 1.0).asin().to_degrees();
                if pitch < bx.pitch_deg.0 || pitch > bx.pitch_deg.1 {
                    continue;
                }
                let Ok(pose) = Pose::look_at(eye, target, Vector3::z()) else {
                    continue;
                };
                if accepts(&renderer, &pose, config) {
                    return Ok(pose);
                }
            }
            Err(RenderError::Sampler(format!(
                "volume: no view {i} seeing ≥ {:.0} % mesh after {} attempts in {bx:?}; widen the \
                 ranges or lower min_coverage",
                config.min_coverage * 100.0,
                config.max_attempts
            )))
        })
        .collect()
}

/// A sampler chosen at run time (the CLI's `--sampler`).
#[derive(Clone, Debug, PartialEq)]
pub enum Sampler {
    /// [`crate::envelope::envelope`]: where the training flight has no coverage (the default).
    Envelope(EnvelopeConfig),
    /// [`perturb`] around the training poses.
    Perturb(PerturbConfig),
    /// [`volume`] above the mesh.
    Volume(VolumeConfig),
    /// [`trajectory`]: the training poses themselves.
    Trajectory,
}

impl Sampler {
    /// Draws `count` poses (for `Trajectory`, at most `count` of the given ones).
    pub fn sample(
        &self,
        scene: &Scene,
        camera: &Camera,
        training: &[Pose],
        count: usize,
        seed: u64,
    ) -> Result<Vec<Pose>, RenderError> {
        match self {
            Self::Envelope(c) => envelope(scene, camera, training, count, c, seed),
            Self::Perturb(c) => {
                let (lo, hi) = scene.bounds();
                let c = PerturbConfig {
                    sigma_position: c
                        .sigma_position
                        .or(Some(RELATIVE_SIGMA * (hi - lo).amax()).filter(|s| *s > 0.0)),
                    ..c.clone()
                };
                perturb(training, count, &c, seed)
            }
            Self::Volume(c) => volume(scene, camera, training, count, c, seed),
            Self::Trajectory => Ok(trajectory(training, Some(count))),
        }
    }
}

fn uniform(rng: &mut impl Rng, (a, b): (f64, f64)) -> f64 {
    if b > a { rng.random_range(a..=b) } else { a }
}

/// A standard normal draw (Box–Muller).
fn normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perturb_is_seeded_and_has_the_requested_spread() {
        let base = [
            Pose::identity(),
            Pose::new(Vector3::new(10.0, 0.0, 0.0), UnitQuaternion::identity()),
        ];
        let cfg = PerturbConfig {
            sigma_position: Some(0.3),
            sigma_angle_deg: 2.0,
        };
        let a = perturb(&base, 4000, &cfg, 11).unwrap();
        assert_eq!(a, perturb(&base, 4000, &cfg, 11).unwrap());
        assert_ne!(a, perturb(&base, 4000, &cfg, 12).unwrap());
        // Offsets from the round-robin base poses: σ per axis ≈ 0.3 m, rotation per axis ≈ 2°.
        let mut sq = 0.0;
        let mut ang = 0.0;
        for (i, p) in a.iter().enumerate() {
            let b = &base[i % 2];
            sq += (p.position - b.position).norm_squared();
            ang += (b.orientation.inverse() * p.orientation)
                .scaled_axis()
                .norm_squared();
        }
        let sigma_pos = (sq / (3.0 * a.len() as f64)).sqrt();
        let sigma_ang = (ang / (3.0 * a.len() as f64)).sqrt().to_degrees();
        assert!((sigma_pos - 0.3).abs() < 0.015, "{sigma_pos}");
        assert!((sigma_ang - 2.0).abs() < 0.1, "{sigma_ang}");
        assert!(perturb(&[], 3, &cfg, 0).is_err());
    }

    #[test]
    fn trajectory_returns_the_given_poses() {
        let poses = vec![Pose::identity(); 3];
        assert_eq!(trajectory(&poses, None), poses);
        assert_eq!(trajectory(&poses, Some(2)).len(), 2);
        assert_eq!(trajectory(&poses, Some(9)).len(), 3);
    }
}
