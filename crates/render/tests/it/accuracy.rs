//! Rendered images against independent computations written here: a homography warp of a textured
//! plane, ray–box intersection with several materials, a GLB with node transforms, PLY vertex
//! colours, lens distortion, the texel/pixel conventions, and mip-mapping against aliasing.

use crate::common;

use common::*;
use image::{Rgb, RgbImage};
use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector2, Vector3, Vector4};
use squeezepose_geom::{Camera, Point2, Pose};
use squeezepose_render::{LoadOptions, RenderOptions, Renderer, load_scene};

fn look_at(eye: [f64; 3], target: [f64; 3]) -> Pose {
    Pose::look_at(Vector3::from(eye), Vector3::from(target), Vector3::z()).unwrap()
}

/// A textured square `[-s, s]²` on the plane z = 0, `vt` repeating `reps` times across it.
fn write_plane_obj(
    dir: &std::path::Path,
    s: f64,
    reps: f64,
    texture: &RgbImage,
) -> std::path::PathBuf {
    write_png(dir, "plane.png", texture);
    std::fs::write(
        dir.join("plane.mtl"),
        "newmtl tex\nKd 1 1 1\nmap_Kd plane.png\n",
    )
    .unwrap();
    let obj = format!(
        "mtllib plane.mtl\nv {m} {m} 0\nv {s} {m} 0\nv {s} {s} 0\nv {m} {s} 0\n\
         vt 0 0\nvt {r} 0\nvt {r} {r}\nvt 0 {r}\nusemtl tex\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n",
        m = -s,
        r = reps
    );
    let path = dir.join("plane.obj");
    std::fs::write(&path, obj).unwrap();
    path
}

/// The plane view by the closed-form homography: pixel → plane point `H⁻¹ (u, v, 1)` with
/// `H = K [r1 r2 t]` (world-to-camera `R_cw`, `t`), then the texture at that point.
fn homography_reference(
    camera: &Camera,
    pose: &Pose,
    texture: &RgbImage,
    s: f64,
    reps: f64,
    background: [u8; 3],
) -> RgbImage {
    let r_cw = pose.rotation_matrix().transpose();
    let t = -(r_cw * pose.position);
    let h = intrinsic_matrix(camera)
        * Matrix3::from_columns(&[r_cw.column(0).into(), r_cw.column(1).into(), t]);
    let h_inv = h.try_inverse().unwrap();
    RgbImage::from_fn(camera.width, camera.height, |col, row| {
        let q = h_inv * Vector3::new(col as f64 + 0.5, row as f64 + 0.5, 1.0);
        let (x, y) = (q.x / q.z, q.y / q.z);
        // In front of the camera?
        let depth = (r_cw * Vector3::new(x, y, 0.0) + t).z;
        if depth <= 0.0 || x.abs() > s || y.abs() > s {
            return Rgb(background);
        }
        // OBJ vt: u = (x + s)/(2s)·reps, v likewise; v = 0 is the bottom image row.
        let u = (x + s) / (2.0 * s) * reps;
        let v = (y + s) / (2.0 * s) * reps;
        Rgb(bilinear(texture, u, 1.0 - v).map(|c| c.round() as u8))
    })
}

#[test]
fn a_textured_plane_at_oblique_poses_matches_its_homography_warp() {
    let dir = tempfile::tempdir().unwrap();
    let texture = smooth_texture(256, 256, 0.1);
    let camera = Camera::pinhole(150.0, 150.0, 80.0, 60.0, 160, 120);
    let options = RenderOptions {
        background: [255, 0, 255],
        ..RenderOptions::default()
    };
    let mut psnrs = Vec::new();
    // A small square seen whole, obliquely from several sides.
    let path = write_plane_obj(dir.path(), 1.0, 1.0, &texture);
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let renderer = Renderer::new(&scene, &camera, &options).unwrap();
    for (eye, target) in [
        ([0.0, -3.0, 2.5], [0.0, 0.0, 0.0]),
        ([2.0, 1.5, 1.8], [0.1, -0.2, 0.0]),
        ([-2.5, 0.5, 1.2], [0.3, 0.0, 0.0]),
        ([0.3, 0.2, 3.0], [0.0, 0.0, 0.0]),
    ] {
        let pose = look_at(eye, target);
        let got = renderer.render(&pose);
        let want = homography_reference(&camera, &pose, &texture, 1.0, 1.0, options.background);
        psnrs.push(psnr(&got, &want));
    }
    // A large repeating plane extending behind the camera (near-plane clipping), seen from low.
    let dir2 = tempfile::tempdir().unwrap();
    let path = write_plane_obj(dir2.path(), 20.0, 5.0, &texture);
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let renderer = Renderer::new(&scene, &camera, &options).unwrap();
    let pose = look_at([0.5, -1.0, 1.5], [0.5, 2.0, 0.0]);
    let got = renderer.render(&pose);
    let want = homography_reference(&camera, &pose, &texture, 20.0, 5.0, options.background);
    psnrs.push(psnr(&got, &want));
    let mean = psnrs.iter().sum::<f64>() / psnrs.len() as f64;
    println!("plane PSNRs {psnrs:.1?}, mean {mean:.1} dB");
    assert!(mean >= 30.0, "mean PSNR {mean:.1} dB ({psnrs:.1?})");
    assert!(psnrs.iter().all(|&p| p >= 25.0), "{psnrs:.1?}");
}

#[test]
fn a_box_with_several_materials_matches_ray_plane_intersection() {
    let dir = tempfile::tempdir().unwrap();
    let bx = BoxFaces {
        lo: Vector3::new(-1.0, -0.8, 0.0),
        hi: Vector3::new(1.2, 0.9, 1.5),
    };
    let textures = [
        smooth_texture(64, 64, 0.0),
        smooth_texture(128, 64, 0.37),
        smooth_texture(64, 96, 0.71),
    ];
    for (i, t) in textures.iter().enumerate() {
        write_png(dir.path(), &format!("t{i}.png"), t);
    }
    let kd = [0.2f64, 0.6, 0.9];
    std::fs::write(
        dir.path().join("box.mtl"),
        format!(
            "newmtl a\nmap_Kd t0.png\nnewmtl b\nmap_Kd t1.png\nnewmtl c\nmap_Kd t2.png\n\
             newmtl plain\nKd {} {} {}\n",
            kd[0], kd[1], kd[2]
        ),
    )
    .unwrap();
    let materials = ["a", "a", "b", "b", "c", "plain"];
    let path = dir.path().join("box.obj");
    std::fs::write(&path, bx.obj("box.mtl", materials)).unwrap();
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    assert_eq!(scene.stats().triangles, 12);
    assert_eq!(scene.stats().textures, 3);

    let camera = Camera::pinhole(140.0, 140.0, 80.0, 60.0, 160, 120);
    let options = RenderOptions {
        background: [0, 40, 0],
        ..RenderOptions::default()
    };
    let renderer = Renderer::new(&scene, &camera, &options).unwrap();
    let mut psnrs = Vec::new();
    for (eye, target) in [
        ([3.5, -3.0, 2.5], [0.1, 0.0, 0.7]),
        ([-3.0, 2.5, 3.0], [0.0, 0.0, 0.6]),
        ([0.5, -4.0, 0.8], [0.0, 0.0, 0.8]),
        ([-2.0, -2.5, -1.5], [0.0, 0.0, 0.7]), // from below: the plain-coloured bottom face
    ] {
        let pose = look_at(eye, target);
        let got = renderer.render(&pose);
        let want = RgbImage::from_fn(camera.width, camera.height, |col, row| {
            let dir = pinhole_ray(&camera, &pose, col, row);
            match bx.intersect(&pose.position, &dir) {
                None => Rgb(options.background),
                Some((f, u, v)) => {
                    let c = match materials[f] {
                        "a" => bilinear(&textures[0], u, 1.0 - v),
                        "b" => bilinear(&textures[1], u, 1.0 - v),
                        "c" => bilinear(&textures[2], u, 1.0 - v),
                        _ => kd.map(|k| k * 255.0),
                    };
                    Rgb(c.map(|x| x.round() as u8))
                }
            }
        });
        psnrs.push(psnr(&got, &want));
    }
    let mean = psnrs.iter().sum::<f64>() / psnrs.len() as f64;
    println!("box PSNRs {psnrs:.1?}, mean {mean:.1} dB");
    assert!(mean >= 30.0, "mean PSNR {mean:.1} dB ({psnrs:.1?})");
}

/// A GLB: a textured square `[-1, 1]²` (z = 0 locally, glTF uv with v = 0 at the top image row),
/// under a parent node (translation + scale) and a child node (rotation about z), with a base
/// colour factor and the PNG in a buffer view.
fn write_glb(path: &std::path::Path, texture: &RgbImage, parent: &Matrix4<f64>, factor: [f64; 4]) {
    let mut png = Vec::new();
    texture
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let positions: [[f32; 3]; 4] = [
        [-1.0, -1.0, 0.0],
        [1.0, -1.0, 0.0],
        [1.0, 1.0, 0.0],
        [-1.0, 1.0, 0.0],
    ];
    let uvs: [[f32; 2]; 4] = positions.map(|p| [(p[0] + 1.0) / 2.0, (1.0 - p[1]) / 2.0]);
    let indices: [u16; 6] = [0, 1, 2, 0, 2, 3];
    let mut bin: Vec<u8> = Vec::new();
    for p in positions {
        p.iter()
            .for_each(|v| bin.extend_from_slice(&v.to_le_bytes()));
    }
    let uv_offset = bin.len();
    for t in uvs {
        t.iter()
            .for_each(|v| bin.extend_from_slice(&v.to_le_bytes()));
    }
    let idx_offset = bin.len();
    indices
        .iter()
        .for_each(|v| bin.extend_from_slice(&v.to_le_bytes()));
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let png_offset = bin.len();
    bin.extend_from_slice(&png);
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let m: Vec<String> = (0..16)
        .map(|i| format!("{}", parent[(i % 4, i / 4)]))
        .collect();
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0]}}],
        "nodes":[{{"matrix":[{m}],"children":[1]}},{{"mesh":0,"rotation":[0,0,0.25881904510252074,0.9659258262890683]}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"TEXCOORD_0":1}},"indices":2,"material":0}}]}}],
        "materials":[{{"pbrMetallicRoughness":{{"baseColorFactor":[{f0},{f1},{f2},{f3}],"baseColorTexture":{{"index":0}}}}}}],
        "textures":[{{"source":0}}],
        "images":[{{"bufferView":3,"mimeType":"image/png"}}],
        "accessors":[
          {{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-1,-1,0],"max":[1,1,0]}},
          {{"bufferView":1,"componentType":5126,"count":4,"type":"VEC2"}},
          {{"bufferView":2,"componentType":5123,"count":6,"type":"SCALAR"}}],
        "bufferViews":[
          {{"buffer":0,"byteOffset":0,"byteLength":{uv_offset}}},
          {{"buffer":0,"byteOffset":{uv_offset},"byteLength":32}},
          {{"buffer":0,"byteOffset":{idx_offset},"byteLength":12}},
          {{"buffer":0,"byteOffset":{png_offset},"byteLength":{png_len}}}],
        "buffers":[{{"byteLength":{bin_len}}}]}}"#,
        m = m.join(","),
        f0 = factor[0],
        f1 = factor[1],
        f2 = factor[2],
        f3 = factor[3],
        png_len = png.len(),
        bin_len = bin.len(),
    );
    let mut json = json.into_bytes();
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut glb = Vec::new();
    glb.extend_from_slice(b"glTF");
    glb.extend_from_slice(&2u32.to_le_bytes());
    glb.extend_from_slice(&(total as u32).to_le_bytes());
    glb.extend_from_slice(&(json.len() as u32).to_le_bytes());
    glb.extend_from_slice(b"JSON");
    glb.extend_from_slice(&json);
    glb.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    glb.extend_from_slice(b"BIN\0");
    glb.extend_from_slice(&bin);
    std::fs::write(path, glb).unwrap();
}

fn srgb(v: f64) -> f64 {
    if v <= 0.0031308 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

#[test]
fn a_glb_with_node_transforms_and_a_colour_factor_matches_ray_plane_intersection() {
    let dir = tempfile::tempdir().unwrap();
    let texture = smooth_texture(128, 128, 0.5);
    // Parent: scale 1.5, then translate to (0.4, -0.2, 0.3). Child: 30° about z.
    let parent =
        Matrix4::new_translation(&Vector3::new(0.4, -0.2, 0.3)) * Matrix4::new_scaling(1.5);
    let child =
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians()).to_homogeneous();
    let world = parent * child;
    let factor = [1.0, 0.5, 1.0, 1.0];
    let path = dir.path().join("plane.glb");
    write_glb(&path, &texture, &parent, factor);
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    assert_eq!(scene.stats().triangles, 2);
    assert_eq!(scene.stats().textures, 1);

    let camera = Camera::pinhole(150.0, 150.0, 80.0, 60.0, 160, 120);
    let options = RenderOptions::default();
    let renderer = Renderer::new(&scene, &camera, &options).unwrap();
    let inverse = world.try_inverse().unwrap();
    let mut psnrs = Vec::new();
    for (eye, target) in [
        ([0.0, -4.0, 3.5], [0.4, -0.2, 0.3]),
        ([3.0, 2.0, 2.5], [0.2, 0.0, 0.3]),
    ] {
        let pose = look_at(eye, target);
        let got = renderer.render(&pose);
        let want = RgbImage::from_fn(camera.width, camera.height, |col, row| {
            let d = pinhole_ray(&camera, &pose, col, row);
            // The plane is z = 0.3 in the world (rotation about z and uniform scale keep it flat).
            let t = (0.3 - pose.position.z) / d.z;
            if t <= 0.0 {
                return Rgb([0, 0, 0]);
            }
            let p = pose.position + d * t;
            let local = inverse * Vector4::new(p.x, p.y, p.z, 1.0);
            if local.x.abs() > 1.0 || local.y.abs() > 1.0 {
                return Rgb([0, 0, 0]);
            }
            let c = bilinear(&texture, (local.x + 1.0) / 2.0, (1.0 - local.y) / 2.0);
            Rgb([0, 1, 2].map(|i| (c[i] * srgb(factor[i])).round() as u8))
        });
        psnrs.push(psnr(&got, &want));
    }
    println!("GLB PSNRs {psnrs:.1?}");
    assert!(psnrs.iter().all(|&p| p >= 30.0), "{psnrs:.1?}");
}

#[test]
fn ply_vertex_colours_interpolate_perspective_correctly_ascii_and_binary() {
    let dir = tempfile::tempdir().unwrap();
    let corners = [[-1.0f32, -1.0, 0.0], [1.5, -0.5, 0.2], [0.0, 1.2, -0.3]];
    let colors: [[u8; 3]; 3] = [[255, 0, 0], [0, 255, 0], [0, 0, 255]];
    let header = |format: &str| {
        format!(
            "ply\nformat {format} 1.0\ncomment made by a test\nelement vertex 3\nproperty float x\n\
             property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
             property uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        )
    };
    let mut ascii = header("ascii");
    for (p, c) in corners.iter().zip(&colors) {
        ascii += &format!("{} {} {} {} {} {}\n", p[0], p[1], p[2], c[0], c[1], c[2]);
    }
    ascii += "3 0 1 2\n";
    std::fs::write(dir.path().join("a.ply"), ascii).unwrap();
    let mut binary = header("binary_little_endian").into_bytes();
    for (p, c) in corners.iter().zip(&colors) {
        p.iter()
            .for_each(|v| binary.extend_from_slice(&v.to_le_bytes()));
        binary.extend_from_slice(c);
    }
    binary.push(3);
    for i in [0i32, 1, 2] {
        binary.extend_from_slice(&i.to_le_bytes());
    }
    std::fs::write(dir.path().join("b.ply"), binary).unwrap();

    let camera = Camera::pinhole(120.0, 120.0, 64.0, 48.0, 128, 96);
    let pose = look_at([1.0, -2.5, 2.0], [0.1, 0.0, 0.0]);
    let p: Vec<Vector3<f64>> = corners
        .iter()
        .map(|c| Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64))
        .collect();
    let normal = (p[1] - p[0]).cross(&(p[2] - p[0]));
    let want = RgbImage::from_fn(camera.width, camera.height, |col, row| {
        let d = pinhole_ray(&camera, &pose, col, row);
        let t = normal.dot(&(p[0] - pose.position)) / normal.dot(&d);
        let x = pose.position + d * t;
        // Barycentric coordinates by sub-triangle areas.
        let area = |a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>| {
            (b - a).cross(&(c - a)).dot(&normal)
        };
        let total = area(&p[0], &p[1], &p[2]);
        let l = [
            area(&x, &p[1], &p[2]) / total,
            area(&p[0], &x, &p[2]) / total,
            area(&p[0], &p[1], &x) / total,
        ];
        if t <= 0.0 || l.iter().any(|&v| v < 0.0) {
            return Rgb([0, 0, 0]);
        }
        Rgb([0, 1, 2].map(|ch| {
            (0..3)
                .map(|k| l[k] * colors[k][ch] as f64)
                .sum::<f64>()
                .round() as u8
        }))
    });
    for name in ["a.ply", "b.ply"] {
        let scene = load_scene(&dir.path().join(name), &LoadOptions::default()).unwrap();
        let got = Renderer::new(&scene, &camera, &RenderOptions::default())
            .unwrap()
            .render(&pose);
        let q = psnr(&got, &want);
        println!("{name}: PSNR {q:.1} dB");
        assert!(q >= 35.0, "{name}: {q:.1} dB");
    }
}

#[test]
fn a_nadir_camera_sees_the_top_left_texel_at_the_predicted_pixel() {
    // A 4×4 texture of distinct colours on the unit square z = 0, OBJ vt = (x, y): the image's top
    // row (v = 1) lies at y = 1 (north). A camera 1 m above (0.5, 0.5) looking straight down with
    // image-up north (camera x = world +x, camera y = world −y, z = world −z).
    let dir = tempfile::tempdir().unwrap();
    let texture = RgbImage::from_fn(4, 4, |x, y| {
        Rgb([
            (x * 60 + 20) as u8,
            (y * 60 + 20) as u8,
            ((x + y) * 25) as u8,
        ])
    });
    write_png(dir.path(), "grid.png", &texture);
    std::fs::write(dir.path().join("m.mtl"), "newmtl g\nmap_Kd grid.png\n").unwrap();
    std::fs::write(
        dir.path().join("m.obj"),
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
         usemtl g\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n",
    )
    .unwrap();
    let scene = load_scene(&dir.path().join("m.obj"), &LoadOptions::default()).unwrap();
    let r = Matrix3::from_columns(&[Vector3::x(), -Vector3::y(), -Vector3::z()]);
    let pose = Pose::new(
        Vector3::new(0.5, 0.5, 1.0),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    );
    // Pose::look_at agrees about what "nadir, image-up north" means.
    let la = Pose::look_at(
        Vector3::new(0.5, 0.5, 1.0),
        Vector3::new(0.5, 0.5, 0.0),
        Vector3::z(),
    )
    .unwrap();
    assert!(la.orientation.angle_to(&pose.orientation) < 1e-9);
    let camera = Camera::pinhole(200.0, 200.0, 100.0, 100.0, 200, 200);
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    // Texel (col i, row j) of the image file has its centre at world x = (i + 0.5)/4,
    // y = 1 − (j + 0.5)/4; the camera maps world (x, y) to pixel u = 100 + 200 (x − 0.5),
    // v = 100 − 200 (y − 0.5), i.e. pixel (col, row) = (u − 0.5, v − 0.5).
    for (i, j) in [(0u32, 0u32), (3, 0), (0, 3), (2, 1)] {
        let x = (i as f64 + 0.5) / 4.0;
        let y = 1.0 - (j as f64 + 0.5) / 4.0;
        let (u, v) = (100.0 + 200.0 * (x - 0.5), 100.0 - 200.0 * (y - 0.5));
        let (col, row) = ((u - 0.5).round() as u32, (v - 0.5).round() as u32);
        let got = img.get_pixel(col, row).0;
        let want = texture.get_pixel(i, j).0;
        for c in 0..3 {
            assert!(
                (got[c] as i32 - want[c] as i32).abs() <= 2,
                "texel ({i},{j}) at pixel ({col},{row}): {got:?} vs {want:?}"
            );
        }
    }
    // And the geometry: pixel (0, 0)'s centre looks at world (0.0025, 0.9975), inside the square.
    let p = camera.unproject(&Point2::new(0.5, 0.5));
    let hit = pose.camera_to_world(&p);
    assert!((hit - Vector3::new(0.0025, 0.9975, 0.0)).norm() < 1e-12);
}

#[test]
fn a_distorted_camera_matches_per_pixel_unprojection() {
    let dir = tempfile::tempdir().unwrap();
    let texture = smooth_texture(256, 256, 0.2);
    let path = write_plane_obj(dir.path(), 30.0, 8.0, &texture);
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let camera = Camera::from_colmap(
        "OPENCV",
        160,
        120,
        &[130.0, 132.0, 79.0, 61.0, -0.25, 0.06, 0.002, -0.001],
    )
    .unwrap();
    let pose = look_at([0.0, -2.0, 4.0], [0.3, 0.5, 0.0]);
    let got = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    let want = RgbImage::from_fn(camera.width, camera.height, |col, row| {
        let ray = camera.unproject(&Point2::new(col as f64 + 0.5, row as f64 + 0.5));
        let d = pose.rotation_matrix() * ray;
        let t = -pose.position.z / d.z;
        let p = pose.position + d * t;
        if t <= 0.0 || p.x.abs() > 30.0 || p.y.abs() > 30.0 {
            return Rgb([0, 0, 0]);
        }
        let (u, v) = ((p.x + 30.0) / 60.0 * 8.0, (p.y + 30.0) / 60.0 * 8.0);
        Rgb(bilinear(&texture, u, 1.0 - v).map(|c| c.round() as u8))
    });
    let q = psnr(&got, &want);
    println!("distorted PSNR {q:.1} dB");
    assert!(q >= 30.0, "{q:.1} dB");
    // The distortion matters: the pinhole part alone is far off.
    let pinhole = Renderer::new(&scene, &camera.pinhole_part(), &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert!(psnr(&pinhole, &want) < q - 5.0);
    let _ = Vector2::<f64>::zeros();
}

#[test]
fn mip_mapping_removes_the_aliasing_of_a_minified_checkerboard() {
    let dir = tempfile::tempdir().unwrap();
    // 1-texel checkerboard, 512² texels on a 2 m square seen from 6 m: ~8 texels per pixel.
    let texture = RgbImage::from_fn(512, 512, |x, y| {
        if (x + y) % 2 == 0 {
            Rgb([255; 3])
        } else {
            Rgb([0; 3])
        }
    });
    let path = write_plane_obj(dir.path(), 1.0, 1.0, &texture);
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let camera = Camera::pinhole(100.0, 100.0, 50.0, 50.0, 100, 100);
    let pose = look_at([0.3, -4.0, 4.5], [0.0, 0.0, 0.0]);
    let stats = |mipmaps: bool| {
        let img = Renderer::new(
            &scene,
            &camera,
            &RenderOptions {
                mipmaps,
                ..RenderOptions::default()
            },
        )
        .unwrap()
        .render(&pose);
        // The central 20×20 pixels lie on the plane.
        let v: Vec<f64> = (40..60)
            .flat_map(|y| (40..60).map(move |x| (x, y)))
            .map(|(x, y)| img.get_pixel(x, y)[0] as f64)
            .collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        (mean, sd)
    };
    let (mean, sd) = stats(true);
    assert!(
        (mean - 127.5).abs() < 8.0 && sd < 8.0,
        "mip-mapped: mean {mean:.1}, sd {sd:.1}"
    );
    let (_, sd_aliased) = stats(false);
    assert!(
        sd_aliased > 40.0,
        "without mip-mapping the checkerboard aliases: sd {sd_aliased:.1}"
    );
    // Supersampling also renders it grey.
    let ss = Renderer::new(
        &scene,
        &camera,
        &RenderOptions {
            supersample: 3,
            ..RenderOptions::default()
        },
    )
    .unwrap()
    .render(&pose);
    let c = ss.get_pixel(50, 50)[0] as f64;
    assert!((c - 127.5).abs() < 15.0, "supersampled centre {c}");
}
