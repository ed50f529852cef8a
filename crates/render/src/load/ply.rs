//! PLY (ascii, binary_little_endian, binary_big_endian): `vertex` with `x y z`, optional colours
//! (`red green blue` / `r g b` / `diffuse_*`, integers scaled by their type's maximum, floats as
//! 0..1), optional texture coordinates (`u v`, `s t`, `texture_u texture_v`, `texture_s texture_t`)
//! with the texture named by a `comment TextureFile NAME` line (MeshLab's convention, `v = 0` at the
//! bottom row); `face` with `vertex_indices` (or `vertex_index`), polygons fan-triangulated, and an
//! optional per-corner `texcoord` list. Other elements and properties are skipped.
//!
//! The header's counts are checked before the body is read: against [`crate::MeshLimits`] and
//! against the bytes the file has left (every record takes at least its scalars' bytes, or in
//! ascii a character and a separator per value), so `element vertex 4000000000` in a 190-byte file
//! is refused rather than looped over; list lengths likewise. Only the vertex properties that are
//! used are kept, in one flat array.

use nalgebra::Vector3;

use super::{Context, TextureCache, invalid, texture_name};
use crate::RenderError;
use crate::scene::{Material, MeshBuilder};

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// The scale that maps this type's colour values to 0..1.
    fn color_scale(self) -> f64 {
        match self {
            Self::U8 | Self::I8 => 255.0,
            Self::U16 | Self::I16 => 65535.0,
            _ => 1.0,
        }
    }
}

#[derive(Clone, Debug)]
enum Property {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    LittleEndian,
    BigEndian,
}

/// Reads values of the body, ascii or binary.
struct Body<'a> {
    format: Format,
    bytes: &'a [u8],
    pos: usize,
}

impl Body<'_> {
    fn value(&mut self, ty: Scalar) -> Result<f64, String> {
        if self.format == Format::Ascii {
            while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            let start = self.pos;
            while self.pos < self.bytes.len() && !self.bytes[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            if start == self.pos {
                return Err("unexpected end of data".into());
            }
            let token = std::str::from_utf8(&self.bytes[start..self.pos])
                .map_err(|_| "non-ascii data".to_string())?;
            return token
                .parse::<f64>()
                .map_err(|_| format!("{token:?} is not a number"));
        }
        let n = ty.size();
        let Some(raw) = self.bytes.get(self.pos..self.pos + n) else {
            return Err("unexpected end of data".into());
        };
        self.pos += n;
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(raw);
        if self.format == Format::BigEndian {
            b[..n].reverse();
        }
        Ok(match ty {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(b),
        })
    }
}

const COLOR_NAMES: [[&str; 3]; 3] = [
    ["red", "green", "blue"],
    ["r", "g", "b"],
    ["diffuse_red", "diffuse_green", "diffuse_blue"],
];
const UV_NAMES: [[&str; 2]; 4] = [
    ["u", "v"],
    ["s", "t"],
    ["texture_u", "texture_v"],
    ["texture_s", "texture_t"],
];

pub(super) fn load(cx: &Context) -> Result<MeshBuilder, RenderError> {
    let path = cx.mesh();
    let limits = cx.limits();
    let bytes = cx.read_mesh()?;
    let bad = |m: String| invalid(path, format!("PLY: {m}"));
    // Header.
    let header_end = bytes.len().min(limits.max_header_bytes);
    let mut pos = 0;
    let mut lines = Vec::new();
    loop {
        let Some(end) = bytes[pos..header_end].iter().position(|&b| b == b'\n') else {
            if header_end < bytes.len() {
                return Err(cx.too_large(format!(
                    "the PLY header is longer than the limit of {} bytes",
                    limits.max_header_bytes
                )));
            }
            return Err(bad("no end_header line".into()));
        };
        let line = String::from_utf8_lossy(&bytes[pos..pos + end])
            .trim()
            .to_string();
        pos += end + 1;
        if line == "end_header" {
            break;
        }
        lines.push(line);
    }
    if lines.first().map(String::as_str) != Some("ply") {
        return Err(bad("the file does not start with \"ply\"".into()));
    }
    let mut format = None;
    let mut texture_file = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in &lines[1..] {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, _version] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::LittleEndian,
                    "binary_big_endian" => Format::BigEndian,
                    other => return Err(bad(format!("unknown format {other:?}"))),
                })
            }
            ["comment", "TextureFile", name @ ..] if !name.is_empty() => {
                texture_file = Some(name.join(" "))
            }
            ["comment", ..] | ["obj_info", ..] | [] => {}
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| bad(format!("bad element count {count:?}")))?,
                properties: Vec::new(),
            }),
            ["property", "list", count, item, name] => {
                let (Some(c), Some(i)) = (Scalar::parse(count), Scalar::parse(item)) else {
                    return Err(bad(format!("bad list property {line:?}")));
                };
                elements
                    .last_mut()
                    .ok_or_else(|| bad("property before element".into()))?
                    .properties
                    .push(Property::List(name.to_string(), c, i));
            }
            ["property", ty, name] => {
                let ty = Scalar::parse(ty).ok_or_else(|| bad(format!("bad property {line:?}")))?;
                elements
                    .last_mut()
                    .ok_or_else(|| bad("property before element".into()))?
                    .properties
                    .push(Property::Scalar(name.to_string(), ty));
            }
            _ => return Err(bad(format!("unexpected header line {line:?}"))),
        }
    }
    let format = format.ok_or_else(|| bad("no format line".into()))?;
    for name in ["vertex", "face"] {
        if elements.iter().filter(|e| e.name == name).count() > 1 {
            return Err(bad(format!("several {name} elements")));
        }
    }
    let vertex_element = elements.iter().find(|e| e.name == "vertex");
    let vertex_props: Vec<(String, Scalar)> = vertex_element
        .map(|e| {
            e.properties
                .iter()
                .filter_map(|p| match p {
                    Property::Scalar(n, t) => Some((n.clone(), *t)),
                    Property::List(..) => None,
                })
                .collect()
        })
        .unwrap_or_default();
    let find = |name: &str| vertex_props.iter().position(|(n, _)| n == name);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err(bad("vertex element without x, y, z".into()));
    };
    let color = COLOR_NAMES.iter().find_map(|names| {
        let idx = names.map(find);
        match idx {
            [Some(r), Some(g), Some(b)] => Some([r, g, b]),
            _ => None,
        }
    });
    let uv = UV_NAMES.iter().find_map(|names| match names.map(find) {
        [Some(u), Some(v)] => Some([u, v]),
        _ => None,
    });
    // The counts the header declares, against the limits and the bytes the file has left: every
    // record takes at least its scalars' bytes (binary) or one character and a separator per
    // value (ascii), so a count the file cannot hold is refused before anything is allocated.
    let body_len = (bytes.len() - pos) as u128;
    let mut needed: u128 = 0;
    for element in &elements {
        let cap = match element.name.as_str() {
            "vertex" => limits.max_vertices,
            "face" => limits.max_triangles,
            _ => usize::MAX,
        };
        if element.count > cap {
            return Err(cx.too_large(format!(
                "element {} declares {} items, more than the limit of {cap}",
                element.name, element.count
            )));
        }
        let record: usize = match format {
            Format::Ascii => 2 * element.properties.len(),
            _ => element
                .properties
                .iter()
                .map(|p| match p {
                    Property::Scalar(_, t) | Property::List(_, t, _) => t.size(),
                })
                .sum(),
        };
        needed += element.count as u128 * record.max(1) as u128;
    }
    let slack = u128::from(format == Format::Ascii);
    if needed > body_len + slack {
        return Err(bad(format!(
            "the header declares at least {needed} bytes of data, the file holds {body_len}"
        )));
    }

    let mut body = Body {
        format,
        bytes: &bytes,
        pos,
    };
    // Vertices as rows of `x y z [r g b] [u v]`; faces as corner lists with their ends.
    let mut columns = vec![ix, iy, iz];
    columns.extend(color.iter().flatten());
    columns.extend(uv.iter().flatten());
    let width = columns.len();
    let vertex_count = vertex_element.map_or(0, |e| e.count);
    let mut vertices: Vec<f64> = Vec::with_capacity(vertex_count * width);
    let mut corners: Vec<u32> = Vec::new();
    let mut corner_ends: Vec<usize> = Vec::new();
    let mut texcoords: Vec<f32> = Vec::new();
    let mut texcoord_ends: Vec<usize> = Vec::new();
    let (mut triangles, mut extra_vertices) = (0usize, 0usize);
    let mut scalars = Vec::with_capacity(vertex_props.len());
    for element in &elements {
        let is_vertex = element.name == "vertex";
        let is_face = element.name == "face";
        for row in 0..element.count {
            let at = |e: String| bad(format!("{} {row}: {e}", element.name));
            scalars.clear();
            let face_start = (corners.len(), texcoords.len());
            for p in &element.properties {
                match p {
                    Property::Scalar(_, ty) => scalars.push(body.value(*ty).map_err(at)?),
                    Property::List(name, count_ty, item_ty) => {
                        let n = body.value(*count_ty).map_err(at)?;
                        if !(0.0..=limits.max_list_len as f64).contains(&n) || n.fract() != 0.0 {
                            return Err(at(format!("bad list length {n}")));
                        }
                        let n = n as usize;
                        let left = bytes.len() - body.pos;
                        let fits = match format {
                            Format::Ascii => n <= left / 2 + 1,
                            _ => n.saturating_mul(item_ty.size()) <= left,
                        };
                        if !fits {
                            return Err(at(format!(
                                "a list of {n} items is longer than the rest of the file"
                            )));
                        }
                        let vertex_indices = name == "vertex_indices" || name == "vertex_index";
                        for _ in 0..n {
                            let v = body.value(*item_ty).map_err(at)?;
                            if is_face && vertex_indices {
                                if !(v >= 0.0 && v < u32::MAX as f64) {
                                    return Err(bad(format!("face {row}: bad vertex index {v}")));
                                }
                                corners.push(v as u32);
                            } else if is_face && name == "texcoord" {
                                texcoords.push(v as f32);
                            }
                        }
                    }
                }
            }
            if is_vertex {
                vertices.extend(columns.iter().map(|&c| scalars[c]));
            } else if is_face {
                let n = corners.len() - face_start.0;
                let t = texcoords.len() - face_start.1;
                triangles = triangles.saturating_add(n.saturating_sub(2));
                if t == 2 * n {
                    extra_vertices = extra_vertices.saturating_add(n);
                }
                if triangles > limits.max_triangles {
                    return Err(cx.too_large(format!(
                        "more than the limit of {} triangles",
                        limits.max_triangles
                    )));
                }
                corner_ends.push(corners.len());
                texcoord_ends.push(texcoords.len());
            }
        }
    }

    let mut builder = MeshBuilder::new();
    let n = vertices.len() / width.max(1);
    cx.reserve(&builder, n.saturating_add(extra_vertices), triangles)?;
    let mut textures = TextureCache::new(cx);
    let texture = match &texture_file {
        Some(name) => textures.named(
            texture_name(name),
            || "the TextureFile".into(),
            &mut builder,
        )?,
        None => None,
    };
    let material = match (texture, &texture_file, color) {
        (Some(t), _, _) => Material::textured("ply", t),
        (None, Some(_), _) => Material::colored("ply", Material::GREY),
        (None, None, Some(_)) => Material::colored("ply", [1.0; 3]),
        (None, None, None) => Material::colored("ply", Material::GREY),
    };
    let material = builder.add_material(material);
    // Column offsets in a vertex row.
    let scales = color.map(|c| c.map(|i| vertex_props[i].1.color_scale()));
    let vertex_color = |v: &[f64]| scales.map(|s| [0, 1, 2].map(|k| (v[3 + k] / s[k]) as f32));
    let uv_at = 3 + if color.is_some() { 3 } else { 0 };
    for v in vertices.chunks_exact(width) {
        let uv = uv.map(|_| [v[uv_at] as f32, 1.0 - v[uv_at + 1] as f32]);
        builder.add_vertex(Vector3::new(v[0], v[1], v[2]), uv, vertex_color(v));
    }
    let (mut corner_start, mut texcoord_start) = (0, 0);
    for (row, (&corner_end, &texcoord_end)) in corner_ends.iter().zip(&texcoord_ends).enumerate() {
        let face = &corners[corner_start..corner_end];
        let face_texcoords = &texcoords[texcoord_start..texcoord_end];
        (corner_start, texcoord_start) = (corner_end, texcoord_end);
        if let Some(&bad_index) = face.iter().find(|&&i| i as usize >= n) {
            return Err(bad(format!(
                "face {row}: vertex index {bad_index} out of range ({n} vertices)"
            )));
        }
        // Per-corner texture coordinates: give this face its own vertices.
        let own: Vec<u32>;
        let face = if face_texcoords.len() == 2 * face.len() && !face.is_empty() {
            own = face
                .iter()
                .enumerate()
                .map(|(k, &i)| {
                    let v = &vertices[i as usize * width..(i as usize + 1) * width];
                    builder.add_vertex(
                        Vector3::new(v[0], v[1], v[2]),
                        Some([face_texcoords[2 * k], 1.0 - face_texcoords[2 * k + 1]]),
                        vertex_color(v),
                    )
                })
                .collect();
            &own[..]
        } else {
            face
        };
        for k in 2..face.len() {
            builder.add_triangle([face[0], face[k - 1], face[k]], material);
        }
    }
    Ok(builder)
}
