//! A generated atrium: a floor, four walls and a few pillars, each with its own procedural texture
//! (colour fields, large shapes, big digits, noise) so that every view has something to localize
//! against. Written as OBJ + MTL + PNG; deterministic from a seed.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The atrium's size in metres (x, y, z), as the paper's Atrium.
pub const SIZE: [f64; 3] = [39.0, 36.0, 18.0];

/// What [`generate`] wrote.
#[derive(Clone, Debug)]
pub struct GeneratedScene {
    /// The OBJ file.
    pub obj: PathBuf,
    /// Number of materials (each with its own texture).
    pub materials: usize,
    /// Axis-aligned bounds, min and max corners.
    pub bounds: [[f64; 3]; 2],
}

/// 5×7 bitmaps of the digits 0–9, one byte a row, the low five bits used (bit 4 = left column).
const DIGITS: [[u8; 7]; 10] = [
    [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
    [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
    [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
    [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
    [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
    [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
    [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
    [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
    [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
    [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
];

fn hsv(h: f64, s: f64, v: f64) -> [f64; 3] {
    let h = h.rem_euclid(1.0) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

/// Smooth value noise on a lattice of `cell` pixels.
struct ValueNoise {
    lattice: Vec<f64>,
    nx: usize,
    ny: usize,
    cell: f64,
}

impl ValueNoise {
    fn new(rng: &mut ChaCha8Rng, width: u32, height: u32, cell: f64) -> Self {
        let nx = (width as f64 / cell) as usize + 2;
        let ny = (height as f64 / cell) as usize + 2;
        let lattice = (0..nx * ny).map(|_| rng.random::<f64>()).collect();
        Self {
            lattice,
            nx,
            ny,
            cell,
        }
    }

    fn at(&self, x: f64, y: f64) -> f64 {
        let (fx, fy) = (x / self.cell, y / self.cell);
        let (ix, iy) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - ix as f64, fy - iy as f64);
        let s = |t: f64| t * t * (3.0 - 2.0 * t);
        let g =
            |i: usize, j: usize| self.lattice[(j.min(self.ny - 1)) * self.nx + i.min(self.nx - 1)];
        let a = g(ix, iy) + (g(ix + 1, iy) - g(ix, iy)) * s(tx);
        let b = g(ix, iy + 1) + (g(ix + 1, iy + 1) - g(ix, iy + 1)) * s(tx);
        a + (b - a) * s(ty)
    }
}

/// Paints one procedural texture: a base hue field, noise at three scales, large discs, rectangles
/// and stripes, a grid, and big digits (the `label`) in several places.
pub(crate) fn texture(
    rng: &mut ChaCha8Rng,
    width: u32,
    height: u32,
    hue: f64,
    label: u32,
) -> RgbImage {
    let noises: Vec<ValueNoise> = [96.0, 24.0, 6.0]
        .iter()
        .map(|&c| ValueNoise::new(rng, width, height, c))
        .collect();
    let hue_noise = ValueNoise::new(rng, width, height, width as f64 / 3.0);
    let mut px = vec![[0.0f64; 3]; (width * height) as usize];
    for y in 0..height {
        for x in 0..width {
            let (fx, fy) = (x as f64, y as f64);
            let n = 0.5 * noises[0].at(fx, fy)
                + 0.3 * noises[1].at(fx, fy)
                + 0.2 * noises[2].at(fx, fy);
            let h = hue + 0.25 * (hue_noise.at(fx, fy) - 0.5);
            px[(y * width + x) as usize] = hsv(h, 0.55 + 0.3 * n, 0.35 + 0.5 * n);
        }
    }
    let mut paint = |x: i64, y: i64, c: [f64; 3], alpha: f64| {
        if x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height {
            let p = &mut px[(y as u32 * width + x as u32) as usize];
            for k in 0..3 {
                p[k] = p[k] * (1.0 - alpha) + c[k] * alpha;
            }
        }
    };
    let scale = width.min(height) as f64;
    // Large discs and rectangles in contrasting colours.
    for _ in 0..14 {
        let (cx, cy) = (
            rng.random_range(0.0..width as f64),
            rng.random_range(0.0..height as f64),
        );
        let r = rng.random_range(0.04..0.14) * scale;
        let c = hsv(
            hue + rng.random_range(0.3..0.7),
            rng.random_range(0.5..1.0),
            rng.random_range(0.4..1.0),
        );
        let disc = rng.random_bool(0.5);
        let (w, h) = (
            r * rng.random_range(0.6..2.0),
            r * rng.random_range(0.6..2.0),
        );
        for y in (cy - r.max(h)) as i64..=(cy + r.max(h)) as i64 {
            for x in (cx - r.max(w)) as i64..=(cx + r.max(w)) as i64 {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let inside = if disc {
                    dx * dx + dy * dy <= r * r
                } else {
                    dx.abs() <= w && dy.abs() <= h
                };
                if inside {
                    paint(x, y, c, 0.85);
                }
            }
        }
    }
    // Diagonal stripes in one band.
    let band = rng.random_range(0.0..height as f64 * 0.7);
    let period = rng.random_range(0.02..0.05) * scale;
    for y in band as i64..(band + 0.12 * height as f64) as i64 {
        for x in 0..width as i64 {
            if ((x + y) as f64 / period).floor() as i64 % 2 == 0 {
                paint(x, y, [0.95, 0.95, 0.9], 0.7);
            }
        }
    }
    // A faint grid every 2 m-ish.
    let step = (scale / 8.0).max(8.0) as i64;
    for y in 0..height as i64 {
        for x in 0..width as i64 {
            if x % step == 0 || y % step == 0 {
                paint(x, y, [0.1, 0.1, 0.1], 0.5);
            }
        }
    }
    // Big numbers at three places, dark on a light plate: `label`, `label + 1`, `label + 2`, so that
    // no two plates in the scene read the same.
    for k in 0..3 {
        let digits: Vec<usize> = (label + k)
            .to_string()
            .bytes()
            .map(|b| (b - b'0') as usize)
            .collect();
        let cell = (0.035 * scale).max(2.0) as i64;
        let x0 = ((0.12 + 0.33 * k as f64) * width as f64) as i64;
        let y0 = (rng.random_range(0.15..0.6) * height as f64) as i64;
        let plate_w = digits.len() as i64 * 6 * cell + cell;
        for y in y0 - cell..y0 + 8 * cell {
            for x in x0 - cell..x0 + plate_w {
                paint(x, y, [0.92, 0.9, 0.85], 1.0);
            }
        }
        for (i, &d) in digits.iter().enumerate() {
            for (row, bits) in DIGITS[d].iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        for yy in 0..cell {
                            for xx in 0..cell {
                                paint(
                                    x0 + (i as i64 * 6 + col) * cell + xx,
                                    y0 + row as i64 * cell + yy,
                                    [0.05, 0.05, 0.08],
                                    1.0,
                                );
                            }
                        }
                    }
                }
            }
        }
    }
    let mut img = RgbImage::new(width, height);
    for (i, p) in img.pixels_mut().enumerate() {
        let c = px[i];
        *p = Rgb([0, 1, 2].map(|k| (c[k].clamp(0.0, 1.0) * 255.0).round() as u8));
    }
    img
}

/// One axis-aligned textured quad: corners in counter-clockwise order seen from the side it faces,
/// the texture spanning it with `vt` (0, 0) at corner 0 (bottom-left of the image) and (1, 1) at
/// corner 2.
struct Quad {
    corners: [[f64; 3]; 4],
    material: usize,
}

fn box_quads(min: [f64; 3], max: [f64; 3], material: usize) -> Vec<Quad> {
    let [x0, y0, z0] = min;
    let [x1, y1, z1] = max;
    vec![
        Quad {
            corners: [[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]],
            material,
        },
        Quad {
            corners: [[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]],
            material,
        },
        Quad {
            corners: [[x1, y1, z0], [x0, y1, z0], [x0, y1, z1], [x1, y1, z1]],
            material,
        },
        Quad {
            corners: [[x0, y1, z0], [x0, y0, z0], [x0, y0, z1], [x0, y1, z1]],
            material,
        },
        Quad {
            corners: [[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]],
            material,
        },
    ]
}

/// Writes the atrium into `dir` (`atrium.obj`, `atrium.mtl`, `tex_*.png`), deterministically from
/// `seed`. `texture_scale` multiplies the texture resolution (1.0: 1024 px across a long wall).
pub fn generate(dir: &Path, seed: u64, texture_scale: f64) -> anyhow::Result<GeneratedScene> {
    std::fs::create_dir_all(dir)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let [sx, sy, sz] = SIZE;
    // Materials: floor, four walls, pillars (two kinds).
    let names = [
        "floor",
        "wall_south",
        "wall_east",
        "wall_north",
        "wall_west",
        "pillar_a",
        "pillar_b",
    ];
    let dims: [(f64, f64); 7] = [
        (sx, sy),
        (sx, sz),
        (sy, sz),
        (sx, sz),
        (sy, sz),
        (8.0, 10.0),
        (8.0, 10.0),
    ];
    let mut mtl = String::new();
    for (i, name) in names.iter().enumerate() {
        let (w, h) = dims[i];
        let px_per_m = 1024.0 / sx * texture_scale;
        let (tw, th) = (
            ((w * px_per_m) as u32).max(64),
            ((h * px_per_m) as u32).max(64),
        );
        let hue = i as f64 / names.len() as f64 + rng.random_range(-0.03..0.03);
        let img = texture(&mut rng, tw, th, hue, 10 + i as u32 * 7);
        let file = format!("tex_{name}.png");
        img.save(dir.join(&file))?;
        let _ = writeln!(
            mtl,
            "newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {file}\n"
        );
    }
    let mut quads = vec![
        Quad {
            corners: [
                [0.0, 0.0, 0.0],
                [sx, 0.0, 0.0],
                [sx, sy, 0.0],
                [0.0, sy, 0.0],
            ],
            material: 0,
        },
        // Walls are seen from inside the atrium: corner 0 is bottom-left as seen from there, so the
        // numbers on them read the right way round.
        Quad {
            corners: [
                [sx, 0.0, 0.0],
                [0.0, 0.0, 0.0],
                [0.0, 0.0, sz],
                [sx, 0.0, sz],
            ],
            material: 1,
        },
        Quad {
            corners: [[sx, sy, 0.0], [sx, 0.0, 0.0], [sx, 0.0, sz], [sx, sy, sz]],
            material: 2,
        },
        Quad {
            corners: [[0.0, sy, 0.0], [sx, sy, 0.0], [sx, sy, sz], [0.0, sy, sz]],
            material: 3,
        },
        Quad {
            corners: [
                [0.0, 0.0, 0.0],
                [0.0, sy, 0.0],
                [0.0, sy, sz],
                [0.0, 0.0, sz],
            ],
            material: 4,
        },
    ];
    // Pillars and blocks for parallax, away from the centre where the flights are.
    for (i, &(x, y, w, d, h)) in [
        (6.0, 6.0, 2.0, 2.0, 8.0),
        (31.0, 7.0, 2.5, 2.0, 10.0),
        (7.0, 28.0, 3.0, 3.0, 5.0),
        (30.0, 27.0, 2.0, 3.5, 12.0),
        (18.0, 31.5, 5.0, 1.5, 3.0),
    ]
    .iter()
    .enumerate()
    {
        quads.extend(box_quads([x, y, 0.0], [x + w, y + d, h], 5 + i % 2));
    }
    let mut obj = String::from("# squeezepose demo atrium, generated\nmtllib atrium.mtl\n");
    let mut current = usize::MAX;
    for (q, quad) in quads.iter().enumerate() {
        for c in &quad.corners {
            let _ = writeln!(obj, "v {} {} {}", c[0], c[1], c[2]);
        }
        for uv in [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]] {
            let _ = writeln!(obj, "vt {} {}", uv[0], uv[1]);
        }
        if quad.material != current {
            current = quad.material;
            let _ = writeln!(obj, "usemtl {}", names[current]);
        }
        let b = q * 4 + 1;
        let _ = writeln!(obj, "f {}/{} {}/{} {}/{}", b, b, b + 1, b + 1, b + 2, b + 2);
        let _ = writeln!(obj, "f {}/{} {}/{} {}/{}", b, b, b + 2, b + 2, b + 3, b + 3);
    }
    std::fs::write(dir.join("atrium.mtl"), mtl)?;
    let obj_path = dir.join("atrium.obj");
    std::fs::write(&obj_path, obj)?;
    Ok(GeneratedScene {
        obj: obj_path,
        materials: names.len(),
        bounds: [[0.0, 0.0, 0.0], SIZE],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scene_is_deterministic_and_loads_as_obj() {
        let a = tempfile::tempdir().unwrap();
        let b = tempfile::tempdir().unwrap();
        let sa = generate(a.path(), 3, 0.25).unwrap();
        generate(b.path(), 3, 0.25).unwrap();
        for f in [
            "atrium.obj",
            "atrium.mtl",
            "tex_floor.png",
            "tex_wall_north.png",
        ] {
            assert_eq!(
                std::fs::read(a.path().join(f)).unwrap(),
                std::fs::read(b.path().join(f)).unwrap(),
                "{f}"
            );
        }
        let (models, materials) = tobj::load_obj(&sa.obj, &tobj::GPU_LOAD_OPTIONS).unwrap();
        let materials = materials.unwrap();
        assert_eq!(materials.len(), sa.materials);
        assert!(materials.iter().all(|m| m.diffuse_texture.is_some()));
        let triangles: usize = models.iter().map(|m| m.mesh.indices.len() / 3).sum();
        assert_eq!(triangles, 2 * (5 + 5 * 5));
        // Textures differ between walls (each wall is distinguishable).
        let n = image::open(a.path().join("tex_wall_north.png"))
            .unwrap()
            .to_rgb8();
        let s = image::open(a.path().join("tex_wall_south.png"))
            .unwrap()
            .to_rgb8();
        let mean = |img: &RgbImage| {
            img.pixels()
                .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
                .fold([0.0; 3], |a, p| [a[0] + p[0], a[1] + p[1], a[2] + p[2]])
        };
        let (mn, ms) = (mean(&n), mean(&s));
        let diff: f64 = (0..3)
            .map(|k| (mn[k] / n.len() as f64 - ms[k] / s.len() as f64).abs())
            .sum();
        assert!(diff > 10.0, "north and south walls look alike ({diff})");
        let other = tempfile::tempdir().unwrap();
        generate(other.path(), 4, 0.25).unwrap();
        assert_ne!(
            std::fs::read(a.path().join("tex_floor.png")).unwrap(),
            std::fs::read(other.path().join("tex_floor.png")).unwrap()
        );
    }
}
