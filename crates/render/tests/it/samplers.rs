//! The volume sampler's contract, checked independently: ranges, aim, coverage, reproducibility.

use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::sampler::{self, PerturbConfig, Sampler, VolumeConfig};
use squeezepose_render::{Material, MeshBuilder, RenderOptions, Renderer, Scene, Texture};

/// A 100 m × 60 m textured terrain (gentle hills), x ∈ [0, 100], y ∈ [0, 60], built in code.
fn terrain() -> Scene {
    let tex = RgbImage::from_fn(64, 64, |x, y| Rgb([(x * 4) as u8, (y * 4) as u8, 100]));
    let mut b = MeshBuilder::new();
    let m = b.add_material(Material::textured(
        "ground",
        std::sync::Arc::new(Texture::from_image(&tex)),
    ));
    let (nx, ny) = (21, 13);
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (i as f64 * 5.0, j as f64 * 5.0);
            let z = 2.0 * (x / 15.0).sin() * (y / 11.0).cos();
            b.add_vertex(
                Vector3::new(x, y, z),
                Some([x as f32 / 20.0, y as f32 / 20.0]),
                None,
            );
        }
    }
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let v = (j * nx + i) as u32;
            b.add_triangle([v, v + 1, v + nx as u32 + 1], m);
            b.add_triangle([v, v + nx as u32 + 1, v + nx as u32], m);
        }
    }
    b.build("<terrain>").unwrap()
}

#[test]
fn volume_views_lie_in_the_box_aim_at_the_mesh_and_see_at_least_half_of_it() {
    let scene = terrain();
    let camera = Camera::pinhole(200.0, 200.0, 160.0, 120.0, 320, 240);
    let training: Vec<Pose> = [(20.0, 10.0, 15.0), (70.0, 40.0, 25.0)]
        .iter()
        .map(|&(x, y, z)| {
            Pose::look_at(
                Vector3::new(x, y, z),
                Vector3::new(50.0, 30.0, 0.0),
                Vector3::z(),
            )
            .unwrap()
        })
        .collect();
    let config = VolumeConfig::default();
    let bx = config.resolve(&scene, &training);
    // Training altitudes 15..25; "well above": 25 + max(5, 0.25 · 100) = 50.
    assert_eq!(bx.altitude, (15.0, 50.0));
    assert_eq!(bx.x, (0.0, 100.0));
    assert_eq!(bx.pitch_deg, (0.0, 90.0));
    let poses = sampler::volume(&scene, &camera, &training, 24, &config, 42).unwrap();
    assert_eq!(poses.len(), 24);
    assert_eq!(
        poses,
        sampler::volume(&scene, &camera, &training, 24, &config, 42).unwrap()
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    assert_eq!(
        poses,
        pool.install(|| sampler::volume(&scene, &camera, &training, 24, &config, 42).unwrap())
    );
    assert_ne!(
        poses,
        sampler::volume(&scene, &camera, &training, 24, &config, 43).unwrap()
    );

    let options = RenderOptions {
        background: [255, 0, 255],
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(&scene, &camera, &options).unwrap();
    let (lo, hi) = scene.bounds();
    for p in &poses {
        let c = p.position;
        assert!((15.0..=50.0).contains(&c.z), "altitude {}", c.z);
        assert!(
            (0.0..=100.0).contains(&c.x) && (0.0..=60.0).contains(&c.y),
            "{c:?}"
        );
        let pitch = p.pitch_below_horizon_deg();
        assert!((0.0..=90.0).contains(&pitch), "pitch {pitch}");
        // Aimed at the mesh: the optical axis meets the terrain's bounding box from above.
        let d = p.viewing_direction();
        let t = (hi.z - c.z) / d.z;
        let q = c + d * t;
        assert!(
            t > 0.0
                && q.x > lo.x - 1e-6
                && q.x < hi.x + 1e-6
                && q.y > lo.y - 1e-6
                && q.y < hi.y + 1e-6,
            "{q:?}"
        );
        // No roll: the camera x axis is horizontal.
        assert!((p.orientation * Vector3::x()).z.abs() < 1e-9);
        // At least half of the full-resolution image shows the mesh (not the magenta background).
        let img = renderer.render(p);
        let covered = img.pixels().filter(|px| px.0 != [255, 0, 255]).count();
        assert!(
            covered as f64 >= 0.45 * (320.0 * 240.0),
            "covered {covered}"
        );
        // The centre pixel sees the terrain.
        assert_ne!(img.get_pixel(160, 120).0, [255, 0, 255]);
    }
}

#[test]
fn the_sampler_enum_dispatches_and_validates() {
    let scene = terrain();
    let camera = Camera::pinhole(100.0, 100.0, 50.0, 40.0, 100, 80);
    let training = vec![
        Pose::look_at(
            Vector3::new(50.0, 30.0, 20.0),
            Vector3::new(50.0, 31.0, 0.0),
            Vector3::z(),
        )
        .unwrap(),
    ];
    let p = Sampler::Perturb(PerturbConfig::default())
        .sample(&scene, &camera, &training, 5, 1)
        .unwrap();
    assert_eq!(p.len(), 5);
    // The default jitter is relative to the scene: σ = 3 % of the terrain's 100 m per axis.
    let sigma = sampler::RELATIVE_SIGMA * 100.0;
    assert!(
        p.iter()
            .all(|q| (q.position - training[0].position).norm() < 5.0 * sigma)
    );
    assert!(
        p.iter()
            .any(|q| (q.position - training[0].position).norm() > 0.3 * sigma)
    );
    let t = Sampler::Trajectory
        .sample(&scene, &camera, &training, 5, 1)
        .unwrap();
    assert_eq!(t, training);
    let v = Sampler::Volume(VolumeConfig::default())
        .sample(&scene, &camera, &[], 3, 1)
        .unwrap();
    assert_eq!(v.len(), 3);
    let bad = VolumeConfig {
        altitude: Some((10.0, 5.0)),
        ..VolumeConfig::default()
    };
    assert!(sampler::volume(&scene, &camera, &[], 1, &bad, 0).is_err());
}
