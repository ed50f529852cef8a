//! Rendering augmentation for squeezepose: load an environment's textured mesh, render RGB views of
//! it at given poses with the environment's camera, sample new poses, and perturb images
//! photometrically. DESIGN §6.
//!
//! - **Loading** ([`load_scene`]): OBJ + MTL (several materials, `map_Kd` textures, `Kd` colours,
//!   vertex colours), glTF / GLB (base-colour textures and factors, vertex colours, node transforms),
//!   PLY (ascii, binary little/big endian; vertex colours; per-vertex `u v`/`s t` with a
//!   `comment TextureFile` texture). Degenerate and non-finite triangles are skipped and counted in
//!   [`LoadStats`]; an empty mesh is an error; a missing texture is an error unless
//!   [`LoadOptions::allow_missing_textures`] (then it is grey). Mesh files are untrusted input:
//!   [`load_scene_with`] takes a [`LoadPolicy`] that confines the files a mesh names to an upload's
//!   folder ([`LoadPolicy::confined`]: relative paths only, no `..`, no links, no URI schemes) and
//!   bounds what it may declare ([`MeshLimits`]: file sizes, vertices, triangles, texture sizes,
//!   node depth), checked before allocating; [`load_scene`] is the trusted default for local files.
//! - **Rendering** ([`render`], [`Renderer`]): a CPU rasterizer with a z-buffer, near-plane clipping,
//!   no back-face culling, perspective-correct attributes, trilinear mip-mapped texture filtering and
//!   optional supersampling, a background colour; [`Renderer::render_all`] is parallel over views
//!   (rayon). Unlit: the texture colour is the pixel colour.
//! - **Sampling** ([`sampler`]): `perturb`, `volume` and `trajectory` pose samplers, seeded.
//! - **Augmentation** ([`augment`]): exposure, white balance, gamma, blur, noise and JPEG re-encoding
//!   of an RGB image with a seeded RNG; never a geometric change.
//! - **Uploads** ([`upload`]): a mesh from its bytes (a GLB file or a zip of OBJ + MTL + textures,
//!   unpacked safely), as the API checks an upload and the render worker loads it; always confined
//!   to the upload.
//!
//! # Conventions
//! Poses are [`squeezepose_geom::Pose`] (camera-to-world, OpenCV camera axes x right, y down,
//! z forward); cameras are [`squeezepose_geom::Camera`] (COLMAP models, the centre of pixel
//! (col, row) at (col + 0.5, row + 0.5)). Texture coordinates follow the file formats: OBJ and PLY
//! `v = 0` is the bottom row of the texture image, glTF `v = 0` the top row. The world is z-up for
//! the samplers' altitude and pitch.
//!
//! # Distortion
//! Triangles are rasterized in the pinhole image of the camera (straight edges), enlarged to cover
//! every undistorted output pixel. Each output pixel then takes the triangle visible at its
//! undistorted position in that pinhole image (nearest sample) and is shaded with the exact ray of
//! the output pixel (ray–triangle intersection), so texture coordinates are exact and only
//! silhouettes are resolved to the pinhole grid. Distortion-free cameras skip the indirection.
//!
//! ```no_run
//! use squeezepose_geom::{Camera, Pose, Vector3};
//! use squeezepose_render::{LoadOptions, RenderOptions, load_scene, render, save_image};
//!
//! let scene = load_scene("scene.obj".as_ref(), &LoadOptions::default())?;
//! let camera = Camera::pinhole(300.0, 300.0, 160.0, 120.0, 320, 240);
//! let pose = Pose::look_at(Vector3::new(0.0, -5.0, 3.0), Vector3::zeros(), Vector3::z())?;
//! let image = render(&scene, &camera, &pose, &RenderOptions::default())?;
//! save_image(&image, "view.jpg".as_ref(), 90)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod augment;
pub mod envelope;
mod load;
mod raster;
pub mod sampler;
mod scene;
pub mod upload;

pub use augment::{PhotometricConfig, PhotometricParams, augment};
pub use image::{Rgb, RgbImage};
pub use load::{LoadOptions, LoadPolicy, MeshLimits, load_scene, load_scene_with};
pub use raster::{Coverage, RenderOptions, Renderer, render};
pub use scene::{LoadStats, Material, MeshBuilder, Scene, Texture};

use std::path::{Path, PathBuf};

/// Writes `img` to `path`, as JPEG (with `jpeg_quality`, 1–100) when the extension is `.jpg` or
/// `.jpeg`, else as PNG when it is `.png`; any other extension is an error.
pub fn save_image(img: &RgbImage, path: &Path, jpeg_quality: u8) -> Result<(), RenderError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let encode = |message: String| RenderError::Encode {
        path: path.to_owned(),
        message,
    };
    let file = std::fs::File::create(path).map_err(|e| encode(e.to_string()))?;
    let mut out = std::io::BufWriter::new(file);
    match ext.as_str() {
        "jpg" | "jpeg" => {
            let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(
                &mut out,
                jpeg_quality.clamp(1, 100),
            );
            img.write_with_encoder(encoder)
        }
        "png" => img.write_with_encoder(image::codecs::png::PngEncoder::new(&mut out)),
        _ => return Err(encode("the extension must be .png, .jpg or .jpeg".into())),
    }
    .map_err(|e| encode(e.to_string()))?;
    std::io::Write::flush(&mut out).map_err(|e| encode(e.to_string()))
}

/// What can go wrong when loading a scene or sampling views.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file extension names no format this crate reads.
    #[error("unsupported mesh format {path} (expected .obj, .gltf, .glb or .ply)")]
    UnsupportedFormat {
        /// The file.
        path: PathBuf,
    },
    /// The mesh file is malformed.
    #[error("invalid mesh {path}: {message}")]
    InvalidMesh {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A texture (or material library) the mesh refers to does not exist or cannot be decoded.
    #[error(
        "missing texture {texture} referenced by {mesh}: {message} (pass allow_missing_textures / --allow-missing-textures to render it grey)"
    )]
    MissingTexture {
        /// The mesh file.
        mesh: PathBuf,
        /// The texture file (or material library) it refers to.
        texture: PathBuf,
        /// Why it could not be used.
        message: String,
    },
    /// A file the mesh names that the [`LoadPolicy`] does not allow it to name (outside an
    /// upload's folder, through a link, or by a URI scheme). The reason depends on the name alone,
    /// never on what exists outside the folder; `reference` says which reference it was (a buffer
    /// or image number, a material), not the name, which may be a server path.
    #[error("{mesh}: {reference} refused: {reason}")]
    Refused {
        /// The mesh file.
        mesh: PathBuf,
        /// Which reference (e.g. `buffer 0`, `image 2`, `material library 1`).
        reference: String,
        /// Why.
        reason: String,
    },
    /// The mesh, or a file or count it declares, exceeds a [`MeshLimits`] bound (checked before
    /// allocating).
    #[error("{path} is too large: {message}")]
    TooLarge {
        /// The mesh file.
        path: PathBuf,
        /// Which limit, and by how much.
        message: String,
    },
    /// The mesh has no renderable triangle (none at all, or all degenerate).
    #[error("mesh {path} has no renderable triangles ({stats})")]
    EmptyMesh {
        /// The file, or `<memory>` for a scene built in code.
        path: PathBuf,
        /// What was read and skipped.
        stats: LoadStats,
    },
    /// An image could not be encoded or written.
    #[error("cannot write image {path}: {message}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// A camera or option that cannot be rendered with.
    #[error("invalid render input: {0}")]
    InvalidInput(String),
    /// A sampler could not produce the requested poses.
    #[error("sampler: {0}")]
    Sampler(String),
}
