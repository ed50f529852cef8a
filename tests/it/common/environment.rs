//! A small generated environment for the service tests: a textured mesh, a training and a test
//! flight rendered from it (`squeezepose render`), packed as the archives a client uploads.

use std::path::{Path, PathBuf};

use super::{ok, p};

/// What [`prepare`] made.
pub(crate) struct Prepared {
    /// `train.tar` and `test.tar` (COLMAP datasets) and `scene.zip` (the mesh and its texture).
    pub(crate) archives: PathBuf,
    /// The test flight's images, sorted (named `test_…`).
    pub(crate) test_images: Vec<PathBuf>,
}

/// Every file under `dir` as a tar, paths relative to `dir`'s parent (so the archive has one
/// top-level folder).
fn tar_dir(dir: &Path) -> Vec<u8> {
    let base = dir.parent().unwrap();
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let rel = path
                    .strip_prefix(base)
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .to_owned();
                files.push((rel, std::fs::read(&path).unwrap()));
            }
        }
    }
    files.sort();
    let refs: Vec<(&str, &[u8])> = files
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    squeezepose_dataset::archive::tar_of(&refs)
}

/// Renders the environment under `root`: `train` training views and `test` test views.
pub(crate) fn prepare(root: &Path, train: usize, test: usize) -> Prepared {
    // A small generated environment: a textured mesh, a training and a test flight rendered from it.
    let scene = squeezepose_demo::scene::generate(&root.join("scene"), 3, 0.25).unwrap();
    let camera = "40,40,24,18,48,36";
    for (name, count, seed) in [
        ("train", train.to_string(), "1"),
        ("test", test.to_string(), "2"),
    ] {
        ok(&[
            "render",
            "--scene",
            p(&scene.obj),
            "--camera",
            camera,
            "--sampler",
            "volume",
            "--count",
            &count,
            "--seed",
            seed,
            "--quiet",
            "--out",
            p(&root.join(name)),
        ]);
    }
    // Distinct image names in the two flights (the renderer names views render_NNNNNN).
    let test_dir = root.join("test");
    let model_txt = std::fs::read_to_string(test_dir.join("images.txt")).unwrap();
    std::fs::write(
        test_dir.join("images.txt"),
        model_txt.replace("render_", "test_"),
    )
    .unwrap();
    for dir in [test_dir.clone(), test_dir.join("images")] {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries {
            let path = e.unwrap().path();
            let name = path.file_name().unwrap().to_str().unwrap().to_owned();
            if name.starts_with("render_") {
                std::fs::rename(&path, dir.join(name.replace("render_", "test_"))).unwrap();
            }
        }
    }
    let scene_zip = {
        let dir = scene.obj.parent().unwrap();
        let files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| {
                (
                    p.file_name().unwrap().to_str().unwrap().to_owned(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        let refs: Vec<(&str, &[u8])> = files
            .iter()
            .map(|(n, b)| (n.as_str(), b.as_slice()))
            .collect();
        squeezepose_dataset::archive::zip_of(&refs)
    };
    let archives = root.join("archives");
    std::fs::create_dir_all(&archives).unwrap();
    for name in ["train", "test"] {
        std::fs::write(
            archives.join(format!("{name}.tar")),
            tar_dir(&root.join(name)),
        )
        .unwrap();
    }
    std::fs::write(archives.join("scene.zip"), &scene_zip).unwrap();

    let test_images: Vec<PathBuf> = {
        let dir = if root.join("test").join("images").is_dir() {
            root.join("test").join("images")
        } else {
            root.join("test")
        };
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| {
                p.file_name()
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .starts_with("test_")
            })
            .collect();
        v.sort();
        v
    };
    Prepared {
        archives,
        test_images,
    }
}
