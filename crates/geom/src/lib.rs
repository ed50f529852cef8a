//! Geometry shared by every squeezepose crate: one set of conventions, everywhere.
//!
//! - **World frame**: right-handed, metres; local ENU (x east, y north, z up) when geo-referenced.
//! - **Camera frame**: OpenCV — x right, y down, z forward along the optical axis.
//! - **A [`Pose`] is camera-to-world**: `X_world = R(q) · X_cam + C`, with the camera centre `C` as
//!   `position` and the unit quaternion `q` (w, x, y, z) as `orientation`, canonical sign `w ≥ 0`.
//! - **Image coordinates** (as in COLMAP): continuous, the top-left corner of the image at (0, 0), the
//!   centre of pixel (col, row) at (col + 0.5, row + 0.5); `u = fx · x/z + cx`.
//!
//! Conversions to and from the dataset conventions (COLMAP, Cambridge/NVM, 7-Scenes) live on [`Pose`];
//! camera intrinsics with distortion on [`Camera`]; error metrics and their summaries in [`metrics`];
//! WGS84 ↔ ECEF ↔ ENU in [`geodetic`].

pub mod camera;
pub mod geodetic;
pub mod metrics;
pub mod pose;

pub use camera::{Camera, CameraModel, MAX_CAMERA_PIXELS, MAX_CAMERA_SIDE};
pub use geodetic::{EnuFrame, Geodetic};
pub use metrics::{ErrorSummary, PoseError, Stats};
pub use nalgebra::{Matrix3, Matrix4, Point2, Quaternion, UnitQuaternion, Vector2, Vector3};
pub use pose::{Pose, rotation_from_columns, unit_quaternion_checked};

/// What can go wrong when building geometric objects from untrusted numbers.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeomError {
    /// A value that must be finite is NaN or infinite.
    #[error("{what} is not finite")]
    NotFinite {
        /// Which value.
        what: &'static str,
    },
    /// A quaternion whose norm is too far from 1 to be a rotation written with rounding.
    #[error("quaternion norm {norm} is not 1 (tolerance {tolerance})")]
    NotUnitQuaternion {
        /// Its norm.
        norm: f64,
        /// The accepted deviation of the norm from 1.
        tolerance: f64,
    },
    /// A 3×3 block that is not a rotation (not orthonormal, or a reflection).
    #[error("matrix is not a rotation: {0}")]
    NotRotation(String),
    /// Camera parameters that do not describe a camera.
    #[error("invalid camera: {0}")]
    InvalidCamera(String),
}
