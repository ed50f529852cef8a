//! The flights of the experiment, as in the paper's Atrium: a ground-level training flight, a
//! medium-coverage test flight near it, and a low-coverage flight high above (oblique views the
//! training flight never had).

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use squeezepose_geom::Pose;

use crate::scene::SIZE;

/// The three flights' poses.
#[derive(Clone, Debug)]
pub struct Flights {
    /// Ground-level training flight.
    pub train: Vec<Pose>,
    /// Medium coverage: near the training flight, a little higher, other headings.
    pub test_medium: Vec<Pose>,
    /// Low coverage: high above, looking obliquely down.
    pub test_low: Vec<Pose>,
}

/// A camera at `eye` with heading `yaw` (radians, 0 = +x, counter-clockwise) pitched `pitch_deg`
/// below the horizon.
fn heading_pose(eye: Vector3<f64>, yaw: f64, pitch_deg: f64) -> Pose {
    let p = pitch_deg.to_radians();
    let dir = Vector3::new(yaw.cos() * p.cos(), yaw.sin() * p.cos(), -p.sin());
    Pose::look_at(eye, eye + dir, Vector3::z()).expect("a finite heading is a valid pose")
}

/// Laps around the atrium's centre on an ellipse with radii `r` (fractions of the half sizes),
/// altitude and pitch ranges, the camera looking outwards with a heading spread.
#[allow(clippy::too_many_arguments)]
fn laps(
    rng: &mut ChaCha8Rng,
    count: usize,
    r: (f64, f64),
    altitude: (f64, f64),
    pitch_deg: (f64, f64),
    heading_spread_deg: f64,
    phase: f64,
) -> Vec<Pose> {
    let (cx, cy) = (SIZE[0] / 2.0, SIZE[1] / 2.0);
    (0..count)
        .map(|i| {
            let t = phase + i as f64 / count as f64 * std::f64::consts::TAU;
            let wobble = rng.random_range(-0.06..0.06);
            let eye = Vector3::new(
                cx + r.0 * cx * (1.0 + wobble) * t.cos(),
                cy + r.1 * cy * (1.0 + wobble) * t.sin(),
                rng.random_range(altitude.0..altitude.1),
            );
            // Outwards, turned towards the direction of travel, with a spread.
            let yaw = t + 0.6 + rng.random_range(-1.0..1.0) * heading_spread_deg.to_radians();
            heading_pose(eye, yaw, rng.random_range(pitch_deg.0..pitch_deg.1))
        })
        .collect()
}

/// The flights for a seed; `scale` multiplies the image counts (1.0: 160 training, 48 + 48 test).
pub fn flights(seed: u64, scale: f64) -> Flights {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_f11e);
    let n = |base: f64| ((base * scale).round() as usize).max(8);
    Flights {
        train: laps(
            &mut rng,
            n(160.0),
            (0.55, 0.55),
            (1.5, 3.0),
            (0.0, 15.0),
            50.0,
            0.0,
        ),
        test_medium: laps(
            &mut rng,
            n(48.0),
            (0.45, 0.5),
            (2.5, 4.5),
            (5.0, 20.0),
            40.0,
            0.37,
        ),
        test_low: laps(
            &mut rng,
            n(48.0),
            (0.3, 0.3),
            (11.0, 15.0),
            (35.0, 60.0),
            30.0,
            0.11,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flights_cover_what_the_experiment_needs() {
        let f = flights(1, 1.0);
        assert_eq!(f.train.len(), 160);
        let inside = |p: &Pose| {
            (0.0..SIZE[0]).contains(&p.position.x) && (0.0..SIZE[1]).contains(&p.position.y)
        };
        assert!(
            f.train
                .iter()
                .chain(&f.test_medium)
                .chain(&f.test_low)
                .all(inside)
        );
        let max_train_alt = f.train.iter().map(|p| p.position.z).fold(0.0, f64::max);
        let min_low_alt = f
            .test_low
            .iter()
            .map(|p| p.position.z)
            .fold(f64::INFINITY, f64::min);
        assert!(
            min_low_alt > 3.0 * max_train_alt,
            "the low-coverage flight is far above the training flight"
        );
        assert!(
            f.test_low
                .iter()
                .all(|p| p.pitch_below_horizon_deg() >= 35.0 - 1e-9)
        );
        assert!(
            f.train
                .iter()
                .all(|p| p.pitch_below_horizon_deg() <= 15.0 + 1e-9)
        );
        let again = flights(1, 1.0);
        assert_eq!(again.test_low[3], f.test_low[3]);
    }
}
