//! glTF 2.0 / GLB through the `gltf` crate: the default scene's node hierarchy with its transforms,
//! triangle primitives (lists, strips, fans), `baseColorFactor` × `baseColorTexture` (its
//! `TEXCOORD_n`), `COLOR_0`. Linear factors and vertex colours are sRGB-encoded for shading.
//! Images come from buffer views, data URIs or files beside the mesh; only those a material's base
//! colour uses are decoded.
//!
//! The `gltf` crate trusts what it reads: its importer opens `file:` URIs and absolute paths, its
//! accessor readers panic on a type they do not expect and allocate an accessor's declared count,
//! and nothing stops a node from being its own child. So buffers and images are resolved here
//! (only `data:` URIs, the GLB chunk and names the [`crate::LoadPolicy`] allows), every accessor
//! read is checked against its type and its buffer view first, and the node walk refuses cycles
//! and bounds its depth and the nodes it visits.

use std::path::Path;
use std::sync::Arc;

use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Mode;
use gltf::{Accessor, Semantic};
use nalgebra::{Matrix4, Vector3, Vector4};

use super::files::SCHEME;
use super::{Context, RefError, TextureCache, invalid, linear_to_srgb};
use crate::RenderError;
use crate::scene::{Material, MeshBuilder, Texture};

/// Parses and validates a glTF or GLB document. The gltf crate's validation indexes the accessor
/// of a primitive's POSITION before checking that index (gltf-json 1.4 panics on one that does
/// not exist, found by the `mesh_gltf` fuzz target), so every primitive's accessor indices are
/// checked here first; anything else still goes through the crate's own validation.
fn parse(bytes: &[u8]) -> Result<gltf::Gltf, String> {
    let unchecked = gltf::Gltf::from_slice_without_validation(bytes).map_err(|e| e.to_string())?;
    let json = unchecked.document.into_json();
    let accessors = json.accessors.len();
    for (m, mesh) in json.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let named = primitive
                .attributes
                .values()
                .chain(primitive.indices.iter());
            if let Some(bad) = named.map(|i| i.value()).find(|&i| i >= accessors) {
                return Err(format!(
                    "mesh {m} primitive {p} names accessor {bad}, but there are {accessors}"
                ));
            }
        }
    }
    let document = gltf::Document::from_json(json).map_err(|e| e.to_string())?;
    Ok(gltf::Gltf {
        document,
        blob: unchecked.blob,
    })
}

pub(super) fn load(cx: &Context) -> Result<MeshBuilder, RenderError> {
    let path = cx.mesh();
    let limits = cx.limits();
    let bytes = cx.read_mesh()?;
    if json_values(&bytes) > limits.max_json_values {
        return Err(cx.too_large(format!(
            "more than the limit of {} JSON objects and arrays",
            limits.max_json_values
        )));
    }
    let gltf = parse(&bytes).map_err(|e| invalid(path, format!("glTF: {e}")))?;
    drop(bytes);
    let document = gltf.document;
    if document.materials().len() > limits.max_materials {
        return Err(cx.too_large(format!(
            "more than the limit of {} materials",
            limits.max_materials
        )));
    }
    let buffers = load_buffers(cx, &document, gltf.blob)?;

    let mut builder = MeshBuilder::new();
    let mut cache = TextureCache::new(cx);
    // Images, each decoded once, when a material uses it.
    let mut images: Vec<Option<Option<Arc<Texture>>>> = vec![None; document.images().len()];
    // Materials; index `n` is glTF's default material (white).
    let mut materials = Vec::new();
    for m in document.materials() {
        let pbr = m.pbr_metallic_roughness();
        let f = pbr.base_color_factor();
        let color = [f[0], f[1], f[2]].map(linear_to_srgb);
        let name = m.name().unwrap_or("material").to_owned();
        let (texture, set) = match pbr.base_color_texture() {
            Some(info) => {
                let image = info.texture().source();
                let texture = match &images[image.index()] {
                    Some(t) => t.clone(),
                    None => {
                        let t = load_image(&mut cache, &buffers, &image, &mut builder)?;
                        images[image.index()] = Some(t.clone());
                        t
                    }
                };
                (Some(texture), info.tex_coord())
            }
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

    // Depth-first over the node hierarchy. `path` holds the world transforms of the nodes from a
    // root to the current one; `on_path` refuses a node that is its own ancestor.
    enum Step {
        Enter(usize, usize),
        Exit(usize),
    }
    let nodes: Vec<gltf::Node> = document.nodes().collect();
    let mut on_path = vec![false; nodes.len()];
    let mut path_worlds: Vec<Matrix4<f64>> = Vec::new();
    let mut visited = 0usize;
    let mut stack: Vec<Step> = match document
        .default_scene()
        .or_else(|| document.scenes().next())
    {
        Some(scene) => scene.nodes().map(|n| Step::Enter(n.index(), 1)).collect(),
        None => Vec::new(),
    };
    while let Some(step) = stack.pop() {
        let (index, depth) = match step {
            Step::Enter(index, depth) => (index, depth),
            Step::Exit(index) => {
                on_path[index] = false;
                path_worlds.pop();
                continue;
            }
        };
        if depth > limits.max_node_depth {
            return Err(cx.too_large(format!(
                "the node hierarchy is deeper than the limit of {} levels",
                limits.max_node_depth
            )));
        }
        visited += 1;
        if visited > limits.max_node_instances {
            return Err(cx.too_large(format!(
                "the scene visits more than the limit of {} nodes",
                limits.max_node_instances
            )));
        }
        if on_path[index] {
            return Err(invalid(
                path,
                format!("node {index} is its own ancestor (a cycle in the node hierarchy)"),
            ));
        }
        let node = &nodes[index];
        let local = node.transform().matrix();
        let local = Matrix4::from_fn(|r, c| local[c][r] as f64);
        let world = path_worlds
            .last()
            .copied()
            .unwrap_or_else(Matrix4::identity)
            * local;
        if let Some(mesh) = node.mesh() {
            for primitive in mesh.primitives() {
                let (material, set) = match primitive.material().index() {
                    Some(i) => materials[i],
                    None => default_material,
                };
                add_primitive(
                    cx,
                    &mut builder,
                    &buffers,
                    &mesh,
                    &primitive,
                    &world,
                    material,
                    set,
                )?;
            }
        }
        on_path[index] = true;
        path_worlds.push(world);
        stack.push(Step::Exit(index));
        stack.extend(
            node.children()
                .map(|child| Step::Enter(child.index(), depth + 1)),
        );
    }
    Ok(builder)
}

/// The JSON objects and arrays of a glTF file (of its JSON chunk, for a GLB), counted before serde
/// builds them.
fn json_values(bytes: &[u8]) -> usize {
    let json = match bytes {
        [
            b'g',
            b'l',
            b'T',
            b'F',
            _,
            _,
            _,
            _,
            _,
            _,
            _,
            _,
            l0,
            l1,
            l2,
            l3,
            _,
            _,
            _,
            _,
            rest @ ..,
        ] => {
            let len = u32::from_le_bytes([*l0, *l1, *l2, *l3]) as usize;
            &rest[..rest.len().min(len)]
        }
        _ => bytes,
    };
    let (mut count, mut in_string, mut escaped) = (0usize, false, false);
    for &b in json {
        if in_string {
            if escaped {
                escaped = false;
            } else if b == b'\\' {
                escaped = true;
            } else if b == b'"' {
                in_string = false;
            }
        } else {
            match b {
                b'"' => in_string = true,
                b'{' | b'[' => count += 1,
                _ => {}
            }
        }
    }
    count
}

/// A URI in a glTF file.
enum Uri<'a> {
    /// `data:`, with what follows the colon.
    Data(&'a str),
    /// Any other scheme (`file:`, `http:`, a drive letter): refused.
    Scheme,
    /// A relative reference, percent-decoded: a path relative to the glTF file.
    Path(String),
}

impl<'a> Uri<'a> {
    /// Classifies `uri` by RFC 3986: a scheme is a letter followed by letters, digits, `+`, `-` or
    /// `.`, up to the first `:` (which must come before any `/`).
    fn parse(uri: &'a str) -> Self {
        if let Some((scheme, rest)) = uri.split_once(':') {
            let mut chars = scheme.chars();
            let is_scheme = chars.next().is_some_and(|c| c.is_ascii_alphabetic())
                && chars.all(|c| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'));
            if is_scheme {
                return if scheme.eq_ignore_ascii_case("data") {
                    Self::Data(rest)
                } else {
                    Self::Scheme
                };
            }
        }
        Self::Path(percent_decode(uri))
    }
}

/// The bytes of a `data:` URI (what follows `data:`): base64 only.
fn data_uri(rest: &str) -> Result<Vec<u8>, String> {
    let (_, b64) = rest
        .split_once(";base64,")
        .ok_or_else(|| "only base64 data URIs are supported".to_string())?;
    base64_decode(b64)
}

/// The data of every buffer: the GLB chunk, a data URI, or a file the policy allows, each within
/// [`crate::MeshLimits::max_buffer_bytes`] and at least its `byteLength`.
fn load_buffers(
    cx: &Context,
    document: &gltf::Document,
    mut blob: Option<Vec<u8>>,
) -> Result<Vec<Vec<u8>>, RenderError> {
    let path = cx.mesh();
    let max = cx.limits().max_buffer_bytes;
    let mut buffers = Vec::new();
    for buffer in document.buffers() {
        let i = buffer.index();
        let length = buffer.length();
        if length as u64 > max {
            return Err(cx.too_large(format!(
                "buffer {i} declares {length} bytes, more than the limit of {max}"
            )));
        }
        let refused = |reason: &str| RenderError::Refused {
            mesh: path.to_owned(),
            reference: format!("buffer {i}"),
            reason: reason.into(),
        };
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => blob.take().ok_or_else(|| {
                invalid(
                    path,
                    format!("buffer {i} refers to a GLB binary chunk that is missing"),
                )
            })?,
            gltf::buffer::Source::Uri(uri) => match Uri::parse(uri) {
                Uri::Data(rest) => {
                    data_uri(rest).map_err(|e| invalid(path, format!("buffer {i}: {e}")))?
                }
                Uri::Scheme => return Err(refused(SCHEME)),
                Uri::Path(name) => {
                    let file = match cx.files.reference(&name) {
                        Ok(file) => file,
                        Err(RefError::Refused(reason)) => return Err(refused(reason)),
                        Err(RefError::Unusable { path, message }) => {
                            return Err(RenderError::Io {
                                path,
                                source: std::io::Error::other(message),
                            });
                        }
                    };
                    cx.files
                        .read(&file, max, "a glTF buffer")
                        .map_err(|e| cx.read_error(&file, e))?
                }
            },
        };
        if data.len() < length {
            return Err(invalid(
                path,
                format!(
                    "buffer {i} holds {} bytes, fewer than its byteLength {length}",
                    data.len()
                ),
            ));
        }
        buffers.push(data);
    }
    Ok(buffers)
}

/// The texture of `image`: from a buffer view, a data URI, or a file the policy allows.
fn load_image(
    cache: &mut TextureCache,
    buffers: &[Vec<u8>],
    image: &gltf::Image,
    builder: &mut MeshBuilder,
) -> Result<Option<Arc<Texture>>, RenderError> {
    let index = image.index();
    match image.source() {
        gltf::image::Source::View { view, .. } => {
            let bytes = buffers.get(view.buffer().index()).and_then(|data| {
                let end = view.offset().checked_add(view.length())?;
                data.get(view.offset()..end)
            });
            let decoded = match bytes {
                Some(b) => cache.decode(b),
                None => Err("buffer view out of range".into()),
            };
            let name = format!("<image {index} in buffer view {}>", view.index());
            cache.outcome(Path::new(&name), decoded, builder)
        }
        gltf::image::Source::Uri { uri, .. } => match Uri::parse(uri) {
            Uri::Data(rest) => {
                let decoded = data_uri(rest).and_then(|bytes| cache.decode(&bytes));
                let name = format!("<image {index} data URI>");
                cache.outcome(Path::new(&name), decoded, builder)
            }
            Uri::Scheme => cache
                .refused(format!("image {index}"), SCHEME, builder)
                .map(|()| None),
            Uri::Path(name) => cache.named(&name, || format!("image {index}"), builder),
        },
    }
}

/// Checks that `accessor` has one of `types` × `dims` and that its elements (and its sparse
/// indices and values) lie inside their buffer views and buffers, so that the `gltf` readers
/// neither panic nor read past the data. Messages name accessors and views, never data.
fn check_accessor(
    accessor: &Accessor,
    buffers: &[Vec<u8>],
    types: &[DataType],
    dims: &[Dimensions],
) -> Result<(), String> {
    let i = accessor.index();
    if !types.contains(&accessor.data_type()) || !dims.contains(&accessor.dimensions()) {
        return Err(format!(
            "accessor {i} has an unsupported type ({:?} {:?})",
            accessor.data_type(),
            accessor.dimensions()
        ));
    }
    let count = accessor.count();
    if count == 0 {
        return Err(format!("accessor {i} is empty"));
    }
    let element = accessor.size();
    if let Some(view) = accessor.view() {
        check_view(&view, accessor.offset(), count, element, buffers)
            .map_err(|m| format!("accessor {i}: {m}"))?;
    }
    if let Some(sparse) = accessor.sparse() {
        let k = sparse.count();
        if k == 0 || k > count {
            return Err(format!(
                "accessor {i}: {k} sparse values for {count} elements"
            ));
        }
        let indices = sparse.indices();
        check_view(
            &indices.view(),
            indices.offset(),
            k,
            indices.index_type().size(),
            buffers,
        )
        .map_err(|m| format!("accessor {i} sparse indices: {m}"))?;
        let values = sparse.values();
        check_view(&values.view(), values.offset(), k, element, buffers)
            .map_err(|m| format!("accessor {i} sparse values: {m}"))?;
    }
    Ok(())
}

/// `count` elements of `element` bytes from `offset` in `view` (with its stride) lie inside the
/// view, and the view inside its buffer.
fn check_view(
    view: &gltf::buffer::View,
    offset: usize,
    count: usize,
    element: usize,
    buffers: &[Vec<u8>],
) -> Result<(), String> {
    let v = view.index();
    let stride = view.stride().unwrap_or(element);
    if stride < element {
        return Err(format!(
            "buffer view {v} has a byteStride of {stride}, less than an element's {element} bytes"
        ));
    }
    let end = (count - 1)
        .checked_mul(stride)
        .and_then(|b| b.checked_add(element))
        .and_then(|b| b.checked_add(offset));
    if end.is_none_or(|end| end > view.length()) {
        return Err(format!(
            "{count} elements from byte {offset} do not fit in buffer view {v} ({} bytes)",
            view.length()
        ));
    }
    let b = view.buffer().index();
    let inside = buffers.get(b).is_some_and(|data| {
        view.offset()
            .checked_add(view.length())
            .is_some_and(|end| end <= data.len())
    });
    if !inside {
        return Err(format!("buffer view {v} lies outside buffer {b}"));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn add_primitive(
    cx: &Context,
    builder: &mut MeshBuilder,
    buffers: &[Vec<u8>],
    mesh: &gltf::Mesh,
    primitive: &gltf::Primitive,
    world: &Matrix4<f64>,
    material: u32,
    set: u32,
) -> Result<(), RenderError> {
    let path = cx.mesh();
    let mode = primitive.mode();
    if !matches!(
        mode,
        Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
    ) {
        tracing::warn!(mesh = %cx.files.shown(path).display(), ?mode, "skipping a non-triangle glTF primitive");
        return Ok(());
    }
    let what = format!("mesh {} primitive {}", mesh.index(), primitive.index());
    let bad = |m: String| invalid(path, format!("{what}: {m}"));
    let Some(positions) = primitive.get(&Semantic::Positions) else {
        return Err(bad("no POSITION attribute".into()));
    };
    check_accessor(&positions, buffers, &[DataType::F32], &[Dimensions::Vec3]).map_err(bad)?;
    let n = positions.count();
    let index_accessor = primitive.indices();
    if let Some(a) = &index_accessor {
        check_accessor(
            a,
            buffers,
            &[DataType::U8, DataType::U16, DataType::U32],
            &[Dimensions::Scalar],
        )
        .map_err(bad)?;
    }
    let index_count = index_accessor.as_ref().map_or(n, |a| a.count());
    let triangles = match mode {
        Mode::Triangles => index_count / 3,
        _ => index_count.saturating_sub(2),
    };
    // Before anything is read: the readers allocate what the accessors declare.
    cx.reserve(builder, n, triangles)?;
    let tex_coords = primitive.get(&Semantic::TexCoords(set));
    if let Some(a) = &tex_coords {
        check_accessor(
            a,
            buffers,
            &[DataType::F32, DataType::U8, DataType::U16],
            &[Dimensions::Vec2],
        )
        .map_err(bad)?;
    }
    let colors = primitive.get(&Semantic::Colors(0));
    if let Some(a) = &colors {
        check_accessor(
            a,
            buffers,
            &[DataType::F32, DataType::U8, DataType::U16],
            &[Dimensions::Vec3, Dimensions::Vec4],
        )
        .map_err(bad)?;
    }

    let reader = primitive.reader(|b| buffers.get(b.index()).map(|d| &d[..]));
    let Some(positions) = reader.read_positions() else {
        return Err(bad("the POSITION attribute cannot be read".into()));
    };
    let positions: Vec<[f32; 3]> = positions.collect();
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
    // Indices are checked before any triangle is built, and the message does not repeat the value:
    // in a trusted file a buffer may be any file, and its bytes have no place in an error.
    if indices.iter().any(|&i| i as usize >= n) {
        let accessor =
            index_accessor.map_or(String::new(), |a| format!(" (accessor {})", a.index()));
        return Err(bad(format!(
            "an index{accessor} is out of range ({n} vertices)"
        )));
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
    fn json_values_are_counted_outside_strings() {
        assert_eq!(json_values(br#"{"a":[1,{"b":"{[\"{"}],"c":{}}"#), 4);
        let mut glb = b"glTF\x02\0\0\0\0\0\0\0\x04\0\0\0JSON[{}]".to_vec();
        glb.extend_from_slice(b"\0\0\0\0BIN\0{{{{");
        assert_eq!(json_values(&glb), 2);
    }

    #[test]
    fn uris_are_classified_by_scheme() {
        assert!(matches!(
            Uri::parse("data:x;base64,AA"),
            Uri::Data("x;base64,AA")
        ));
        for scheme in [
            "file:///etc/passwd",
            "file:x",
            "http://x",
            "C:/x",
            "a+b.c-d:x",
        ] {
            assert!(matches!(Uri::parse(scheme), Uri::Scheme), "{scheme}");
        }
        for path in ["a.bin", "dir/a:b.bin", "../a.bin", "/abs", "1a:b"] {
            assert!(matches!(Uri::parse(path), Uri::Path(_)), "{path}");
        }
        assert!(matches!(Uri::parse("my%20file.bin"), Uri::Path(p) if p == "my file.bin"));
    }

    #[test]
    fn base64_and_percent_decoding() {
        assert_eq!(base64_decode("aGVsbG8gd29ybGQ=").unwrap(), b"hello world");
        assert_eq!(base64_decode("YQ").unwrap(), b"a");
        assert!(base64_decode("a*b").is_err());
        assert_eq!(percent_decode("my%20tex.png"), "my tex.png");
        assert_eq!(percent_decode("plain.png"), "plain.png");
    }
}
