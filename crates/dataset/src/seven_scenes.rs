//! 7-Scenes: a sequence folder of `frame-NNNNNN.color.png` images with `frame-NNNNNN.pose.txt` 4×4
//! camera-to-world matrices (metres), or a scene folder of `seq-*` sequence folders. The intrinsics come
//! from a `cameras.txt` in the folder, from [`LoadOptions::camera`], or else the dataset's published
//! Kinect values (fx = fy = 585, cx = 320, cy = 240, 640×480), with a warning.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use squeezepose_geom::{Camera, Pose};

use crate::{
    Dataset, DatasetError, LoadOptions, PosedImage, RowCheck, colmap, file_inside, parse_floats,
    text, write_atomic,
};

/// What is wrong with a file, without its path (the bad row names it).
fn error_reason(e: &DatasetError) -> String {
    match e {
        DatasetError::Io { source, .. } => source.to_string(),
        DatasetError::Invalid { message, .. } | DatasetError::TooLarge { message, .. } => {
            message.clone()
        }
        other => other.to_string(),
    }
}

/// The intrinsics published with 7-Scenes.
pub fn default_camera() -> Camera {
    Camera::pinhole(585.0, 585.0, 320.0, 240.0, 640, 480)
}

/// The sorted `frame-*.pose.txt` files directly in `dir` (links included: reading refuses them).
pub(crate) fn pose_files(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| DatasetError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("frame-") && n.ends_with(".pose.txt"))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// The sorted `seq-*` sub-folders of a scene folder that hold frames (a link to a folder is not
/// one: it may lead out of the dataset).
pub(crate) fn sequences(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut seqs = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let p = entry.map_err(|e| DatasetError::io(dir, e))?.path();
        let is_seq = p
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("seq"));
        let is_dir = std::fs::symlink_metadata(&p).is_ok_and(|m| m.is_dir());
        if is_seq && is_dir && !pose_files(&p)?.is_empty() {
            seqs.push(p);
        }
    }
    seqs.sort();
    Ok(seqs)
}

fn parse_matrix(text: &str) -> Result<Matrix4<f64>, (usize, String)> {
    let rows: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    if rows.len() != 4 {
        return Err((
            rows.last().map_or(1, |r| r.0),
            format!("expected 4 rows of 4 numbers, got {} rows", rows.len()),
        ));
    }
    let mut m = Matrix4::zeros();
    for (r, (lineno, line)) in rows.iter().enumerate() {
        let t: Vec<&str> = line.split_whitespace().collect();
        if t.len() != 4 {
            return Err((*lineno, format!("expected 4 numbers, got {}", t.len())));
        }
        let v = parse_floats(&t, &["m0", "m1", "m2", "m3"]).map_err(|e| (*lineno, e))?;
        for c in 0..4 {
            m[(r, c)] = v[c];
        }
    }
    Ok(m)
}

/// Reads a 7-Scenes sequence folder, or a scene folder of sequences (names then start `seq-XX/`).
///
/// Pose files are at most [`crate::ReadLimits::max_pose_file_bytes`] long; a pose file or a
/// `frame-*.color.png` that is a symbolic link is a bad row, never followed.
pub fn read(dir: &Path, opts: &LoadOptions) -> Result<Dataset, DatasetError> {
    let limits = &opts.limits;
    let mut dataset = Dataset::default();
    let camera = if let Some(c) = opts.camera {
        c
    } else if dir.join("cameras.txt").is_file() {
        let cams = colmap::read_cameras_within(&dir.join("cameras.txt"), limits)?;
        *cams
            .values()
            .next()
            .ok_or_else(|| DatasetError::invalid(&dir.join("cameras.txt"), "no camera in it"))?
    } else {
        dataset.warnings.push(format!(
            "{}: no cameras.txt and no --camera; assuming the 7-Scenes Kinect intrinsics (585, 585, 320, 240, 640x480)",
            dir.display()
        ));
        default_camera()
    };
    dataset.cameras.insert(1, camera);
    let direct = pose_files(dir)?;
    let groups: Vec<(String, PathBuf)> = if direct.is_empty() {
        sequences(dir)?
            .into_iter()
            .map(|s| {
                (
                    format!(
                        "{}/",
                        s.file_name().and_then(|n| n.to_str()).unwrap_or("seq")
                    ),
                    s,
                )
            })
            .collect()
    } else {
        vec![(String::new(), dir.to_path_buf())]
    };
    let mut check = RowCheck::new(limits);
    let mut frames = 0usize;
    for (prefix, seq) in groups {
        for pose_file in pose_files(&seq)? {
            check.within_limit(&pose_file)?;
            frames += 1;
            if frames > limits.max_images {
                return Err(DatasetError::TooLarge {
                    path: dir.to_path_buf(),
                    message: format!("more than {} frames", limits.max_images),
                });
            }
            let stem = pose_file
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".pose.txt"))
                .unwrap_or_default()
                .to_string();
            let text = match text::read_small(&pose_file, limits.max_pose_file_bytes) {
                Ok(t) => t,
                Err(e) => {
                    check.bad(&pose_file, 1, format!("unreadable: {}", error_reason(&e)));
                    continue;
                }
            };
            let pose = match parse_matrix(&text) {
                Ok(m) => match Pose::from_matrix4(&m) {
                    Ok(p) => p,
                    Err(e) => {
                        check.bad(&pose_file, 1, e.to_string());
                        continue;
                    }
                },
                Err((line, message)) => {
                    check.bad(&pose_file, line, message);
                    continue;
                }
            };
            let name = format!("{prefix}{stem}.color.png");
            // Beside the pose file, else under the extra root; never through a link. (The name is
            // made of a folder's and a file's names, so it is relative and has no `..`.)
            let found = file_inside(&seq, &format!("{stem}.color.png")).and_then(|p| {
                match (p, &opts.image_root) {
                    (None, Some(root)) => file_inside(root, &name),
                    (p, _) => Ok(p),
                }
            });
            let path = match found {
                Ok(path) => path,
                Err(message) => {
                    check.bad(&pose_file, 1, message);
                    continue;
                }
            };
            if opts.require_images && path.is_none() {
                check.bad(&pose_file, 1, format!("image file {name:?} not found"));
                continue;
            }
            if !check.unique_name(&pose_file, 1, &name) {
                continue;
            }
            dataset.images.push(PosedImage {
                name,
                camera_id: 1,
                pose,
                path,
            });
        }
    }
    for w in &dataset.warnings {
        tracing::warn!("{w}");
    }
    check.finish(dataset, opts)
}

/// Writes a 7-Scenes sequence: `frame-NNNNNN.pose.txt` for image i (in order) into `dir`, and a
/// `cameras.txt`. Returns the `frame-NNNNNN.color.png` name each image must be stored under.
pub fn write(dir: &Path, dataset: &Dataset) -> Result<Vec<String>, DatasetError> {
    let mut names = Vec::with_capacity(dataset.images.len());
    for (i, image) in dataset.images.iter().enumerate() {
        let m = image.pose.to_matrix4();
        let mut s = String::new();
        for r in 0..4 {
            let row: Vec<String> = (0..4).map(|c| format!("{:.10e}", m[(r, c)])).collect();
            s.push_str(&row.join("\t"));
            s.push('\n');
        }
        write_atomic(&dir.join(format!("frame-{i:06}.pose.txt")), &s)?;
        names.push(format!("frame-{i:06}.color.png"));
    }
    if let Some(camera) = dataset.cameras.values().next() {
        write_atomic(
            &dir.join("cameras.txt"),
            &colmap::cameras_txt(&[(1, *camera)].into_iter().collect()),
        )?;
    }
    Ok(names)
}
