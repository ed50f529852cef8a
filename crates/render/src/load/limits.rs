//! The bounds on the work a mesh file can ask for, in one place.
//!
//! Every limit is checked *before* the memory it guards is allocated: a file that claims four
//! billion vertices in 190 bytes, or a texture that declares itself 100 000 × 100 000 texels, is
//! refused from its header, because an allocation failure aborts the process (no `catch_unwind`
//! saves it). The defaults admit the largest scenes the service is meant for (tens of millions of
//! triangles, a few GiB of files) and nothing that would exhaust a worker's memory on its own.

/// Bounds on the size of a scene and the work of loading it.
///
/// [`MeshLimits::default`] is what uploads are loaded with; a trusted local caller with a bigger
/// machine may raise fields through [`crate::LoadPolicy::limits`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MeshLimits {
    /// Bytes of the mesh file itself (OBJ text, glTF JSON or GLB, PLY).
    pub max_mesh_bytes: u64,
    /// Bytes of one external glTF buffer file.
    pub max_buffer_bytes: u64,
    /// Bytes of one OBJ material library (`.mtl`).
    pub max_mtl_bytes: u64,
    /// Bytes of one texture file (PNG or JPEG, encoded).
    pub max_texture_file_bytes: u64,
    /// Bytes read from all files of a scene together (mesh, buffers, libraries, textures).
    pub max_total_bytes: u64,
    /// Vertices of the scene, all meshes and instances together (at most `u32::MAX`: vertex
    /// indices are 32-bit).
    pub max_vertices: usize,
    /// Triangles read, all meshes and instances together (after triangulating polygons).
    pub max_triangles: usize,
    /// Materials (all OBJ material libraries together, or a glTF's materials).
    pub max_materials: usize,
    /// Width and height of one texture, in texels (at most 65 535).
    pub max_texture_side: u32,
    /// Texels of all decoded textures together.
    pub max_texture_pixels: u64,
    /// JSON objects and arrays of a glTF document (its JSON chunk, for a GLB): parsed, each costs
    /// a few hundred bytes against the two or three of its text.
    pub max_json_values: usize,
    /// Depth of the glTF node hierarchy (a root node has depth 1).
    pub max_node_depth: usize,
    /// glTF nodes visited while walking the scene (a node reached through several parents counts
    /// each time).
    pub max_node_instances: usize,
    /// Items of one PLY list property (corners of one face).
    pub max_list_len: usize,
    /// Bytes of a PLY header.
    pub max_header_bytes: usize,
}

impl MeshLimits {
    /// 512 MiB.
    pub const MESH_BYTES: u64 = 512 << 20;
    /// 512 MiB.
    pub const BUFFER_BYTES: u64 = 512 << 20;
    /// 4 MiB.
    pub const MTL_BYTES: u64 = 4 << 20;
    /// 256 MiB.
    pub const TEXTURE_FILE_BYTES: u64 = 256 << 20;
    /// 4 GiB (what an upload's zip may unpack to).
    pub const TOTAL_BYTES: u64 = 4 << 30;
    /// 50 million.
    pub const VERTICES: usize = 50_000_000;
    /// 50 million.
    pub const TRIANGLES: usize = 50_000_000;
    /// 65 536 materials.
    pub const MATERIALS: usize = 65_536;
    /// 16 384 texels.
    pub const TEXTURE_SIDE: u32 = 16_384;
    /// 16 384² texels (about 1.4 GiB with the mip-map pyramid).
    pub const TEXTURE_PIXELS: u64 = 16_384 * 16_384;
    /// 8 million.
    pub const JSON_VALUES: usize = 8_000_000;
    /// 64 levels.
    pub const NODE_DEPTH: usize = 64;
    /// 100 000 nodes.
    pub const NODE_INSTANCES: usize = 100_000;
    /// One million items.
    pub const LIST_LEN: usize = 1_000_000;
    /// 1 MiB.
    pub const HEADER_BYTES: usize = 1 << 20;
}

impl Default for MeshLimits {
    /// The constants of [`MeshLimits`].
    fn default() -> Self {
        Self {
            max_mesh_bytes: Self::MESH_BYTES,
            max_buffer_bytes: Self::BUFFER_BYTES,
            max_mtl_bytes: Self::MTL_BYTES,
            max_texture_file_bytes: Self::TEXTURE_FILE_BYTES,
            max_total_bytes: Self::TOTAL_BYTES,
            max_vertices: Self::VERTICES,
            max_triangles: Self::TRIANGLES,
            max_materials: Self::MATERIALS,
            max_texture_side: Self::TEXTURE_SIDE,
            max_texture_pixels: Self::TEXTURE_PIXELS,
            max_json_values: Self::JSON_VALUES,
            max_node_depth: Self::NODE_DEPTH,
            max_node_instances: Self::NODE_INSTANCES,
            max_list_len: Self::LIST_LEN,
            max_header_bytes: Self::HEADER_BYTES,
        }
    }
}
