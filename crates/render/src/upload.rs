//! A scene mesh from uploaded (or stored) bytes rather than a path: a `.glb` file, or a zip of
//! `.obj` + `.mtl` + textures (also a `.gltf` with its buffers). Loading is what validates an
//! upload: the API loads the mesh before storing it, the render worker loads it again to render.
//! Blocking.

use std::path::{Path, PathBuf};

use squeezepose_dataset::archive::{self, ArchiveError, Limits};

use crate::{LoadOptions, LoadPolicy, Scene};

/// The format of a mesh's bytes (the store's scene formats, one to one).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ (without its MTL and textures).
    Obj,
    /// glTF (without external buffers).
    Gltf,
    /// Binary glTF.
    Glb,
    /// Stanford PLY.
    Ply,
    /// A zip of the mesh file with its materials and textures.
    Zip,
}

impl MeshFormat {
    /// The file extension the loader recognizes the format by.
    pub fn extension(self) -> &'static str {
        match self {
            Self::Obj => "obj",
            Self::Gltf => "gltf",
            Self::Glb => "glb",
            Self::Ply => "ply",
            Self::Zip => "zip",
        }
    }
}

/// Why a mesh upload is unusable (all client errors except [`SceneError::Io`]).
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// Neither a GLB file nor a zip archive.
    #[error("the scene must be a .glb file or a zip of .obj + .mtl + textures")]
    UnknownFormat,
    /// The zip is unsafe or corrupt.
    #[error(transparent)]
    Archive(#[from] ArchiveError),
    /// The zip holds no mesh, or several.
    #[error("{0}")]
    NoMesh(String),
    /// The mesh does not load (the renderer's message, with paths inside the upload).
    #[error("the mesh does not load: {0}")]
    Load(String),
    /// A local failure (temporary files).
    #[error("scene files: {0}")]
    Io(#[from] std::io::Error),
}

/// The format of uploaded scene bytes, from their content.
pub fn sniff(bytes: &[u8]) -> Result<MeshFormat, SceneError> {
    if bytes.starts_with(b"glTF") {
        Ok(MeshFormat::Glb)
    } else if archive::ArchiveKind::sniff(bytes) == Some(archive::ArchiveKind::Zip) {
        Ok(MeshFormat::Zip)
    } else {
        Err(SceneError::UnknownFormat)
    }
}

/// The mesh file in an unpacked zip: the one `.obj` (or `.gltf`/`.glb`/`.ply` when there is no
/// OBJ), the shallowest when there are several in different folders.
fn find_mesh(root: &Path, files: &[PathBuf]) -> Result<PathBuf, SceneError> {
    for exts in [&["obj"][..], &["gltf", "glb"], &["ply"]] {
        let mut found: Vec<&PathBuf> = files
            .iter()
            .filter(|f| {
                f.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| exts.contains(&e.to_ascii_lowercase().as_str()))
            })
            .collect();
        found.sort_by_key(|f| (f.components().count(), (*f).clone()));
        match found.as_slice() {
            [] => continue,
            [one] => return Ok(root.join(one)),
            [a, b, ..] if a.components().count() < b.components().count() => {
                return Ok(root.join(a));
            }
            several => {
                return Err(SceneError::NoMesh(format!(
                    "the zip holds several meshes ({}): upload one",
                    several
                        .iter()
                        .map(|p| p.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
        }
    }
    Err(SceneError::NoMesh(
        "the zip holds no .obj, .gltf, .glb or .ply file".into(),
    ))
}

/// Loads a mesh from its stored bytes, confined to the upload ([`LoadPolicy::confined`] on the
/// folder it is unpacked into: the mesh may name only files of the upload, by relative path, and
/// the sizes it declares are bounded by the default [`crate::MeshLimits`]). Paths in error
/// messages are relative to the upload.
pub fn load(bytes: &[u8], format: MeshFormat) -> Result<Scene, SceneError> {
    let dir = tempfile::tempdir()?;
    let (root, path) = match format {
        MeshFormat::Zip => {
            let archive_path = dir.path().join("upload.zip");
            std::fs::write(&archive_path, bytes)?;
            let root = dir.path().join("scene");
            let x = archive::extract(&archive_path, &root, Limits::default())?;
            let path = find_mesh(&root, &x.files)?;
            (root, path)
        }
        other => {
            // Alone in its folder: a name in it can reach nothing but the file itself.
            let root = dir.path().join("scene");
            std::fs::create_dir(&root)?;
            let path = root.join(format!("scene.{}", other.extension()));
            std::fs::write(&path, bytes)?;
            (root, path)
        }
    };
    let prefix = format!("{}/", dir.path().display());
    let policy = LoadPolicy::confined(&root);
    // A malformed mesh must never take the process down: a panic in a loader is a bad upload.
    // (Allocation failures abort whatever catches them: the policy's limits prevent those.)
    let loaded = std::panic::catch_unwind(|| {
        crate::load_scene_with(&path, &LoadOptions::default(), &policy)
    });
    match loaded {
        Ok(Ok(scene)) => Ok(scene),
        Ok(Err(e)) => Err(SceneError::Load(e.to_string().replace(&prefix, ""))),
        Err(_) => Err(SceneError::Load(
            "the mesh loader failed on this file".into(),
        )),
    }
}
