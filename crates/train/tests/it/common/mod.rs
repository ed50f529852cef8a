//! A posed dataset generated in the test: a textured plane (z = 0) seen by pinhole cameras from known
//! poses, each pixel drawn by the closed-form plane homography (ray from the camera centre through
//! the pixel, intersected with z = 0), 3×3 supersampled. No renderer involved.

#![allow(dead_code, unreachable_pub)]

use std::path::{Path, PathBuf};

use squeezepose_dataset::{Dataset, PosedImage};
use squeezepose_geom::{Pose, UnitQuaternion, Vector3};

/// Image size of the generated views.
pub const W: usize = 64;
/// Image height.
pub const H: usize = 48;
/// Focal length in pixels.
pub const F: f64 = 50.0;

/// The plane's colour at world (x, y): smooth, aperiodic over the scene, distinct everywhere.
pub fn texture(x: f64, y: f64) -> [f64; 3] {
    let r = 0.5 + 0.25 * (1.3 * x).sin() * (0.7 * y + 0.4).cos() + 0.2 * (3.1 * x + 1.7 * y).sin();
    let g = 0.5 + 0.3 * (0.9 * y - 0.5).sin() + 0.15 * (2.3 * x * y * 0.3).cos() * (2.9 * y).sin();
    let b = 0.5
        + 0.3 * ((x - 1.0).powi(2) + (y + 0.5).powi(2)).sqrt().sin()
        + 0.15 * (4.1 * x - 2.0 * y).cos();
    // A checker that is invisible at large scale but gives texture.
    let c = if ((x * 2.0).floor() + (y * 2.0).floor()) as i64 % 2 == 0 {
        0.08
    } else {
        -0.08
    };
    [r + c, g - c, b + c].map(|v: f64| v.clamp(0.0, 1.0))
}

/// Renders the plane from `pose` (camera-to-world, OpenCV axes) as 8-bit RGB.
pub fn render(pose: &Pose) -> Vec<u8> {
    let (cx, cy) = (W as f64 / 2.0, H as f64 / 2.0);
    let r = pose.rotation_matrix();
    let c = pose.position;
    let mut out = vec![0u8; W * H * 3];
    let ss = 3;
    for v in 0..H {
        for u in 0..W {
            let mut acc = [0.0; 3];
            for sv in 0..ss {
                for su in 0..ss {
                    let px = u as f64 + (su as f64 + 0.5) / ss as f64;
                    let py = v as f64 + (sv as f64 + 0.5) / ss as f64;
                    let d = r * Vector3::new((px - cx) / F, (py - cy) / F, 1.0);
                    let col = if d.z < -1e-9 {
                        let t = -c.z / d.z;
                        let p = c + d * t;
                        texture(p.x, p.y)
                    } else {
                        [0.2, 0.2, 0.2]
                    };
                    for k in 0..3 {
                        acc[k] += col[k];
                    }
                }
            }
            for k in 0..3 {
                out[(v * W + u) * 3 + k] = (acc[k] / (ss * ss) as f64 * 255.0).round() as u8;
            }
        }
    }
    out
}

/// A camera at (x, y, height) looking down, yawed by `yaw` and tilted by `tilt` (radians).
pub fn nadir_pose(x: f64, y: f64, height: f64, yaw: f64, tilt: f64) -> Pose {
    // Camera looking down: camera z = world -z; x = world x; y = world -y. Then yaw about world z and
    // tilt about the camera x axis.
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * down
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt);
    Pose::new(Vector3::new(x, y, height), q)
}

/// The pose of grid point (i, j) of an n×n grid over [-2, 2]², with yaw and tilt varying smoothly
/// across the grid; fractional (i, j) give interpolated poses.
pub fn grid_pose(i: f64, j: f64, n: usize) -> Pose {
    let s = 4.0 / (n - 1) as f64;
    let x = -2.0 + i * s;
    let y = -2.0 + j * s;
    let yaw = 0.35 * (x / 2.0) + 0.2 * (y / 2.0);
    let tilt = 0.12 * (y / 2.0);
    let height = 3.0 + 0.3 * (x / 2.0);
    nadir_pose(x, y, height, yaw, tilt)
}

/// Writes PNG `pixels` to `path`.
pub fn write_png(path: &Path, pixels: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), W as u32, H as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(pixels)
        .unwrap();
}

/// Renders `poses` into `dir` as PNG files and returns the dataset (paths resolved).
pub fn make_dataset(dir: &Path, prefix: &str, poses: &[Pose]) -> Dataset {
    std::fs::create_dir_all(dir).unwrap();
    let images = poses
        .iter()
        .enumerate()
        .map(|(k, pose)| {
            let name = format!("{prefix}_{k:03}.png");
            let path: PathBuf = dir.join(&name);
            write_png(&path, &render(pose));
            PosedImage {
                name,
                camera_id: 1,
                pose: *pose,
                path: Some(path),
            }
        })
        .collect();
    Dataset {
        images,
        ..Default::default()
    }
}

/// Training grid (n×n) and held-out interpolated poses (cell centres of the inner cells).
pub fn grid_poses(n: usize) -> (Vec<Pose>, Vec<Pose>) {
    let mut train = Vec::new();
    for i in 0..n {
        for j in 0..n {
            train.push(grid_pose(i as f64, j as f64, n));
        }
    }
    let mut test = Vec::new();
    for i in 1..n - 2 {
        for j in 1..n - 2 {
            test.push(grid_pose(i as f64 + 0.5, j as f64 + 0.5, n));
        }
    }
    (train, test)
}
