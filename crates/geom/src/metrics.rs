//! Pose error metrics and their summaries (DESIGN §3): position error in metres, rotation error
//! `2·acos(|⟨q_est, q_gt⟩|)` in degrees; mean, median, p90 and the share within the usual thresholds.

use nalgebra::UnitQuaternion;
use serde::{Deserialize, Serialize};

use crate::Pose;

/// Euclidean distance between two camera centres, in metres.
pub fn position_error(estimate: &Pose, truth: &Pose) -> f64 {
    (estimate.position - truth.position).norm()
}

/// The angle of the rotation between two orientations, `2·acos(|⟨q_a, q_b⟩|)`, in degrees (0–180).
pub fn rotation_error_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    // 2·atan2(|v|, |w|) of the relative rotation equals 2·acos(|⟨a, b⟩|) but stays accurate near 0°.
    let rel = a.inverse() * b;
    (2.0 * rel.imag().norm().atan2(rel.w.abs())).to_degrees()
}

/// The error of one estimate against its ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseError {
    /// Position error in metres.
    pub position_m: f64,
    /// Rotation error in degrees.
    pub rotation_deg: f64,
}

impl PoseError {
    /// Compares an estimate with the ground truth.
    pub fn between(estimate: &Pose, truth: &Pose) -> Self {
        Self {
            position_m: position_error(estimate, truth),
            rotation_deg: rotation_error_deg(&estimate.orientation, &truth.orientation),
        }
    }

    /// Whether both errors are within the thresholds (inclusive).
    pub fn within(&self, metres: f64, degrees: f64) -> bool {
        self.position_m <= metres && self.rotation_deg <= degrees
    }
}

/// Mean, median and 90th percentile of a set of errors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Arithmetic mean.
    pub mean: f64,
    /// Median (the 50th percentile).
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
}

impl Stats {
    /// Statistics of `values` (percentiles by linear interpolation between order statistics, as
    /// numpy's default); zeros for an empty set.
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        Self {
            mean: values.iter().sum::<f64>() / values.len() as f64,
            median: percentile_sorted(&sorted, 50.0),
            p90: percentile_sorted(&sorted, 90.0),
        }
    }
}

/// The `p`-th percentile (0–100) of sorted values, interpolating linearly.
pub fn percentile_sorted(sorted: &[f64], p: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        1 => sorted[0],
        n => {
            let rank = (p / 100.0).clamp(0.0, 1.0) * (n - 1) as f64;
            let lo = rank.floor() as usize;
            let hi = rank.ceil() as usize;
            sorted[lo] + (sorted[hi] - sorted[lo]) * (rank - lo as f64)
        }
    }
}

/// Shares of estimates within the usual thresholds (0–1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Within {
    /// Within 0.25 m and 2°.
    #[serde(rename = "0.25m_2deg")]
    pub m025_deg2: f64,
    /// Within 0.5 m and 5°.
    #[serde(rename = "0.5m_5deg")]
    pub m05_deg5: f64,
    /// Within 5 m and 10°.
    #[serde(rename = "5m_10deg")]
    pub m5_deg10: f64,
}

/// The summary of an evaluation, in the JSON shape of `eval --json` (without `per_image`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ErrorSummary {
    /// Number of estimates.
    pub count: usize,
    /// Position error statistics, metres.
    pub position_error_m: Stats,
    /// Rotation error statistics, degrees.
    pub rotation_error_deg: Stats,
    /// Shares within thresholds.
    pub within: Within,
}

impl ErrorSummary {
    /// Summarizes a set of errors.
    pub fn of(errors: &[PoseError]) -> Self {
        let n = errors.len();
        let share = |m: f64, d: f64| {
            if n == 0 {
                0.0
            } else {
                errors.iter().filter(|e| e.within(m, d)).count() as f64 / n as f64
            }
        };
        let pos: Vec<f64> = errors.iter().map(|e| e.position_m).collect();
        let rot: Vec<f64> = errors.iter().map(|e| e.rotation_deg).collect();
        Self {
            count: n,
            position_error_m: Stats::of(&pos),
            rotation_error_deg: Stats::of(&rot),
            within: Within {
                m025_deg2: share(0.25, 2.0),
                m05_deg5: share(0.5, 5.0),
                m5_deg10: share(5.0, 10.0),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Vector3, Vector3 as V};

    #[test]
    fn rotation_error_of_a_known_rotation() {
        let a = UnitQuaternion::from_axis_angle(&V::z_axis(), 0.3);
        let b = UnitQuaternion::from_axis_angle(&V::z_axis(), 0.3 + 25f64.to_radians());
        assert_relative_eq!(rotation_error_deg(&a, &b), 25.0, epsilon = 1e-9);
        // Sign of the quaternion does not matter.
        let nb = UnitQuaternion::new_unchecked(-b.into_inner());
        assert_relative_eq!(rotation_error_deg(&a, &nb), 25.0, epsilon = 1e-9);
        // Agrees with the angle of the relative rotation matrix: acos((tr R − 1)/2).
        let r = (a.inverse() * b).to_rotation_matrix();
        let angle = ((r.matrix().trace() - 1.0) / 2.0).acos().to_degrees();
        assert_relative_eq!(rotation_error_deg(&a, &b), angle, epsilon = 1e-6);
        assert_relative_eq!(rotation_error_deg(&a, &a), 0.0);
    }

    #[test]
    fn summary_matches_hand_computed_numbers() {
        let truth = Pose::identity();
        let errors: Vec<PoseError> = [0.1, 0.3, 0.6, 2.0, 7.0]
            .iter()
            .zip([1.0, 1.0, 4.0, 9.0, 20.0])
            .map(|(&m, d): (&f64, f64)| {
                let est = Pose::new(
                    Vector3::new(m, 0.0, 0.0),
                    UnitQuaternion::from_axis_angle(&V::x_axis(), d.to_radians()),
                );
                PoseError::between(&est, &truth)
            })
            .collect();
        let s = ErrorSummary::of(&errors);
        assert_eq!(s.count, 5);
        assert_relative_eq!(s.position_error_m.mean, 10.0 / 5.0, epsilon = 1e-12);
        assert_relative_eq!(s.position_error_m.median, 0.6, epsilon = 1e-12);
        // numpy.percentile([0.1,0.3,0.6,2,7], 90) = 2 + 0.6 * 5 = 5.0
        assert_relative_eq!(s.position_error_m.p90, 5.0, epsilon = 1e-12);
        assert_relative_eq!(s.rotation_error_deg.median, 4.0, epsilon = 1e-9);
        assert_relative_eq!(s.within.m025_deg2, 0.2);
        assert_relative_eq!(s.within.m05_deg5, 0.4);
        assert_relative_eq!(s.within.m5_deg10, 0.8);
        let v = serde_json::to_value(s).unwrap();
        assert!(v["within"]["0.25m_2deg"].is_f64());
        assert!(v["position_error_m"]["p90"].is_f64());
        assert_eq!(ErrorSummary::of(&[]).count, 0);
    }
}
