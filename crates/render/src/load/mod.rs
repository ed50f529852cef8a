//! Mesh loaders: OBJ + MTL, glTF / GLB, PLY. Each fills a [`MeshBuilder`].

mod gltf;
mod obj;
mod ply;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::RenderError;
use crate::scene::{MeshBuilder, Scene, Texture};

/// How meshes are loaded.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Render a texture (or OBJ material library) that is missing or cannot be decoded as grey
    /// instead of failing; each is counted in [`crate::LoadStats::missing_textures`] and logged.
    pub allow_missing_textures: bool,
}

/// Loads a textured mesh, choosing the format by extension: `.obj` (with its `.mtl` and `map_Kd`
/// textures), `.gltf` / `.glb`, `.ply`.
pub fn load_scene(path: &Path, options: &LoadOptions) -> Result<Scene, RenderError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    if !path.is_file() {
        return Err(RenderError::Io {
            path: path.to_owned(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let builder = match ext.as_str() {
        "obj" => obj::load(path, options)?,
        "gltf" | "glb" => gltf::load(path, options)?,
        "ply" => ply::load(path, options)?,
        _ => {
            return Err(RenderError::UnsupportedFormat {
                path: path.to_owned(),
            });
        }
    };
    let scene = builder.build(path)?;
    let s = scene.stats();
    if s.skipped_degenerate + s.skipped_non_finite > 0 {
        tracing::warn!(
            mesh = %path.display(),
            degenerate = s.skipped_degenerate,
            non_finite = s.skipped_non_finite,
            "skipped triangles"
        );
    }
    tracing::info!(mesh = %path.display(), stats = %s, "loaded scene");
    Ok(scene)
}

/// Decodes texture files once each, and applies the missing-texture policy.
struct TextureCache<'a> {
    mesh: &'a Path,
    options: &'a LoadOptions,
    loaded: HashMap<PathBuf, Option<Arc<Texture>>>,
}

impl<'a> TextureCache<'a> {
    fn new(mesh: &'a Path, options: &'a LoadOptions) -> Self {
        Self {
            mesh,
            options,
            loaded: HashMap::new(),
        }
    }

    /// The texture in `file`; `None` (grey) when it is missing and that is allowed.
    fn file(
        &mut self,
        file: &Path,
        builder: &mut MeshBuilder,
    ) -> Result<Option<Arc<Texture>>, RenderError> {
        if let Some(t) = self.loaded.get(file) {
            return Ok(t.clone());
        }
        let decoded = std::fs::read(file)
            .map_err(|e| e.to_string())
            .and_then(|bytes| decode(&bytes));
        let texture = self.outcome(file, decoded, builder)?;
        self.loaded.insert(file.to_owned(), texture.clone());
        Ok(texture)
    }

    /// Applies the policy to a decoding result for a texture named `what`.
    fn outcome(
        &self,
        what: &Path,
        decoded: Result<Texture, String>,
        builder: &mut MeshBuilder,
    ) -> Result<Option<Arc<Texture>>, RenderError> {
        match decoded {
            Ok(t) => {
                builder.count_texture(false);
                Ok(Some(Arc::new(t)))
            }
            Err(message) => self.missing(what, message, builder).map(|()| None),
        }
    }

    /// A texture or material library that cannot be used: an error, or a warning and grey.
    fn missing(
        &self,
        what: &Path,
        message: String,
        builder: &mut MeshBuilder,
    ) -> Result<(), RenderError> {
        if self.options.allow_missing_textures {
            tracing::warn!(mesh = %self.mesh.display(), texture = %what.display(), %message, "missing texture drawn grey");
            builder.count_texture(true);
            Ok(())
        } else {
            Err(RenderError::MissingTexture {
                mesh: self.mesh.to_owned(),
                texture: what.to_owned(),
                message,
            })
        }
    }
}

/// Decodes PNG or JPEG bytes into a texture.
fn decode(bytes: &[u8]) -> Result<Texture, String> {
    let img = image::load_from_memory(bytes).map_err(|e| e.to_string())?;
    Ok(Texture::from_image(&img.to_rgb8()))
}

/// Resolves a texture name written in a mesh file relative to the mesh's folder (backslashes as
/// separators; for an MTL `map_Kd` with options, the file is the last word).
fn texture_path(mesh: &Path, name: &str) -> PathBuf {
    let name = name.trim();
    let name = if name.starts_with('-') {
        name.split_whitespace().last().unwrap_or(name)
    } else {
        name
    };
    let name = name.replace('\\', "/");
    mesh.parent().unwrap_or(Path::new(".")).join(name)
}

fn invalid(path: &Path, message: impl Into<String>) -> RenderError {
    RenderError::InvalidMesh {
        path: path.to_owned(),
        message: message.into(),
    }
}

/// sRGB encoding of a linear value (glTF factors and vertex colours are linear).
fn linear_to_srgb(v: f32) -> f32 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texture_names_resolve_beside_the_mesh() {
        let mesh = Path::new("/data/scene/mesh.obj");
        assert_eq!(
            texture_path(mesh, "tex.png"),
            Path::new("/data/scene/tex.png")
        );
        assert_eq!(
            texture_path(mesh, "maps\\a.jpg"),
            Path::new("/data/scene/maps/a.jpg")
        );
        assert_eq!(
            texture_path(mesh, "-bm 0.5 b.png"),
            Path::new("/data/scene/b.png")
        );
    }

    #[test]
    fn srgb_encoding_matches_the_standard() {
        assert_eq!(linear_to_srgb(0.0), 0.0);
        assert!((linear_to_srgb(1.0) - 1.0).abs() < 1e-6);
        // sRGB 0.5 ↔ linear 0.214.
        assert!((linear_to_srgb(0.214_041) - 0.5).abs() < 1e-4);
    }
}
