//! Posed-image datasets, the way users bring them: COLMAP text models, Cambridge Landmarks
//! `dataset_*.txt` files and 7-Scenes sequences, read into one [`Dataset`] in squeezepose's pose
//! convention (camera-to-world, see `squeezepose_geom`), and written back out.
//!
//! [`load`] detects the format of a path ([`detect`]), parses it, validates every row and resolves
//! every image file. Bad rows are collected with their file and line; by default any bad row fails the
//! whole load (nothing is imported), with [`LoadOptions::skip_bad`] they are dropped and listed in
//! [`Dataset::skipped`].
//!
//! [`archive`] unpacks an uploaded dataset archive (tar, tar.gz, zip) safely into a folder.
//!
//! Datasets are untrusted input: every bound on them (archive entries and bytes, line lengths, row
//! counts, name lengths, camera sizes) is in [`limits`]. An image name from a pose file is a
//! relative path without `..` that is looked up only inside the dataset's image folders, and no
//! symbolic link is followed on the way (see [`LoadOptions`]).

pub mod archive;
pub mod cambridge;
pub mod colmap;
mod detect;
mod error;
pub mod limits;
pub mod seven_scenes;
mod text;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use squeezepose_geom::{Camera, Pose};

pub use detect::{Format, detect};
pub use error::{BadRow, DatasetError};
pub use limits::ReadLimits;

/// Quaternions whose norm is off by more than this are rejected; within it they are renormalized
/// with a warning.
pub const QUATERNION_TOLERANCE: f64 = 1e-3;

/// One image with its pose.
#[derive(Clone, Debug, PartialEq)]
pub struct PosedImage {
    /// The image's name as the dataset spells it (a relative path, kept on conversion).
    pub name: String,
    /// Key into [`Dataset::cameras`].
    pub camera_id: u32,
    /// Camera-to-world pose.
    pub pose: Pose,
    /// The resolved image file (absolute or relative to the working directory); `None` when the
    /// load did not look for image files.
    pub path: Option<PathBuf>,
}

/// A set of posed images and the cameras that took them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    /// Cameras by id. Empty when the source had no intrinsics (a Cambridge file alone).
    pub cameras: BTreeMap<u32, Camera>,
    /// Images in file order.
    pub images: Vec<PosedImage>,
    /// Rows dropped by [`LoadOptions::skip_bad`].
    pub skipped: Vec<BadRow>,
    /// Non-fatal findings (renormalized quaternions, assumed intrinsics).
    pub warnings: Vec<String>,
}

/// How to load a dataset.
///
/// Image names are resolved only inside the image folders of the dataset: [`LoadOptions::image_root`],
/// the folder of the pose file, its `images/` folder, and for COLMAP's `project/sparse` and
/// `project/sparse/N` layouts `project/images`. A name that is absolute, has a `..`, or is over the
/// name limits is a bad row, and so is a name that leads through a symbolic link inside those
/// folders (the folders themselves may be links): nothing outside the dataset is opened or even
/// looked at.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Intrinsics to use instead of (or for lack of) the dataset's own.
    pub camera: Option<Camera>,
    /// Drop bad rows (listed in [`Dataset::skipped`]) instead of failing.
    pub skip_bad: bool,
    /// Resolve every image file and treat a missing one as a bad row.
    pub require_images: bool,
    /// An extra folder to look for images in (tried first).
    pub image_root: Option<PathBuf>,
    /// Bounds on what the files may make the readers hold.
    pub limits: ReadLimits,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            camera: None,
            skip_bad: false,
            require_images: true,
            image_root: None,
            limits: ReadLimits::default(),
        }
    }
}

impl Dataset {
    /// The camera of an image, if the dataset has intrinsics for it.
    pub fn camera_of(&self, image: &PosedImage) -> Option<&Camera> {
        self.cameras.get(&image.camera_id)
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// Whether the dataset has no images.
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }
}

/// Loads the dataset at `path`, detecting its format.
pub fn load(path: &Path, opts: &LoadOptions) -> Result<Dataset, DatasetError> {
    match detect(path)? {
        (Format::Colmap, dir) => colmap::read(&dir, opts),
        (Format::Cambridge, file) => cambridge::read(&file, opts),
        (Format::SevenScenes, dir) => seven_scenes::read(&dir, opts),
    }
}

/// Collects bad rows while parsing and applies the skip-or-fail policy at the end.
#[derive(Debug)]
pub(crate) struct RowCheck {
    bad: Vec<BadRow>,
    names: HashSet<String>,
    max_bad: usize,
}

impl RowCheck {
    pub(crate) fn new(limits: &ReadLimits) -> Self {
        Self {
            bad: Vec::new(),
            names: HashSet::new(),
            max_bad: limits.max_bad_rows,
        }
    }

    /// [`DatasetError::TooLarge`] once more than [`ReadLimits::max_bad_rows`] rows are bad: the
    /// read stops there (a file of nothing but bad rows must not be read, and listed, to its end).
    pub(crate) fn within_limit(&self, file: &Path) -> Result<(), DatasetError> {
        if self.bad.len() > self.max_bad {
            let first = self
                .bad
                .first()
                .map(ToString::to_string)
                .unwrap_or_default();
            return Err(DatasetError::TooLarge {
                path: file.to_path_buf(),
                message: format!("more than {} bad rows; the first: {first}", self.max_bad),
            });
        }
        Ok(())
    }

    pub(crate) fn bad(&mut self, file: &Path, line: usize, message: impl Into<String>) {
        self.bad.push(BadRow {
            file: file.to_path_buf(),
            line,
            message: message.into(),
        });
    }

    /// Records a name; false (and a bad row) when it was seen before.
    pub(crate) fn unique_name(&mut self, file: &Path, line: usize, name: &str) -> bool {
        if self.names.insert(name.to_string()) {
            true
        } else {
            self.bad(file, line, format!("duplicate image name {name:?}"));
            false
        }
    }

    pub(crate) fn finish(
        self,
        mut dataset: Dataset,
        opts: &LoadOptions,
    ) -> Result<Dataset, DatasetError> {
        if self.bad.is_empty() {
            return Ok(dataset);
        }
        if opts.skip_bad {
            for row in &self.bad {
                tracing::warn!(file = %row.file.display(), line = row.line, "skipped bad row: {}", row.message);
            }
            dataset.skipped = self.bad;
            Ok(dataset)
        } else {
            Err(DatasetError::BadRows(self.bad))
        }
    }
}

/// Checks an image name from a pose file: a safe relative path ([`is_safe_relative_name`]) within
/// the name limits and without control characters.
pub(crate) fn check_image_name(name: &str, limits: &ReadLimits) -> Result<(), String> {
    if name.len() > limits.max_name_bytes {
        return Err(format!(
            "image name is {} bytes long, more than the {} accepted",
            name.len(),
            limits.max_name_bytes
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(format!("image name {name:?} has control characters in it"));
    }
    if !is_safe_relative_name(name) {
        return Err(format!(
            "image name {name:?} is not a relative path inside the dataset (absolute, or with ..)"
        ));
    }
    let depth = Path::new(name).components().count();
    if depth > limits.max_name_depth {
        return Err(format!(
            "image name {name:?} is {depth} levels deep, more than the {} accepted",
            limits.max_name_depth
        ));
    }
    Ok(())
}

/// Where the image named `name` of a dataset whose pose file is in `dir` is: the first of the
/// image folders (see [`LoadOptions`]) that holds it as a regular file. The name is checked first
/// ([`check_image_name`]); a symbolic link on the way from the folder to the file is an error,
/// not followed.
pub(crate) fn resolve_image(
    dir: &Path,
    name: &str,
    opts: &LoadOptions,
) -> Result<Option<PathBuf>, String> {
    check_image_name(name, &opts.limits)?;
    let mut folders = Vec::new();
    if let Some(root) = &opts.image_root {
        folders.push(root.clone());
    }
    folders.push(dir.to_path_buf());
    folders.push(dir.join("images"));
    // COLMAP keeps `project/images` beside `project/sparse` (one model) or `project/sparse/N`.
    let is_sparse = |p: &Path| p.file_name().is_some_and(|n| n == "sparse");
    if is_sparse(dir)
        && let Some(project) = dir.parent()
    {
        folders.push(project.join("images"));
    }
    if let Some(sparse) = dir.parent()
        && is_sparse(sparse)
        && let Some(project) = sparse.parent()
    {
        folders.push(project.join("images"));
    }
    for folder in folders {
        if let Some(path) = file_inside(&folder, name)? {
            return Ok(Some(path));
        }
    }
    Ok(None)
}

/// `folder/name` when it is a regular file reached without a symbolic link below `folder`; `None`
/// when it is not there. `name` is a checked relative name.
pub(crate) fn file_inside(folder: &Path, name: &str) -> Result<Option<PathBuf>, String> {
    let mut path = folder.to_path_buf();
    let mut meta = None;
    for c in Path::new(name).components() {
        path.push(c);
        match std::fs::symlink_metadata(&path) {
            Ok(m) if m.file_type().is_symlink() => {
                return Err(format!(
                    "image {name:?} is (or is under) a symbolic link; links are not followed"
                ));
            }
            Ok(m) => meta = Some(m),
            Err(_) => return Ok(None),
        }
    }
    Ok(meta.filter(|m| m.is_file()).map(|_| path))
}

/// Whether an image name is a safe relative path (no `..`, not absolute), so writing it under an
/// output folder stays inside that folder.
pub fn is_safe_relative_name(name: &str) -> bool {
    let p = Path::new(name);
    !name.is_empty()
        && !p.is_absolute()
        && !name.starts_with('\\')
        && p.components()
            .all(|c| matches!(c, std::path::Component::Normal(_)))
}

/// Parses whitespace-separated floats, naming the field that failed.
pub(crate) fn parse_floats(tokens: &[&str], fields: &[&str]) -> Result<Vec<f64>, String> {
    tokens
        .iter()
        .zip(fields)
        .map(|(t, f)| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(format!("{f} is not finite ({t})")),
            Err(_) => Err(format!("{f} is not a number ({t:?})")),
        })
        .collect()
}

/// Copies (hard-linking where possible) every image of `dataset` under `out_dir`, keeping names.
pub fn copy_images(dataset: &Dataset, out_dir: &Path) -> Result<(), DatasetError> {
    for image in &dataset.images {
        let Some(src) = &image.path else {
            return Err(DatasetError::Invalid {
                path: out_dir.to_path_buf(),
                message: format!("image {:?} has no resolved file to copy", image.name),
            });
        };
        if !is_safe_relative_name(&image.name) {
            return Err(DatasetError::Invalid {
                path: src.clone(),
                message: format!("image name {:?} would escape the output folder", image.name),
            });
        }
        let dst = out_dir.join(&image.name);
        if let Some(parent) = dst.parent() {
            std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
        }
        if dst.exists() {
            std::fs::remove_file(&dst).map_err(|e| DatasetError::io(&dst, e))?;
        }
        if std::fs::hard_link(src, &dst).is_err() {
            std::fs::copy(src, &dst).map_err(|e| DatasetError::io(&dst, e))?;
        }
    }
    Ok(())
}

/// Writes `contents` to `path` atomically (a temporary file beside it, then a rename), so a failed
/// write never leaves a half-written model.
pub(crate) fn write_atomic(path: &Path, contents: &str) -> Result<(), DatasetError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("out"),
        std::process::id()
    ));
    std::fs::write(&tmp, contents).map_err(|e| DatasetError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| DatasetError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safe_names() {
        assert!(is_safe_relative_name("a.png"));
        assert!(is_safe_relative_name("seq1/frame00001.png"));
        assert!(!is_safe_relative_name("../a.png"));
        assert!(!is_safe_relative_name("/etc/passwd"));
        assert!(!is_safe_relative_name("a/../../b.png"));
        assert!(!is_safe_relative_name(""));
    }
}

/// Reads a `--camera` argument: either `fx,fy,cx,cy,width,height` or a dataset whose first camera is
/// taken.
pub fn camera_from_arg(arg: &str) -> Result<Camera, DatasetError> {
    if !Path::new(arg).exists() && arg.contains(',') {
        return Camera::parse_intrinsics(arg)
            .map_err(|e| DatasetError::invalid(Path::new(arg), e.to_string()));
    }
    let opts = LoadOptions {
        require_images: false,
        ..LoadOptions::default()
    };
    let dataset = load(Path::new(arg), &opts)?;
    dataset.cameras.values().next().copied().ok_or_else(|| {
        DatasetError::invalid(Path::new(arg), "the dataset has no camera intrinsics")
    })
}

/// Summary statistics of a dataset, as `dataset info` prints them.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Number of images.
    pub images: usize,
    /// Number of cameras.
    pub cameras: usize,
    /// Per-axis minimum of the camera centres.
    pub position_min: [f64; 3],
    /// Per-axis maximum of the camera centres.
    pub position_max: [f64; 3],
    /// Lowest and highest camera (world z).
    pub altitude_range: [f64; 2],
    /// Smallest and largest pitch of the optical axis below the horizon, degrees (90 = nadir).
    pub pitch_range_deg: [f64; 2],
}

impl Dataset {
    /// Extent, altitude and pitch ranges of the cameras; `None` when there are no images.
    pub fn summary(&self) -> Option<Summary> {
        let first = self.images.first()?;
        let mut min = first.pose.position;
        let mut max = first.pose.position;
        let mut pitch = [f64::INFINITY, f64::NEG_INFINITY];
        for image in &self.images {
            min = min.inf(&image.pose.position);
            max = max.sup(&image.pose.position);
            let p = image.pose.pitch_below_horizon_deg();
            pitch = [pitch[0].min(p), pitch[1].max(p)];
        }
        Some(Summary {
            images: self.images.len(),
            cameras: self.cameras.len(),
            position_min: min.into(),
            position_max: max.into(),
            altitude_range: [min.z, max.z],
            pitch_range_deg: pitch,
        })
    }
}
