//! Hostile meshes: files that name files outside their upload, and files that declare
//! more than they hold. Each case builds its input in a temporary folder and expects a clear error,
//! never a panic or an abort; for the file-reading cases, an error that names no server path,
//! repeats nothing of the outside file, and reads the same whether the outside file exists or not.

use crate::common;

use std::path::PathBuf;

use common::*;
use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::upload::{self, MeshFormat, SceneError};
use squeezepose_render::{
    LoadOptions, LoadPolicy, MeshLimits, RenderError, RenderOptions, Renderer, Scene, load_scene,
    load_scene_with,
};

/// What the outside file holds; no error may repeat it.
const SECRET: &str = "TOP-SECRET-CONTENT-d41d8cd98f";

/// An upload folder `upload/` beside a folder `outside/` that holds `secret.txt` (and no
/// `missing.txt`).
struct Site {
    base: tempfile::TempDir,
}

impl Site {
    fn new() -> Self {
        let base = tempfile::tempdir().unwrap();
        std::fs::create_dir(base.path().join("upload")).unwrap();
        std::fs::create_dir(base.path().join("outside")).unwrap();
        std::fs::write(base.path().join("outside/secret.txt"), SECRET).unwrap();
        Self { base }
    }

    fn root(&self) -> PathBuf {
        self.base.path().join("upload")
    }

    fn write(&self, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
        let path = self.root().join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).unwrap();
        }
        std::fs::write(&path, bytes).unwrap();
        path
    }

    /// The outside file (`secret.txt`, which exists, or `missing.txt`) as an absolute path.
    fn absolute(&self, file: &str) -> String {
        self.base
            .path()
            .join("outside")
            .join(file)
            .display()
            .to_string()
    }

    fn load(&self, mesh: &str) -> Result<Scene, RenderError> {
        load_scene_with(
            &self.root().join(mesh),
            &LoadOptions::default(),
            &LoadPolicy::confined(self.root()),
        )
    }
}

/// The ways to name the outside file `file` from inside the upload.
fn outside_names(site: &Site, file: &str) -> Vec<String> {
    let abs = site.absolute(file);
    vec![
        abs.clone(),
        format!("../outside/{file}"),
        format!("./../outside/{file}"),
        format!("sub/../../outside/{file}"),
        format!("..\\outside\\{file}"),
    ]
}

/// The same as [`outside_names`], for glTF URIs (also `file:` URIs and percent-encoded paths).
fn outside_uris(site: &Site, file: &str) -> Vec<String> {
    let abs = site.absolute(file);
    let mut names = outside_names(site, file);
    names.extend([
        format!("file://{abs}"),
        format!("file:{abs}"),
        format!("FILE://{abs}"),
        format!("..%2Foutside%2F{file}"),
        abs.replace('/', "%2F"),
    ]);
    names
}

/// Loads the mesh `build` writes for the outside file named `existing` and for the same name of a
/// missing file: both must fail alike, refused, without the secret or the server's paths.
fn assert_refused_alike(
    existing: &str,
    missing: &str,
    build: impl Fn(&Site, &str) -> Result<Scene, RenderError>,
) -> String {
    let (site_a, site_b) = (Site::new(), Site::new());
    let a = build(&site_a, existing).expect_err(existing);
    let b = build(&site_b, missing).expect_err(missing);
    let (ta, tb) = (a.to_string(), b.to_string());
    eprintln!("MSG {ta}");
    assert!(matches!(a, RenderError::Refused { .. }), "{existing}: {ta}");
    assert_eq!(ta, tb, "the outside file's existence shows");
    for site in [&site_a, &site_b] {
        let base = site.base.path().display().to_string();
        assert!(!ta.contains(&base), "{ta}");
        assert!(!ta.contains("/tmp"), "{ta}");
    }
    assert!(
        !ta.contains(SECRET) && !ta.contains("secret") && !ta.contains("outside/"),
        "{ta}"
    );
    ta
}

/// [`assert_refused_alike`] for each of the names `names` builds (in each site, for `secret.txt`
/// and for `missing.txt`).
fn assert_all_refused(
    names: fn(&Site, &str) -> Vec<String>,
    build: impl Fn(&Site, &str) -> Result<Scene, RenderError> + Copy,
) {
    let count = names(&Site::new(), "secret.txt").len();
    for index in 0..count {
        assert_refused_alike("secret.txt", "missing.txt", |site, file| {
            build(site, &names(site, file)[index])
        });
    }
}

// ---------------------------------------------------------------------------------------------
// glTF

/// A unit quad: 4 positions (48 bytes), 4 uvs (32 bytes), 6 u16 indices (12 bytes).
fn quad_bin(indices: [u16; 6]) -> Vec<u8> {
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
    for i in indices {
        bin.extend_from_slice(&i.to_le_bytes());
    }
    bin
}

/// A glTF document of the quad. `buffer` is the buffer object's `uri` member (or empty, for the
/// GLB chunk); `image` an image URI (the quad is textured with it); `nodes` the nodes array and
/// `scene_nodes` the scene's roots; `count` the position accessor's count.
struct QuadJson<'a> {
    buffer: &'a str,
    image: Option<&'a str>,
    nodes: &'a str,
    scene_nodes: &'a str,
    count: u64,
}

impl Default for QuadJson<'_> {
    fn default() -> Self {
        Self {
            buffer: "",
            image: None,
            nodes: r#"[{"mesh":0}]"#,
            scene_nodes: "[0]",
            count: 4,
        }
    }
}

impl QuadJson<'_> {
    fn json(&self) -> String {
        let (material, textures) = match self.image {
            Some(uri) => (
                r#","material":0"#.to_string(),
                format!(
                    r#""materials":[{{"pbrMetallicRoughness":{{"baseColorTexture":{{"index":0}}}}}}],
                    "textures":[{{"source":0}}],"images":[{{"uri":{}}}],"#,
                    json_string(uri)
                ),
            ),
            None => (String::new(), String::new()),
        };
        let buffer = if self.buffer.is_empty() {
            String::new()
        } else {
            format!(r#","uri":{}"#, json_string(self.buffer))
        };
        format!(
            r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":{scene_nodes}}}],"nodes":{nodes},
            "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"TEXCOORD_0":1}},"indices":2{material}}}]}}],
            {textures}
            "accessors":[
              {{"bufferView":0,"componentType":5126,"count":{count},"type":"VEC3","min":[-1,-1,0],"max":[1,1,0]}},
              {{"bufferView":1,"componentType":5126,"count":4,"type":"VEC2"}},
              {{"bufferView":2,"componentType":5123,"count":6,"type":"SCALAR"}}],
            "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},{{"buffer":0,"byteOffset":48,"byteLength":32}},
              {{"buffer":0,"byteOffset":80,"byteLength":12}}],
            "buffers":[{{"byteLength":92{buffer}}}]}}"#,
            scene_nodes = self.scene_nodes,
            nodes = self.nodes,
            count = self.count,
        )
    }
}

fn json_string(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

/// A GLB container of `json` and an optional binary chunk.
fn glb(json: &str, bin: Option<&[u8]>) -> Vec<u8> {
    let mut j = json.as_bytes().to_vec();
    while !j.len().is_multiple_of(4) {
        j.push(b' ');
    }
    let bin = bin.map(|b| {
        let mut v = b.to_vec();
        while !v.len().is_multiple_of(4) {
            v.push(0);
        }
        v
    });
    let total = 12 + 8 + j.len() + bin.as_ref().map_or(0, |b| 8 + b.len());
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(j.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&j);
    if let Some(b) = bin {
        out.extend_from_slice(&(b.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&b);
    }
    out
}

fn data_uri(bytes: &[u8]) -> String {
    format!("data:application/octet-stream;base64,{}", base64(bytes))
}

/// A GLB of the quad with its geometry in the binary chunk.
fn quad_glb(q: &QuadJson) -> Vec<u8> {
    glb(&q.json(), Some(&quad_bin([0, 1, 2, 0, 2, 3])))
}

#[test]
fn gltf_buffer_uris_outside_the_upload_are_refused_alike() {
    // A .gltf beside its (would-be) buffer, and the same as a GLB through the upload path.
    assert_all_refused(outside_uris, |site, uri| {
        let q = QuadJson {
            buffer: uri,
            ..Default::default()
        };
        site.write("scene.gltf", q.json());
        site.load("scene.gltf")
    });
    for uri in [
        "http://x",
        "https://example.com/a.bin",
        "ftp://x/y",
        "C:/x.bin",
        "urn:x",
    ] {
        let site = Site::new();
        let q = QuadJson {
            buffer: uri,
            ..Default::default()
        };
        site.write("scene.gltf", q.json());
        let err = site.load("scene.gltf").unwrap_err();
        assert!(matches!(err, RenderError::Refused { .. }), "{uri}: {err}");
        assert!(err.to_string().contains("buffer 0"), "{err}");
    }
    // Through the upload path, whose messages the API returns.
    let site = Site::new();
    for uri in [
        site.absolute("secret.txt"),
        format!("file://{}", site.absolute("secret.txt")),
        "../../../../../../etc/passwd".into(),
        "/etc/passwd".into(),
        "file:///etc/shadow".into(),
        "http://x".into(),
    ] {
        let q = QuadJson {
            buffer: &uri,
            ..Default::default()
        };
        let err = upload::load(&glb(&q.json(), None), MeshFormat::Glb).unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, SceneError::Load(_)), "{uri}: {text}");
        assert!(
            text.contains("refused") && text.contains("buffer 0"),
            "{text}"
        );
        assert!(
            !text.contains("/tmp") && !text.contains(SECRET) && !text.contains("root:"),
            "{text}"
        );
    }
}

#[test]
fn gltf_image_uris_outside_the_upload_are_refused_alike() {
    let bin = data_uri(&quad_bin([0, 1, 2, 0, 2, 3]));
    assert_all_refused(outside_uris, |site, uri| {
        let q = QuadJson {
            buffer: &bin,
            image: Some(uri),
            ..Default::default()
        };
        site.write("scene.gltf", q.json());
        site.load("scene.gltf")
    });
    for uri in ["http://x/t.png", "file:///etc/passwd"] {
        let q = QuadJson {
            image: Some(uri),
            ..Default::default()
        };
        let err = upload::load(&quad_glb(&q), MeshFormat::Glb).unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("image 0") && text.contains("refused"),
            "{text}"
        );
        assert!(!text.contains("/tmp"), "{text}");
    }
    // A trusted load still refuses URI schemes, but may draw the image grey when allowed.
    let site = Site::new();
    let q = QuadJson {
        buffer: &bin,
        image: Some("http://x/t.png"),
        ..Default::default()
    };
    let path = site.write("scene.gltf", q.json());
    let err = load_scene(&path, &LoadOptions::default()).unwrap_err();
    assert!(matches!(err, RenderError::Refused { .. }), "{err}");
    let scene = load_scene(
        &path,
        &LoadOptions {
            allow_missing_textures: true,
        },
    )
    .unwrap();
    assert_eq!(scene.stats().missing_textures, 1);
}

#[test]
fn an_index_error_does_not_print_buffer_bytes() {
    // An index far out of range: the message names the accessor, not the value.
    let site = Site::new();
    let q = QuadJson::default();
    let path = site.write(
        "scene.glb",
        glb(&q.json(), Some(&quad_bin([0, 1, 2, 0, 2, 0xBEEF]))),
    );
    let err = site.load("scene.glb").unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("out of range") && text.contains("accessor 2"),
        "{text}"
    );
    assert!(!text.contains(&0xBEEFu32.to_string()), "{text}");
    assert!(!text.contains(&site.root().display().to_string()), "{text}");
    // The same in a trusted load.
    let text = load_scene(&path, &LoadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(!text.contains(&0xBEEFu32.to_string()), "{text}");
}

#[test]
fn gltf_node_cycles_and_deep_hierarchies_are_refused() {
    let site = Site::new();
    let cases: Vec<(String, &str, &str)> = vec![
        (r#"[{"mesh":0,"children":[0]}]"#.into(), "[0]", "cycle"),
        (
            r#"[{"children":[1]},{"mesh":0,"children":[0]}]"#.into(),
            "[0]",
            "cycle",
        ),
        (
            r#"[{"children":[1]},{"children":[2]},{"mesh":0,"children":[1]}]"#.into(),
            "[0]",
            "cycle",
        ),
        // 65 levels.
        (
            format!(
                "[{}{{\"mesh\":0}}]",
                (1..65)
                    .map(|i| format!("{{\"children\":[{i}]}},"))
                    .collect::<String>()
            ),
            "[0]",
            "deeper",
        ),
        // A diamond ladder: 2^40 paths through 41 nodes.
        (
            format!(
                "[{}{{\"mesh\":0}}]",
                (1..41)
                    .map(|i| format!("{{\"children\":[{i},{i}]}},"))
                    .collect::<String>()
            ),
            "[0]",
            "nodes",
        ),
    ];
    for (nodes, roots, expect) in &cases {
        let q = QuadJson {
            nodes,
            scene_nodes: roots,
            ..Default::default()
        };
        site.write("scene.glb", quad_glb(&q));
        let err = site.load("scene.glb").unwrap_err();
        assert!(err.to_string().contains(expect), "{nodes}: {err}");
        // And through the upload path.
        let err = upload::load(&quad_glb(&q), MeshFormat::Glb).unwrap_err();
        assert!(err.to_string().contains(expect), "{err}");
    }
    // 64 levels are fine.
    let nodes = format!(
        "[{}{{\"mesh\":0}}]",
        (1..64)
            .map(|i| format!("{{\"children\":[{i}]}},"))
            .collect::<String>()
    );
    let q = QuadJson {
        nodes: &nodes,
        ..Default::default()
    };
    site.write("scene.glb", quad_glb(&q));
    assert_eq!(site.load("scene.glb").unwrap().triangle_count(), 2);
}

#[test]
fn gltf_accessors_beyond_their_buffers_are_refused() {
    let site = Site::new();
    for count in [5, 1_000_000, 4_000_000_000u64, u64::from(u32::MAX) * 8] {
        let q = QuadJson {
            count,
            ..Default::default()
        };
        site.write("scene.glb", quad_glb(&q));
        let err = site.load("scene.glb").unwrap_err();
        assert!(
            matches!(
                err,
                RenderError::InvalidMesh { .. } | RenderError::TooLarge { .. }
            ),
            "{count}: {err}"
        );
    }
    // A sparse accessor without a buffer view declares four billion zeros.
    let json = QuadJson::default().json().replace(
        r#"{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[-1,-1,0],"max":[1,1,0]}"#,
        r#"{"componentType":5126,"count":4000000000,"type":"VEC3","min":[-1,-1,0],"max":[1,1,0],
           "sparse":{"count":1,"indices":{"bufferView":2,"componentType":5123},"values":{"bufferView":0}}}"#,
    );
    site.write("scene.glb", glb(&json, Some(&quad_bin([0, 1, 2, 0, 2, 3]))));
    let err = site.load("scene.glb").unwrap_err();
    assert!(matches!(err, RenderError::TooLarge { .. }), "{err}");
    // A buffer that declares more bytes than the limit, and a POSITION of the wrong type (the gltf
    // crate's reader would panic on it).
    let json = QuadJson::default()
        .json()
        .replace(r#""byteLength":92"#, r#""byteLength":99999999999"#);
    site.write("scene.glb", glb(&json, Some(&quad_bin([0, 1, 2, 0, 2, 3]))));
    assert!(matches!(
        site.load("scene.glb").unwrap_err(),
        RenderError::TooLarge { .. }
    ));
    let json = QuadJson::default().json().replace(
        r#""componentType":5123,"count":6"#,
        r#""componentType":5126,"count":3"#,
    );
    site.write("scene.glb", glb(&json, Some(&quad_bin([0, 1, 2, 0, 2, 3]))));
    let err = site.load("scene.glb").unwrap_err();
    assert!(err.to_string().contains("unsupported type"), "{err}");
    // A byte stride shorter than the element.
    let json = QuadJson::default().json().replace(
        r#"{"buffer":0,"byteOffset":0,"byteLength":48}"#,
        r#"{"buffer":0,"byteOffset":0,"byteLength":48,"byteStride":4}"#,
    );
    site.write("scene.glb", glb(&json, Some(&quad_bin([0, 1, 2, 0, 2, 3]))));
    let err = site.load("scene.glb").unwrap_err();
    assert!(err.to_string().contains("byteStride"), "{err}");
}

// ---------------------------------------------------------------------------------------------
// OBJ + MTL

const QUAD: &str = "v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n";

fn quad_obj(mtllib: &str) -> String {
    format!("mtllib {mtllib}\n{QUAD}usemtl m\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
}

#[test]
fn obj_material_libraries_outside_the_upload_are_refused_alike() {
    assert_all_refused(outside_names, |site, name| {
        site.write("m.obj", quad_obj(name));
        site.load("m.obj")
    });
    for name in ["/dev/zero", "/etc/passwd", "/proc/self/environ", "../x.mtl"] {
        let site = Site::new();
        site.write("m.obj", quad_obj(name));
        let err = site.load("m.obj").unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, RenderError::Refused { .. }), "{name}: {text}");
        assert!(text.contains("material library 0"), "{text}");
        assert!(!text.contains(name), "{text}");
    }
}

#[test]
fn a_device_or_fifo_is_never_read_even_when_trusted() {
    // /dev/zero would be read forever; a trusted load refuses what is not a regular file.
    let site = Site::new();
    let path = site.write("m.obj", quad_obj("/dev/zero"));
    let err = load_scene(&path, &LoadOptions::default()).unwrap_err();
    assert!(err.to_string().contains("not a regular file"), "{err}");
    // A folder named as a texture, confined.
    std::fs::create_dir(site.root().join("dir.png")).unwrap();
    site.write("m.mtl", "newmtl m\nmap_Kd dir.png\n");
    site.write("m.obj", quad_obj("m.mtl"));
    let err = site.load("m.obj").unwrap_err();
    assert!(err.to_string().contains("not a regular file"), "{err}");
    // A FIFO would block the reader forever: it is never opened, trusted or confined.
    #[cfg(unix)]
    {
        let fifo = site.root().join("pipe.mtl");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            let path = site.write("m.obj", quad_obj("pipe.mtl"));
            let err = load_scene(&path, &LoadOptions::default()).unwrap_err();
            assert!(err.to_string().contains("not a regular file"), "{err}");
            let err = site.load("m.obj").unwrap_err();
            assert!(err.to_string().contains("not a regular file"), "{err}");
            // And as the mesh itself.
            let mesh = site.root().join("pipe.obj");
            std::process::Command::new("mkfifo")
                .arg(&mesh)
                .status()
                .unwrap();
            assert!(load_scene(&mesh, &LoadOptions::default()).is_err());
            assert!(site.load("pipe.obj").is_err());
        }
    }
}

#[test]
fn mtl_textures_outside_the_upload_are_refused_alike() {
    assert_all_refused(outside_names, |site, name| {
        site.write("m.mtl", format!("newmtl m\nmap_Kd {name}\n"));
        site.write("m.obj", quad_obj("m.mtl"));
        site.load("m.obj")
    });
    // With MTL options before the file name.
    assert_refused_alike("secret.txt", "missing.txt", |site, file| {
        site.write(
            "m.mtl",
            format!("newmtl m\nmap_Kd -bm 0.5 ../outside/{file}\n"),
        );
        site.write("m.obj", quad_obj("m.mtl"));
        site.load("m.obj")
    });
    let site = Site::new();
    site.write("m.mtl", "newmtl m\nmap_Kd ../x.png\n");
    site.write("m.obj", quad_obj("m.mtl"));
    let text = site.load("m.obj").unwrap_err().to_string();
    assert!(
        text.contains("material \"m\"") && !text.contains("x.png"),
        "{text}"
    );
}

#[test]
fn a_ply_texture_outside_the_upload_is_refused_alike() {
    assert_all_refused(outside_names, |site, name| {
        site.write(
            "m.ply",
            format!(
                "ply\nformat ascii 1.0\ncomment TextureFile {name}\nelement vertex 3\n\
                 property float x\nproperty float y\nproperty float z\nproperty float u\nproperty float v\n\
                 element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                 0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n"
            ),
        );
        site.load("m.ply")
    });
}

#[cfg(unix)]
#[test]
fn links_inside_the_upload_are_refused_alike() {
    use std::os::unix::fs::symlink;
    // A link to a file, and a link to a folder, both pointing outside.
    assert_refused_alike("secret.txt", "missing.txt", |site, file| {
        symlink(
            site.base.path().join("outside").join(file),
            site.root().join("lib.mtl"),
        )
        .unwrap();
        site.write("m.obj", quad_obj("lib.mtl"));
        site.load("m.obj")
    });
    assert_refused_alike("secret.txt", "missing.txt", |site, file| {
        symlink(site.base.path().join("outside"), site.root().join("sub")).unwrap();
        site.write("m.mtl", format!("newmtl m\nmap_Kd sub/{file}\n"));
        site.write("m.obj", quad_obj("m.mtl"));
        site.load("m.obj")
    });
    assert_refused_alike("secret.txt", "missing.txt", |site, file| {
        symlink(
            site.base.path().join("outside").join(file),
            site.root().join("scene.bin"),
        )
        .unwrap();
        let q = QuadJson {
            buffer: "scene.bin",
            ..Default::default()
        };
        site.write("scene.gltf", q.json());
        site.load("scene.gltf")
    });
    // A link inside the folder to a file inside it is refused too (the rule is "no links").
    let site = Site::new();
    site.write("real.mtl", "newmtl m\nKd 1 0 0\n");
    symlink(site.root().join("real.mtl"), site.root().join("lib.mtl")).unwrap();
    site.write("m.obj", quad_obj("lib.mtl"));
    assert!(matches!(
        site.load("m.obj"),
        Err(RenderError::Refused { .. })
    ));
    // The mesh itself must not be a link.
    let site = Site::new();
    std::fs::write(site.base.path().join("outside/m.obj"), quad_obj("x.mtl")).unwrap();
    symlink(
        site.base.path().join("outside/m.obj"),
        site.root().join("m.obj"),
    )
    .unwrap();
    assert!(matches!(
        site.load("m.obj"),
        Err(RenderError::Refused { .. })
    ));
    // A mesh outside the confinement folder is refused before it is read.
    let site = Site::new();
    std::fs::write(site.base.path().join("outside/m.obj"), quad_obj("x.mtl")).unwrap();
    let err = load_scene_with(
        &site.base.path().join("outside/m.obj"),
        &LoadOptions::default(),
        &LoadPolicy::confined(site.root()),
    )
    .unwrap_err();
    assert!(matches!(err, RenderError::InvalidInput(_)), "{err}");
}

#[test]
fn a_missing_file_inside_the_upload_is_named_relative_to_it() {
    let site = Site::new();
    site.write("models/m.obj", quad_obj("m.mtl"));
    let err = site.load("models/m.obj").unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, RenderError::MissingTexture { .. }), "{text}");
    assert!(
        text.contains("models/m.mtl") && text.contains("models/m.obj"),
        "{text}"
    );
    assert!(!text.contains(&site.root().display().to_string()), "{text}");
}

// ---------------------------------------------------------------------------------------------
// Counts that the file cannot hold

#[test]
fn ply_counts_beyond_the_file_are_refused_before_allocating() {
    let site = Site::new();
    let props = "property float x\nproperty float y\nproperty float z\n";
    let cases = [
        format!("ply\nformat ascii 1.0\nelement vertex 4000000000\n{props}end_header\n0 0 0\n"),
        format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\n{props}end_header\n\
             \0\0\0\0\0\0\0\0\0\0\0\0"
        ),
        format!(
            "ply\nformat binary_big_endian 1.0\nelement vertex 40000000\n{props}end_header\n\
             \0\0\0\0\0\0\0\0\0\0\0\0"
        ),
        // Elements without properties take no bytes: refused by the count limit or the file size.
        format!(
            "ply\nformat ascii 1.0\nelement vertex 3\n{props}element junk 4000000000\nend_header\n\
             0 0 0\n1 0 0\n0 1 0\n"
        ),
        "ply\nformat ascii 1.0\nelement vertex 4000000000\nend_header\n".into(),
        format!(
            "ply\nformat ascii 1.0\nelement vertex 3\n{props}element face 4000000000\n\
             property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
        ),
        "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\nend_header\n".into(),
    ];
    for ply in &cases {
        site.write("m.ply", ply);
        let err = site.load("m.ply").unwrap_err();
        assert!(
            matches!(
                err,
                RenderError::InvalidMesh { .. } | RenderError::TooLarge { .. }
            ),
            "{ply}: {err}"
        );
    }
}

#[test]
fn ply_lists_longer_than_the_file_are_refused() {
    let site = Site::new();
    let head = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n\
                property float y\nproperty float z\nelement face 1\n";
    let mut vertices = Vec::new();
    for v in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
        v.iter()
            .for_each(|c| vertices.extend_from_slice(&c.to_le_bytes()));
    }
    for (count_type, count) in [
        ("uint", 4_000_000_000u32),
        ("uint", 900_000),
        ("int", u32::MAX),
    ] {
        let mut bytes =
            format!("{head}property list {count_type} int vertex_indices\nend_header\n")
                .into_bytes();
        bytes.extend_from_slice(&vertices);
        bytes.extend_from_slice(&count.to_le_bytes());
        bytes.extend_from_slice(&[0; 12]);
        site.write("m.ply", &bytes);
        let err = site.load("m.ply").unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, RenderError::InvalidMesh { .. }), "{text}");
        assert!(text.contains("list"), "{text}");
    }
    // An ascii list of a huge count.
    site.write(
        "m.ply",
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
         element face 1\nproperty list uint int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n\
         999999 0 1 2\n",
    );
    assert!(site.load("m.ply").unwrap_err().to_string().contains("list"));
}

/// A PNG that declares `w × h` texels (valid signature, header and CRCs; the data is garbage).
fn png_header(w: u32, h: u32) -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &b in bytes {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
    fn chunk(out: &mut Vec<u8>, ty: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = ty.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

#[test]
fn a_texture_declaring_huge_dimensions_is_refused_from_its_header() {
    let site = Site::new();
    site.write("huge.png", png_header(100_000, 100_000));
    site.write("m.mtl", "newmtl m\nmap_Kd huge.png\n");
    site.write("m.obj", quad_obj("m.mtl"));
    let err = site.load("m.obj").unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, RenderError::MissingTexture { .. }), "{text}");
    assert!(
        text.contains("100000×100000") && text.contains("limit"),
        "{text}"
    );
    // The same in a GLB buffer view... as an image data URI.
    let q = QuadJson {
        image: Some(
            &data_uri(&png_header(100_000, 100_000))
                .replace("application/octet-stream", "image/png"),
        ),
        ..Default::default()
    };
    let err = upload::load(&quad_glb(&q), MeshFormat::Glb).unwrap_err();
    assert!(err.to_string().contains("100000×100000"), "{err}");
}

#[test]
fn the_scene_texel_budget_counts_every_texture() {
    let site = Site::new();
    write_png(
        &site.root(),
        "a.png",
        &RgbImage::from_pixel(8, 8, Rgb([255, 0, 0])),
    );
    write_png(
        &site.root(),
        "b.png",
        &RgbImage::from_pixel(8, 8, Rgb([0, 255, 0])),
    );
    site.write("m.mtl", "newmtl a\nmap_Kd a.png\nnewmtl b\nmap_Kd b.png\n");
    let path = site.write(
        "m.obj",
        format!("mtllib m.mtl\n{QUAD}usemtl a\nf 1/1 2/2 3/3\nusemtl b\nf 1/1 3/3 4/4\n"),
    );
    let policy = |pixels| LoadPolicy {
        confine_to: Some(site.root()),
        limits: MeshLimits {
            max_texture_pixels: pixels,
            ..MeshLimits::default()
        },
    };
    let scene = load_scene_with(&path, &LoadOptions::default(), &policy(128)).unwrap();
    assert_eq!(scene.stats().textures, 2);
    let err = load_scene_with(&path, &LoadOptions::default(), &policy(127)).unwrap_err();
    assert!(err.to_string().contains("texels"), "{err}");
}

#[test]
fn vertex_triangle_and_file_size_limits_are_enforced() {
    let site = Site::new();
    let path = site.write("m.obj", format!("{QUAD}f 1 2 3\nf 1 3 4\n"));
    let with = |limits: MeshLimits| {
        load_scene_with(
            &path,
            &LoadOptions::default(),
            &LoadPolicy {
                confine_to: Some(site.root()),
                limits,
            },
        )
    };
    assert!(with(MeshLimits::default()).is_ok());
    let gltf = site.write("scene.glb", quad_glb(&QuadJson::default()));
    let err = load_scene_with(
        &gltf,
        &LoadOptions::default(),
        &LoadPolicy {
            confine_to: Some(site.root()),
            limits: MeshLimits {
                max_json_values: 10,
                ..MeshLimits::default()
            },
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("JSON"), "{err}");
    for limits in [
        MeshLimits {
            max_vertices: 3,
            ..MeshLimits::default()
        },
        MeshLimits {
            max_triangles: 1,
            ..MeshLimits::default()
        },
        MeshLimits {
            max_mesh_bytes: 20,
            ..MeshLimits::default()
        },
    ] {
        let err = with(limits).unwrap_err();
        assert!(matches!(err, RenderError::TooLarge { .. }), "{err}");
        assert!(!err.to_string().contains("/tmp"), "{err}");
    }
}

// ---------------------------------------------------------------------------------------------
// Honest uploads still load

fn top_down() -> (Camera, Pose) {
    let camera = Camera::pinhole(50.0, 50.0, 32.0, 32.0, 64, 64);
    let pose = Pose::look_at(Vector3::new(0.0, 0.0, 3.0), Vector3::zeros(), Vector3::z()).unwrap();
    (camera, pose)
}

fn centre_colour(scene: &Scene) -> [u8; 3] {
    let (camera, pose) = top_down();
    Renderer::new(scene, &camera, &RenderOptions::default())
        .unwrap()
        .render(&pose)
        .get_pixel(32, 32)
        .0
}

#[test]
fn confined_loads_of_honest_meshes_still_work() {
    let red = RgbImage::from_pixel(4, 4, Rgb([255, 0, 0]));
    // OBJ with its library and texture in subfolders.
    let site = Site::new();
    std::fs::create_dir(site.root().join("textures")).unwrap();
    write_png(&site.root().join("textures"), "red.png", &red);
    site.write("m.mtl", "newmtl m\nmap_Kd textures/red.png\n");
    site.write("m.obj", quad_obj("m.mtl"));
    let scene = site.load("m.obj").unwrap();
    assert_eq!(scene.stats().textures, 1);
    assert_eq!(centre_colour(&scene), [255, 0, 0]);
    site.write("m.obj", quad_obj("./m.mtl"));
    assert_eq!(centre_colour(&site.load("m.obj").unwrap()), [255, 0, 0]);

    // glTF with a relative .bin and a relative image (percent-encoded name).
    let site = Site::new();
    site.write("data/scene.bin", quad_bin([0, 1, 2, 0, 2, 3]));

    write_png(&site.root().join("data"), "red tex.png", &red);
    let q = QuadJson {
        buffer: "data/scene.bin",
        image: Some("data/red%20tex.png"),
        ..Default::default()
    };
    site.write("scene.gltf", q.json());
    let scene = site.load("scene.gltf").unwrap();
    assert_eq!(scene.stats().textures, 1);
    assert_eq!(centre_colour(&scene), [255, 0, 0]);

    // PLY with its texture.
    let site = Site::new();
    write_png(&site.root(), "red.png", &red);
    site.write(
        "m.ply",
        "ply\nformat ascii 1.0\ncomment TextureFile red.png\nelement vertex 4\n\
         property float x\nproperty float y\nproperty float z\nproperty float u\nproperty float v\n\
         element face 1\nproperty list uchar int vertex_indices\nend_header\n\
         -1 -1 0 0 0\n1 -1 0 1 0\n1 1 0 1 1\n-1 1 0 0 1\n4 0 1 2 3\n",
    );
    let scene = site.load("m.ply").unwrap();
    assert_eq!(scene.stats().triangles, 2);
    assert_eq!(centre_colour(&scene), [255, 0, 0]);
}

#[test]
fn honest_uploads_load_through_the_upload_path() {
    // A GLB with its geometry and texture in the binary chunk... and the texture as a data URI.
    let mut png = Vec::new();
    RgbImage::from_pixel(4, 4, Rgb([0, 0, 255]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let image = data_uri(&png).replace("application/octet-stream", "image/png");
    let q = QuadJson {
        image: Some(&image),
        ..Default::default()
    };
    let scene = upload::load(&quad_glb(&q), MeshFormat::Glb).unwrap();
    assert_eq!(centre_colour(&scene), [0, 0, 255]);

    // A zip of OBJ + MTL + texture in a folder.
    let obj = quad_obj("m.mtl");
    let zip = squeezepose_dataset::archive::zip_of(&[
        ("model/m.obj", obj.as_bytes()),
        ("model/m.mtl", b"newmtl m\nmap_Kd tex/blue.png\n"),
        ("model/tex/blue.png", &png),
    ]);
    let scene = upload::load(&zip, MeshFormat::Zip).unwrap();
    assert_eq!(centre_colour(&scene), [0, 0, 255]);

    // `..` that stays inside the upload is followed (exporters write `../textures/…`).
    let zip = squeezepose_dataset::archive::zip_of(&[
        ("model/m.obj", obj.as_bytes()),
        ("model/m.mtl", b"newmtl m\nmap_Kd ../textures/./blue.png\n"),
        ("textures/blue.png", &png),
    ]);
    let scene = upload::load(&zip, MeshFormat::Zip).unwrap();
    assert_eq!(centre_colour(&scene), [0, 0, 255]);

    // The same zip whose library names files outside the upload.
    for mtllib in [
        "../../upload.zip",
        "/etc/passwd",
        "../../m.mtl",
        "a/../../../m.mtl",
    ] {
        let obj = quad_obj(mtllib);
        let zip = squeezepose_dataset::archive::zip_of(&[("model/m.obj", obj.as_bytes())]);
        let text = upload::load(&zip, MeshFormat::Zip).unwrap_err().to_string();
        assert!(
            text.contains("model/m.obj") && text.contains("refused"),
            "{text}"
        );
        assert!(!text.contains("/tmp") && !text.contains(mtllib), "{text}");
    }
    // A missing library is named inside the upload.
    let zip = squeezepose_dataset::archive::zip_of(&[("model/m.obj", obj.as_bytes())]);
    let text = upload::load(&zip, MeshFormat::Zip).unwrap_err().to_string();
    assert!(
        text.contains("model/m.mtl") && !text.contains("/tmp"),
        "{text}"
    );
}

#[test]
fn a_trusted_load_may_still_leave_the_mesh_folder() {
    // Local files: `..` and absolute names are followed (only URI schemes and non-regular files
    // are refused).
    let site = Site::new();
    let red = RgbImage::from_pixel(4, 4, Rgb([255, 0, 0]));
    write_png(&site.base.path().join("outside"), "red.png", &red);
    let abs = site.absolute("red.png");
    for name in ["../outside/red.png", abs.as_str()] {
        site.write("m.mtl", format!("newmtl m\nmap_Kd {name}\n"));
        let path = site.write("m.obj", quad_obj("m.mtl"));
        let scene = load_scene(&path, &LoadOptions::default()).unwrap();
        assert_eq!(centre_colour(&scene), [255, 0, 0]);
        assert!(matches!(
            site.load("m.obj"),
            Err(RenderError::Refused { .. })
        ));
    }
}

/// Inputs the fuzz targets (`fuzz/`) found to crash a loader, each now a clear error.
#[test]
fn fuzz_findings_are_errors() {
    let cases: [(&str, &[u8]); 2] = [
        (
            "scene.gltf",
            include_bytes!("fuzz_regressions/gltf_position_accessor_missing.gltf"),
        ),
        (
            "scene.gltf",
            include_bytes!("fuzz_regressions/gltf_position_accessor_missing_2.gltf"),
        ),
    ];
    for (name, bytes) in cases {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let r = load_scene_with(
            &path,
            &LoadOptions::default(),
            &LoadPolicy::confined(dir.path()),
        );
        assert!(r.is_err(), "{name} loaded");
    }
}
