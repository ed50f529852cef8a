//! The CPU rasterizer: a visibility pass (z-buffer of triangle ids, near-plane clipping, no culling)
//! in the pinhole image of the camera, then a shading pass that intersects each output pixel's ray
//! with its visible triangle for exact, perspective-correct attributes and mip levels.

use image::RgbImage;
use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;
use squeezepose_geom::{Camera, Point2, Pose};

use crate::RenderError;
use crate::scene::{HAS_UV, Scene};

const NONE: u32 = u32::MAX;

/// How views are rendered.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Colour of pixels that see no geometry.
    pub background: [u8; 3],
    /// Near clipping plane: distance along the optical axis in metres; geometry closer than this is
    /// clipped away.
    pub near: f64,
    /// Supersampling factor per axis (1 = one sample per pixel; `k` renders `k × k` samples per pixel
    /// and averages them, which also anti-aliases silhouettes). Clamped to 1..=8.
    pub supersample: u32,
    /// Trilinear mip-mapping (on by default). Off samples the full-resolution texture bilinearly,
    /// which aliases when the texture is minified.
    pub mipmaps: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            background: [0, 0, 0],
            near: 0.01,
            supersample: 1,
            mipmaps: true,
        }
    }
}

/// How much of a view is covered by geometry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Coverage {
    /// Pixels (samples) in the view.
    pub pixels: usize,
    /// Pixels that see a triangle.
    pub covered: usize,
    /// Pixels that see the front side of a triangle (counter-clockwise corners as seen from the
    /// camera, the OBJ/glTF convention). A camera inside a closed mesh sees only back faces.
    pub front: usize,
}

impl Coverage {
    /// Share of pixels that see any triangle.
    pub fn fraction(&self) -> f64 {
        self.covered as f64 / self.pixels.max(1) as f64
    }

    /// Share of pixels that see the front side of a triangle.
    pub fn front_fraction(&self) -> f64 {
        self.front as f64 / self.pixels.max(1) as f64
    }
}

/// The pinhole raster in which triangles are drawn.
#[derive(Clone, Debug)]
struct Grid {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: usize,
    height: usize,
}

/// A scene prepared for rendering with one camera: reusable for any number of poses, `Sync`.
#[derive(Debug)]
pub struct Renderer<'a> {
    scene: &'a Scene,
    camera: Camera,
    options: RenderOptions,
    /// Samples per axis and output size in samples.
    k: u32,
    width: usize,
    height: usize,
    grid: Grid,
    /// With distortion: the undistorted normalized image coordinates of every sample.
    rays: Option<Vec<[f32; 2]>>,
}

/// Renders one view of `scene` from `pose` with `camera` (a convenience over [`Renderer`], which
/// should be reused when rendering many views with one camera).
pub fn render(
    scene: &Scene,
    camera: &Camera,
    pose: &Pose,
    options: &RenderOptions,
) -> Result<RgbImage, RenderError> {
    Ok(Renderer::new(scene, camera, options)?.render(pose))
}

/// Per-view scratch buffers.
struct Frame {
    cam: Vec<[f32; 3]>,
    depth: Vec<f32>,
    ids: Vec<u32>,
}

impl<'a> Renderer<'a> {
    /// Prepares `scene` for `camera` (validated; with distortion, the per-pixel rays are computed
    /// here once).
    pub fn new(
        scene: &'a Scene,
        camera: &Camera,
        options: &RenderOptions,
    ) -> Result<Self, RenderError> {
        camera
            .validate()
            .map_err(|e| RenderError::InvalidInput(format!("camera: {e}")))?;
        if options.near.is_nan() || options.near <= 0.0 || options.near.is_infinite() {
            return Err(RenderError::InvalidInput(format!(
                "near plane must be positive, got {}",
                options.near
            )));
        }
        let k = options.supersample.clamp(1, 8);
        let sampled = if k == 1 {
            *camera
        } else {
            camera.resized(camera.width * k, camera.height * k)
        };
        let (width, height) = (sampled.width as usize, sampled.height as usize);
        let (fx, fy) = sampled.focal();
        let (cx, cy) = sampled.principal_point();
        let (grid, rays) = if sampled.has_distortion() {
            let mut rays = Vec::with_capacity(width * height);
            let (mut lo, mut hi) = (
                Vector2::repeat(f64::INFINITY),
                Vector2::repeat(f64::NEG_INFINITY),
            );
            for row in 0..height {
                for col in 0..width {
                    let n = sampled.unproject(&Point2::new(col as f64 + 0.5, row as f64 + 0.5));
                    let n = Vector2::new(n.x, n.y);
                    if n.iter().all(|v| v.is_finite()) {
                        lo = lo.inf(&n);
                        hi = hi.sup(&n);
                        rays.push([n.x as f32, n.y as f32]);
                    } else {
                        rays.push([f32::NAN; 2]);
                    }
                }
            }
            // The pinhole raster covers every undistorted sample, at most 4× the size per axis.
            let (x0, x1) = clamp_span(
                lo.x,
                hi.x,
                (cx - 2.0 * width as f64) / fx,
                (cx + 2.0 * width as f64) / fx,
            );
            let (y0, y1) = clamp_span(
                lo.y,
                hi.y,
                (cy - 2.0 * height as f64) / fy,
                (cy + 2.0 * height as f64) / fy,
            );
            let gw = ((x1 - x0) * fx).ceil() as usize + 2;
            let gh = ((y1 - y0) * fy).ceil() as usize + 2;
            let grid = Grid {
                fx,
                fy,
                cx: -x0 * fx + 1.0,
                cy: -y0 * fy + 1.0,
                width: gw.max(1),
                height: gh.max(1),
            };
            (grid, Some(rays))
        } else {
            (
                Grid {
                    fx,
                    fy,
                    cx,
                    cy,
                    width,
                    height,
                },
                None,
            )
        };
        Ok(Self {
            scene,
            camera: *camera,
            options: options.clone(),
            k,
            width,
            height,
            grid,
            rays,
        })
    }

    /// The output camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Renders one view.
    pub fn render(&self, pose: &Pose) -> RgbImage {
        self.render_with_coverage(pose).0
    }

    /// Renders views in parallel (rayon), in the order of `poses`.
    pub fn render_all(&self, poses: &[Pose]) -> Vec<RgbImage> {
        poses.par_iter().map(|p| self.render(p)).collect()
    }

    /// Renders views in parallel (rayon) and hands each to `sink` with its index as soon as it is
    /// done (in no particular order); stops at the first error `sink` returns.
    pub fn render_each<E: Send>(
        &self,
        poses: &[Pose],
        sink: impl Fn(usize, RgbImage) -> Result<(), E> + Sync,
    ) -> Result<(), E> {
        poses
            .par_iter()
            .enumerate()
            .try_for_each(|(i, p)| sink(i, self.render(p)))
    }

    /// Renders one view and says how much of it the mesh covers.
    pub fn render_with_coverage(&self, pose: &Pose) -> (RgbImage, Coverage) {
        let frame = self.visibility(pose);
        let mut samples = vec![[0f32; 3]; self.width * self.height];
        let coverage = self.shade(&frame, Some(&mut samples));
        (self.resolve(&samples), coverage)
    }

    /// How much of the view from `pose` the mesh covers, without shading.
    pub fn coverage(&self, pose: &Pose) -> Coverage {
        let frame = self.visibility(pose);
        self.shade(&frame, None)
    }

    fn visibility(&self, pose: &Pose) -> Frame {
        let g = &self.grid;
        let mut frame = Frame {
            cam: Vec::new(),
            depth: vec![0.0; g.width * g.height],
            ids: vec![NONE; g.width * g.height],
        };
        if !pose.is_finite() {
            return frame;
        }
        let rt: Matrix3<f64> = pose.rotation_matrix().transpose();
        let c = pose.position;
        let near = self.options.near;
        let scene = self.scene;
        // Camera coordinates (f32 for shading) and pinhole projections (f64 for rasterizing).
        let mut proj: Vec<[f64; 3]> = Vec::with_capacity(scene.positions.len());
        frame.cam.reserve(scene.positions.len());
        for p in &scene.positions {
            let q = rt * (p - c);
            frame.cam.push([q.x as f32, q.y as f32, q.z as f32]);
            if q.z >= near {
                let iz = 1.0 / q.z;
                proj.push([g.fx * q.x * iz + g.cx, g.fy * q.y * iz + g.cy, iz]);
            } else {
                proj.push([0.0, 0.0, -1.0]);
            }
        }
        let mut raster = Raster {
            width: g.width,
            height: g.height,
            depth: &mut frame.depth,
            ids: &mut frame.ids,
        };
        for (ti, t) in scene.triangles.iter().enumerate() {
            let [a, b, cc] = t.vertices.map(|v| v as usize);
            let (pa, pb, pc) = (proj[a], proj[b], proj[cc]);
            let in_front = (pa[2] > 0.0) as u8 + (pb[2] > 0.0) as u8 + (pc[2] > 0.0) as u8;
            match in_front {
                3 => raster.triangle(pa, pb, pc, ti as u32),
                0 => {}
                _ => {
                    // Clip against z = near in camera coordinates (Sutherland–Hodgman, one plane).
                    let corners = [a, b, cc].map(|v| rt * (scene.positions[v] - c));
                    let mut poly: [[f64; 3]; 4] = [[0.0; 3]; 4];
                    let mut n = 0;
                    for i in 0..3 {
                        let (p, q) = (corners[i], corners[(i + 1) % 3]);
                        let (pin, qin) = (p.z >= near, q.z >= near);
                        if pin {
                            poly[n] = project(g, &p);
                            n += 1;
                        }
                        if pin != qin {
                            let s = (near - p.z) / (q.z - p.z);
                            let mut x = p + (q - p) * s;
                            x.z = near;
                            poly[n] = project(g, &x);
                            n += 1;
                        }
                    }
                    for i in 1..n.saturating_sub(1) {
                        raster.triangle(poly[0], poly[i], poly[i + 1], ti as u32);
                    }
                }
            }
        }
        frame
    }

    /// Shades every sample (when `out` is given) and counts coverage.
    fn shade(&self, frame: &Frame, mut out: Option<&mut Vec<[f32; 3]>>) -> Coverage {
        let g = &self.grid;
        let scene = self.scene;
        let bg = self.options.background.map(|v| v as f32);
        let mut coverage = Coverage {
            pixels: self.width * self.height,
            ..Coverage::default()
        };
        let (w, h) = (self.width, self.height);
        for row in 0..h {
            for col in 0..w {
                let o = row * w + col;
                // The sample's ray (z = 1) and the rays of its right and lower neighbours.
                let (ray, id) = match &self.rays {
                    None => {
                        let d = [
                            ((col as f64 + 0.5 - g.cx) / g.fx) as f32,
                            ((row as f64 + 0.5 - g.cy) / g.fy) as f32,
                        ];
                        (d, frame.ids[o])
                    }
                    Some(rays) => {
                        let d = rays[o];
                        let gx = (g.fx * d[0] as f64 + g.cx).floor();
                        let gy = (g.fy * d[1] as f64 + g.cy).floor();
                        let id = if gx >= 0.0
                            && gy >= 0.0
                            && (gx as usize) < g.width
                            && (gy as usize) < g.height
                        {
                            frame.ids[gy as usize * g.width + gx as usize]
                        } else {
                            NONE
                        };
                        (d, id)
                    }
                };
                if id == NONE {
                    if let Some(out) = out.as_deref_mut() {
                        out[o] = bg;
                    }
                    continue;
                }
                let t = &scene.triangles[id as usize];
                let [p0, p1, p2] = t.vertices.map(|v| Vector3::from(frame.cam[v as usize]));
                coverage.covered += 1;
                let normal = (p1 - p0).cross(&(p2 - p0));
                if normal.dot(&p0) < 0.0 {
                    coverage.front += 1;
                }
                let Some(out) = out.as_deref_mut() else {
                    continue;
                };
                let n = [p1.cross(&p2), p2.cross(&p0), p0.cross(&p1)];
                let d = Vector3::new(ray[0], ray[1], 1.0);
                let lambda = |d: &Vector3<f32>| -> [f32; 3] {
                    let e = [n[0].dot(d), n[1].dot(d), n[2].dot(d)];
                    let s = e[0] + e[1] + e[2];
                    [e[0] / s, e[1] / s, e[2] / s]
                };
                let l = lambda(&d);
                // Clamp into the triangle (rounding, or a neighbouring grid sample with distortion).
                let lc = {
                    let c = l.map(|v| if v.is_finite() { v.max(0.0) } else { 0.0 });
                    let s = c[0] + c[1] + c[2];
                    if s > 0.0 {
                        c.map(|v| v / s)
                    } else {
                        [1.0 / 3.0; 3]
                    }
                };
                let material = &scene.materials[t.material as usize];
                let mut color = material.color.map(|v| v * 255.0);
                let vc = t.vertices.map(|v| scene.colors[v as usize]);
                for ch in 0..3 {
                    color[ch] *= lc[0] * vc[0][ch] + lc[1] * vc[1][ch] + lc[2] * vc[2][ch];
                }
                if let (Some(texture), true) = (&material.texture, t.flags & HAS_UV != 0) {
                    let uv = t.vertices.map(|v| scene.uvs[v as usize]);
                    let at = |l: &[f32; 3]| {
                        [
                            l[0] * uv[0][0] + l[1] * uv[1][0] + l[2] * uv[2][0],
                            l[0] * uv[0][1] + l[1] * uv[1][1] + l[2] * uv[2][1],
                        ]
                    };
                    let st = at(&lc);
                    let lod = if self.options.mipmaps {
                        let (dx, dy) = self.neighbour_steps(col, row, &ray);
                        let lx = lambda(&(d + dx));
                        let ly = lambda(&(d + dy));
                        let s0 = at(&l);
                        let (sx, sy) = (at(&lx), at(&ly));
                        let (tw, th) = texture.dimensions();
                        let (tw, th) = (tw as f32, th as f32);
                        let gx = ((sx[0] - s0[0]) * tw).powi(2) + ((sx[1] - s0[1]) * th).powi(2);
                        let gy = ((sy[0] - s0[0]) * tw).powi(2) + ((sy[1] - s0[1]) * th).powi(2);
                        0.5 * fast_log2(gx.max(gy))
                    } else {
                        0.0
                    };
                    let texel = texture.sample(st[0], st[1], lod);
                    for ch in 0..3 {
                        color[ch] *= texel[ch] / 255.0;
                    }
                }
                out[o] = color;
            }
        }
        coverage
    }

    /// The ray steps to the right and lower neighbouring samples.
    fn neighbour_steps(
        &self,
        col: usize,
        row: usize,
        ray: &[f32; 2],
    ) -> (Vector3<f32>, Vector3<f32>) {
        match &self.rays {
            None => (
                Vector3::new((1.0 / self.grid.fx) as f32, 0.0, 0.0),
                Vector3::new(0.0, (1.0 / self.grid.fy) as f32, 0.0),
            ),
            Some(rays) => {
                let (w, h) = (self.width, self.height);
                let step = |other: usize, sign: f32| -> Vector3<f32> {
                    let r = rays[other];
                    let v = Vector3::new((r[0] - ray[0]) * sign, (r[1] - ray[1]) * sign, 0.0);
                    if v.iter().all(|c| c.is_finite()) {
                        v
                    } else {
                        Vector3::zeros()
                    }
                };
                let dx = if col + 1 < w {
                    step(row * w + col + 1, 1.0)
                } else if col > 0 {
                    step(row * w + col - 1, -1.0)
                } else {
                    Vector3::zeros()
                };
                let dy = if row + 1 < h {
                    step((row + 1) * w + col, 1.0)
                } else if row > 0 {
                    step((row - 1) * w + col, -1.0)
                } else {
                    Vector3::zeros()
                };
                (dx, dy)
            }
        }
    }

    /// Averages `k × k` samples into each output pixel.
    fn resolve(&self, samples: &[[f32; 3]]) -> RgbImage {
        let k = self.k as usize;
        let (w, h) = (self.camera.width, self.camera.height);
        let mut img = RgbImage::new(w, h);
        let norm = 1.0 / (k * k) as f32;
        for (x, y, px) in img.enumerate_pixels_mut() {
            let mut acc = [0f32; 3];
            for sy in 0..k {
                let row = (y as usize * k + sy) * self.width;
                for sx in 0..k {
                    let s = samples[row + x as usize * k + sx];
                    for c in 0..3 {
                        acc[c] += s[c];
                    }
                }
            }
            px.0 = acc.map(|v| (v * norm + 0.5).clamp(0.0, 255.0) as u8);
        }
        img
    }
}

fn clamp_span(lo: f64, hi: f64, min: f64, max: f64) -> (f64, f64) {
    if lo <= hi {
        (lo.max(min), hi.min(max))
    } else {
        (0.0, 0.0)
    }
}

/// `floor` without a libm call (saturating).
#[inline]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    i - ((i as f64) > x) as i64
}

/// `ceil` without a libm call (saturating).
#[inline]
fn ceil_i64(x: f64) -> i64 {
    let i = x as i64;
    i + ((i as f64) < x) as i64
}

/// log2 to about ±0.005 (plenty for a mip level), without a libm call; −∞ for 0, NaN stays NaN.
#[inline]
fn fast_log2(x: f32) -> f32 {
    if x.is_nan() || x <= 0.0 || x.is_infinite() {
        return if x > 0.0 {
            f32::INFINITY
        } else if x == 0.0 {
            f32::NEG_INFINITY
        } else {
            f32::NAN
        };
    }
    let bits = x.to_bits();
    let exponent = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000); // mantissa in [1, 2)
    exponent as f32 + (-0.344_848_43 * m + 2.024_665_8) * m - 1.674_877_6
}

#[inline]
fn project(g: &Grid, p: &Vector3<f64>) -> [f64; 3] {
    let iz = 1.0 / p.z;
    [g.fx * p.x * iz + g.cx, g.fy * p.y * iz + g.cy, iz]
}

/// The z-buffer of triangle ids (depth stored as 1/z: larger is nearer, 0 is empty).
struct Raster<'b> {
    width: usize,
    height: usize,
    depth: &'b mut [f32],
    ids: &'b mut [u32],
}

impl Raster<'_> {
    /// Draws a projected triangle `(x, y, 1/z)` over the samples whose centres it contains (edges
    /// inclusive, so shared edges leave no holes).
    #[inline]
    fn triangle(&mut self, v0: [f64; 3], v1: [f64; 3], v2: [f64; 3], id: u32) {
        let min_x = v0[0].min(v1[0]).min(v2[0]);
        let max_x = v0[0].max(v1[0]).max(v2[0]);
        let min_y = v0[1].min(v1[1]).min(v2[1]);
        let max_y = v0[1].max(v1[1]).max(v2[1]);
        if (min_x + max_x + min_y + max_y).is_nan() {
            return;
        }
        let x0 = ceil_i64(min_x - 0.5).max(0);
        let x1 = floor_i64(max_x - 0.5).min(self.width as i64 - 1);
        let y0 = ceil_i64(min_y - 0.5).max(0);
        let y1 = floor_i64(max_y - 0.5).min(self.height as i64 - 1);
        if x0 > x1 || y0 > y1 {
            return; // off-screen, or covers no sample centre
        }
        let area = (v1[0] - v0[0]) * (v2[1] - v0[1]) - (v1[1] - v0[1]) * (v2[0] - v0[0]);
        if area.is_nan() || area.abs() <= 1e-12 {
            return;
        }
        let inv = 1.0 / area;
        // λ_i(x, y) = a_i x + b_i y + c_i, the barycentric coordinate of corner i.
        let edge = |p: [f64; 3], q: [f64; 3]| {
            let a = -(q[1] - p[1]) * inv;
            let b = (q[0] - p[0]) * inv;
            let c = ((q[1] - p[1]) * p[0] - (q[0] - p[0]) * p[1]) * inv;
            (a, b, c)
        };
        let e0 = edge(v1, v2);
        let e1 = edge(v2, v0);
        let e2 = edge(v0, v1);
        let za = e0.0 * v0[2] + e1.0 * v1[2] + e2.0 * v2[2];
        let zb = e0.1 * v0[2] + e1.1 * v1[2] + e2.1 * v2[2];
        let zc = e0.2 * v0[2] + e1.2 * v1[2] + e2.2 * v2[2];
        const EPS: f64 = -1e-9;
        let (x0, x1, y0, y1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
        let px0 = x0 as f64 + 0.5;
        for y in y0..=y1 {
            let py = y as f64 + 0.5;
            let mut l0 = e0.0 * px0 + e0.1 * py + e0.2;
            let mut l1 = e1.0 * px0 + e1.1 * py + e1.2;
            let mut l2 = e2.0 * px0 + e2.1 * py + e2.2;
            let mut z = za * px0 + zb * py + zc;
            let row = y * self.width;
            for x in x0..=x1 {
                if l0 >= EPS && l1 >= EPS && l2 >= EPS {
                    let zf = z as f32;
                    let i = row + x;
                    if zf > self.depth[i] {
                        self.depth[i] = zf;
                        self.ids[i] = id;
                    }
                }
                l0 += e0.0;
                l1 += e1.0;
                l2 += e2.0;
                z += za;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Material, MeshBuilder};

    #[test]
    fn fast_rounding_helpers_match_std() {
        for &x in &[-2.5f64, -1.0, -0.3, 0.0, 0.3, 1.0, 2.7, 1e9] {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
            assert_eq!(ceil_i64(x), x.ceil() as i64, "{x}");
        }
        for &x in &[1e-6f32, 0.3, 1.0, 1.5, 2.0, 3.7, 1000.0, 1e7] {
            assert!(
                (fast_log2(x) - x.log2()).abs() < 0.006,
                "{x}: {} vs {}",
                fast_log2(x),
                x.log2()
            );
        }
        assert_eq!(fast_log2(0.0), f32::NEG_INFINITY);
        assert!(fast_log2(f32::NAN).is_nan());
    }

    fn quad(z: f64, color: [f32; 3]) -> MeshBuilder {
        let mut b = MeshBuilder::new();
        let m = b.add_material(Material::colored("q", color));
        let v: Vec<u32> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .map(|&(x, y)| b.add_vertex(Vector3::new(x, y, z), None, None))
            .collect();
        b.add_triangle([v[0], v[1], v[2]], m);
        b.add_triangle([v[0], v[2], v[3]], m);
        b
    }

    #[test]
    fn fronto_parallel_square_covers_the_projected_pixels() {
        // Camera at the origin looking along world +z (identity pose); square at z = 4 of half-size
        // 1 projects to a square of half-size f/4 = 25 pixels around the principal point.
        let scene = quad(4.0, [1.0, 0.0, 0.0]).build("<memory>").unwrap();
        let camera = Camera::pinhole(100.0, 100.0, 50.0, 40.0, 100, 80);
        let r = Renderer::new(&scene, &camera, &RenderOptions::default()).unwrap();
        let (img, cov) = r.render_with_coverage(&Pose::identity());
        assert_eq!(cov.covered, 50 * 50);
        for (x, y, p) in img.enumerate_pixels() {
            let inside = (25..75).contains(&x) && (15..65).contains(&y);
            assert_eq!(
                p.0,
                if inside { [255, 0, 0] } else { [0, 0, 0] },
                "pixel {x},{y}"
            );
        }
        // Winding: corners counter-clockwise around +z seen from the camera at z < 4 looking along
        // +z means the camera sees the side the normal points away from: back faces.
        assert_eq!(cov.front, 0);
    }

    #[test]
    fn z_buffer_keeps_the_nearest_surface_in_either_order() {
        for near_first in [true, false] {
            let mut b = MeshBuilder::new();
            let red = b.add_material(Material::colored("r", [1.0, 0.0, 0.0]));
            let blue = b.add_material(Material::colored("b", [0.0, 0.0, 1.0]));
            let order = if near_first {
                [(2.0, red), (5.0, blue)]
            } else {
                [(5.0, blue), (2.0, red)]
            };
            for (z, m) in order {
                let v: Vec<u32> = [(-9.0, -9.0), (9.0, -9.0), (0.0, 9.0)]
                    .iter()
                    .map(|&(x, y)| b.add_vertex(Vector3::new(x, y, z), None, None))
                    .collect();
                b.add_triangle([v[0], v[1], v[2]], m);
            }
            let scene = b.build("<memory>").unwrap();
            let camera = Camera::pinhole(20.0, 20.0, 10.0, 10.0, 20, 20);
            let img = render(
                &scene,
                &camera,
                &Pose::identity(),
                &RenderOptions::default(),
            )
            .unwrap();
            assert_eq!(img.get_pixel(10, 10).0, [255, 0, 0]);
        }
    }

    #[test]
    fn geometry_behind_the_near_plane_is_clipped() {
        // A huge ground plane z = 0 seen from 1 m above, looking horizontally: half of it lies behind
        // the camera. The lower half of the image must be covered, the upper half not.
        let mut b = MeshBuilder::new();
        let m = b.add_material(Material::colored("g", [0.0, 1.0, 0.0]));
        let s = 1000.0;
        let v: Vec<u32> = [(-s, -s), (s, -s), (s, s), (-s, s)]
            .iter()
            .map(|&(x, y)| b.add_vertex(Vector3::new(x, y, 0.0), None, None))
            .collect();
        b.add_triangle([v[0], v[1], v[2]], m);
        b.add_triangle([v[0], v[2], v[3]], m);
        let scene = b.build("<memory>").unwrap();
        let camera = Camera::pinhole(50.0, 50.0, 50.0, 50.0, 100, 100);
        let pose = Pose::look_at(
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.0, 10.0, 1.0),
            Vector3::z(),
        )
        .unwrap();
        let img = render(&scene, &camera, &pose, &RenderOptions::default()).unwrap();
        // Row r sees the ground when its ray points down: (r + 0.5 - 50) / 50 > 1/1000 (the plane's
        // edge, 1000 m away); rows 0..50 look up.
        for y in [0u32, 30, 49, 50, 70, 99] {
            let covered = img.get_pixel(50, y).0 == [0, 255, 0];
            assert_eq!(covered, y >= 50, "row {y}");
        }
    }
}
