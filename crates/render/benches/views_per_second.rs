//! Rendering throughput: views per second at 320×240 for a 100k-triangle textured terrain, on one
//! and two threads. Run with `cargo bench -p squeezepose-render` (prints its numbers; no criterion,
//! so it costs no extra dependencies). `SQUEEZEPOSE_BENCH_VIEWS` sets the views per measurement.

use std::sync::Arc;
use std::time::Instant;

use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use squeezepose_geom::Camera;
use squeezepose_render::sampler::{self, VolumeConfig};
use squeezepose_render::{Material, MeshBuilder, RenderOptions, Renderer, Scene, Texture};

/// A 200 m × 200 m height field of 225 × 225 vertices (100 352 triangles) with a 1024² texture.
fn terrain() -> Scene {
    let tex = RgbImage::from_fn(1024, 1024, |x, y| {
        let (fx, fy) = (x as f32 / 1024.0, y as f32 / 1024.0);
        let r = 120.0 + 80.0 * (fx * 40.0).sin() * (fy * 23.0).cos();
        let g = 110.0 + 60.0 * ((fx + fy) * 57.0).sin();
        let b = ((x ^ y) & 63) as f32 * 2.0 + 40.0;
        Rgb([r as u8, g as u8, b as u8])
    });
    let mut b = MeshBuilder::new();
    let m = b.add_material(Material::textured(
        "ground",
        Arc::new(Texture::from_image(&tex)),
    ));
    let n = 225;
    for j in 0..n {
        for i in 0..n {
            let (x, y) = (
                i as f64 * 200.0 / (n - 1) as f64,
                j as f64 * 200.0 / (n - 1) as f64,
            );
            let z = 6.0 * (x / 23.0).sin() * (y / 31.0).cos() + 2.0 * (x / 7.0 + y / 5.0).sin();
            b.add_vertex(
                Vector3::new(x, y, z),
                Some([x as f32 / 200.0, 1.0 - y as f32 / 200.0]),
                None,
            );
        }
    }
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let v = (j * n + i) as u32;
            b.add_triangle([v, v + 1, v + n as u32 + 1], m);
            b.add_triangle([v, v + n as u32 + 1, v + n as u32], m);
        }
    }
    b.build("<bench terrain>").expect("terrain")
}

/// CPU time (user + system) of this process so far, from /proc (Linux); `None` elsewhere. The
/// shared machines the bench runs on are often busy, so CPU time says more than wall-clock time.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let after = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0) // clock ticks (USER_HZ = 100 on Linux)
}

fn main() {
    let views: usize = std::env::var("SQUEEZEPOSE_BENCH_VIEWS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let scene = terrain();
    let camera = Camera::pinhole(280.0, 280.0, 160.0, 120.0, 320, 240);
    // Drone-like views: 20–80 m up, aimed at the terrain, at least half of the image on it.
    let config = VolumeConfig {
        altitude: Some((20.0, 80.0)),
        pitch_deg: (20.0, 90.0),
        ..VolumeConfig::default()
    };
    let poses = sampler::volume(&scene, &camera, &[], 64, &config, 7).expect("poses");
    let renderer = Renderer::new(&scene, &camera, &RenderOptions::default()).expect("renderer");
    let batch: Vec<_> = poses.iter().cycle().take(views).copied().collect();
    let coverage: f64 = poses
        .iter()
        .map(|p| renderer.coverage(p).fraction())
        .sum::<f64>()
        / poses.len() as f64;
    let start = Instant::now();
    let n = poses.len() * 4;
    for p in poses.iter().cycle().take(n) {
        std::hint::black_box(renderer.coverage(p));
    }
    println!(
        "coverage only (visibility pass), 1 thread: {:.1} views/s",
        n as f64 / start.elapsed().as_secs_f64()
    );
    println!(
        "render bench: {} triangles, texture 1024x1024, 320x240, {} views per run, mean coverage {:.0} %",
        scene.triangle_count(),
        views,
        coverage * 100.0
    );
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| renderer.render_all(&batch[..views.min(16)])); // warm-up
        let mut best = f64::INFINITY;
        let mut best_cpu = f64::INFINITY;
        for _ in 0..3 {
            let cpu0 = cpu_seconds();
            let start = Instant::now();
            let images = pool.install(|| renderer.render_all(&batch));
            let secs = start.elapsed().as_secs_f64();
            let cpu = cpu_seconds().map(|c| c - cpu0.unwrap_or(0.0));
            assert_eq!(images.len(), views);
            best = best.min(secs);
            if let Some(c) = cpu {
                best_cpu = best_cpu.min(c);
            }
        }
        println!(
            "render/320x240/100k-triangles/{threads}-thread: {:.1} views/s wall-clock ({:.2} ms per view per thread); \
             CPU time {:.2} ms per view, i.e. {:.1} views/s on {threads} idle core(s)",
            views as f64 / best,
            best * 1000.0 * threads as f64 / views as f64,
            best_cpu * 1000.0 / views as f64,
            views as f64 * threads as f64 / best_cpu
        );
    }
}
