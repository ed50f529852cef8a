//! Cambridge Landmarks `dataset_*.txt`: three header lines, then `path X Y Z W P Q R` per image, where
//! `X Y Z` is the camera centre and `W P Q R` the world-to-camera rotation (NVM convention). The file
//! carries no intrinsics: they come from a `cameras.txt` beside it (its first camera) or from
//! [`LoadOptions::camera`].

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Vector3;
use squeezepose_geom::{Pose, unit_quaternion_checked};

use crate::text::Lines;
use crate::{
    Dataset, DatasetError, LoadOptions, PosedImage, QUATERNION_TOLERANCE, RowCheck, colmap,
    parse_floats, resolve_image, write_atomic,
};

/// The header Cambridge files start with.
pub const HEADER: &str =
    "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n";

fn parse_row(line: &str) -> Result<(String, Pose, bool), String> {
    let t: Vec<&str> = line.split_whitespace().collect();
    if t.len() < 8 {
        return Err(format!(
            "expected path X Y Z W P Q R, got {} fields",
            t.len()
        ));
    }
    // The path is everything before the last seven numbers (paths may contain spaces).
    let nums = &t[t.len() - 7..];
    let v = parse_floats(nums, &["X", "Y", "Z", "W", "P", "Q", "R"])?;
    let name_end = {
        let mut rest = line.trim_end();
        for _ in 0..7 {
            let start = rest.rfind(char::is_whitespace).unwrap_or(0);
            rest = rest[..start].trim_end();
        }
        rest.trim_start().to_string()
    };
    let (q_cw, renormalized) =
        unit_quaternion_checked([v[3], v[4], v[5], v[6]], QUATERNION_TOLERANCE)
            .map_err(|e| e.to_string())?;
    Ok((
        name_end,
        Pose::from_cambridge(Vector3::new(v[0], v[1], v[2]), q_cw),
        renormalized,
    ))
}

/// Reads a Cambridge `dataset_*.txt` file, line by line within [`LoadOptions::limits`].
pub fn read(file: &Path, opts: &LoadOptions) -> Result<Dataset, DatasetError> {
    let limits = &opts.limits;
    let mut lines = Lines::open(file, limits)?;
    let dir = file
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut dataset = Dataset::default();
    if let Some(camera) = opts.camera {
        dataset.cameras.insert(1, camera);
    } else if dir.join("cameras.txt").is_file() {
        let cameras = colmap::read_cameras_within(&dir.join("cameras.txt"), limits)?;
        if let Some((_, &camera)) = cameras.iter().next() {
            dataset.cameras.insert(1, camera);
        }
    } else {
        dataset.warnings.push(format!(
            "{}: no intrinsics (no cameras.txt beside it and no --camera)",
            file.display()
        ));
    }
    let mut check = RowCheck::new(limits);
    let mut rows = 0usize;
    while let Some(raw) = lines.next_text()? {
        check.within_limit(file)?;
        let lineno = lines.number;
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        let parsed = parse_row(line);
        // The first three lines are the header; a header line is any that is not a row.
        if lineno <= 3 && parsed.is_err() {
            continue;
        }
        rows += 1;
        if rows > limits.max_images {
            return Err(lines.too_large(format!("more than {} images", limits.max_images)));
        }
        match parsed {
            Ok((name, pose, renormalized)) => {
                // The name is checked (and refused) before it is looked up or remembered.
                let path = match resolve_image(dir, &name, opts) {
                    Ok(path) => path,
                    Err(message) => {
                        check.bad(file, lineno, message);
                        continue;
                    }
                };
                if !check.unique_name(file, lineno, &name) {
                    continue;
                }
                if renormalized {
                    dataset.warnings.push(format!(
                        "{}:{lineno}: quaternion renormalized",
                        file.display()
                    ));
                }
                if opts.require_images && path.is_none() {
                    check.bad(file, lineno, format!("image file {name:?} not found"));
                    continue;
                }
                dataset.images.push(PosedImage {
                    name,
                    camera_id: 1,
                    pose,
                    path,
                });
            }
            Err(message) => check.bad(file, lineno, message),
        }
    }
    for w in &dataset.warnings {
        tracing::warn!("{w}");
    }
    check.finish(dataset, opts)
}

/// Writes `file` as a Cambridge dataset file, and the intrinsics (when known) as `cameras.txt` beside
/// it so that the file reads back complete. Images must all share one camera.
pub fn write(file: &Path, dataset: &Dataset) -> Result<(), DatasetError> {
    let ids: std::collections::BTreeSet<u32> = dataset.images.iter().map(|i| i.camera_id).collect();
    if ids.len() > 1
        && ids
            .iter()
            .any(|id| dataset.cameras.get(id) != dataset.cameras.get(ids.first().unwrap_or(&0)))
    {
        return Err(DatasetError::invalid(
            file,
            "a Cambridge file has one camera for all images; this dataset has several different ones",
        ));
    }
    let mut s = String::from(HEADER);
    for image in &dataset.images {
        if image.name.chars().any(char::is_control)
            || image.name.trim() != image.name
            || image.name.is_empty()
        {
            return Err(DatasetError::invalid(
                file,
                format!("image name {:?} cannot be written", image.name),
            ));
        }
        let (c, q) = image.pose.to_cambridge();
        let _ = writeln!(
            s,
            "{} {} {} {} {} {} {} {}",
            image.name, c.x, c.y, c.z, q.w, q.i, q.j, q.k
        );
    }
    if let Some(camera) = ids.first().and_then(|id| dataset.cameras.get(id)) {
        let dir = file
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        write_atomic(
            &dir.join("cameras.txt"),
            &colmap::cameras_txt(&BTreeMap::from([(1, *camera)])),
        )?;
    }
    write_atomic(file, &s)
}
