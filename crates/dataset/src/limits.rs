//! Every bound this crate puts on untrusted input, in one place: what an uploaded archive may unpack
//! to ([`ArchiveLimits`], re-exported as `archive::Limits`) and what a dataset's text files may make
//! the readers hold ([`ReadLimits`], in [`crate::LoadOptions::limits`]).
//!
//! The defaults are far above any real dataset (the numbers in the field docs say why) and low
//! enough that a hostile file fails fast, with an error naming the limit, instead of filling the
//! memory or the disk. Sizes are always counted on the bytes actually read or written, never taken
//! from a size a header declares (a header may lie); a declared size over a limit only makes the
//! refusal earlier.

/// Bounds on what one archive may unpack to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArchiveLimits {
    /// Entries (files, folders, and the headers that describe them), default 100 000.
    pub max_entries: usize,
    /// Bytes written, all files together, default 4 GiB.
    pub max_bytes: u64,
    /// Bytes written for one file, default 1 GiB (a COLMAP `images.txt` with every keypoint of
    /// 100 000 images stays under it).
    pub max_entry_bytes: u64,
    /// Bytes of an entry's path, default 1024 (the longest image name the API stores is 512).
    pub max_name_bytes: usize,
    /// Bytes of one component of an entry's path, default 255 (`NAME_MAX` of Linux file systems:
    /// a longer name would fail as a local write error instead of a refusal).
    pub max_component_bytes: usize,
    /// Folders an entry's path may go down, default 32.
    pub max_depth: usize,
    /// Bytes of the headers read between two entries (tar: GNU long names, pax records, which the
    /// `tar` crate holds in memory whole), default 1 MiB.
    pub max_header_bytes: u64,
    /// How many times its own size an archive may unpack to, default 100 (a decompression bomb
    /// unpacks to a thousand times its size; images do not compress, and pose files a few times).
    pub max_expansion: u64,
    /// …except that any archive may unpack to this many bytes, default 64 MiB.
    pub expansion_floor: u64,
}

impl ArchiveLimits {
    /// The bytes an archive of `size` bytes may unpack to: [`Self::max_bytes`], bounded by
    /// [`Self::max_expansion`] times `size` (but never below [`Self::expansion_floor`]).
    pub fn unpack_budget(&self, size: u64) -> u64 {
        self.max_bytes.min(
            size.saturating_mul(self.max_expansion)
                .max(self.expansion_floor),
        )
    }
}

impl Default for ArchiveLimits {
    fn default() -> Self {
        Self {
            max_entries: 100_000,
            max_bytes: 4 << 30,
            max_entry_bytes: 1 << 30,
            max_name_bytes: 1024,
            max_component_bytes: 255,
            max_depth: 32,
            max_header_bytes: 1 << 20,
            max_expansion: 100,
            expansion_floor: 64 << 20,
        }
    }
}

/// Bounds on what a dataset's text files (COLMAP `cameras.txt` / `images.txt`, Cambridge
/// `dataset_*.txt`, 7-Scenes `frame-*.pose.txt`) may make the readers hold. Files are read line by
/// line; nothing holds a whole file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLimits {
    /// Bytes of one line, default 64 KiB (a pose or camera row is under 1 KiB).
    pub max_line_bytes: usize,
    /// Bytes of one COLMAP `POINTS2D[]` line, which is skipped without being held, default 16 MiB
    /// (about 500 000 keypoints; COLMAP extracts at most 8192 per image by default).
    pub max_points_line_bytes: u64,
    /// Bytes of one 7-Scenes pose file (a 4×4 matrix), default 64 KiB.
    pub max_pose_file_bytes: u64,
    /// Images of one dataset (rows, good or bad), default 1 000 000.
    pub max_images: usize,
    /// Cameras of one `cameras.txt`, default 1 000 000 (one per image at most).
    pub max_cameras: usize,
    /// Parameters of one camera row, default 16 (COLMAP's models take at most 12).
    pub max_camera_params: usize,
    /// Pixels of a camera's image size, default 2²⁶: `squeezepose_model::preprocess::MAX_PIXELS`,
    /// over which no image of that camera could be decoded.
    pub max_camera_pixels: u64,
    /// Bad rows collected before the read stops, default 10 000.
    pub max_bad_rows: usize,
    /// Bytes of an image name, default 512 (what the API stores).
    pub max_name_bytes: usize,
    /// Folders an image name may go down, default 32.
    pub max_name_depth: usize,
}

impl Default for ReadLimits {
    fn default() -> Self {
        Self {
            max_line_bytes: 64 << 10,
            max_points_line_bytes: 16 << 20,
            max_pose_file_bytes: 64 << 10,
            max_images: 1_000_000,
            max_cameras: 1_000_000,
            max_camera_params: 16,
            max_camera_pixels: 1 << 26,
            max_bad_rows: 10_000,
            max_name_bytes: 512,
            max_name_depth: 32,
        }
    }
}
