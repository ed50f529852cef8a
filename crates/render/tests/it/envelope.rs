//! The envelope sampler's contract, checked against independently computed geometry: views lie in
//! the derived ranges, never under the surface or inside the mesh, headings stay within the
//! training spread plus the margin, and nothing depends on the scene's scale.

use nalgebra::{UnitQuaternion, Vector3};
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::envelope::{
    self, Envelope, EnvelopeConfig, heading, pose_from_heading_tilt, tilt_deg,
};
use squeezepose_render::{Material, MeshBuilder, Scene};

/// Ground `[0, 100] × [0, 60]` at z = 0 and a closed box (a building) `[40, 50] × [20, 30] ×
/// [0, 15]`, every face counter-clockwise seen from outside; all lengths × `s`.
fn town(s: f64) -> Scene {
    let mut b = MeshBuilder::new();
    let ground = b.add_material(Material::colored("ground", [0.4, 0.6, 0.3]));
    let wall = b.add_material(Material::colored("wall", [0.8, 0.3, 0.2]));
    let quad = |b: &mut MeshBuilder, c: [[f64; 3]; 4], m: u32| {
        let v: Vec<u32> = c
            .iter()
            .map(|p| b.add_vertex(Vector3::new(p[0] * s, p[1] * s, p[2] * s), None, None))
            .collect();
        b.add_triangle([v[0], v[1], v[2]], m);
        b.add_triangle([v[0], v[2], v[3]], m);
    };
    quad(
        &mut b,
        [[0., 0., 0.], [100., 0., 0.], [100., 60., 0.], [0., 60., 0.]],
        ground,
    );
    let (x0, x1, y0, y1, h) = (40., 50., 20., 30., 15.);
    quad(
        &mut b,
        [[x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]],
        wall,
    );
    quad(
        &mut b,
        [[x0, y0, 0.], [x1, y0, 0.], [x1, y0, h], [x0, y0, h]],
        wall,
    );
    quad(
        &mut b,
        [[x1, y0, 0.], [x1, y1, 0.], [x1, y1, h], [x1, y0, h]],
        wall,
    );
    quad(
        &mut b,
        [[x1, y1, 0.], [x0, y1, 0.], [x0, y1, h], [x1, y1, h]],
        wall,
    );
    quad(
        &mut b,
        [[x0, y1, 0.], [x0, y0, 0.], [x0, y0, h], [x0, y1, h]],
        wall,
    );
    b.build("<town>").unwrap()
}

/// The surface height under `(x, y)` of [`town`] at scale `s`, from its definition.
fn surface(x: f64, y: f64, s: f64) -> f64 {
    if (40.0 * s..=50.0 * s).contains(&x) && (20.0 * s..=30.0 * s).contains(&y) {
        15.0 * s
    } else {
        0.0
    }
}

/// A nadir-ish training flight at 20–30 m over the ground, heading north (90°) ± 10°.
fn training(s: f64) -> Vec<Pose> {
    (0..12)
        .map(|i| {
            let eye = Vector3::new(
                (15.0 + 6.0 * i as f64) * s,
                (10.0 + 3.0 * (i % 4) as f64) * s,
                (20.0 + 10.0 * (i % 3) as f64 / 2.0) * s,
            );
            let h = (90.0 + 10.0 * ((i % 5) as f64 - 2.0) / 2.0).to_radians();
            pose_from_heading_tilt(eye, h, (5.0 * (i % 3) as f64).to_radians())
        })
        .collect()
}

fn camera() -> Camera {
    Camera::pinhole(200.0, 200.0, 160.0, 120.0, 320, 240)
}

fn angle_diff_deg(a: f64, b: f64) -> f64 {
    ((a - b).to_degrees() + 540.0).rem_euclid(360.0) - 180.0
}

#[test]
fn the_envelope_is_derived_from_the_training_flight_and_the_mesh() {
    let scene = town(1.0);
    let train = training(1.0);
    let env = Envelope::derive(&scene, &train, &EnvelopeConfig::default()).unwrap();
    // Training altitudes over flat ground are the camera heights: 20, 25, 30 m.
    assert!((env.training.altitude.0 - 20.0).abs() < 1e-9, "{env}");
    assert!((env.training.altitude.1 - 30.0).abs() < 1e-9, "{env}");
    assert!(env.training.tilt_deg.1 <= 10.0 + 1e-9);
    // The mesh (15 m) is lower than the flight: an open scene, widened to closer and higher views
    // by amounts relative to its size (100 m).
    assert!((env.altitude.0 - 0.4 * 20.0).abs() < 1e-9);
    assert!((env.altitude.1 - (30.0 + 0.5 * 100.0)).abs() < 1e-9);
    assert_eq!(env.z_cap, None);
    // Tilt widened by 50° towards oblique views.
    assert!((env.tilt_deg.0 - 0.0).abs() < 1e-9 && (env.tilt_deg.1 - 60.0).abs() < 1e-9);
    assert!(
        (env.training.heading_centre_deg - 90.0).abs() < 1e-6,
        "{env}"
    );
    assert!(
        (env.training.heading_half_spread_deg - 10.0).abs() < 1e-6,
        "{env}"
    );
    // Explicit ranges win.
    let set = EnvelopeConfig {
        altitude: Some((5.0, 6.0)),
        tilt_deg: Some((10.0, 20.0)),
        ..EnvelopeConfig::default()
    };
    let e = Envelope::derive(&scene, &train, &set).unwrap();
    assert_eq!((e.altitude, e.tilt_deg), ((5.0, 6.0), (10.0, 20.0)));
    let bad = EnvelopeConfig {
        altitude: Some((6.0, 5.0)),
        ..EnvelopeConfig::default()
    };
    assert!(Envelope::derive(&scene, &train, &bad).is_err());
    assert!(Envelope::derive(&scene, &[], &EnvelopeConfig::default()).is_err());
}

#[test]
fn views_stay_in_the_envelope_above_the_surface_and_outside_the_mesh() {
    let scene = town(1.0);
    let train = training(1.0);
    let config = EnvelopeConfig::default();
    let env = Envelope::derive(&scene, &train, &config).unwrap();
    let poses = envelope::envelope(&scene, &camera(), &train, 80, &config, 7).unwrap();
    assert_eq!(poses.len(), 80);
    let train_headings: Vec<f64> = train.iter().map(|p| heading(p).unwrap()).collect();
    let mut over_building = 0;
    for p in &poses {
        let c = p.position;
        let ground = surface(c.x, c.y, 1.0);
        over_building += usize::from(ground > 0.0);
        let altitude = c.z - ground;
        assert!(
            altitude >= env.altitude.0 - 1e-9 && altitude <= env.altitude.1 + 1e-9,
            "altitude {altitude} outside {:?}",
            env.altitude
        );
        assert!(c.z > ground, "a camera under the surface: {c:?}");
        assert!((env.x.0..=env.x.1).contains(&c.x) && (env.y.0..=env.y.1).contains(&c.y));
        let t = tilt_deg(p);
        assert!(
            t >= env.tilt_deg.0 - 1e-6 && t <= env.tilt_deg.1 + 1e-6,
            "tilt {t}"
        );
        let h = heading(p).unwrap();
        let nearest = train_headings
            .iter()
            .map(|&th| angle_diff_deg(h, th).abs())
            .fold(f64::INFINITY, f64::min);
        assert!(
            nearest <= config.heading_spread_deg + 1e-6,
            "heading {nearest}° off"
        );
        // No roll: image rows stay horizontal.
        assert!((p.orientation * Vector3::x()).z.abs() < 1e-9);
    }
    // Higher than the training flight and more oblique, as the envelope asks.
    let max_train_z = train.iter().map(|p| p.position.z).fold(0.0, f64::max);
    assert!(poses.iter().any(|p| p.position.z > max_train_z + 10.0));
    assert!(poses.iter().any(|p| tilt_deg(p) > 30.0));
    assert!(poses.iter().any(|p| p.position.z < 20.0));
    let _ = over_building;
    // Seeded: the same seed gives the same views, another seed others.
    assert_eq!(
        poses,
        envelope::envelope(&scene, &camera(), &train, 80, &config, 7).unwrap()
    );
    assert_ne!(
        poses[0],
        envelope::envelope(&scene, &camera(), &train, 1, &config, 8).unwrap()[0]
    );
}

/// A view takes the heading the survey flew where it looks or stands: two groups of training
/// cameras, the western one heading east and the eastern one heading west, give renders that head
/// east over the west of the town and west over its east (an aimed view stands back from its
/// target against its heading, so it stays on its target's side). Drawing a random training
/// camera's heading instead would break this for about half the views.
#[test]
fn headings_follow_the_training_flight_where_the_view_is() {
    let scene = town(1.0);
    let mut train = Vec::new();
    for (i, &x) in [10.0, 20.0, 30.0, 70.0, 80.0, 90.0].iter().enumerate() {
        for &y in &[10.0, 30.0, 50.0] {
            let h: f64 = if i < 3 { 0.0 } else { 180.0 };
            let eye = Vector3::new(x, y, 25.0);
            train.push(pose_from_heading_tilt(eye, h.to_radians(), 0.3));
        }
    }
    let config = EnvelopeConfig {
        heading_spread_deg: 20.0,
        ..EnvelopeConfig::default()
    };
    let poses = envelope::envelope(&scene, &camera(), &train, 120, &config, 5).unwrap();
    let (mut west, mut east) = (0, 0);
    for p in &poses {
        let h = heading(p).unwrap();
        if p.position.x < 35.0 {
            west += 1;
            let off = angle_diff_deg(h, 0.0);
            assert!(off.abs() <= 20.0 + 1e-6, "west, heading {off}° off east");
        } else if p.position.x > 65.0 {
            east += 1;
            let off = angle_diff_deg(h, std::f64::consts::PI);
            assert!(off.abs() <= 20.0 + 1e-6, "east, heading {off}° off west");
        }
    }
    assert!(
        west >= 10 && east >= 10,
        "views on both sides: {west} west, {east} east"
    );
}

#[test]
fn a_camera_inside_a_closed_object_or_under_a_plane_is_never_chosen() {
    let scene = town(1.0);
    let train = training(1.0);
    // A range that puts every candidate low: only cameras outside the building and above the
    // ground may be kept.
    let config = EnvelopeConfig {
        altitude: Some((1.0, 14.0)),
        footprint: Some(((38.0, 52.0), (18.0, 32.0))),
        tilt_deg: Some((60.0, 90.0)),
        heading_spread_deg: 180.0,
        ..EnvelopeConfig::default()
    };
    let poses = envelope::envelope(&scene, &camera(), &train, 30, &config, 3).unwrap();
    for p in &poses {
        let c = p.position;
        let inside = (40.0..=50.0).contains(&c.x) && (20.0..=30.0).contains(&c.y) && c.z <= 15.0;
        assert!(!inside, "a camera inside the building: {c:?}");
        assert!(c.z > surface(c.x, c.y, 1.0));
    }
}

#[test]
fn a_tall_mesh_keeps_views_under_its_top() {
    // A hall: walls 18 m high around the ground, training near the floor.
    let scene = {
        let mut b = MeshBuilder::new();
        let m = b.add_material(Material::colored("hall", [0.5, 0.5, 0.5]));
        let quad = |b: &mut MeshBuilder, c: [[f64; 3]; 4]| {
            let v: Vec<u32> = c
                .iter()
                .map(|p| b.add_vertex(Vector3::new(p[0], p[1], p[2]), None, None))
                .collect();
            b.add_triangle([v[0], v[1], v[2]], m);
            b.add_triangle([v[0], v[2], v[3]], m);
        };
        let (sx, sy, sz) = (39.0, 36.0, 18.0);
        quad(
            &mut b,
            [[0., 0., 0.], [sx, 0., 0.], [sx, sy, 0.], [0., sy, 0.]],
        );
        quad(
            &mut b,
            [[sx, 0., 0.], [0., 0., 0.], [0., 0., sz], [sx, 0., sz]],
        );
        quad(
            &mut b,
            [[sx, sy, 0.], [sx, 0., 0.], [sx, 0., sz], [sx, sy, sz]],
        );
        quad(
            &mut b,
            [[0., sy, 0.], [sx, sy, 0.], [sx, sy, sz], [0., sy, sz]],
        );
        quad(
            &mut b,
            [[0., 0., 0.], [0., sy, 0.], [0., sy, sz], [0., 0., sz]],
        );
        b.build("<hall>").unwrap()
    };
    let train: Vec<Pose> = (0..16)
        .map(|i| {
            let a = i as f64 / 16.0 * std::f64::consts::TAU;
            let eye = Vector3::new(
                19.5 + 10.0 * a.cos(),
                18.0 + 9.0 * a.sin(),
                1.5 + (i % 3) as f64 * 0.75,
            );
            pose_from_heading_tilt(eye, a, (85.0f64).to_radians())
        })
        .collect();
    let env = Envelope::derive(&scene, &train, &EnvelopeConfig::default()).unwrap();
    assert!((env.altitude.1 - 0.9 * 18.0).abs() < 1e-9, "{env}");
    assert!(env.z_cap.is_some());
    // Horizontal training views get views looking down.
    assert!((env.tilt_deg.0 - 35.0).abs() < 1e-6 && (env.tilt_deg.1 - 90.0).abs() < 1e-6);
    let poses =
        envelope::envelope(&scene, &camera(), &train, 40, &EnvelopeConfig::default(), 1).unwrap();
    assert!(poses.iter().all(|p| p.position.z <= 18.0));
    assert!(poses.iter().any(|p| p.position.z > 10.0));
}

#[test]
fn the_sampler_does_not_depend_on_the_scene_scale() {
    let config = EnvelopeConfig::default();
    let base = envelope::envelope(&town(1.0), &camera(), &training(1.0), 20, &config, 11).unwrap();
    for s in [10.0, 100.0] {
        let scaled =
            envelope::envelope(&town(s), &camera(), &training(s), 20, &config, 11).unwrap();
        for (a, b) in base.iter().zip(&scaled) {
            assert!(
                (a.position * s - b.position).norm() < 1e-6 * s,
                "scale {s}: {a:?} vs {b:?}"
            );
            assert!(a.orientation.angle_to(&b.orientation) < 1e-9);
        }
    }
    let _ = UnitQuaternion::<f64>::identity();
}
