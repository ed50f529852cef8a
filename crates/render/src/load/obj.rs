//! OBJ + MTL through tobj: one material per `usemtl`, `map_Kd` textures (which replace `Kd`),
//! `Kd` colours, vertex colours (`v x y z r g b`). OBJ `vt` has `v = 0` at the bottom row of the
//! texture image; it is flipped into image convention here.
//!
//! tobj parses whole files and keeps every face it reads, so the mesh is read within
//! [`crate::MeshLimits::max_mesh_bytes`] and its vertex and face lines are counted before tobj sees
//! it; each material library is read once, within [`crate::MeshLimits::max_mtl_bytes`], and only
//! when the [`crate::LoadPolicy`] allows its name.

use std::cell::{Cell, RefCell};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use super::{Context, RefError, TextureCache, invalid, texture_name};
use crate::RenderError;
use crate::scene::{Material, MeshBuilder};

/// A material library that could not be used.
enum Failure {
    /// Its name is refused; the `index`-th `mtllib` of the file.
    Refused { index: usize, reason: &'static str },
    /// Missing, unreadable or malformed.
    Unusable { path: PathBuf, message: String },
    /// The libraries together define more materials than the limit.
    TooMany(usize),
}

pub(super) fn load(cx: &Context) -> Result<MeshBuilder, RenderError> {
    let path = cx.mesh();
    let limits = cx.limits();
    let bytes = cx.read_mesh()?;
    let (vertices, faces) = count(&bytes);
    let mut builder = MeshBuilder::new();
    // tobj keeps every face (about 100 bytes each) and vertex it reads: bound them first.
    cx.reserve(&builder, vertices, faces)?;

    let failures: RefCell<Vec<Failure>> = RefCell::new(Vec::new());
    let libraries = Cell::new(0usize);
    let materials_read = Cell::new(0usize);
    let read_libraries: RefCell<HashSet<PathBuf>> = RefCell::new(HashSet::new());
    let load_options = tobj::LoadOptions {
        single_index: true,
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
    };
    let material_loader = |mtl: &Path| -> tobj::MTLLoadResult {
        let index = libraries.get();
        libraries.set(index + 1);
        let fail = |f: Failure| {
            failures.borrow_mut().push(f);
            Err(tobj::LoadError::OpenFileFailed)
        };
        if failures
            .borrow()
            .iter()
            .any(|f| matches!(f, Failure::TooMany(_)))
        {
            return Err(tobj::LoadError::OpenFileFailed);
        }
        let full = match cx.files.reference(&mtl.to_string_lossy()) {
            Ok(full) => full,
            Err(RefError::Refused(reason)) => return fail(Failure::Refused { index, reason }),
            Err(RefError::Unusable { path, message }) => {
                return fail(Failure::Unusable { path, message });
            }
        };
        // A library named again adds nothing (tobj already holds its materials).
        if !read_libraries.borrow_mut().insert(full.clone()) {
            return Ok((Vec::new(), Default::default()));
        }
        let bytes = match cx
            .files
            .read(&full, limits.max_mtl_bytes, "a material library")
        {
            Ok(bytes) => bytes,
            Err(e) => {
                return fail(Failure::Unusable {
                    path: full,
                    message: e.to_string(),
                });
            }
        };
        match tobj::load_mtl_buf(&mut &bytes[..]) {
            Ok((materials, names)) => {
                let total = materials_read.get() + materials.len();
                materials_read.set(total);
                if total > limits.max_materials {
                    return fail(Failure::TooMany(limits.max_materials));
                }
                Ok((materials, names))
            }
            Err(e) => fail(Failure::Unusable {
                path: full,
                message: format!("MTL: {e}"),
            }),
        }
    };
    let (models, materials) = tobj::load_obj_buf(&mut &bytes[..], &load_options, material_loader)
        .map_err(|e| invalid(path, format!("OBJ: {e}")))?;
    drop(bytes);

    let mut textures = TextureCache::new(cx);
    for failure in failures.into_inner() {
        match failure {
            Failure::TooMany(max) => {
                return Err(cx.too_large(format!(
                    "the material libraries define more than the limit of {max} materials"
                )));
            }
            Failure::Refused { index, reason } => {
                textures.refused(format!("material library {index}"), reason, &mut builder)?
            }
            Failure::Unusable { path, message } => textures.missing(
                &path,
                format!("material library cannot be read: {message}"),
                &mut builder,
            )?,
        }
    }
    let materials = materials.unwrap_or_default();
    let mut material_ids = Vec::with_capacity(materials.len());
    for m in &materials {
        let texture = match &m.diffuse_texture {
            Some(name) => textures.named(
                texture_name(name),
                || format!("the texture of material {:?}", m.name),
                &mut builder,
            )?,
            None => None,
        };
        let material = match texture {
            Some(t) => Material::textured(&m.name, t),
            None if m.diffuse_texture.is_some() => Material::colored(&m.name, Material::GREY),
            None => Material::colored(&m.name, m.diffuse.unwrap_or(Material::GREY)),
        };
        material_ids.push(builder.add_material(material));
    }
    let mut default_material = None;

    for model in &models {
        let mesh = &model.mesh;
        let n = mesh.positions.len() / 3;
        cx.reserve(&builder, n, mesh.indices.len() / 3)?;
        let has_uv = mesh.texcoords.len() >= 2 * n && n > 0;
        let has_color = mesh.vertex_color.len() >= 3 * n && n > 0;
        let material = match mesh.material_id.and_then(|i| material_ids.get(i)) {
            Some(&m) => m,
            None => *default_material.get_or_insert_with(|| {
                builder.add_material(Material::colored("default", Material::GREY))
            }),
        };
        let base = builder.vertex_count() as u32;
        for i in 0..n {
            let p = &mesh.positions[3 * i..3 * i + 3];
            let uv = has_uv.then(|| [mesh.texcoords[2 * i], 1.0 - mesh.texcoords[2 * i + 1]]);
            let color = has_color.then(|| {
                let c = &mesh.vertex_color[3 * i..3 * i + 3];
                [c[0], c[1], c[2]]
            });
            builder.add_vertex(
                Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64),
                uv,
                color,
            );
        }
        for tri in mesh.indices.chunks_exact(3) {
            if let Some(&bad) = tri.iter().find(|&&i| i as usize >= n) {
                return Err(invalid(
                    path,
                    format!("object {:?}: vertex index {bad} out of range", model.name),
                ));
            }
            builder.add_triangle([base + tri[0], base + tri[1], base + tri[2]], material);
        }
    }
    Ok(builder)
}

/// The vertices (`v` lines) and faces an OBJ declares, counted as tobj will store them: a polygon
/// as its triangles, a face of fewer than three corners as one, a line (`l`) as its corners.
fn count(bytes: &[u8]) -> (usize, usize) {
    let (mut vertices, mut faces) = (0usize, 0usize);
    // Split as tobj splits (lines, then Unicode whitespace); a line that is not UTF-8 fails tobj.
    for line in bytes.split(|&b| b == b'\n') {
        let Ok(line) = std::str::from_utf8(line) else {
            continue;
        };
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => vertices += 1,
            Some("f") => faces = faces.saturating_add(words.count().saturating_sub(2).max(1)),
            Some("l") => faces = faces.saturating_add(words.count()),
            _ => {}
        }
    }
    (vertices, faces)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_vertices_and_faces_as_tobj_stores_them() {
        let obj = "v 0 0 0\nv 1 0 0\n  v 0 1 0\nvt 0 0\nf 1 2 3\nf 1 2 3 1\r\nf 1\nl 1 2 3\n# f 1 2 3\n\
                   f\u{3000}1\u{3000}2\u{3000}3\n";
        assert_eq!(count(obj.as_bytes()), (3, 1 + 2 + 1 + 3 + 1));
    }
}
