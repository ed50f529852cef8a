//! The one geometric augmentation that keeps a label exact: the camera turned about its own centre.
//!
//! A camera that turns by `ΔR` (in its own frame) without moving sees the same scene, mapped by the
//! homography `K·ΔR·K⁻¹` (no parallax: the centre does not move). A training image warped so is the
//! image the camera would have taken with the orientation `R·ΔR`, at the same position, except
//! near the borders, where the turned view sees what the original did not (filled by repeating the
//! border). [`ViewTurn`] draws such turns within a share of the camera's field of view, so a survey
//! flown level teaches the model views pitched, yawed and rolled a little beyond it (the Atrium's
//! medium flight looks 5–20° down where the training flight looks 0–15°, docs/training.md).

use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use squeezepose_geom::Camera;
use squeezepose_model::Preprocessor;

/// A pinhole camera at the network input's resolution: `[fx, fy, cx, cy]` in input pixels (top-left
/// corner at 0, pixel centres at +0.5).
pub type InputIntrinsics = [f64; 4];

/// The intrinsics `camera` has once `pre` has brought its images to the network input (the
/// resize policy's source rectangle scaled onto the input; lens distortion ignored).
pub fn input_intrinsics(camera: &Camera, pre: &Preprocessor) -> InputIntrinsics {
    let (x0, y0, cw, ch) = pre.source_rect(camera.width, camera.height);
    let (sx, sy) = (pre.width as f64 / cw, pre.height as f64 / ch);
    let (fx, fy) = camera.focal();
    let (cx, cy) = camera.principal_point();
    [fx * sx, fy * sy, (cx - x0) * sx, (cy - y0) * sy]
}

/// How training views are turned about their centres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewTurn {
    /// Share of the images of a batch that are turned.
    pub probability: f64,
    /// Largest pitch and yaw, as a share of the vertical field of view (uniform within ±).
    pub tilt_fov_share: f64,
    /// Largest roll, as a share of the vertical field of view (uniform within ±).
    pub roll_fov_share: f64,
}

impl Default for ViewTurn {
    fn default() -> Self {
        Self {
            probability: 0.5,
            tilt_fov_share: 1.0 / 6.0,
            roll_fov_share: 1.0 / 6.0,
        }
    }
}

impl ViewTurn {
    /// The turn (in the camera's frame) image `index` of the batch seeded `seed` gets, or `None`
    /// when it stays as it is.
    pub fn draw(
        &self,
        k: &InputIntrinsics,
        height: usize,
        seed: u64,
        index: u64,
    ) -> Option<Rotation3<f64>> {
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ TURN_SALT ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        if rng.random::<f64>() >= self.probability {
            return None;
        }
        let fov = 2.0 * (height as f64 / (2.0 * k[1])).atan();
        let mut within = |share: f64| {
            let a = share * fov;
            if a > 0.0 {
                rng.random_range(-a..=a)
            } else {
                0.0
            }
        };
        let (pitch, yaw, roll) = (
            within(self.tilt_fov_share),
            within(self.tilt_fov_share),
            within(self.roll_fov_share),
        );
        Some(
            Rotation3::from_axis_angle(&Vector3::x_axis(), pitch)
                * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw)
                * Rotation3::from_axis_angle(&Vector3::z_axis(), roll),
        )
    }
}

const TURN_SALT: u64 = 0x7e11_0005_7e11;

/// The orientation (camera-to-world) of the turned view: `q · Δq`.
pub fn turned_orientation(q: &UnitQuaternion<f64>, turn: &Rotation3<f64>) -> UnitQuaternion<f64> {
    q * UnitQuaternion::from_rotation_matrix(turn)
}

/// Warps one planar `[3, H, W]` image `src` into `dst` as the camera with intrinsics `k` would see
/// it turned by `turn`: each output pixel's ray, turned, is projected into the source and sampled
/// bilinearly; rays that leave the source repeat its border.
pub fn warp(
    src: &[f32],
    dst: &mut [f32],
    width: usize,
    height: usize,
    k: &InputIntrinsics,
    turn: &Rotation3<f64>,
) {
    let plane = width * height;
    debug_assert!(src.len() == 3 * plane && dst.len() == 3 * plane);
    let [fx, fy, cx, cy] = *k;
    let m = turn.matrix();
    let (wmax, hmax) = ((width - 1) as f64, (height - 1) as f64);
    for v in 0..height {
        for u in 0..width {
            let ray = Vector3::new((u as f64 + 0.5 - cx) / fx, (v as f64 + 0.5 - cy) / fy, 1.0);
            let r = m * ray;
            // A ray turned behind the camera (only for turns near 90°) repeats the nearest border.
            let z = r.z.max(1e-6);
            let x = (fx * r.x / z + cx - 0.5).clamp(0.0, wmax);
            let y = (fy * r.y / z + cy - 0.5).clamp(0.0, hmax);
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
            let (ax, ay) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
            let weights = [
                (1.0 - ax) * (1.0 - ay),
                ax * (1.0 - ay),
                (1.0 - ax) * ay,
                ax * ay,
            ];
            let taps = [
                y0 * width + x0,
                y0 * width + x1,
                y1 * width + x0,
                y1 * width + x1,
            ];
            for c in 0..3 {
                let s = &src[c * plane..(c + 1) * plane];
                dst[c * plane + v * width + u] =
                    taps.iter().zip(weights).map(|(&t, w)| s[t] * w).sum();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use squeezepose_model::ResizePolicy;

    #[test]
    fn intrinsics_follow_the_crop_and_the_scale() {
        // 640×360 covered onto 80×60: scale 60/360, the centre 480 source columns kept.
        let cam = Camera::pinhole(500.0, 500.0, 320.0, 180.0, 640, 360);
        let pre = Preprocessor::new(80, 60, ResizePolicy::CoverCenterCrop);
        let k = input_intrinsics(&cam, &pre);
        let s = 60.0 / 360.0;
        for (a, b) in k.iter().zip([500.0 * s, 500.0 * s, 40.0, 30.0]) {
            assert!((a - b).abs() < 1e-9, "{k:?}");
        }
        let stretch = Preprocessor::new(80, 60, ResizePolicy::Stretch);
        let k = input_intrinsics(&cam, &stretch);
        assert!((k[0] - 500.0 / 8.0).abs() < 1e-9 && (k[1] - 500.0 / 6.0).abs() < 1e-9);
    }

    #[test]
    fn no_turn_is_the_identity_and_a_yaw_shifts_columns() {
        let (w, h) = (16, 12);
        let src: Vec<f32> = (0..3 * w * h).map(|i| (i % 97) as f32 * 0.1).collect();
        let k = [20.0, 20.0, 8.0, 6.0];
        let mut dst = vec![0.0; src.len()];
        warp(&src, &mut dst, w, h, &k, &Rotation3::identity());
        assert!(src.iter().zip(&dst).all(|(a, b)| (a - b).abs() < 1e-5));
        // A yaw that moves the centre ray exactly one pixel: the centre row's pixel u reads u + 1.
        let yaw = (1.0f64 / 20.0).atan();
        let turn = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
        warp(&src, &mut dst, w, h, &k, &turn);
        let row = 6 * w;
        assert!(
            (dst[row + 7] - src[row + 8]).abs() < 1e-4,
            "{} {}",
            dst[row + 7],
            src[row + 8]
        );
    }

    #[test]
    fn turns_stay_within_their_share_of_the_field_of_view() {
        let k = [65.0, 65.0, 40.0, 30.0];
        let fov = 2.0 * (60.0f64 / 130.0).atan();
        let t = ViewTurn::default();
        let mut turned = 0;
        for i in 0..400 {
            if let Some(r) = t.draw(&k, 60, 7, i) {
                turned += 1;
                // Three angles each within fov/6: the whole turn within √3 of that.
                assert!(r.angle() <= 3f64.sqrt() * fov / 6.0 + 1e-9);
                assert_eq!(t.draw(&k, 60, 7, i), Some(r), "deterministic");
            }
        }
        assert!(
            (150..250).contains(&turned),
            "{turned} of 400 turned at p = 0.5"
        );
    }
}
