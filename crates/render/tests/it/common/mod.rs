//! Test helpers: mesh files written into temp dirs, an independent bilinear texture sampler, PSNR.
#![allow(dead_code, unreachable_pub)]

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use nalgebra::{Matrix3, Vector3};
use squeezepose_geom::{Camera, Pose};

/// A smooth texture (periods of ≥ 32 texels) so that point sampling and filtered sampling agree.
pub fn smooth_texture(w: u32, h: u32, phase: f64) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let (fx, fy) = (x as f64 / w as f64, y as f64 / h as f64);
        let tau = std::f64::consts::TAU;
        let r = 128.0 + 100.0 * (tau * (2.0 * fx + phase)).sin() * (tau * fy).cos();
        let g = 128.0 + 100.0 * (tau * (3.0 * fy + 0.3 * phase)).cos();
        let b = 128.0 + 90.0 * (tau * (fx + fy + phase)).sin();
        Rgb([r, g, b].map(|v| v.round().clamp(0.0, 255.0) as u8))
    })
}

/// Bilinear sample with repeat wrapping at image-convention coordinates (u right, v down, 0..1
/// across the image), written independently of the crate.
pub fn bilinear(img: &RgbImage, u: f64, v: f64) -> [f64; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let x = u * w as f64 - 0.5;
    let y = v * h as f64 - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    let (tx, ty) = (x - x0, y - y0);
    let px = |xi: i64, yi: i64| {
        let p = img.get_pixel(xi.rem_euclid(w) as u32, yi.rem_euclid(h) as u32);
        [p[0] as f64, p[1] as f64, p[2] as f64]
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (a, b, c, d) = (
        px(x0, y0),
        px(x0 + 1, y0),
        px(x0, y0 + 1),
        px(x0 + 1, y0 + 1),
    );
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] =
            (a[i] * (1.0 - tx) + b[i] * tx) * (1.0 - ty) + (c[i] * (1.0 - tx) + d[i] * tx) * ty;
    }
    out
}

/// PSNR in dB between two images of equal size (peak 255).
pub fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    assert_eq!(a.dimensions(), b.dimensions());
    let mse: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.as_raw().len() as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

/// The world-space ray direction through the centre of pixel (col, row) of a pinhole camera.
pub fn pinhole_ray(camera: &Camera, pose: &Pose, col: u32, row: u32) -> Vector3<f64> {
    let (fx, fy) = camera.focal();
    let (cx, cy) = camera.principal_point();
    let d = Vector3::new(
        (col as f64 + 0.5 - cx) / fx,
        (row as f64 + 0.5 - cy) / fy,
        1.0,
    );
    pose.rotation_matrix() * d
}

/// `K` of a pinhole camera.
pub fn intrinsic_matrix(camera: &Camera) -> Matrix3<f64> {
    let (fx, fy) = camera.focal();
    let (cx, cy) = camera.principal_point();
    Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0)
}

pub fn write_png(dir: &Path, name: &str, img: &RgbImage) -> PathBuf {
    let p = dir.join(name);
    img.save(&p).unwrap();
    p
}

/// The faces of an axis-aligned box: for face `f` (0..6), axis `f / 2`, sign `+` for even `f`.
/// Its texture coordinates are `u` along axis `(a + 1) % 3` and `v` along `(a + 2) % 3`, each
/// 0..1 across the face; corners are counter-clockwise seen from outside.
pub struct BoxFaces {
    pub lo: Vector3<f64>,
    pub hi: Vector3<f64>,
}

impl BoxFaces {
    /// Corners (world) and their (u, v) for face `f`, counter-clockwise around the outward normal.
    pub fn face(&self, f: usize) -> [(Vector3<f64>, [f64; 2]); 4] {
        let a = f / 2;
        let positive = f.is_multiple_of(2);
        let (b, c) = ((a + 1) % 3, (a + 2) % 3);
        let mut corners = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        if !positive {
            corners.reverse();
        }
        corners.map(|[u, v]| {
            let mut p = Vector3::zeros();
            p[a] = if positive { self.hi[a] } else { self.lo[a] };
            p[b] = self.lo[b] + u * (self.hi[b] - self.lo[b]);
            p[c] = self.lo[c] + v * (self.hi[c] - self.lo[c]);
            (p, [u, v])
        })
    }

    /// The nearest face hit by the ray `origin + t·dir`, t > 0: `(face, u, v)` (OBJ texture coords).
    pub fn intersect(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
    ) -> Option<(usize, f64, f64)> {
        let mut best: Option<(f64, usize, f64, f64)> = None;
        for f in 0..6 {
            let a = f / 2;
            let plane = if f % 2 == 0 { self.hi[a] } else { self.lo[a] };
            if dir[a].abs() < 1e-15 {
                continue;
            }
            let t = (plane - origin[a]) / dir[a];
            if t <= 0.0 {
                continue;
            }
            let p = origin + dir * t;
            let (b, c) = ((a + 1) % 3, (a + 2) % 3);
            let u = (p[b] - self.lo[b]) / (self.hi[b] - self.lo[b]);
            let v = (p[c] - self.lo[c]) / (self.hi[c] - self.lo[c]);
            if (0.0..=1.0).contains(&u) && (0.0..=1.0).contains(&v) && best.is_none_or(|b| t < b.0)
            {
                best = Some((t, f, u, v));
            }
        }
        best.map(|(_, f, u, v)| (f, u, v))
    }

    /// An OBJ of the box with material `materials[f]` on face `f` (two triangles per face).
    pub fn obj(&self, mtllib: &str, materials: [&str; 6]) -> String {
        let mut s = format!("mtllib {mtllib}\n");
        for f in 0..6 {
            for (p, [u, v]) in self.face(f) {
                writeln!(s, "v {} {} {}", p.x, p.y, p.z).unwrap();
                writeln!(s, "vt {u} {v}").unwrap();
            }
        }
        for (f, material) in materials.iter().enumerate() {
            let b = 4 * f + 1;
            writeln!(s, "usemtl {material}").unwrap();
            writeln!(s, "f {0}/{0} {1}/{1} {2}/{2}", b, b + 1, b + 2).unwrap();
            writeln!(s, "f {0}/{0} {1}/{1} {2}/{2}", b, b + 2, b + 3).unwrap();
        }
        s
    }
}

/// Standard base64 (with padding), for data URIs in test meshes.
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::new();
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(A[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}
