//! OBJ + MTL through tobj: one material per `usemtl`, `map_Kd` textures (which replace `Kd`),
//! `Kd` colours, vertex colours (`v x y z r g b`). OBJ `vt` has `v = 0` at the bottom row of the
//! texture image; it is flipped into image convention here.

use std::cell::RefCell;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use super::{LoadOptions, TextureCache, invalid, texture_path};
use crate::RenderError;
use crate::scene::{Material, MeshBuilder};

pub(super) fn load(path: &Path, options: &LoadOptions) -> Result<MeshBuilder, RenderError> {
    let file = std::fs::File::open(path).map_err(|source| RenderError::Io {
        path: path.to_owned(),
        source,
    })?;
    let failed_libraries: RefCell<Vec<PathBuf>> = RefCell::new(Vec::new());
    let load_options = tobj::LoadOptions {
        single_index: true,
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, materials) = tobj::load_obj_buf(&mut BufReader::new(file), &load_options, |mtl| {
        let full = path.parent().unwrap_or(Path::new(".")).join(mtl);
        let result = tobj::load_mtl(&full);
        if result.is_err() {
            failed_libraries.borrow_mut().push(full);
        }
        result
    })
    .map_err(|e| invalid(path, format!("OBJ: {e}")))?;

    let mut builder = MeshBuilder::new();
    let mut textures = TextureCache::new(path, options);
    for library in failed_libraries.into_inner() {
        textures.missing(
            &library,
            "material library cannot be read".into(),
            &mut builder,
        )?;
    }
    let materials = materials.unwrap_or_default();
    let mut material_ids = Vec::with_capacity(materials.len());
    for m in &materials {
        let texture = match &m.diffuse_texture {
            Some(name) => textures.file(&texture_path(path, name), &mut builder)?,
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
