//! PLY (ascii, binary_little_endian, binary_big_endian): `vertex` with `x y z`, optional colours
//! (`red green blue` / `r g b` / `diffuse_*`, integers scaled by their type's maximum, floats as
//! 0..1), optional texture coordinates (`u v`, `s t`, `texture_u texture_v`, `texture_s texture_t`)
//! with the texture named by a `comment TextureFile NAME` line (MeshLab's convention, `v = 0` at the
//! bottom row); `face` with `vertex_indices` (or `vertex_index`), polygons fan-triangulated, and an
//! optional per-corner `texcoord` list. Other elements and properties are skipped.

use std::path::Path;

use nalgebra::Vector3;

use super::{LoadOptions, TextureCache, invalid, texture_path};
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

pub(super) fn load(path: &Path, options: &LoadOptions) -> Result<MeshBuilder, RenderError> {
    let bytes = std::fs::read(path).map_err(|source| RenderError::Io {
        path: path.to_owned(),
        source,
    })?;
    let bad = |m: String| invalid(path, format!("PLY: {m}"));
    // Header.
    let mut pos = 0;
    let mut lines = Vec::new();
    loop {
        let Some(end) = bytes[pos..].iter().position(|&b| b == b'\n') else {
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
    let mut body = Body {
        format,
        bytes: &bytes,
        pos,
    };

    let mut vertices: Vec<Vec<f64>> = Vec::new();
    let mut vertex_props: Vec<(String, Scalar)> = Vec::new();
    let mut faces: Vec<(Vec<u32>, Vec<f32>)> = Vec::new();
    for element in &elements {
        let is_vertex = element.name == "vertex";
        let is_face = element.name == "face";
        if is_vertex {
            vertex_props = element
                .properties
                .iter()
                .filter_map(|p| match p {
                    Property::Scalar(n, t) => Some((n.clone(), *t)),
                    Property::List(..) => None,
                })
                .collect();
        }
        for row in 0..element.count {
            let mut scalars = Vec::new();
            let mut face = (Vec::new(), Vec::new());
            for p in &element.properties {
                match p {
                    Property::Scalar(_, ty) => scalars.push(
                        body.value(*ty)
                            .map_err(|e| bad(format!("{} {row}: {e}", element.name)))?,
                    ),
                    Property::List(name, count_ty, item_ty) => {
                        let n = body
                            .value(*count_ty)
                            .map_err(|e| bad(format!("{} {row}: {e}", element.name)))?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(bad(format!(
                                "{} {row}: bad list length {n}",
                                element.name
                            )));
                        }
                        for _ in 0..n as usize {
                            let v = body
                                .value(*item_ty)
                                .map_err(|e| bad(format!("{} {row}: {e}", element.name)))?;
                            if is_face && (name == "vertex_indices" || name == "vertex_index") {
                                if !(v >= 0.0 && v < u32::MAX as f64) {
                                    return Err(bad(format!("face {row}: bad vertex index {v}")));
                                }
                                face.0.push(v as u32);
                            } else if is_face && name == "texcoord" {
                                face.1.push(v as f32);
                            }
                        }
                    }
                }
            }
            if is_vertex {
                vertices.push(scalars);
            } else if is_face {
                faces.push(face);
            }
        }
    }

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

    let mut builder = MeshBuilder::new();
    let mut textures = TextureCache::new(path, options);
    let texture = match &texture_file {
        Some(name) => textures.file(&texture_path(path, name), &mut builder)?,
        None => None,
    };
    let material = match (texture, &texture_file, color) {
        (Some(t), _, _) => Material::textured("ply", t),
        (None, Some(_), _) => Material::colored("ply", Material::GREY),
        (None, None, Some(_)) => Material::colored("ply", [1.0; 3]),
        (None, None, None) => Material::colored("ply", Material::GREY),
    };
    let material = builder.add_material(material);
    let n = vertices.len();
    for v in &vertices {
        let color = color.map(|c| c.map(|i| (v[i] / vertex_props[i].1.color_scale()) as f32));
        let uv = uv.map(|[u, t]| [v[u] as f32, 1.0 - v[t] as f32]);
        builder.add_vertex(Vector3::new(v[ix], v[iy], v[iz]), uv, color);
    }
    for (row, (corners, texcoords)) in faces.iter().enumerate() {
        if let Some(&bad_index) = corners.iter().find(|&&i| i as usize >= n) {
            return Err(bad(format!(
                "face {row}: vertex index {bad_index} out of range ({n} vertices)"
            )));
        }
        // Per-corner texture coordinates: give this face its own vertices.
        let corners: Vec<u32> = if texcoords.len() == 2 * corners.len() && !corners.is_empty() {
            corners
                .iter()
                .enumerate()
                .map(|(k, &i)| {
                    let v = &vertices[i as usize];
                    let color =
                        color.map(|c| c.map(|j| (v[j] / vertex_props[j].1.color_scale()) as f32));
                    builder.add_vertex(
                        Vector3::new(v[ix], v[iy], v[iz]),
                        Some([texcoords[2 * k], 1.0 - texcoords[2 * k + 1]]),
                        color,
                    )
                })
                .collect()
        } else {
            corners.clone()
        };
        for k in 2..corners.len() {
            builder.add_triangle([corners[0], corners[k - 1], corners[k]], material);
        }
    }
    Ok(builder)
}
