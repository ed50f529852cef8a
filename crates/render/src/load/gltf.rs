//! glTF 2.0 / GLB through the `gltf` crate: the default scene's node hierarchy with its transforms,
//! triangle primitives (lists, strips, fans), `baseColorFactor` × `baseColorTexture` (its
//! `TEXCOORD_n`), `COLOR_0`. Linear factors and vertex colours are sRGB-encoded for shading.
//! Images come from buffer views, data URIs or files beside the mesh.

use std::path::Path;
use std::sync::Arc;

use gltf::mesh::Mode;
use nalgebra::{Matrix4, Vector3, Vector4};

use super::{LoadOptions, TextureCache, decode, invalid, linear_to_srgb};
use crate::RenderError;
use crate::scene::{Material, MeshBuilder, Texture};

pub(super) fn load(path: &Path, options: &LoadOptions) -> Result<MeshBuilder, RenderError> {
    let gltf = gltf::Gltf::open(path).map_err(|e| invalid(path, format!("glTF: {e}")))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let document = gltf.document;
    let buffers = gltf::import_buffers(&document, Some(base), gltf.blob)
        .map_err(|e| invalid(path, format!("glTF buffers: {e}")))?;

    let mut builder = MeshBuilder::new();
    let mut cache = TextureCache::new(path, options);
    // Images, each decoded once.
    let mut images: Vec<Option<Arc<Texture>>> = Vec::new();
    for image in document.images() {
        let texture = match image.source() {
            gltf::image::Source::View { view, .. } => {
                let data = &buffers[view.buffer().index()];
                let bytes = data.get(view.offset()..view.offset() + view.length());
                let decoded = match bytes {
                    Some(b) => decode(b),
                    None => Err("buffer view out of range".into()),
                };
                let name = format!("<image {} in buffer view {}>", image.index(), view.index());
                cache.outcome(Path::new(&name), decoded, &mut builder)?
            }
            gltf::image::Source::Uri { uri, .. } => {
                if let Some(data) = uri.strip_prefix("data:") {
                    let decoded = data
                        .split_once(";base64,")
                        .ok_or_else(|| "only base64 data URIs are supported".to_string())
                        .and_then(|(_, b64)| base64_decode(b64))
                        .and_then(|bytes| decode(&bytes));
                    let name = format!("<image {} data URI>", image.index());
                    cache.outcome(Path::new(&name), decoded, &mut builder)?
                } else {
                    cache.file(&base.join(percent_decode(uri)), &mut builder)?
                }
            }
        };
        images.push(texture);
    }
    // Materials; index `n` is glTF's default material (white).
    let mut materials = Vec::new();
    for m in document.materials() {
        let pbr = m.pbr_metallic_roughness();
        let f = pbr.base_color_factor();
        let color = [f[0], f[1], f[2]].map(linear_to_srgb);
        let name = m.name().unwrap_or("material").to_owned();
        let (texture, set) = match pbr.base_color_texture() {
            Some(info) => (
                Some(images[info.texture().source().index()].clone()),
                info.tex_coord(),
            ),
            None => (None, 0),
        };
        let material = match texture {
            Some(Some(t)) => Material {
                name,
                color,
                texture: Some(t),
            },
            // A missing texture (allowed): grey.
            Some(None) => Material::colored(name, Material::GREY),
            None => Material::colored(name, color),
        };
        materials.push((builder.add_material(material), set));
    }
    let default_material = (
        builder.add_material(Material::colored("default", [1.0; 3])),
        0,
    );

    let roots: Vec<(gltf::Node, Matrix4<f64>)> = match document
        .default_scene()
        .or_else(|| document.scenes().next())
    {
        Some(scene) => scene.nodes().map(|n| (n, Matrix4::identity())).collect(),
        None => Vec::new(),
    };
    let mut stack = roots;
    while let Some((node, parent)) = stack.pop() {
        let local = node.transform().matrix();
        let local = Matrix4::from_fn(|r, c| local[c][r] as f64);
        let world = parent * local;
        if let Some(mesh) = node.mesh() {
            for primitive in mesh.primitives() {
                let (material, set) = match primitive.material().index() {
                    Some(i) => materials[i],
                    None => default_material,
                };
                add_primitive(
                    path,
                    &mut builder,
                    &buffers,
                    &primitive,
                    &world,
                    material,
                    set,
                )?;
            }
        }
        for child in node.children() {
            stack.push((child, world));
        }
    }
    Ok(builder)
}

fn add_primitive(
    path: &Path,
    builder: &mut MeshBuilder,
    buffers: &[gltf::buffer::Data],
    primitive: &gltf::Primitive,
    world: &Matrix4<f64>,
    material: u32,
    set: u32,
) -> Result<(), RenderError> {
    let mode = primitive.mode();
    if !matches!(
        mode,
        Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
    ) {
        tracing::warn!(mesh = %path.display(), ?mode, "skipping a non-triangle glTF primitive");
        return Ok(());
    }
    let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| &d[..]));
    let Some(positions) = reader.read_positions() else {
        return Err(invalid(path, "a primitive has no POSITION attribute"));
    };
    let positions: Vec<[f32; 3]> = positions.collect();
    let n = positions.len();
    let uvs: Option<Vec<[f32; 2]>> = reader
        .read_tex_coords(set)
        .map(|t| t.into_f32().collect())
        .filter(|v: &Vec<[f32; 2]>| v.len() == n);
    let colors: Option<Vec<[f32; 3]>> = reader
        .read_colors(0)
        .map(|c| c.into_rgb_f32().collect())
        .filter(|v: &Vec<[f32; 3]>| v.len() == n);
    let indices: Vec<u32> = match reader.read_indices() {
        Some(i) => i.into_u32().collect(),
        None => (0..n as u32).collect(),
    };
    let base = builder.vertex_count() as u32;
    for (i, p) in positions.iter().enumerate() {
        let w = world * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
        builder.add_vertex(
            Vector3::new(w.x, w.y, w.z),
            uvs.as_ref().map(|u| u[i]),
            colors.as_ref().map(|c| c[i].map(linear_to_srgb)),
        );
    }
    // A mirroring transform flips the winding; flip it back so front faces stay front faces.
    let mirrored = world.fixed_view::<3, 3>(0, 0).determinant() < 0.0;
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    match mode {
        Mode::Triangles => triangles.extend(indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]])),
        Mode::TriangleStrip => {
            for i in 2..indices.len() {
                let (a, b, c) = (indices[i - 2], indices[i - 1], indices[i]);
                triangles.push(if i % 2 == 0 { [a, b, c] } else { [b, a, c] });
            }
        }
        _ => {
            for i in 2..indices.len() {
                triangles.push([indices[0], indices[i - 1], indices[i]]);
            }
        }
    }
    for t in triangles {
        if let Some(&bad) = t.iter().find(|&&i| i as usize >= n) {
            return Err(invalid(
                path,
                format!("vertex index {bad} out of range ({n} vertices)"),
            ));
        }
        let t = if mirrored { [t[0], t[2], t[1]] } else { t };
        builder.add_triangle(t.map(|i| base + i), material);
    }
    Ok(())
}

/// Standard base64 (with or without padding).
fn base64_decode(text: &str) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(text.len() * 3 / 4);
    let mut acc = 0u32;
    let mut bits = 0;
    for c in text.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            b'=' | b'\n' | b'\r' | b' ' => continue,
            _ => return Err(format!("invalid base64 character {:?}", c as char)),
        };
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    Ok(out)
}

/// Decodes `%XX` escapes in a relative URI.
fn percent_decode(uri: &str) -> String {
    let bytes = uri.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%'
            && i + 2 < bytes.len()
            && let Some(v) = std::str::from_utf8(&bytes[i + 1..i + 3])
                .ok()
                .and_then(|h| u8::from_str_radix(h, 16).ok())
        {
            out.push(v);
            i += 3;
            continue;
        }
        out.push(bytes[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_and_percent_decoding() {
        assert_eq!(base64_decode("aGVsbG8gd29ybGQ=").unwrap(), b"hello world");
        assert_eq!(base64_decode("YQ").unwrap(), b"a");
        assert!(base64_decode("a*b").is_err());
        assert_eq!(percent_decode("my%20tex.png"), "my tex.png");
        assert_eq!(percent_decode("plain.png"), "plain.png");
    }
}
