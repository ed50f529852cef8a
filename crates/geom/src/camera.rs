//! Camera intrinsics in COLMAP's models, with projection, unprojection and distortion.
//!
//! Image coordinates are continuous, with the top-left corner of the image at (0, 0) and the centre of
//! pixel (col, row) at (col + 0.5, row + 0.5), as in COLMAP. The camera frame is OpenCV's.

use nalgebra::{Point2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::GeomError;

/// Largest image side a camera may declare, pixels: renders and decodes are sized from it, so it
/// bounds their memory (a camera is user input).
pub const MAX_CAMERA_SIDE: u32 = 32_768;

/// Largest image a camera may declare, pixels: 2^26 (8192 × 8192), the limit of the images the
/// service decodes (`squeezepose_model::preprocess::MAX_PIXELS`).
pub const MAX_CAMERA_PIXELS: u64 = 1 << 26;

/// The intrinsic model and its parameters (COLMAP's names and parameter order).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "SCREAMING_SNAKE_CASE")]
pub enum CameraModel {
    /// `f, cx, cy`.
    SimplePinhole {
        /// Focal length in pixels (both axes).
        f: f64,
        /// Principal point x.
        cx: f64,
        /// Principal point y.
        cy: f64,
    },
    /// `fx, fy, cx, cy`.
    Pinhole {
        /// Focal length x in pixels.
        fx: f64,
        /// Focal length y in pixels.
        fy: f64,
        /// Principal point x.
        cx: f64,
        /// Principal point y.
        cy: f64,
    },
    /// `f, cx, cy, k`: one radial coefficient.
    SimpleRadial {
        /// Focal length in pixels.
        f: f64,
        /// Principal point x.
        cx: f64,
        /// Principal point y.
        cy: f64,
        /// Radial coefficient of r².
        k: f64,
    },
    /// `f, cx, cy, k1, k2`: two radial coefficients.
    Radial {
        /// Focal length in pixels.
        f: f64,
        /// Principal point x.
        cx: f64,
        /// Principal point y.
        cy: f64,
        /// Radial coefficient of r².
        k1: f64,
        /// Radial coefficient of r⁴.
        k2: f64,
    },
    /// `fx, fy, cx, cy, k1, k2, p1, p2`: OpenCV's radial and tangential distortion.
    #[serde(rename = "OPENCV")]
    OpenCv {
        /// Focal length x in pixels.
        fx: f64,
        /// Focal length y in pixels.
        fy: f64,
        /// Principal point x.
        cx: f64,
        /// Principal point y.
        cy: f64,
        /// Radial coefficient of r².
        k1: f64,
        /// Radial coefficient of r⁴.
        k2: f64,
        /// Tangential coefficient p1.
        p1: f64,
        /// Tangential coefficient p2.
        p2: f64,
    },
}

/// A camera: image size in pixels and intrinsic model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Intrinsic model and parameters.
    #[serde(flatten)]
    pub model: CameraModel,
}

/// The COLMAP model names this crate reads and writes.
pub const SUPPORTED_MODELS: [&str; 5] = [
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
];

impl Camera {
    /// A distortion-free pinhole camera.
    pub fn pinhole(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            model: CameraModel::Pinhole { fx, fy, cx, cy },
        }
    }

    /// Builds a camera from a COLMAP model name and its parameters, validating them.
    pub fn from_colmap(
        model: &str,
        width: u32,
        height: u32,
        params: &[f64],
    ) -> Result<Self, GeomError> {
        let expected = match model {
            "SIMPLE_PINHOLE" => 3,
            "PINHOLE" => 4,
            "SIMPLE_RADIAL" => 4,
            "RADIAL" => 5,
            "OPENCV" => 8,
            other => {
                return Err(GeomError::InvalidCamera(format!(
                    "unknown camera model {other:?} (supported: {})",
                    SUPPORTED_MODELS.join(", ")
                )));
            }
        };
        if params.len() != expected {
            return Err(GeomError::InvalidCamera(format!(
                "{model} takes {expected} parameters, got {}",
                params.len()
            )));
        }
        let p = params;
        let model = match model {
            "SIMPLE_PINHOLE" => CameraModel::SimplePinhole {
                f: p[0],
                cx: p[1],
                cy: p[2],
            },
            "PINHOLE" => CameraModel::Pinhole {
                fx: p[0],
                fy: p[1],
                cx: p[2],
                cy: p[3],
            },
            "SIMPLE_RADIAL" => CameraModel::SimpleRadial {
                f: p[0],
                cx: p[1],
                cy: p[2],
                k: p[3],
            },
            "RADIAL" => CameraModel::Radial {
                f: p[0],
                cx: p[1],
                cy: p[2],
                k1: p[3],
                k2: p[4],
            },
            _ => CameraModel::OpenCv {
                fx: p[0],
                fy: p[1],
                cx: p[2],
                cy: p[3],
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
            },
        };
        let camera = Self {
            width,
            height,
            model,
        };
        camera.validate()?;
        Ok(camera)
    }

    /// Parses `fx,fy,cx,cy,w,h` (a pinhole camera, as given on the command line).
    pub fn parse_intrinsics(text: &str) -> Result<Self, GeomError> {
        let parts: Vec<&str> = text.split(',').map(str::trim).collect();
        if parts.len() != 6 {
            return Err(GeomError::InvalidCamera(format!(
                "expected fx,fy,cx,cy,width,height, got {text:?}"
            )));
        }
        let num = |i: usize| -> Result<f64, GeomError> {
            parts[i]
                .parse::<f64>()
                .map_err(|_| GeomError::InvalidCamera(format!("{:?} is not a number", parts[i])))
        };
        let dim = |i: usize| -> Result<u32, GeomError> {
            parts[i].parse::<u32>().map_err(|_| {
                GeomError::InvalidCamera(format!("{:?} is not a pixel count", parts[i]))
            })
        };
        let camera = Self::pinhole(num(0)?, num(1)?, num(2)?, num(3)?, dim(4)?, dim(5)?);
        camera.validate()?;
        Ok(camera)
    }

    /// Checks size (non-empty, at most [`MAX_CAMERA_SIDE`] a side and [`MAX_CAMERA_PIXELS`] in
    /// all), focal lengths and finiteness.
    pub fn validate(&self) -> Result<(), GeomError> {
        if self.width == 0 || self.height == 0 {
            return Err(GeomError::InvalidCamera(format!(
                "image size {}x{} is empty",
                self.width, self.height
            )));
        }
        if self.width > MAX_CAMERA_SIDE
            || self.height > MAX_CAMERA_SIDE
            || u64::from(self.width) * u64::from(self.height) > MAX_CAMERA_PIXELS
        {
            return Err(GeomError::InvalidCamera(format!(
                "image size {}x{} is over the limit ({MAX_CAMERA_SIDE} a side, {} megapixels)",
                self.width,
                self.height,
                MAX_CAMERA_PIXELS / 1_000_000
            )));
        }
        let params = self.colmap_params();
        if params.iter().any(|v| !v.is_finite()) {
            return Err(GeomError::InvalidCamera("a parameter is not finite".into()));
        }
        let (fx, fy) = self.focal();
        if fx <= 0.0 || fy <= 0.0 {
            return Err(GeomError::InvalidCamera(format!(
                "focal lengths must be positive, got {fx}, {fy}"
            )));
        }
        Ok(())
    }

    /// COLMAP's model name.
    pub fn colmap_model(&self) -> &'static str {
        match self.model {
            CameraModel::SimplePinhole { .. } => "SIMPLE_PINHOLE",
            CameraModel::Pinhole { .. } => "PINHOLE",
            CameraModel::SimpleRadial { .. } => "SIMPLE_RADIAL",
            CameraModel::Radial { .. } => "RADIAL",
            CameraModel::OpenCv { .. } => "OPENCV",
        }
    }

    /// COLMAP's parameter list, in COLMAP's order.
    pub fn colmap_params(&self) -> Vec<f64> {
        match self.model {
            CameraModel::SimplePinhole { f, cx, cy } => vec![f, cx, cy],
            CameraModel::Pinhole { fx, fy, cx, cy } => vec![fx, fy, cx, cy],
            CameraModel::SimpleRadial { f, cx, cy, k } => vec![f, cx, cy, k],
            CameraModel::Radial { f, cx, cy, k1, k2 } => vec![f, cx, cy, k1, k2],
            CameraModel::OpenCv {
                fx,
                fy,
                cx,
                cy,
                k1,
                k2,
                p1,
                p2,
            } => {
                vec![fx, fy, cx, cy, k1, k2, p1, p2]
            }
        }
    }

    /// Focal lengths `(fx, fy)` in pixels.
    pub fn focal(&self) -> (f64, f64) {
        match self.model {
            CameraModel::SimplePinhole { f, .. }
            | CameraModel::SimpleRadial { f, .. }
            | CameraModel::Radial { f, .. } => (f, f),
            CameraModel::Pinhole { fx, fy, .. } | CameraModel::OpenCv { fx, fy, .. } => (fx, fy),
        }
    }

    /// Principal point `(cx, cy)` in pixels.
    pub fn principal_point(&self) -> (f64, f64) {
        match self.model {
            CameraModel::SimplePinhole { cx, cy, .. }
            | CameraModel::Pinhole { cx, cy, .. }
            | CameraModel::SimpleRadial { cx, cy, .. }
            | CameraModel::Radial { cx, cy, .. }
            | CameraModel::OpenCv { cx, cy, .. } => (cx, cy),
        }
    }

    /// Whether the model has non-zero distortion.
    pub fn has_distortion(&self) -> bool {
        match self.model {
            CameraModel::SimplePinhole { .. } | CameraModel::Pinhole { .. } => false,
            CameraModel::SimpleRadial { k, .. } => k != 0.0,
            CameraModel::Radial { k1, k2, .. } => k1 != 0.0 || k2 != 0.0,
            CameraModel::OpenCv { k1, k2, p1, p2, .. } => {
                k1 != 0.0 || k2 != 0.0 || p1 != 0.0 || p2 != 0.0
            }
        }
    }

    /// The same camera without distortion (its pinhole part).
    pub fn pinhole_part(&self) -> Self {
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        Self::pinhole(fx, fy, cx, cy, self.width, self.height)
    }

    /// Horizontal and vertical field of view in degrees (of the pinhole part).
    pub fn field_of_view_deg(&self) -> (f64, f64) {
        let (fx, fy) = self.focal();
        (
            2.0 * (self.width as f64 / (2.0 * fx)).atan().to_degrees(),
            2.0 * (self.height as f64 / (2.0 * fy)).atan().to_degrees(),
        )
    }

    /// The camera of the same lens for an image resized to `width × height` (pixel grid scaled).
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        let model = match self.model {
            CameraModel::SimplePinhole { f, cx, cy } if sx == sy => CameraModel::SimplePinhole {
                f: f * sx,
                cx: cx * sx,
                cy: cy * sy,
            },
            CameraModel::SimpleRadial { f, cx, cy, k } if sx == sy => CameraModel::SimpleRadial {
                f: f * sx,
                cx: cx * sx,
                cy: cy * sy,
                k,
            },
            CameraModel::Radial { f, cx, cy, k1, k2 } if sx == sy => CameraModel::Radial {
                f: f * sx,
                cx: cx * sx,
                cy: cy * sy,
                k1,
                k2,
            },
            _ => {
                let (fx, fy) = self.focal();
                let (cx, cy) = self.principal_point();
                let (k1, k2, p1, p2) = self.opencv_distortion();
                CameraModel::OpenCv {
                    fx: fx * sx,
                    fy: fy * sy,
                    cx: cx * sx,
                    cy: cy * sy,
                    k1,
                    k2,
                    p1,
                    p2,
                }
            }
        };
        let mut out = Self {
            width,
            height,
            model,
        };
        if !out.has_distortion() {
            out = match out.model {
                CameraModel::OpenCv { .. } => out.pinhole_part(),
                _ => out,
            };
        }
        out
    }

    /// Distortion coefficients as OpenCV's `(k1, k2, p1, p2)` (every model here is a special case).
    pub fn opencv_distortion(&self) -> (f64, f64, f64, f64) {
        match self.model {
            CameraModel::SimplePinhole { .. } | CameraModel::Pinhole { .. } => (0.0, 0.0, 0.0, 0.0),
            CameraModel::SimpleRadial { k, .. } => (k, 0.0, 0.0, 0.0),
            CameraModel::Radial { k1, k2, .. } => (k1, k2, 0.0, 0.0),
            CameraModel::OpenCv { k1, k2, p1, p2, .. } => (k1, k2, p1, p2),
        }
    }

    /// Applies the lens distortion to normalized image coordinates `(x/z, y/z)`.
    pub fn distort(&self, n: Vector2<f64>) -> Vector2<f64> {
        let (k1, k2, p1, p2) = self.opencv_distortion();
        let (u, v) = (n.x, n.y);
        let r2 = u * u + v * v;
        let radial = k1 * r2 + k2 * r2 * r2;
        Vector2::new(
            u + u * radial + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u),
            v + v * radial + 2.0 * p2 * u * v + p1 * (r2 + 2.0 * v * v),
        )
    }

    /// Inverts [`Camera::distort`] by Newton's method (exact for distortion-free models).
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        if !self.has_distortion() {
            return d;
        }
        let mut n = d;
        for _ in 0..50 {
            let residual = self.distort(n) - d;
            if residual.norm() < 1e-14 {
                break;
            }
            let h = 1e-7;
            let jx = (self.distort(n + Vector2::new(h, 0.0)) - self.distort(n)) / h;
            let jy = (self.distort(n + Vector2::new(0.0, h)) - self.distort(n)) / h;
            let j = nalgebra::Matrix2::from_columns(&[jx, jy]);
            match j.try_inverse() {
                Some(inv) => n -= inv * residual,
                None => break,
            }
        }
        n
    }

    /// Projects a point in camera coordinates to image coordinates; `None` behind the camera
    /// (z ≤ 0). The result may lie outside the image.
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Point2<f64>> {
        if p_cam.z <= 0.0 || !p_cam.iter().all(|v| v.is_finite()) {
            return None;
        }
        let d = self.distort(Vector2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z));
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        Some(Point2::new(fx * d.x + cx, fy * d.y + cy))
    }

    /// The viewing ray of an image point, in camera coordinates, scaled to z = 1.
    pub fn unproject(&self, pixel: &Point2<f64>) -> Vector3<f64> {
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        let n = self.undistort(Vector2::new((pixel.x - cx) / fx, (pixel.y - cy) / fy));
        Vector3::new(n.x, n.y, 1.0)
    }

    /// Whether an image point lies inside the image rectangle.
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= 0.0
            && pixel.y >= 0.0
            && pixel.x < self.width as f64
            && pixel.y < self.height as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn all_models() -> Vec<Camera> {
        vec![
            Camera::from_colmap("SIMPLE_PINHOLE", 640, 480, &[500.0, 320.0, 240.0]).unwrap(),
            Camera::from_colmap("PINHOLE", 640, 480, &[500.0, 510.0, 321.0, 239.0]).unwrap(),
            Camera::from_colmap("SIMPLE_RADIAL", 640, 480, &[500.0, 320.0, 240.0, -0.08]).unwrap(),
            Camera::from_colmap("RADIAL", 640, 480, &[500.0, 320.0, 240.0, -0.1, 0.02]).unwrap(),
            Camera::from_colmap(
                "OPENCV",
                640,
                480,
                &[500.0, 505.0, 320.0, 240.0, -0.1, 0.01, 0.001, -0.002],
            )
            .unwrap(),
        ]
    }

    #[test]
    fn validate_bounds_the_image_size() {
        let ok = Camera::pinhole(500.0, 500.0, 320.0, 240.0, 8192, 8192);
        assert!(ok.validate().is_ok());
        for (w, h) in [(8192, 4_000_000_000), (8193, 8192), (32_769, 1), (0, 480)] {
            let c = Camera::pinhole(500.0, 500.0, 320.0, 240.0, w, h);
            assert!(c.validate().is_err(), "{w}x{h} accepted");
        }
        let c = Camera::pinhole(-1.0, 500.0, 320.0, 240.0, 640, 480);
        assert!(c.validate().is_err());
        let c = Camera::pinhole(500.0, f64::NAN, 320.0, 240.0, 640, 480);
        assert!(c.validate().is_err());
    }

    #[test]
    fn pinhole_projection_hand_worked() {
        let c = Camera::pinhole(500.0, 400.0, 320.0, 240.0, 640, 480);
        let px = c.project(&Vector3::new(1.0, -2.0, 4.0)).unwrap();
        assert_relative_eq!(px, Point2::new(320.0 + 125.0, 240.0 - 200.0));
        assert!(c.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(c.contains(&px));
    }

    #[test]
    fn opencv_distortion_matches_the_reference_formula() {
        // OpenCV's documented model, written out by hand for one point.
        let (k1, k2, p1, p2) = (-0.1, 0.01, 0.001, -0.002);
        let (x, y) = (0.3_f64, -0.2_f64);
        let r2 = x * x + y * y;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let c = all_models()[4];
        let got = c.project(&Vector3::new(x, y, 1.0)).unwrap();
        assert_relative_eq!(
            got,
            Point2::new(500.0 * xd + 320.0, 505.0 * yd + 240.0),
            epsilon = 1e-9
        );
    }

    #[test]
    fn unproject_inverts_project_for_every_model() {
        for c in all_models() {
            for &(x, y) in &[(0.0, 0.0), (0.4, -0.3), (-0.5, 0.35), (0.1, 0.2)] {
                let p = Vector3::new(x * 3.0, y * 3.0, 3.0);
                let px = c.project(&p).unwrap();
                let ray = c.unproject(&px);
                assert_relative_eq!(ray, Vector3::new(x, y, 1.0), epsilon = 1e-9);
            }
        }
    }

    #[test]
    fn colmap_params_round_trip_and_validation() {
        for c in all_models() {
            let back = Camera::from_colmap(c.colmap_model(), c.width, c.height, &c.colmap_params())
                .unwrap();
            assert_eq!(back, c);
        }
        assert!(Camera::from_colmap("FISHEYE", 640, 480, &[1.0]).is_err());
        assert!(Camera::from_colmap("PINHOLE", 640, 480, &[1.0, 2.0]).is_err());
        assert!(Camera::from_colmap("PINHOLE", 0, 480, &[1.0, 1.0, 1.0, 1.0]).is_err());
        assert!(Camera::from_colmap("PINHOLE", 64, 48, &[f64::NAN, 1.0, 1.0, 1.0]).is_err());
        assert!(Camera::from_colmap("PINHOLE", 64, 48, &[-1.0, 1.0, 1.0, 1.0]).is_err());
    }

    #[test]
    fn parse_intrinsics_and_resize() {
        let c = Camera::parse_intrinsics("500, 500, 320, 240, 640, 480").unwrap();
        assert_eq!(c, Camera::pinhole(500.0, 500.0, 320.0, 240.0, 640, 480));
        assert!(Camera::parse_intrinsics("1,2,3").is_err());
        assert!(Camera::parse_intrinsics("a,2,3,4,5,6").is_err());
        let half = c.resized(320, 240);
        assert_eq!(half.focal(), (250.0, 250.0));
        assert_eq!(half.principal_point(), (160.0, 120.0));
        // The same world point lands on the same relative spot of the resized image.
        let p = Vector3::new(0.2, -0.1, 1.0);
        let a = c.project(&p).unwrap();
        let b = half.project(&p).unwrap();
        assert_relative_eq!(a.x / 2.0, b.x, epsilon = 1e-12);
        let (hfov, _) = c.field_of_view_deg();
        assert_relative_eq!(hfov, 2.0 * (320.0_f64 / 500.0).atan().to_degrees());
    }

    #[test]
    fn json_uses_colmap_names() {
        let c = all_models()[4];
        let v = serde_json::to_value(c).unwrap();
        assert_eq!(v["model"], "OPENCV");
        assert_eq!(v["width"], 640);
        let back: Camera = serde_json::from_value(v).unwrap();
        assert_eq!(back, c);
    }
}
