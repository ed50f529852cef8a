//! The paper's Puzzle protocol, generated: a textured plane of 114.3 × 82.6 cm (a jigsaw puzzle on
//! a table), 19 nadir training views on a grid from about 1 m, and 48 oblique test views closer to
//! the plane (tilt 15–40°, heading within ±35° of the training heading); an all-round variant of
//! the test split (any heading) is the harder case. Everything scales with `scale` (1.0: metres as
//! in the paper), so the same protocol can be run on a 1 m table and a 100 m field.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use squeezepose_geom::Pose;
use squeezepose_render::envelope::pose_from_heading_tilt;

/// The plane's size in metres at scale 1 (x, y).
pub const SIZE: [f64; 2] = [1.143, 0.826];

/// The training heading: image-up towards +y (the puzzle read upright from above).
pub const TRAIN_HEADING_DEG: f64 = 90.0;

/// The protocol's flights.
#[derive(Clone, Debug)]
pub struct Flights {
    /// 19 nadir views on a grid, about 1 m above the plane.
    pub train: Vec<Pose>,
    /// 48 oblique views closer to the plane, heading within ±35° of the training heading.
    pub test_oblique: Vec<Pose>,
    /// 48 oblique views closer to the plane, any heading.
    pub test_all_round: Vec<Pose>,
}

/// Writes the plane (`puzzle.obj`, `puzzle.mtl`, `puzzle.png`) into `dir`, `scale` × the paper's
/// size, textured by a procedural image drawn from `seed`. Returns the OBJ file.
pub fn generate(dir: &Path, seed: u64, scale: f64) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9022_1e00);
    let (w, h) = (1024u32, (1024.0 * SIZE[1] / SIZE[0]) as u32);
    let hue = rng.random_range(0.0..1.0);
    let mut img = crate::scene::texture(&mut rng, w, h, hue, 40 + (seed % 50) as u32);
    // Jigsaw piece outlines: a dark grid with a knob on every edge, so pieces differ.
    let (cols, rows) = (12u32, 9u32);
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (
                x as f64 * cols as f64 / w as f64,
                y as f64 * rows as f64 / h as f64,
            );
            let (dx, dy) = (fx - fx.round(), fy - fy.round());
            let knob = |a: f64, b: f64| {
                let (ca, cb) = (a.floor() + 0.5, b.round());
                ((a - ca).powi(2) + (b - cb).powi(2)).sqrt()
            };
            let on_line = dx.abs() < 0.02 || dy.abs() < 0.02;
            let on_knob = (knob(fx, fy) - 0.14).abs() < 0.02 || (knob(fy, fx) - 0.14).abs() < 0.02;
            if on_line || on_knob {
                let p = img.get_pixel_mut(x, y);
                p.0 = p.0.map(|v| v / 3);
            }
        }
    }
    img.save(dir.join("puzzle.png"))?;
    std::fs::write(
        dir.join("puzzle.mtl"),
        "newmtl puzzle\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd puzzle.png\n",
    )?;
    let (sx, sy) = (SIZE[0] * scale, SIZE[1] * scale);
    let mut obj =
        String::from("# squeezepose puzzle protocol plane, generated\nmtllib puzzle.mtl\n");
    for [x, y] in [[0.0, 0.0], [sx, 0.0], [sx, sy], [0.0, sy]] {
        let _ = writeln!(obj, "v {x} {y} 0");
    }
    for uv in ["0 0", "1 0", "1 1", "0 1"] {
        let _ = writeln!(obj, "vt {uv}");
    }
    obj.push_str("usemtl puzzle\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n");
    let path = dir.join("puzzle.obj");
    std::fs::write(&path, obj)?;
    Ok(path)
}

/// The flights for a seed at `scale` (see the module docs).
pub fn flights(seed: u64, scale: f64) -> Flights {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9022_1e5e);
    let (sx, sy) = (SIZE[0] * scale, SIZE[1] * scale);
    let mut train = Vec::with_capacity(19);
    // A 5 × 4 grid without its last point: 19 views, each about 1 m up, nearly nadir.
    'grid: for j in 0..4 {
        for i in 0..5 {
            if train.len() == 19 {
                break 'grid;
            }
            let eye = Vector3::new(
                sx * (0.2 + 0.15 * i as f64) + rng.random_range(-0.01..0.01) * scale,
                sy * (0.25 + 0.5 / 3.0 * j as f64) + rng.random_range(-0.01..0.01) * scale,
                scale * rng.random_range(0.95..1.05),
            );
            let heading = (TRAIN_HEADING_DEG + rng.random_range(-3.0..3.0)).to_radians();
            let tilt = rng.random_range(0.0..3.0f64).to_radians();
            train.push(pose_from_heading_tilt(eye, heading, tilt));
        }
    }
    let oblique = |rng: &mut ChaCha8Rng, spread: f64| -> Vec<Pose> {
        (0..48)
            .map(|_| {
                let target = Vector3::new(
                    sx * rng.random_range(0.3..0.7),
                    sy * rng.random_range(0.3..0.7),
                    0.0,
                );
                let heading = (TRAIN_HEADING_DEG + rng.random_range(-spread..=spread)).to_radians();
                let tilt = rng.random_range(15.0..40.0f64).to_radians();
                let altitude = scale * rng.random_range(0.5..0.8);
                let axis =
                    pose_from_heading_tilt(Vector3::zeros(), heading, tilt).viewing_direction();
                let eye = target - axis * (altitude / tilt.cos());
                pose_from_heading_tilt(eye, heading, tilt)
            })
            .collect()
    };
    let test_oblique = oblique(&mut rng, 35.0);
    let test_all_round = oblique(&mut rng, 180.0);
    Flights {
        train,
        test_oblique,
        test_all_round,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use squeezepose_render::envelope::{heading, tilt_deg};

    #[test]
    fn the_flights_follow_the_protocol() {
        let f = flights(3, 1.0);
        assert_eq!(
            (f.train.len(), f.test_oblique.len(), f.test_all_round.len()),
            (19, 48, 48)
        );
        for p in &f.train {
            assert!(tilt_deg(p) < 3.0 + 1e-9);
            assert!((0.95..=1.05).contains(&p.position.z));
            let dh = (heading(p).unwrap().to_degrees() - TRAIN_HEADING_DEG).abs();
            assert!(dh <= 3.0 + 1e-9);
        }
        let max_train_z = f.train.iter().map(|p| p.position.z).fold(0.0, f64::max);
        let min_train_z = f.train.iter().map(|p| p.position.z).fold(9.0, f64::min);
        for p in &f.test_oblique {
            let t = tilt_deg(p);
            assert!((15.0 - 1e-9..=40.0 + 1e-9).contains(&t), "{t}");
            let dh = (heading(p).unwrap().to_degrees() - TRAIN_HEADING_DEG + 540.0) % 360.0 - 180.0;
            assert!(dh.abs() <= 35.0 + 1e-9, "{dh}");
            assert!(p.position.z < min_train_z, "closer than the training views");
            // Looking at the plane's central region.
            let d = p.viewing_direction();
            let hit = p.position + d * (-p.position.z / d.z);
            assert!(hit.x > 0.3 * SIZE[0] - 1e-9 && hit.x < 0.7 * SIZE[0] + 1e-9);
        }
        assert!(max_train_z <= 1.05);
        let spread = f
            .test_all_round
            .iter()
            .map(|p| (heading(p).unwrap().to_degrees() - TRAIN_HEADING_DEG + 540.0) % 360.0 - 180.0)
            .fold(0.0f64, |m, d| m.max(d.abs()));
        assert!(
            spread > 120.0,
            "the all-round split turns far from the training heading"
        );
        // Scaling scales positions and nothing else.
        let g = flights(3, 10.0);
        for (a, b) in f.test_oblique.iter().zip(&g.test_oblique) {
            assert!((a.position * 10.0 - b.position).norm() < 1e-9);
            assert!(a.orientation.angle_to(&b.orientation) < 1e-12);
        }
    }
}
