//! Camera-to-world poses and their conversions to the dataset conventions.

use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::GeomError;

/// A camera pose, camera-to-world: `X_world = R(orientation) · X_cam + position`.
///
/// `position` is the camera centre in world coordinates (metres); `orientation` is a unit quaternion
/// kept in the canonical hemisphere `w ≥ 0` by every constructor. Camera axes are OpenCV's (x right,
/// y down, z forward). Serialized as
/// `{"position":{"x","y","z"},"orientation":{"w","x","y","z"}}`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Camera centre C in world coordinates.
    pub position: Vector3<f64>,
    /// Camera-to-world rotation, `w ≥ 0`.
    pub orientation: UnitQuaternion<f64>,
}

/// Returns `q` or `-q`, whichever has `w ≥ 0` (the same rotation).
pub fn canonical(q: UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    if q.w < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    }
}

/// The rotation whose first two columns are `a` and `b` made orthonormal by Gram–Schmidt, the
/// third their cross product (the continuous 6-number representation of Zhou et al., CVPR 2019):
/// `c1 = a / ‖a‖`, `c2 = (b − (c1·b) c1) / ‖…‖`, `c3 = c1 × c2`. Canonical (`w ≥ 0`); `None` when
/// `a` is zero, `b` is parallel to it or a value is not finite.
pub fn rotation_from_columns(a: [f64; 3], b: [f64; 3]) -> Option<UnitQuaternion<f64>> {
    let a = Vector3::from(a);
    let b = Vector3::from(b);
    let c1 = a.try_normalize(1e-12)?;
    let c2 = (b - c1 * c1.dot(&b)).try_normalize(1e-12)?;
    let c3 = c1.cross(&c2);
    let m = Matrix3::from_columns(&[c1, c2, c3]);
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let r = Rotation3::from_matrix_unchecked(m);
    Some(canonical(UnitQuaternion::from_rotation_matrix(&r)))
}

/// Builds a unit quaternion from `w, x, y, z` read from a file.
///
/// A norm within `tolerance` of 1 is renormalized (the returned flag says whether the norm was off by
/// more than 1e-9, so callers can warn); a larger deviation, a zero or a non-finite component is an
/// error. The result is canonical (`w ≥ 0`).
pub fn unit_quaternion_checked(
    wxyz: [f64; 4],
    tolerance: f64,
) -> Result<(UnitQuaternion<f64>, bool), GeomError> {
    if wxyz.iter().any(|v| !v.is_finite()) {
        return Err(GeomError::NotFinite { what: "quaternion" });
    }
    let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
    let norm = q.norm();
    if (norm - 1.0).abs() > tolerance {
        return Err(GeomError::NotUnitQuaternion { norm, tolerance });
    }
    let renormalized = (norm - 1.0).abs() > 1e-9;
    Ok((canonical(UnitQuaternion::from_quaternion(q)), renormalized))
}

fn check_finite(v: &Vector3<f64>, what: &'static str) -> Result<(), GeomError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(GeomError::NotFinite { what })
    }
}

impl Pose {
    /// A pose from a camera centre and a camera-to-world rotation (made canonical).
    pub fn new(position: Vector3<f64>, orientation: UnitQuaternion<f64>) -> Self {
        Self {
            position,
            orientation: canonical(orientation),
        }
    }

    /// The identity pose: camera at the origin looking along world +z.
    pub fn identity() -> Self {
        Self::new(Vector3::zeros(), UnitQuaternion::identity())
    }

    /// The camera-to-world rotation matrix `R` (its columns are the camera axes in world coordinates).
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.orientation.to_rotation_matrix().into_inner()
    }

    /// Maps a point from camera coordinates to world coordinates.
    pub fn camera_to_world(&self, p_cam: &Vector3<f64>) -> Vector3<f64> {
        self.orientation * p_cam + self.position
    }

    /// Maps a point from world coordinates to camera coordinates.
    pub fn world_to_camera(&self, p_world: &Vector3<f64>) -> Vector3<f64> {
        self.orientation.inverse() * (p_world - self.position)
    }

    /// The optical axis (camera +z) in world coordinates.
    pub fn viewing_direction(&self) -> Vector3<f64> {
        self.orientation * Vector3::z()
    }

    /// Pitch of the optical axis below the horizon of a z-up world, in degrees: 0 looking
    /// horizontally, 90 looking straight down (nadir), negative looking up.
    pub fn pitch_below_horizon_deg(&self) -> f64 {
        (-self.viewing_direction().z)
            .clamp(-1.0, 1.0)
            .asin()
            .to_degrees()
    }

    /// A camera at `eye` whose optical axis points at `target`; image "up" (camera −y) is as close
    /// to `up` as possible. When the axis is parallel to `up`, world +y (then +x) is used instead, so a
    /// nadir camera in a z-up world has image-up pointing north.
    pub fn look_at(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        up: Vector3<f64>,
    ) -> Result<Self, GeomError> {
        check_finite(&eye, "eye")?;
        check_finite(&target, "target")?;
        let z = target - eye;
        let Some(z) = z.try_normalize(1e-12) else {
            return Err(GeomError::NotRotation("eye and target coincide".into()));
        };
        let mut x = (-up).cross(&z);
        for fallback in [Vector3::y(), Vector3::x()] {
            if x.norm() > 1e-9 {
                break;
            }
            x = (-fallback).cross(&z);
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let r = Matrix3::from_columns(&[x, y, z]);
        let rot = Rotation3::from_matrix_unchecked(r);
        Ok(Self::new(eye, UnitQuaternion::from_rotation_matrix(&rot)))
    }

    /// From COLMAP's `images.txt` convention: `X_cam = R(q_cw) · X_world + t`.
    /// Gives `q = conj(q_cw)`, `C = −R(q_cw)ᵀ · t`.
    pub fn from_colmap(q_cw: UnitQuaternion<f64>, t: Vector3<f64>) -> Self {
        let q = q_cw.inverse();
        Self::new(-(q * t), q)
    }

    /// To COLMAP's convention: `(q_cw, t)` with `q_cw` canonical (`w ≥ 0`).
    pub fn to_colmap(&self) -> (UnitQuaternion<f64>, Vector3<f64>) {
        let q_cw = self.orientation.inverse();
        (canonical(q_cw), -(q_cw * self.position))
    }

    /// From a Cambridge Landmarks `dataset_*.txt` row (NVM convention): `X Y Z` is the camera centre,
    /// `W P Q R` the world-to-camera rotation `q_cw`. Gives `C = XYZ`, `q = conj(WPQR)`.
    pub fn from_cambridge(center: Vector3<f64>, q_cw: UnitQuaternion<f64>) -> Self {
        Self::new(center, q_cw.inverse())
    }

    /// To a Cambridge row: `(C, q_cw)` with `q_cw` canonical.
    pub fn to_cambridge(&self) -> (Vector3<f64>, UnitQuaternion<f64>) {
        (self.position, canonical(self.orientation.inverse()))
    }

    /// From a 4×4 camera-to-world matrix (7-Scenes `frame-*.pose.txt`). The rotation block must be
    /// orthonormal to within 1e-3 (it is re-orthonormalized); the last row must be `0 0 0 1`.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self, GeomError> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(GeomError::NotFinite { what: "matrix" });
        }
        let last = m.row(3);
        if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-6 {
            return Err(GeomError::NotRotation(format!(
                "last row is {} {} {} {}, expected 0 0 0 1",
                last[0], last[1], last[2], last[3]
            )));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let off = (r.transpose() * r - Matrix3::identity()).abs().max();
        if off > 1e-3 {
            return Err(GeomError::NotRotation(format!(
                "rotation block is not orthonormal (RᵀR deviates from I by {off:.2e})"
            )));
        }
        if r.determinant() < 0.0 {
            return Err(GeomError::NotRotation(
                "rotation block is a reflection (determinant < 0)".into(),
            ));
        }
        let rot = Rotation3::from_matrix(&r);
        let position = m.fixed_view::<3, 1>(0, 3).into_owned();
        Ok(Self::new(
            position,
            UnitQuaternion::from_rotation_matrix(&rot),
        ))
    }

    /// The 4×4 camera-to-world matrix `[R C; 0 1]`.
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.rotation_matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.position);
        m
    }

    /// Whether all numbers are finite.
    pub fn is_finite(&self) -> bool {
        self.position.iter().all(|v| v.is_finite())
            && self.orientation.coords.iter().all(|v| v.is_finite())
    }
}

#[derive(Serialize, Deserialize)]
struct XyzJson {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize, Deserialize)]
struct WxyzJson {
    w: f64,
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize, Deserialize)]
struct PoseJson {
    position: XyzJson,
    orientation: WxyzJson,
}

impl Serialize for Pose {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let q = self.orientation;
        PoseJson {
            position: XyzJson {
                x: self.position.x,
                y: self.position.y,
                z: self.position.z,
            },
            orientation: WxyzJson {
                w: q.w,
                x: q.i,
                y: q.j,
                z: q.k,
            },
        }
        .serialize(s)
    }
}

impl<'de> Deserialize<'de> for Pose {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let p = PoseJson::deserialize(d)?;
        let o = p.orientation;
        let (q, _) = unit_quaternion_checked([o.w, o.x, o.y, o.z], 1e-3)
            .map_err(serde::de::Error::custom)?;
        let position = Vector3::new(p.position.x, p.position.y, p.position.z);
        check_finite(&position, "position").map_err(serde::de::Error::custom)?;
        Ok(Self::new(position, q))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
        let q = Quaternion::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        Pose::new(
            Vector3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(0.0..30.0),
            ),
            UnitQuaternion::from_quaternion(q),
        )
    }

    fn assert_same_pose(a: &Pose, b: &Pose) {
        assert_relative_eq!(a.position, b.position, epsilon = 1e-9);
        assert_relative_eq!(a.orientation.coords, b.orientation.coords, epsilon = 1e-9);
    }

    #[test]
    fn two_columns_give_back_their_rotation_near_and_at_half_turns() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut rotations: Vec<UnitQuaternion<f64>> = (0..200)
            .map(|_| random_pose(&mut rng).orientation)
            .collect();
        // Half turns (w = 0) and rotations within 1e-9 of them: where the w ≥ 0 labels flip.
        for axis in [Vector3::x(), Vector3::y(), Vector3::new(0.3, -0.5, 0.8)] {
            for angle in [std::f64::consts::PI, std::f64::consts::PI - 1e-9] {
                let axis = nalgebra::Unit::new_normalize(axis);
                rotations.push(UnitQuaternion::from_axis_angle(&axis, angle));
            }
        }
        for q in rotations {
            let m = q.to_rotation_matrix().into_inner();
            // Any length, and any part of the second column along the first, is undone.
            let k = rng.random_range(0.1..10.0);
            let along = rng.random_range(-3.0..3.0);
            let a = m.column(0) * k;
            let b = m.column(1) * rng.random_range(0.1..10.0) + a * along;
            let got = rotation_from_columns([a.x, a.y, a.z], [b.x, b.y, b.z]).unwrap();
            assert!(got.w >= 0.0);
            assert!(got.angle_to(&q) < 1e-7, "{q:?} -> {got:?}");
        }
        assert!(rotation_from_columns([0.0; 3], [0.0, 1.0, 0.0]).is_none());
        assert!(rotation_from_columns([1.0, 0.0, 0.0], [2.0, 0.0, 0.0]).is_none());
        assert!(rotation_from_columns([f64::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]).is_none());
    }

    #[test]
    fn constructors_are_canonical() {
        let q = UnitQuaternion::from_quaternion(Quaternion::new(-0.5, 0.5, 0.5, 0.5));
        let p = Pose::new(Vector3::zeros(), q);
        assert!(p.orientation.w >= 0.0);
        assert_relative_eq!(
            p.rotation_matrix(),
            q.to_rotation_matrix().into_inner(),
            epsilon = 1e-12
        );
    }

    #[test]
    fn colmap_cambridge_and_matrix_round_trips() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let p = random_pose(&mut rng);
            let (q_cw, t) = p.to_colmap();
            assert!(q_cw.w >= 0.0);
            assert_same_pose(&Pose::from_colmap(q_cw, t), &p);
            let (c, q_cw2) = p.to_cambridge();
            assert_same_pose(&Pose::from_cambridge(c, q_cw2), &p);
            assert_same_pose(&Pose::from_matrix4(&p.to_matrix4()).unwrap(), &p);
            // The COLMAP extrinsics really map world points into the camera frame.
            let x = Vector3::new(1.0, -2.0, 3.0);
            assert_relative_eq!(q_cw * x + t, p.world_to_camera(&x), epsilon = 1e-9);
            assert_relative_eq!(p.camera_to_world(&p.world_to_camera(&x)), x, epsilon = 1e-9);
        }
    }

    /// Hand-worked: a nadir camera 10 m above (3, 4) in a z-up world, image-up to the north.
    /// Camera axes in world: x = east (1,0,0), y (image down) = south (0,−1,0), z = down (0,0,−1).
    /// R = diag(1, −1, −1) = a rotation of 180° about x: q = (0, 1, 0, 0).
    /// COLMAP: q_cw = conj(q) ~ (0, 1, 0, 0) up to sign, t = −R_cw·C = −(3, −4, −10) = (−3, 4, 10).
    #[test]
    fn nadir_camera_hand_worked() {
        let p = Pose::look_at(
            Vector3::new(3.0, 4.0, 10.0),
            Vector3::new(3.0, 4.0, 0.0),
            Vector3::z(),
        )
        .unwrap();
        assert_relative_eq!(
            p.rotation_matrix(),
            Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
            epsilon = 1e-12
        );
        assert_relative_eq!(p.pitch_below_horizon_deg(), 90.0, epsilon = 1e-9);
        let (q_cw, t) = p.to_colmap();
        assert_relative_eq!(q_cw.coords.x.abs(), 1.0, epsilon = 1e-12); // coords = (i, j, k, w)
        assert_relative_eq!(t, Vector3::new(-3.0, 4.0, 10.0), epsilon = 1e-12);
        // The world point straight below lands on the optical axis, 10 m ahead.
        assert_relative_eq!(
            p.world_to_camera(&Vector3::new(3.0, 4.0, 0.0)),
            Vector3::new(0.0, 0.0, 10.0),
            epsilon = 1e-12
        );
        // A point to the north is "up" in the image (negative camera y).
        assert!(p.world_to_camera(&Vector3::new(3.0, 5.0, 0.0)).y < 0.0);
    }

    #[test]
    fn look_at_horizontal_keeps_image_up_to_world_up() {
        let p =
            Pose::look_at(Vector3::zeros(), Vector3::new(0.0, 10.0, 0.0), Vector3::z()).unwrap();
        assert_relative_eq!(p.viewing_direction(), Vector3::y(), epsilon = 1e-12);
        assert_relative_eq!(p.orientation * Vector3::y(), -Vector3::z(), epsilon = 1e-12);
        assert_relative_eq!(p.pitch_below_horizon_deg(), 0.0, epsilon = 1e-9);
        assert!(Pose::look_at(Vector3::zeros(), Vector3::zeros(), Vector3::z()).is_err());
    }

    #[test]
    fn quaternion_checks() {
        let (q, renorm) = unit_quaternion_checked([1.0005, 0.0, 0.0, 0.0], 1e-3).unwrap();
        assert!(renorm);
        assert_relative_eq!(q.w, 1.0);
        let (_, renorm) = unit_quaternion_checked([0.0, 1.0, 0.0, 0.0], 1e-3).unwrap();
        assert!(!renorm);
        assert!(matches!(
            unit_quaternion_checked([1.1, 0.0, 0.0, 0.0], 1e-3),
            Err(GeomError::NotUnitQuaternion { .. })
        ));
        assert!(matches!(
            unit_quaternion_checked([f64::NAN, 0.0, 0.0, 1.0], 1e-3),
            Err(GeomError::NotFinite { .. })
        ));
        let (q, _) = unit_quaternion_checked([-1.0, 0.0, 0.0, 0.0], 1e-3).unwrap();
        assert!(q.w > 0.0);
    }

    #[test]
    fn matrix_validation() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = 2.0;
        assert!(Pose::from_matrix4(&m).is_err());
        let mut m = Matrix4::identity();
        m[(2, 2)] = -1.0;
        assert!(Pose::from_matrix4(&m).is_err(), "reflection accepted");
        let mut m = Matrix4::identity();
        m[(3, 0)] = 1.0;
        assert!(Pose::from_matrix4(&m).is_err());
    }

    #[test]
    fn json_shape_and_round_trip() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let p = random_pose(&mut rng);
        let v = serde_json::to_value(p).unwrap();
        assert!(v["position"]["x"].is_f64() && v["orientation"]["w"].is_f64());
        let back: Pose = serde_json::from_value(v).unwrap();
        assert_same_pose(&back, &p);
        let bad = serde_json::json!({"position":{"x":0,"y":0,"z":0},"orientation":{"w":2,"x":0,"y":0,"z":0}});
        assert!(serde_json::from_value::<Pose>(bad).is_err());
    }
}
