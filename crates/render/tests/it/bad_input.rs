//! Bad input: missing textures and material libraries, degenerate and NaN triangles, meshes without
//! texture coordinates, empty meshes, malformed files, and a camera inside a mesh.

use crate::common;

use common::*;
use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::sampler::{self, VolumeConfig};
use squeezepose_render::{LoadOptions, RenderError, RenderOptions, Renderer, load_scene};

const QUAD: &str = "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n";

fn top_down() -> (Camera, Pose) {
    let camera = Camera::pinhole(50.0, 50.0, 32.0, 32.0, 64, 64);
    let pose = Pose::look_at(Vector3::new(0.0, 0.0, 3.0), Vector3::zeros(), Vector3::z()).unwrap();
    (camera, pose)
}

#[test]
fn a_missing_texture_is_a_clear_error_or_grey_when_allowed() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("m.mtl"),
        "newmtl t\nKd 1 0 0\nmap_Kd textures/missing.png\n",
    )
    .unwrap();
    let path = dir.path().join("m.obj");
    std::fs::write(
        &path,
        format!("mtllib m.mtl\n{QUAD}usemtl t\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"),
    )
    .unwrap();
    let err = load_scene(&path, &LoadOptions::default()).unwrap_err();
    assert!(matches!(err, RenderError::MissingTexture { .. }), "{err:?}");
    let message = err.to_string();
    assert!(
        message.contains("missing.png") && message.contains("allow-missing-textures"),
        "{message}"
    );

    let scene = load_scene(
        &path,
        &LoadOptions {
            allow_missing_textures: true,
        },
    )
    .unwrap();
    assert_eq!(scene.stats().missing_textures, 1);
    let (camera, pose) = top_down();
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert_eq!(img.get_pixel(32, 32).0, [128, 128, 128]);

    // An undecodable texture counts as missing too.
    std::fs::create_dir(dir.path().join("textures")).unwrap();
    std::fs::write(dir.path().join("textures/missing.png"), b"not a png").unwrap();
    assert!(matches!(
        load_scene(&path, &LoadOptions::default()),
        Err(RenderError::MissingTexture { .. })
    ));
}

#[test]
fn a_missing_material_library_is_an_error_or_grey_when_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.obj");
    std::fs::write(
        &path,
        format!("mtllib nowhere.mtl\n{QUAD}usemtl t\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"),
    )
    .unwrap();
    let err = load_scene(&path, &LoadOptions::default()).unwrap_err();
    assert!(err.to_string().contains("nowhere.mtl"), "{err}");
    let scene = load_scene(
        &path,
        &LoadOptions {
            allow_missing_textures: true,
        },
    )
    .unwrap();
    let (camera, pose) = top_down();
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert_eq!(img.get_pixel(32, 32).0, [128, 128, 128]);
}

#[test]
fn degenerate_and_nan_triangles_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.obj");
    // Faces 1–2 are the good quad; 3 is collinear, 4 repeats a corner, 5 has a NaN corner,
    // 6 an infinite one.
    std::fs::write(
        &path,
        "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nv 0 0 0\nv 2 2 0\nv nan 0 0\nv 0 inf 0\n\
         f 1 2 3\nf 1 3 4\nf 1 5 3\nf 1 1 2\nf 7 2 3\nf 1 8 2\n",
    )
    .unwrap();
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let s = scene.stats();
    assert_eq!((s.triangles_read, s.triangles), (6, 2), "{s}");
    assert_eq!((s.skipped_degenerate, s.skipped_non_finite), (2, 2), "{s}");
    // The rest renders: grey (no material library, no texture coordinates).
    let (camera, pose) = top_down();
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert_eq!(img.get_pixel(32, 32).0, [128, 128, 128]);
    assert_eq!(img.get_pixel(1, 1).0, [0, 0, 0]);
}

#[test]
fn a_mesh_without_texture_coordinates_uses_vertex_colours_or_grey() {
    let dir = tempfile::tempdir().unwrap();
    // OBJ with a texture but no vt, and vertex colours: vertex colours (× texture-less colour 1).
    let tex = RgbImage::from_pixel(4, 4, Rgb([0, 0, 255]));
    write_png(dir.path(), "t.png", &tex);
    std::fs::write(dir.path().join("m.mtl"), "newmtl t\nmap_Kd t.png\n").unwrap();
    let path = dir.path().join("m.obj");
    std::fs::write(
        &path,
        "mtllib m.mtl\nv -1 -1 0 1 0.5 0\nv 1 -1 0 1 0.5 0\nv 1 1 0 1 0.5 0\nv -1 1 0 1 0.5 0\n\
         usemtl t\nf 1 2 3\nf 1 3 4\n",
    )
    .unwrap();
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    assert_eq!(scene.stats().untextured_triangles, 2);
    let (camera, pose) = top_down();
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert_eq!(img.get_pixel(32, 32).0, [255, 128, 0]);

    // PLY without colours or texture coordinates: grey.
    let ply = dir.path().join("g.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
         element face 1\nproperty list uchar int vertex_indices\nend_header\n\
         -1 -1 0\n1 -1 0\n1 1 0\n-1 1 0\n4 0 1 2 3\n",
    )
    .unwrap();
    let scene = load_scene(&ply, &LoadOptions::default()).unwrap();
    assert_eq!(scene.stats().triangles, 2);
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert_eq!(img.get_pixel(32, 32).0, [128, 128, 128]);
}

#[test]
fn empty_meshes_and_malformed_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.obj");
    std::fs::write(&empty, "# nothing\nv 0 0 0\n").unwrap();
    assert!(matches!(
        load_scene(&empty, &LoadOptions::default()),
        Err(RenderError::EmptyMesh { .. })
    ));
    let flat = dir.path().join("flat.obj");
    std::fs::write(&flat, "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n").unwrap();
    let err = load_scene(&flat, &LoadOptions::default()).unwrap_err();
    assert!(matches!(err, RenderError::EmptyMesh { .. }), "{err}");
    assert!(err.to_string().contains("1 degenerate"), "{err}");

    let ply = dir.path().join("bad.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n",
    )
    .unwrap();
    assert!(matches!(
        load_scene(&ply, &LoadOptions::default()),
        Err(RenderError::InvalidMesh { .. })
    ));
    let ply = dir.path().join("range.ply");
    std::fs::write(
        &ply,
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
         element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
    )
    .unwrap();
    let err = load_scene(&ply, &LoadOptions::default()).unwrap_err();
    assert!(err.to_string().contains("out of range"), "{err}");
    let glb = dir.path().join("bad.glb");
    std::fs::write(&glb, b"glTF garbage").unwrap();
    assert!(matches!(
        load_scene(&glb, &LoadOptions::default()),
        Err(RenderError::InvalidMesh { .. })
    ));
    let stl = dir.path().join("x.stl");
    std::fs::write(&stl, b"solid").unwrap();
    assert!(matches!(
        load_scene(&stl, &LoadOptions::default()),
        Err(RenderError::UnsupportedFormat { .. })
    ));
    assert!(matches!(
        load_scene(&dir.path().join("absent.obj"), &LoadOptions::default()),
        Err(RenderError::Io { .. })
    ));
}

#[test]
fn a_camera_inside_a_closed_mesh_sees_nothing_and_the_sampler_rejects_it() {
    let dir = tempfile::tempdir().unwrap();
    let bx = BoxFaces {
        lo: Vector3::new(-2.0, -2.0, 0.0),
        hi: Vector3::new(2.0, 2.0, 3.0),
    };
    std::fs::write(dir.path().join("b.mtl"), "newmtl w\nKd 0.8 0.8 0.8\n").unwrap();
    let path = dir.path().join("b.obj");
    std::fs::write(&path, bx.obj("b.mtl", ["w"; 6])).unwrap();
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let camera = Camera::pinhole(60.0, 60.0, 40.0, 30.0, 80, 60);
    let renderer = Renderer::new(&scene, &camera, &RenderOptions::default()).unwrap();
    let config = VolumeConfig::default();

    let inside = Pose::look_at(
        Vector3::new(0.0, 0.0, 1.5),
        Vector3::new(1.0, 0.5, 1.0),
        Vector3::z(),
    )
    .unwrap();
    let c = renderer.coverage(&inside);
    // Every pixel sees a wall, but only its inside (back faces): nothing of the mesh's surface.
    assert_eq!(c.covered, c.pixels);
    assert_eq!(c.front, 0);
    assert!(!sampler::accepts(&renderer, &inside, &config));
    let outside = Pose::look_at(
        Vector3::new(3.2, -2.8, 2.8),
        Vector3::new(0.0, 0.0, 1.5),
        Vector3::z(),
    )
    .unwrap();
    let c = renderer.coverage(&outside);
    // From outside every visible face is a front face.
    assert_eq!(c.front, c.covered);
    assert!(c.front_fraction() > 0.5, "{c:?}");
    assert!(sampler::accepts(&renderer, &outside, &config));

    // A volume confined to the inside of the box finds no acceptable view.
    let inside_only = VolumeConfig {
        x: Some((-1.5, 1.5)),
        y: Some((-1.5, 1.5)),
        altitude: Some((0.5, 2.5)),
        pitch_deg: (-90.0, 90.0),
        max_attempts: 30,
        ..VolumeConfig::default()
    };
    let err = sampler::volume(&scene, &camera, &[], 2, &inside_only, 1).unwrap_err();
    assert!(matches!(err, RenderError::Sampler(_)), "{err}");
}

#[test]
fn a_gltf_with_an_external_image_renders_it_or_reports_it_missing() {
    let dir = tempfile::tempdir().unwrap();
    // Quad z = 0, [-1, 1]², glTF uv (v = 0 at the top image row); buffer as a base64 data URI.
    let mut bin = Vec::new();
    for p in [
        [-1.0f32, -1.0, 0.0],
        [1.0, -1.0, 0.0],
        [1.0, 1.0, 0.0],
        [-1.0, 1.0, 0.0],
    ] {
        p.iter()
            .for_each(|v| bin.extend_from_slice(&v.to_le_bytes()));
    }
    for t in [[0.0f32, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]] {
        t.iter()
            .for_each(|v| bin.extend_from_slice(&v.to_le_bytes()));
    }
    for i in [0u16, 1, 2, 0, 2, 3] {
        bin.extend_from_slice(&i.to_le_bytes());
    }
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"TEXCOORD_0":1}},"indices":2,"material":0}}]}}],
        "materials":[{{"pbrMetallicRoughness":{{"baseColorTexture":{{"index":0}}}}}}],
        "textures":[{{"source":0}}],"images":[{{"uri":"tex%20file.png"}}],
        "accessors":[
          {{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-1,-1,0],"max":[1,1,0]}},
          {{"bufferView":1,"componentType":5126,"count":4,"type":"VEC2"}},
          {{"bufferView":2,"componentType":5123,"count":6,"type":"SCALAR"}}],
        "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},{{"buffer":0,"byteOffset":48,"byteLength":32}},
          {{"buffer":0,"byteOffset":80,"byteLength":12}}],
        "buffers":[{{"byteLength":{},"uri":"data:application/octet-stream;base64,{}"}}]}}"#,
        bin.len(),
        base64(&bin)
    );
    let path = dir.path().join("quad.gltf");
    std::fs::write(&path, json).unwrap();
    let err = load_scene(&path, &LoadOptions::default()).unwrap_err();
    assert!(
        matches!(err, RenderError::MissingTexture { .. })
            && err.to_string().contains("tex file.png"),
        "{err}"
    );
    let scene = load_scene(
        &path,
        &LoadOptions {
            allow_missing_textures: true,
        },
    )
    .unwrap();
    let (camera, pose) = top_down();
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    assert_eq!(img.get_pixel(32, 32).0, [128, 128, 128]);

    // With the image present: its top-left quadrant (red) shows at the image's top-left (north-west,
    // as the nadir camera has image-up north), its bottom-right (blue) at the bottom-right.
    let tex = RgbImage::from_fn(2, 2, |x, y| match (x, y) {
        (0, 0) => Rgb([255, 0, 0]),
        (1, 1) => Rgb([0, 0, 255]),
        _ => Rgb([0, 255, 0]),
    });
    write_png(dir.path(), "tex file.png", &tex);
    let scene = load_scene(&path, &LoadOptions::default()).unwrap();
    let img = Renderer::new(&scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose);
    // Pixels 23 and 40 look at about the texel centres (u, v = 0.25 and 0.75).
    let near = |got: [u8; 3], want: [u8; 3]| {
        got.iter()
            .zip(want)
            .all(|(&g, w)| (g as i32 - w as i32).abs() <= 6)
    };
    assert!(
        near(img.get_pixel(23, 23).0, [255, 0, 0]),
        "{:?}",
        img.get_pixel(23, 23)
    );
    assert!(
        near(img.get_pixel(40, 40).0, [0, 0, 255]),
        "{:?}",
        img.get_pixel(40, 40)
    );
}
