//! The in-memory scene: one vertex array, triangles with a material each, mip-mapped textures.

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;

use image::RgbImage;
use nalgebra::Vector3;
use rand::Rng;

use crate::RenderError;

/// What a loader read and what it skipped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoadStats {
    /// Vertices kept.
    pub vertices: usize,
    /// Triangles read from the file (after triangulating polygons).
    pub triangles_read: usize,
    /// Triangles kept for rendering.
    pub triangles: usize,
    /// Triangles skipped because two corners coincide or the area is zero.
    pub skipped_degenerate: usize,
    /// Triangles skipped because a corner has a NaN or infinite coordinate.
    pub skipped_non_finite: usize,
    /// Materials.
    pub materials: usize,
    /// Textures decoded.
    pub textures: usize,
    /// Textures (or material libraries) that were missing and replaced by grey.
    pub missing_textures: usize,
    /// Triangles whose material has a texture but which have no texture coordinates (drawn with
    /// the material colour and vertex colours only).
    pub untextured_triangles: usize,
}

impl fmt::Display for LoadStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} triangles kept of {} read ({} degenerate, {} non-finite skipped), {} vertices, \
             {} materials, {} textures, {} missing textures",
            self.triangles,
            self.triangles_read,
            self.skipped_degenerate,
            self.skipped_non_finite,
            self.vertices,
            self.materials,
            self.textures,
            self.missing_textures
        )
    }
}

/// One mip level: `width × height` RGB texels (padded to 4 bytes), row-major from the top row of
/// the image.
#[derive(Clone, Debug)]
struct Level {
    width: u32,
    height: u32,
    wf: f32,
    hf: f32,
    texels: Vec<[u8; 4]>,
}

impl Level {
    fn new(width: u32, height: u32, texels: Vec<[u8; 3]>) -> Self {
        Self {
            width,
            height,
            wf: width as f32,
            hf: height as f32,
            texels: texels.into_iter().map(|[r, g, b]| [r, g, b, 255]).collect(),
        }
    }
}

/// An RGB texture with its mip-map pyramid (2×2 box filter down to 1×1), sampled with repeat
/// wrapping and trilinear filtering.
#[derive(Clone, Debug)]
pub struct Texture {
    levels: Vec<Level>,
}

impl Texture {
    /// Builds the pyramid of an RGB image.
    pub fn from_image(image: &RgbImage) -> Self {
        let (width, height) = image.dimensions();
        if width == 0 || height == 0 {
            return Self::solid([128; 3]);
        }
        let texels = image.pixels().map(|p| p.0).collect();
        Self::from_texels(width, height, texels)
    }

    /// A 1×1 texture of one colour.
    pub fn solid(rgb: [u8; 3]) -> Self {
        Self::from_texels(1, 1, vec![rgb])
    }

    fn from_texels(width: u32, height: u32, texels: Vec<[u8; 3]>) -> Self {
        assert_eq!(texels.len(), (width * height) as usize);
        let mut levels = vec![Level::new(width, height, texels)];
        while let Some(last) = levels.last() {
            if last.width == 1 && last.height == 1 {
                break;
            }
            let (w, h) = ((last.width / 2).max(1), (last.height / 2).max(1));
            let mut texels = Vec::with_capacity((w * h) as usize);
            for y in 0..h {
                let y0 = (2 * y).min(last.height - 1);
                let y1 = (2 * y + 1).min(last.height - 1);
                for x in 0..w {
                    let x0 = (2 * x).min(last.width - 1);
                    let x1 = (2 * x + 1).min(last.width - 1);
                    let at = |xx: u32, yy: u32| last.texels[(yy * last.width + xx) as usize];
                    let q = [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)];
                    let mut out = [0u8; 3];
                    for (c, o) in out.iter_mut().enumerate() {
                        let s: u32 = q.iter().map(|t| t[c] as u32).sum();
                        *o = ((s + 2) / 4) as u8;
                    }
                    texels.push(out);
                }
            }
            levels.push(Level::new(w, h, texels));
        }
        Self { levels }
    }

    /// Width and height of the full-resolution level.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.levels[0].width, self.levels[0].height)
    }

    /// Number of mip levels.
    pub fn mip_levels(&self) -> usize {
        self.levels.len()
    }

    /// Samples at texture coordinates `(u, v)` in image convention (`(0, 0)` the top-left corner of
    /// the image, `(1, 1)` the bottom-right), with repeat wrapping, at mip level `lod` (0 = full
    /// resolution, fractional levels blend two levels). Returns RGB in 0..255.
    pub fn sample(&self, u: f32, v: f32, lod: f32) -> [f32; 3] {
        let max = (self.levels.len() - 1) as f32;
        let lod = if lod.is_finite() {
            lod.clamp(0.0, max)
        } else {
            0.0
        };
        let l0 = lod.floor();
        let t = lod - l0;
        let a = bilinear(&self.levels[l0 as usize], u, v);
        if t > 1e-3 {
            let b = bilinear(&self.levels[l0 as usize + 1], u, v);
            [
                a[0] + (b[0] - a[0]) * t,
                a[1] + (b[1] - a[1]) * t,
                a[2] + (b[2] - a[2]) * t,
            ]
        } else {
            a
        }
    }
}

/// `floor` as an integer, without a libm call (saturating; NaN gives 0).
#[inline]
pub(crate) fn floor_i32(x: f32) -> i32 {
    let i = x as i32;
    i - ((i as f32) > x) as i32
}

/// Wraps a texel index into `0..n` (repeat).
#[inline]
fn wrap(i: i32, n: i32) -> i32 {
    if (i as u32) < (n as u32) {
        i
    } else {
        i.rem_euclid(n)
    }
}

#[inline]
fn bilinear(level: &Level, u: f32, v: f32) -> [f32; 3] {
    let (w, h) = (level.width as i32, level.height as i32);
    let x = u * level.wf - 0.5;
    let y = v * level.hf - 0.5;
    let (xi, yi) = (floor_i32(x), floor_i32(y));
    let (fx, fy) = (x - xi as f32, y - yi as f32);
    let x0 = wrap(xi, w);
    let y0 = wrap(yi, h);
    let x1 = if x0 + 1 == w { 0 } else { x0 + 1 };
    let y1 = if y0 + 1 == h { 0 } else { y0 + 1 };
    let (r0, r1) = ((y0 * w) as usize, (y1 * w) as usize);
    let t = &level.texels;
    let (t00, t10, t01, t11) = (
        t[r0 + x0 as usize],
        t[r0 + x1 as usize],
        t[r1 + x0 as usize],
        t[r1 + x1 as usize],
    );
    let mut out = [0.0f32; 3];
    for c in 0..3 {
        let top = t00[c] as f32 + (t10[c] as f32 - t00[c] as f32) * fx;
        let bottom = t01[c] as f32 + (t11[c] as f32 - t01[c] as f32) * fx;
        out[c] = top + (bottom - top) * fy;
    }
    out
}

/// A material: a colour factor (sRGB-encoded, 0..1 per channel) and an optional texture.
///
/// The shaded colour of a point is `colour × texture(uv) × vertex colour`, each factor present only
/// where the mesh provides it; unlit.
#[derive(Clone, Debug)]
pub struct Material {
    /// Name (from the file), for messages.
    pub name: String,
    /// Colour factor, sRGB-encoded, 0..1.
    pub color: [f32; 3],
    /// Texture, shared between materials that use the same file.
    pub texture: Option<Arc<Texture>>,
}

impl Material {
    /// The grey used where nothing else gives a colour (also for missing textures).
    pub const GREY: [f32; 3] = [0.5, 0.5, 0.5];

    /// A plain colour material.
    pub fn colored(name: impl Into<String>, color: [f32; 3]) -> Self {
        Self {
            name: name.into(),
            color,
            texture: None,
        }
    }

    /// A textured material (colour factor 1).
    pub fn textured(name: impl Into<String>, texture: Arc<Texture>) -> Self {
        Self {
            name: name.into(),
            color: [1.0; 3],
            texture: Some(texture),
        }
    }
}

/// Flag of a triangle whose corners have texture coordinates.
pub(crate) const HAS_UV: u32 = 1;

/// A triangle: three vertex indices, its material and flags.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Triangle {
    pub(crate) vertices: [u32; 3],
    pub(crate) material: u32,
    pub(crate) flags: u32,
}

/// A renderable scene: vertices (world coordinates, metres), triangles and materials.
///
/// Build one with [`crate::load_scene`] or [`MeshBuilder`]. Immutable and `Sync`: one scene serves
/// every rendering thread.
#[derive(Clone, Debug)]
pub struct Scene {
    pub(crate) positions: Vec<Vector3<f64>>,
    /// Texture coordinates in image convention (v = 0 top row), per vertex.
    pub(crate) uvs: Vec<[f32; 2]>,
    pub(crate) colors: Vec<[f32; 3]>,
    pub(crate) triangles: Vec<Triangle>,
    pub(crate) materials: Vec<Material>,
    pub(crate) stats: LoadStats,
    bounds: (Vector3<f64>, Vector3<f64>),
    /// Cumulative triangle areas, for area-uniform surface sampling.
    area_cdf: Vec<f64>,
}

impl Scene {
    /// What the loader read and skipped.
    pub fn stats(&self) -> &LoadStats {
        &self.stats
    }

    /// Number of renderable triangles.
    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// The materials.
    pub fn materials(&self) -> &[Material] {
        &self.materials
    }

    /// Axis-aligned bounds `(min, max)` of the vertices used by triangles.
    pub fn bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        self.bounds
    }

    /// Total surface area in square metres.
    pub fn surface_area(&self) -> f64 {
        self.area_cdf.last().copied().unwrap_or(0.0)
    }

    /// A point drawn uniformly (by area) on the surface.
    pub fn sample_surface_point(&self, rng: &mut impl Rng) -> Vector3<f64> {
        let total = self.surface_area();
        let target = rng.random::<f64>() * total;
        let i = self
            .area_cdf
            .partition_point(|&c| c < target)
            .min(self.triangles.len() - 1);
        let [a, b, c] = self.triangles[i]
            .vertices
            .map(|v| self.positions[v as usize]);
        let (mut s, mut t) = (rng.random::<f64>(), rng.random::<f64>());
        if s + t > 1.0 {
            (s, t) = (1.0 - s, 1.0 - t);
        }
        a + (b - a) * s + (c - a) * t
    }
}

/// Builds a [`Scene`] in code (the loaders use it too): add materials, vertices and triangles.
///
/// Texture coordinates given to [`MeshBuilder::add_vertex`] are in image convention: `(0, 0)` is
/// the top-left corner of the texture image and `v` grows downwards (glTF's convention; an OBJ `vt`
/// is `(u, 1 − v)` here).
#[derive(Debug, Default)]
pub struct MeshBuilder {
    positions: Vec<Vector3<f64>>,
    uvs: Vec<[f32; 2]>,
    has_uv: Vec<bool>,
    colors: Vec<[f32; 3]>,
    triangles: Vec<Triangle>,
    materials: Vec<Material>,
    stats: LoadStats,
}

impl MeshBuilder {
    /// An empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a material and returns its index.
    pub fn add_material(&mut self, material: Material) -> u32 {
        self.materials.push(material);
        (self.materials.len() - 1) as u32
    }

    /// Number of materials added so far.
    pub fn material_count(&self) -> usize {
        self.materials.len()
    }

    /// Counts textures decoded and textures missing (for [`LoadStats`]).
    pub fn count_texture(&mut self, missing: bool) {
        if missing {
            self.stats.missing_textures += 1;
        } else {
            self.stats.textures += 1;
        }
    }

    /// Adds a vertex (world coordinates; optional texture coordinate in image convention; optional
    /// sRGB colour 0..1) and returns its index.
    pub fn add_vertex(
        &mut self,
        position: Vector3<f64>,
        uv: Option<[f32; 2]>,
        color: Option<[f32; 3]>,
    ) -> u32 {
        self.positions.push(position);
        self.uvs.push(uv.unwrap_or([0.0, 0.0]));
        self.has_uv.push(uv.is_some());
        self.colors.push(color.unwrap_or([1.0; 3]));
        (self.positions.len() - 1) as u32
    }

    /// Number of vertices added so far.
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// Number of triangles added so far (kept or skipped).
    pub fn triangles_read(&self) -> usize {
        self.stats.triangles_read
    }

    /// Adds a triangle of existing vertices with material `material`; returns whether it was kept.
    /// Triangles with a non-finite corner, two equal corners or zero area are skipped and counted.
    ///
    /// # Panics
    /// When a vertex or the material index is out of range (loaders check indices first).
    pub fn add_triangle(&mut self, vertices: [u32; 3], material: u32) -> bool {
        assert!(
            (material as usize) < self.materials.len(),
            "material {material} out of range"
        );
        self.stats.triangles_read += 1;
        let p = vertices.map(|v| self.positions[v as usize]);
        if p.iter().any(|q| !q.iter().all(|c| c.is_finite())) {
            self.stats.skipped_non_finite += 1;
            return false;
        }
        let cross = (p[1] - p[0]).cross(&(p[2] - p[0]));
        let scale = (p[1] - p[0])
            .norm_squared()
            .max((p[2] - p[0]).norm_squared())
            .max((p[2] - p[1]).norm_squared());
        if vertices[0] == vertices[1]
            || vertices[1] == vertices[2]
            || vertices[0] == vertices[2]
            || cross.norm() <= 1e-12 * scale
            || scale == 0.0
        {
            self.stats.skipped_degenerate += 1;
            return false;
        }
        let has_uv = vertices.iter().all(|&v| self.has_uv[v as usize]);
        if !has_uv && self.materials[material as usize].texture.is_some() {
            self.stats.untextured_triangles += 1;
        }
        self.triangles.push(Triangle {
            vertices,
            material,
            flags: if has_uv { HAS_UV } else { 0 },
        });
        true
    }

    /// Finishes the scene; an error when no triangle was kept. `path` names the source in messages.
    pub fn build(mut self, path: impl Into<PathBuf>) -> Result<Scene, RenderError> {
        self.stats.materials = self.materials.len();
        self.stats.triangles = self.triangles.len();
        if self.triangles.is_empty() {
            return Err(RenderError::EmptyMesh {
                path: path.into(),
                stats: self.stats,
            });
        }
        let mut used = vec![false; self.positions.len()];
        let mut min = Vector3::repeat(f64::INFINITY);
        let mut max = Vector3::repeat(f64::NEG_INFINITY);
        let mut area_cdf = Vec::with_capacity(self.triangles.len());
        let mut total = 0.0;
        for t in &self.triangles {
            for &v in &t.vertices {
                used[v as usize] = true;
                let p = self.positions[v as usize];
                min = min.inf(&p);
                max = max.sup(&p);
            }
            let [a, b, c] = t.vertices.map(|v| self.positions[v as usize]);
            total += 0.5 * (b - a).cross(&(c - a)).norm();
            area_cdf.push(total);
        }
        self.stats.vertices = used.iter().filter(|&&u| u).count();
        Ok(Scene {
            positions: self.positions,
            uvs: self.uvs,
            colors: self.colors,
            triangles: self.triangles,
            materials: self.materials,
            stats: self.stats,
            bounds: (min, max),
            area_cdf,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mip_pyramid_averages_and_trilinear_blends() {
        // 4×2 image: left half black, right half white.
        let mut img = RgbImage::new(4, 2);
        for (x, _, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb(if x >= 2 { [255; 3] } else { [0; 3] });
        }
        let t = Texture::from_image(&img);
        assert_eq!(t.mip_levels(), 3); // 4×2, 2×1, 1×1
        assert_eq!(t.levels[1].texels, vec![[0, 0, 0, 255], [255; 4]]);
        assert_eq!(t.levels[2].texels, vec![[128, 128, 128, 255]]);
        // Texel centre of texel (3, 0) at full resolution is pure white.
        assert_eq!(t.sample(3.5 / 4.0, 0.25, 0.0), [255.0; 3]);
        // Halfway between level 1 (white at this spot) and level 2 (grey).
        let s = t.sample(0.75, 0.5, 1.5);
        assert!((s[0] - (255.0 + 128.0) / 2.0).abs() < 1e-3, "{s:?}");
        // Repeat wrapping: u + 1 samples the same spot.
        assert_eq!(t.sample(1.0 + 3.5 / 4.0, 0.25, 0.0), [255.0; 3]);
    }

    #[test]
    fn builder_skips_and_counts_bad_triangles() {
        let mut b = MeshBuilder::new();
        let m = b.add_material(Material::colored("m", Material::GREY));
        let a = b.add_vertex(Vector3::new(0.0, 0.0, 0.0), None, None);
        let c = b.add_vertex(Vector3::new(1.0, 0.0, 0.0), None, None);
        let d = b.add_vertex(Vector3::new(0.0, 1.0, 0.0), None, None);
        let e = b.add_vertex(Vector3::new(2.0, 0.0, 0.0), None, None);
        let n = b.add_vertex(Vector3::new(f64::NAN, 0.0, 0.0), None, None);
        assert!(b.add_triangle([a, c, d], m));
        assert!(!b.add_triangle([a, c, e], m)); // collinear
        assert!(!b.add_triangle([a, a, d], m)); // repeated corner
        assert!(!b.add_triangle([a, n, d], m)); // NaN
        let scene = b.build("<memory>").unwrap();
        let s = scene.stats();
        assert_eq!(
            (
                s.triangles_read,
                s.triangles,
                s.skipped_degenerate,
                s.skipped_non_finite
            ),
            (4, 1, 2, 1)
        );
        assert_eq!(s.vertices, 3);
        assert!((scene.surface_area() - 0.5).abs() < 1e-12);
        let mut empty = MeshBuilder::new();
        empty.add_material(Material::colored("m", Material::GREY));
        assert!(matches!(
            empty.build("x.obj"),
            Err(RenderError::EmptyMesh { .. })
        ));
    }
}
