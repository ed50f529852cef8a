//! Each format against hand-worked examples, round trips, an independent Cambridge → COLMAP
//! conversion, and bad input.

use std::f64::consts::FRAC_1_SQRT_2;
use std::fs;
use std::path::Path;

use approx::assert_relative_eq;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use squeezepose_dataset::{
    Dataset, DatasetError, Format, LoadOptions, PosedImage, cambridge, colmap, detect, load,
    seven_scenes,
};
use squeezepose_geom::{Camera, Pose};

/// Camera at (1, 2, 3) looking horizontally north (+y) in a z-up world, image-up = world-up.
/// Camera axes in world: x = east, y (down) = (0, 0, −1), z = north; R = Rx(−90°),
/// q = (cos −45°, sin −45°, 0, 0). COLMAP: q_cw = (√½, √½, 0, 0), t = −Rᵀ·C = (−1, 3, −2).
fn assert_north_pose(p: &Pose) {
    assert_relative_eq!(p.position, Vector3::new(1.0, 2.0, 3.0), epsilon = 1e-9);
    let expected = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0);
    assert_relative_eq!(p.rotation_matrix(), expected, epsilon = 1e-9);
    assert_relative_eq!(p.orientation.w, FRAC_1_SQRT_2, epsilon = 1e-9);
    assert_relative_eq!(p.orientation.i, -FRAC_1_SQRT_2, epsilon = 1e-9);
}

fn touch(path: &Path) {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    fs::write(path, b"not really a png").unwrap();
}

const CAMERAS: &str = "# Camera list\n1 PINHOLE 640 480 500 500 320 240\n";

#[test]
fn colmap_hand_worked_example() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    fs::write(
        dir.path().join("images.txt"),
        format!(
            "# header\n1 {s} {s} 0 0 -1 3 -2 1 north.png\n100.5 20.25 -1 300 400 7\n",
            s = FRAC_1_SQRT_2
        ),
    )
    .unwrap();
    touch(&dir.path().join("images/north.png"));
    let d = load(dir.path(), &LoadOptions::default()).unwrap();
    assert_eq!(d.images.len(), 1);
    assert_north_pose(&d.images[0].pose);
    assert_eq!(
        d.images[0].path.as_deref(),
        Some(dir.path().join("images/north.png").as_path())
    );
    assert_eq!(
        d.cameras[&1],
        Camera::pinhole(500.0, 500.0, 320.0, 240.0, 640, 480)
    );
    // Writing gives back COLMAP's numbers.
    let (q, t) = d.images[0].pose.to_colmap();
    assert_relative_eq!(q.w, FRAC_1_SQRT_2, epsilon = 1e-12);
    assert_relative_eq!(q.i, FRAC_1_SQRT_2, epsilon = 1e-12);
    assert_relative_eq!(t, Vector3::new(-1.0, 3.0, -2.0), epsilon = 1e-12);
}

#[test]
fn cambridge_hand_worked_example() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("dataset_train.txt");
    fs::write(
        &file,
        format!(
            "{}seq1/north.png 1 2 3 {s} {s} 0 0\n",
            cambridge::HEADER,
            s = FRAC_1_SQRT_2
        ),
    )
    .unwrap();
    touch(&dir.path().join("seq1/north.png"));
    let d = load(dir.path(), &LoadOptions::default()).unwrap();
    assert_eq!(d.images[0].name, "seq1/north.png");
    assert_north_pose(&d.images[0].pose);
    assert!(
        d.cameras.is_empty(),
        "a Cambridge file alone has no intrinsics"
    );
    assert!(colmap::write(&dir.path().join("out"), &d).is_err());
    // With a cameras.txt beside it, the intrinsics come from there.
    fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    let d = load(&file, &LoadOptions::default()).unwrap();
    assert_eq!(d.cameras[&1].width, 640);
}

#[test]
fn seven_scenes_hand_worked_example() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(
        dir.path().join("frame-000000.pose.txt"),
        "1.0000000e+000\t0.0000000e+000\t0.0000000e+000\t1.0000000e+000\n\
         0.0000000e+000\t0.0000000e+000\t1.0000000e+000\t2.0000000e+000\n\
         0.0000000e+000\t-1.0000000e+000\t0.0000000e+000\t3.0000000e+000\n\
         0.0000000e+000\t0.0000000e+000\t0.0000000e+000\t1.0000000e+000\n",
    )
    .unwrap();
    touch(&dir.path().join("frame-000000.color.png"));
    let (format, _) = detect(dir.path()).unwrap();
    assert_eq!(format, Format::SevenScenes);
    let d = load(dir.path(), &LoadOptions::default()).unwrap();
    assert_north_pose(&d.images[0].pose);
    assert_eq!(d.cameras[&1], seven_scenes::default_camera());
    assert!(
        !d.warnings.is_empty(),
        "assumed intrinsics must be reported"
    );
}

fn random_dataset(seed: u64, n: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let camera = Camera::from_colmap(
        "OPENCV",
        800,
        600,
        &[700.0, 710.0, 400.0, 300.0, -0.05, 0.01, 0.001, 0.0],
    )
    .unwrap();
    let images = (0..n)
        .map(|i| {
            let axis = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let q = UnitQuaternion::from_scaled_axis(axis * 2.0);
            PosedImage {
                name: format!("img {i:03}.png"),
                camera_id: 1,
                pose: Pose::new(
                    Vector3::new(
                        rng.random_range(-20.0..20.0),
                        rng.random_range(-20.0..20.0),
                        rng.random_range(0.0..20.0),
                    ),
                    q,
                ),
                path: None,
            }
        })
        .collect();
    Dataset {
        cameras: [(1, camera)].into_iter().collect(),
        images,
        ..Dataset::default()
    }
}

fn assert_same_poses(a: &Dataset, b: &Dataset) {
    assert_eq!(a.images.len(), b.images.len());
    for (x, y) in a.images.iter().zip(&b.images) {
        assert_eq!(x.name, y.name);
        assert_relative_eq!(x.pose.position, y.pose.position, epsilon = 1e-9);
        assert_relative_eq!(
            x.pose.orientation.coords,
            y.pose.orientation.coords,
            epsilon = 1e-9
        );
    }
}

#[test]
fn round_trips_through_every_format() {
    let d = random_dataset(11, 40);
    let no_images = LoadOptions {
        require_images: false,
        ..LoadOptions::default()
    };
    let dir = tempfile::tempdir().unwrap();
    colmap::write(&dir.path().join("colmap"), &d).unwrap();
    let back = load(&dir.path().join("colmap"), &no_images).unwrap();
    assert_same_poses(&d, &back);
    assert_eq!(back.cameras, d.cameras);

    let file = dir.path().join("cam/dataset_test.txt");
    cambridge::write(&file, &d).unwrap();
    let back = load(&file, &no_images).unwrap();
    assert_same_poses(&d, &back);
    assert_eq!(
        back.cameras, d.cameras,
        "cameras.txt written beside the Cambridge file"
    );

    let seq = dir.path().join("seq-01");
    let names = seven_scenes::write(&seq, &d).unwrap();
    let back = load(&seq, &no_images).unwrap();
    assert_eq!(back.images.len(), d.images.len());
    for ((x, y), name) in d.images.iter().zip(&back.images).zip(&names) {
        assert_eq!(&y.name, name);
        assert_relative_eq!(x.pose.position, y.pose.position, epsilon = 1e-8);
        assert_relative_eq!(
            x.pose.orientation.coords,
            y.pose.orientation.coords,
            epsilon = 1e-8
        );
    }
    // A scene folder of sequences prefixes names with the sequence.
    let back = load(dir.path(), &no_images).unwrap();
    assert_eq!(back.images.len(), d.images.len());
    assert_eq!(back.images[0].name, "seq-01/frame-000000.color.png");
}

/// Quaternion (w, x, y, z) of a rotation matrix by Shepperd's method — written here, independently
/// of nalgebra and of the crates under test.
fn quat_of(m: &Matrix3<f64>) -> [f64; 4] {
    let tr = m.trace();
    let (w, x, y, z);
    if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        w = 0.25 * s;
        x = (m[(2, 1)] - m[(1, 2)]) / s;
        y = (m[(0, 2)] - m[(2, 0)]) / s;
        z = (m[(1, 0)] - m[(0, 1)]) / s;
    } else if m[(0, 0)] > m[(1, 1)] && m[(0, 0)] > m[(2, 2)] {
        let s = (1.0 + m[(0, 0)] - m[(1, 1)] - m[(2, 2)]).sqrt() * 2.0;
        w = (m[(2, 1)] - m[(1, 2)]) / s;
        x = 0.25 * s;
        y = (m[(0, 1)] + m[(1, 0)]) / s;
        z = (m[(0, 2)] + m[(2, 0)]) / s;
    } else if m[(1, 1)] > m[(2, 2)] {
        let s = (1.0 + m[(1, 1)] - m[(0, 0)] - m[(2, 2)]).sqrt() * 2.0;
        w = (m[(0, 2)] - m[(2, 0)]) / s;
        x = (m[(0, 1)] + m[(1, 0)]) / s;
        y = 0.25 * s;
        z = (m[(1, 2)] + m[(2, 1)]) / s;
    } else {
        let s = (1.0 + m[(2, 2)] - m[(0, 0)] - m[(1, 1)]).sqrt() * 2.0;
        w = (m[(1, 0)] - m[(0, 1)]) / s;
        x = (m[(0, 2)] + m[(2, 0)]) / s;
        y = (m[(1, 2)] + m[(2, 1)]) / s;
        z = 0.25 * s;
    }
    [w, x, y, z]
}

#[test]
fn cambridge_to_colmap_matches_an_independent_colmap_model() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let dir = tempfile::tempdir().unwrap();
    let mut rows = String::from(cambridge::HEADER);
    let mut expected = Vec::new();
    for i in 0..25 {
        let (roll, pitch, yaw): (f64, f64, f64) = (
            rng.random_range(-3.0..3.0),
            rng.random_range(-1.5..1.5),
            rng.random_range(-3.0..3.0),
        );
        let r_cw = *Rotation3::from_euler_angles(roll, pitch, yaw).matrix();
        let c = Vector3::new(
            rng.random_range(-100.0..100.0),
            rng.random_range(-100.0..100.0),
            rng.random_range(0.0..50.0),
        );
        let q = quat_of(&r_cw);
        let t = -(r_cw * c);
        rows.push_str(&format!(
            "f{i}.png {} {} {} {} {} {} {}\n",
            c.x, c.y, c.z, q[0], q[1], q[2], q[3]
        ));
        expected.push((format!("f{i}.png"), q, t));
        touch(&dir.path().join(format!("f{i}.png")));
    }
    let file = dir.path().join("dataset_train.txt");
    fs::write(&file, rows).unwrap();
    fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    let d = load(&file, &LoadOptions::default()).unwrap();
    let out = dir.path().join("colmap");
    colmap::write(&out, &d).unwrap();
    let text = fs::read_to_string(out.join("images.txt")).unwrap();
    let records: Vec<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .collect();
    assert_eq!(records.len(), expected.len());
    for (line, (name, q, t)) in records.iter().zip(&expected) {
        let f: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(f[9], name);
        let v: Vec<f64> = f[1..8].iter().map(|x| x.parse().unwrap()).collect();
        let sign = if (v[0] * q[0] + v[1] * q[1] + v[2] * q[2] + v[3] * q[3]) < 0.0 {
            -1.0
        } else {
            1.0
        };
        for k in 0..4 {
            assert!(
                (v[k] - sign * q[k]).abs() < 1e-6,
                "{name}: quaternion {v:?} vs {q:?}"
            );
        }
        for k in 0..3 {
            assert!((v[4 + k] - t[k]).abs() < 1e-6, "{name}: translation");
        }
    }
}

#[test]
fn colmap_points_lines_and_names_with_spaces() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(
        dir.path().join("cameras.txt"),
        "1 SIMPLE_RADIAL 100 80 90 50 40 0.01\n2 SIMPLE_PINHOLE 100 80 90 50 40\n",
    )
    .unwrap();
    fs::write(
        dir.path().join("images.txt"),
        "1 1 0 0 0 0 0 0 1 my image.png\n1.5 2.5 -1 3 4 12\n2 1 0 0 0 1 1 1 2 b.png\n\n3 1 0 0 0 2 2 2 1 c.png\n",
    )
    .unwrap();
    let d = load(
        dir.path(),
        &LoadOptions {
            require_images: false,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    let names: Vec<&str> = d.images.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(names, ["my image.png", "b.png", "c.png"]);
    assert_eq!(d.images[1].camera_id, 2);
    assert_eq!(d.cameras.len(), 2);
}

fn bad_rows(err: DatasetError) -> Vec<(usize, String)> {
    match err {
        DatasetError::BadRows(rows) => rows.into_iter().map(|r| (r.line, r.message)).collect(),
        other => panic!("expected bad rows, got {other}"),
    }
}

#[test]
fn bad_colmap_rows_name_file_and_line_and_import_nothing() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    for n in ["ok.png", "renorm.png", "dup.png"] {
        touch(&dir.path().join(n));
    }
    let images = "\
1 1 0 0 0 0 0 0 1 ok.png

2 1 0 0 0 0 0 1
3 nan 0 0 0 0 0 0 1 nan.png

4 1.0005 0 0 0 0 0 0 1 renorm.png

5 1.2 0 0 0 0 0 0 1 nonunit.png

6 1 0 0 0 0 0 0 7 nocam.png

7 1 0 0 0 0 0 0 1 missing.png

8 1 0 0 0 0 0 0 1 ok.png

";
    fs::write(dir.path().join("images.txt"), images).unwrap();
    let err = load(dir.path(), &LoadOptions::default()).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("images.txt:3:"), "{text}");
    let rows = bad_rows(err);
    let lines: Vec<usize> = rows.iter().map(|r| r.0).collect();
    assert_eq!(lines, [3, 4, 8, 10, 12, 14], "{rows:?}");
    assert!(rows[0].1.contains("fields"));
    assert!(rows[1].1.contains("not finite") || rows[1].1.contains("not a number"));
    assert!(rows[2].1.contains("norm"));
    assert!(rows[3].1.contains("camera id 7"));
    assert!(rows[4].1.contains("not found"));
    assert!(rows[5].1.contains("duplicate"));
    // --skip-bad keeps the good rows (the renormalized one with a warning) and lists the bad.
    let d = load(
        dir.path(),
        &LoadOptions {
            skip_bad: true,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    let names: Vec<&str> = d.images.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(names, ["ok.png", "renorm.png"]);
    assert_eq!(d.skipped.len(), 6);
    assert!(d.warnings.iter().any(|w| w.contains("renormalized")));
    assert_relative_eq!(d.images[1].pose.orientation.w, 1.0, epsilon = 1e-12);
}

#[test]
fn unknown_camera_models_and_bad_cambridge_rows() {
    let dir = tempfile::tempdir().unwrap();
    fs::write(
        dir.path().join("cameras.txt"),
        "1 FISHEYE_X 640 480 1 2 3\n",
    )
    .unwrap();
    fs::write(dir.path().join("images.txt"), "").unwrap();
    let err = load(dir.path(), &LoadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cameras.txt:1:") && err.contains("unknown camera model"),
        "{err}"
    );

    let file = dir.path().join("dataset_x.txt");
    touch(&dir.path().join("a.png"));
    fs::write(
        &file,
        format!(
            "{}a.png 1 2 3 1 0 0\na.png 1 2 3 0.5 0 0 0\n",
            cambridge::HEADER
        ),
    )
    .unwrap();
    let rows = bad_rows(
        load(
            &file,
            &LoadOptions {
                camera: Some(Camera::pinhole(1.0, 1.0, 1.0, 1.0, 2, 2)),
                ..LoadOptions::default()
            },
        )
        .unwrap_err(),
    );
    assert_eq!(rows.iter().map(|r| r.0).collect::<Vec<_>>(), [4, 5]);
}

#[test]
fn detection() {
    let dir = tempfile::tempdir().unwrap();
    assert!(detect(dir.path()).is_err());
    let sparse = dir.path().join("sparse/0");
    fs::create_dir_all(&sparse).unwrap();
    fs::write(sparse.join("images.txt"), "").unwrap();
    assert_eq!(
        detect(dir.path()).unwrap(),
        (Format::Colmap, sparse.clone())
    );
    assert_eq!(
        detect(&sparse.join("images.txt")).unwrap().0,
        Format::Colmap
    );
    let other = tempfile::tempdir().unwrap();
    fs::write(other.path().join("images.bin"), "").unwrap();
    assert!(
        detect(other.path())
            .unwrap_err()
            .to_string()
            .contains("binary")
    );
    assert!(detect(&other.path().join("nope")).is_err());
    let cam = tempfile::tempdir().unwrap();
    fs::write(cam.path().join("dataset_train.txt"), cambridge::HEADER).unwrap();
    assert_eq!(detect(cam.path()).unwrap().0, Format::Cambridge);
    fs::write(cam.path().join("dataset_test.txt"), cambridge::HEADER).unwrap();
    assert!(
        detect(cam.path())
            .unwrap_err()
            .to_string()
            .contains("several")
    );
}
