//! Mesh loaders: OBJ + MTL, glTF / GLB, PLY. Each fills a [`MeshBuilder`].
//!
//! Files are untrusted input: every file a mesh names goes through [`Files`] (the [`LoadPolicy`]:
//! confinement to an upload's folder, regular files only, size limits), and every count a file
//! declares is checked against [`MeshLimits`] before anything is allocated for it.

mod files;
mod gltf;
mod limits;
mod obj;
mod ply;

use std::collections::HashMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use files::LoadPolicy;
use files::{Files, ReadError, RefError};
pub use limits::MeshLimits;

use crate::RenderError;
use crate::scene::{MeshBuilder, Scene, Texture};

/// How meshes are loaded.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Render a texture (or OBJ material library) that is missing, cannot be decoded, or is
    /// refused by the [`LoadPolicy`] as grey instead of failing; each is counted in
    /// [`crate::LoadStats::missing_textures`] and logged.
    pub allow_missing_textures: bool,
}

/// Loads a trusted textured mesh ([`load_scene_with`] and the default [`LoadPolicy`]: names in the
/// mesh may leave its folder, limits are [`MeshLimits::default`]).
pub fn load_scene(path: &Path, options: &LoadOptions) -> Result<Scene, RenderError> {
    load_scene_with(path, options, &LoadPolicy::default())
}

/// Loads a textured mesh, choosing the format by extension: `.obj` (with its `.mtl` and `map_Kd`
/// textures), `.gltf` / `.glb`, `.ply`; the files it names and the sizes it may declare are bounded
/// by `policy`. Use [`LoadPolicy::confined`] for anything a client sent: errors then name paths
/// relative to the confinement folder only.
pub fn load_scene_with(
    path: &Path,
    options: &LoadOptions,
    policy: &LoadPolicy,
) -> Result<Scene, RenderError> {
    let files = Files::new(path, policy)?;
    let cx = Context { options, files };
    cx.load(path).map_err(|e| cx.files.relativize(e))
}

/// What the loaders share: the options and the policy-checked file access.
struct Context<'a> {
    options: &'a LoadOptions,
    files: Files,
}

impl Context<'_> {
    fn load(&self, path: &Path) -> Result<Scene, RenderError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .unwrap_or_default();
        let builder = match ext.as_str() {
            "obj" => obj::load(self)?,
            "gltf" | "glb" => gltf::load(self)?,
            "ply" => ply::load(self)?,
            _ => {
                return Err(RenderError::UnsupportedFormat {
                    path: path.to_owned(),
                });
            }
        };
        let scene = builder.build(self.mesh())?;
        let s = scene.stats();
        let shown = self.files.shown(self.mesh());
        if s.skipped_degenerate + s.skipped_non_finite > 0 {
            tracing::warn!(
                mesh = %shown.display(),
                degenerate = s.skipped_degenerate,
                non_finite = s.skipped_non_finite,
                "skipped triangles"
            );
        }
        tracing::info!(mesh = %shown.display(), stats = %s, "loaded scene");
        Ok(scene)
    }

    /// The mesh file.
    fn mesh(&self) -> &Path {
        self.files.mesh()
    }

    fn limits(&self) -> &MeshLimits {
        self.files.limits()
    }

    /// The bytes of the mesh file, within [`MeshLimits::max_mesh_bytes`].
    fn read_mesh(&self) -> Result<Vec<u8>, RenderError> {
        let max = self.limits().max_mesh_bytes;
        self.files
            .read(self.mesh(), max, "a mesh file")
            .map_err(|e| self.read_error(self.mesh(), e))
    }

    /// A [`ReadError`] of `path` as a [`RenderError`].
    fn read_error(&self, path: &Path, e: ReadError) -> RenderError {
        match e {
            ReadError::Io(source) => RenderError::Io {
                path: path.to_owned(),
                source,
            },
            ReadError::NotRegular => RenderError::Io {
                path: path.to_owned(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()),
            },
            ReadError::Limit(message) => RenderError::TooLarge {
                path: path.to_owned(),
                message,
            },
        }
    }

    /// A limit of the mesh exceeded.
    fn too_large(&self, message: impl Into<String>) -> RenderError {
        RenderError::TooLarge {
            path: self.mesh().to_owned(),
            message: message.into(),
        }
    }

    /// Refuses to grow `builder` by `vertices` and `triangles` past [`MeshLimits::max_vertices`]
    /// and [`MeshLimits::max_triangles`]; called before reading or allocating them.
    fn reserve(
        &self,
        builder: &MeshBuilder,
        vertices: usize,
        triangles: usize,
    ) -> Result<(), RenderError> {
        let limits = self.limits();
        let max_vertices = limits.max_vertices.min(u32::MAX as usize);
        if builder.vertex_count().saturating_add(vertices) > max_vertices {
            return Err(self.too_large(format!("more than the limit of {max_vertices} vertices")));
        }
        if builder.triangles_read().saturating_add(triangles) > limits.max_triangles {
            return Err(self.too_large(format!(
                "more than the limit of {} triangles",
                limits.max_triangles
            )));
        }
        Ok(())
    }
}

/// Decodes texture files once each, within the texel limits, and applies the missing-texture
/// policy.
struct TextureCache<'a> {
    cx: &'a Context<'a>,
    /// By name as written in the mesh.
    names: HashMap<String, Option<Arc<Texture>>>,
    /// By file.
    loaded: HashMap<PathBuf, Option<Arc<Texture>>>,
    /// Texels decoded so far.
    pixels: u64,
}

impl<'a> TextureCache<'a> {
    fn new(cx: &'a Context<'a>) -> Self {
        Self {
            cx,
            names: HashMap::new(),
            loaded: HashMap::new(),
            pixels: 0,
        }
    }

    /// The texture the mesh names `name` (relative to the mesh's folder); `reference` describes the reference in a message
    /// about a refused name (which must not repeat the name: it may be a server path). `None`
    /// (grey) when it cannot be used and that is allowed.
    fn named(
        &mut self,
        name: &str,
        reference: impl FnOnce() -> String,
        builder: &mut MeshBuilder,
    ) -> Result<Option<Arc<Texture>>, RenderError> {
        if let Some(t) = self.names.get(name) {
            return Ok(t.clone());
        }
        let texture = match self.cx.files.reference(name) {
            Ok(path) => self.file(&path, builder)?,
            Err(RefError::Refused(reason)) => {
                self.refused(reference(), reason, builder)?;
                None
            }
            Err(RefError::Unusable { path, message }) => {
                self.missing(&path, message, builder)?;
                None
            }
        };
        self.names.insert(name.to_owned(), texture.clone());
        Ok(texture)
    }

    /// The texture in `file` (already checked against the policy).
    fn file(
        &mut self,
        file: &Path,
        builder: &mut MeshBuilder,
    ) -> Result<Option<Arc<Texture>>, RenderError> {
        if let Some(t) = self.loaded.get(file) {
            return Ok(t.clone());
        }
        let max = self.cx.limits().max_texture_file_bytes;
        let decoded = self
            .cx
            .files
            .read(file, max, "a texture file")
            .map_err(|e| e.to_string())
            .and_then(|bytes| self.decode(&bytes));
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
        if self.cx.options.allow_missing_textures {
            tracing::warn!(
                mesh = %self.cx.files.shown(self.cx.mesh()).display(),
                texture = %self.cx.files.shown(what).display(),
                %message,
                "missing texture drawn grey"
            );
            builder.count_texture(true);
            Ok(())
        } else {
            Err(RenderError::MissingTexture {
                mesh: self.cx.mesh().to_owned(),
                texture: what.to_owned(),
                message,
            })
        }
    }

    /// A texture or material library the policy refuses: an error, or (when missing textures are
    /// allowed) a warning and grey.
    fn refused(
        &self,
        reference: String,
        reason: &str,
        builder: &mut MeshBuilder,
    ) -> Result<(), RenderError> {
        if self.cx.options.allow_missing_textures {
            tracing::warn!(
                mesh = %self.cx.files.shown(self.cx.mesh()).display(),
                %reference,
                reason,
                "refused texture drawn grey"
            );
            builder.count_texture(true);
            Ok(())
        } else {
            Err(RenderError::Refused {
                mesh: self.cx.mesh().to_owned(),
                reference,
                reason: reason.into(),
            })
        }
    }

    /// Decodes PNG or JPEG bytes into a texture, refusing from the header an image larger than
    /// [`MeshLimits::max_texture_side`] or one that would take the scene past
    /// [`MeshLimits::max_texture_pixels`].
    fn decode(&mut self, bytes: &[u8]) -> Result<Texture, String> {
        let limits = self.cx.limits();
        let reader = || {
            image::ImageReader::new(Cursor::new(bytes))
                .with_guessed_format()
                .map_err(|e| e.to_string())
        };
        let (w, h) = reader()?.into_dimensions().map_err(|e| e.to_string())?;
        // Texel counts are 32-bit in the mip-map pyramid: a side stays below 2^16.
        let side = limits.max_texture_side.min(65_535);
        if w > side || h > side {
            return Err(format!(
                "{w}×{h} texels, more than the limit of {side}×{side}"
            ));
        }
        let pixels = w as u64 * h as u64;
        if self.pixels.saturating_add(pixels) > limits.max_texture_pixels {
            return Err(format!(
                "the scene's textures together exceed the limit of {} texels",
                limits.max_texture_pixels
            ));
        }
        let mut reader = reader()?;
        let mut image_limits = image::Limits::default();
        image_limits.max_image_width = Some(side);
        image_limits.max_image_height = Some(side);
        // The decoded image (at most 8 bytes a texel: RGBA, 16 bits) and the decoder's own buffers.
        image_limits.max_alloc = Some(pixels.saturating_mul(8).saturating_add(64 << 20));
        reader.limits(image_limits);
        let img = reader.decode().map_err(|e| e.to_string())?;
        self.pixels += pixels;
        Ok(Texture::from_image(&img.to_rgb8()))
    }
}

/// The file of a texture name written in a mesh: for an MTL `map_Kd` with options (`-bm 0.5
/// b.png`), the last word.
fn texture_name(name: &str) -> &str {
    let name = name.trim();
    if name.starts_with('-') {
        name.split_whitespace().last().unwrap_or(name)
    } else {
        name
    }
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
    fn texture_names_drop_mtl_options() {
        assert_eq!(texture_name(" tex.png "), "tex.png");
        assert_eq!(texture_name("-bm 0.5 b.png"), "b.png");
        assert_eq!(texture_name("maps\\a.jpg"), "maps\\a.jpg");
    }

    #[test]
    fn srgb_encoding_matches_the_standard() {
        assert_eq!(linear_to_srgb(0.0), 0.0);
        assert!((linear_to_srgb(1.0) - 1.0).abs() < 1e-6);
        // sRGB 0.5 ↔ linear 0.214.
        assert!((linear_to_srgb(0.214_041) - 0.5).abs() < 1e-4);
    }
}
