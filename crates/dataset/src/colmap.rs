//! COLMAP text models: `cameras.txt`, `images.txt` (two-line records: `IMAGE_ID QW QX QY QZ TX TY TZ
//! CAMERA_ID NAME`, then the 2D points, possibly empty) and `points3D.txt` (empty or absent; written
//! empty). Poses are world-to-camera there (`X_cam = R(q)·X_world + t`) and converted on the way in and
//! out.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Vector3;
use squeezepose_geom::{Camera, Pose, unit_quaternion_checked};

use crate::text::{Line, Lines};
use crate::{
    Dataset, DatasetError, LoadOptions, PosedImage, QUATERNION_TOLERANCE, ReadLimits, RowCheck,
    parse_floats, resolve_image, write_atomic,
};

/// Reads the cameras of a `cameras.txt` file. Every bad row is reported with its line.
pub fn read_cameras(file: &Path) -> Result<BTreeMap<u32, Camera>, DatasetError> {
    read_cameras_within(file, &ReadLimits::default())
}

/// [`read_cameras`] within `limits`.
pub fn read_cameras_within(
    file: &Path,
    limits: &ReadLimits,
) -> Result<BTreeMap<u32, Camera>, DatasetError> {
    let mut lines = Lines::open(file, limits)?;
    let mut check = RowCheck::new(limits);
    let mut cameras = BTreeMap::new();
    while let Some(raw) = lines.next_text()? {
        check.within_limit(file)?;
        let lineno = lines.number;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        match parse_camera_line(line, limits) {
            Ok((id, camera)) => {
                if cameras.insert(id, camera).is_some() {
                    check.bad(file, lineno, format!("duplicate camera id {id}"));
                } else if cameras.len() > limits.max_cameras {
                    return Err(
                        lines.too_large(format!("more than {} cameras", limits.max_cameras))
                    );
                }
            }
            Err(message) => check.bad(file, lineno, message),
        }
    }
    // Cameras are never skipped: an image without its camera cannot be used.
    check.finish(Dataset::default(), &LoadOptions::default())?;
    Ok(cameras)
}

fn parse_camera_line(line: &str, limits: &ReadLimits) -> Result<(u32, Camera), String> {
    let t: Vec<&str> = line.split_whitespace().collect();
    if t.len() < 4 {
        return Err(format!(
            "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {} fields",
            t.len()
        ));
    }
    if t.len() - 4 > limits.max_camera_params {
        return Err(format!(
            "{} parameters, more than the {} any camera model takes",
            t.len() - 4,
            limits.max_camera_params
        ));
    }
    let id: u32 = t[0]
        .parse()
        .map_err(|_| format!("camera id {:?} is not a non-negative integer", t[0]))?;
    let width: u32 = t[2]
        .parse()
        .map_err(|_| format!("width {:?} is not an integer", t[2]))?;
    let height: u32 = t[3]
        .parse()
        .map_err(|_| format!("height {:?} is not an integer", t[3]))?;
    // Camera::from_colmap checks the rest: a known model and its parameter count, finite
    // parameters, positive focal lengths, a non-empty size.
    if u64::from(width) * u64::from(height) > limits.max_camera_pixels {
        return Err(format!(
            "image size {width}x{height} is more than the {} pixels an image may have",
            limits.max_camera_pixels
        ));
    }
    let names: Vec<String> = (0..t.len() - 4)
        .map(|i| format!("parameter {}", i + 1))
        .collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let params = parse_floats(&t[4..], &names)?;
    let camera = Camera::from_colmap(t[1], width, height, &params).map_err(|e| e.to_string())?;
    Ok((id, camera))
}

/// Whether a line is a `POINTS2D[]` line (empty, or all numbers in triples) rather than an image row.
fn is_points_line(line: &str) -> bool {
    let t: Vec<&str> = line.split_whitespace().collect();
    t.len().is_multiple_of(3) && t.iter().all(|x| x.parse::<f64>().is_ok())
}

/// Reads the COLMAP model in `dir` (`cameras.txt` + `images.txt`).
///
/// `images.txt` is read line by line: an image row is at most [`ReadLimits::max_line_bytes`]
/// long; the `POINTS2D[]` line after it is skipped without being kept, up to
/// [`ReadLimits::max_points_line_bytes`].
pub fn read(dir: &Path, opts: &LoadOptions) -> Result<Dataset, DatasetError> {
    let limits = &opts.limits;
    let cameras_file = dir.join("cameras.txt");
    let mut cameras = if cameras_file.is_file() {
        read_cameras_within(&cameras_file, limits)?
    } else if opts.camera.is_some() {
        BTreeMap::new()
    } else {
        return Err(DatasetError::invalid(
            &cameras_file,
            "missing (a COLMAP model needs cameras.txt beside images.txt, or pass --camera)",
        ));
    };
    if let Some(camera) = opts.camera {
        // One camera given for all images overrides the file's.
        cameras = cameras.keys().map(|&id| (id, camera)).collect();
        cameras.entry(1).or_insert(camera);
    }
    let images_file = dir.join("images.txt");
    let mut lines = Lines::open(&images_file, limits)?;
    let mut check = RowCheck::new(limits);
    let mut dataset = Dataset {
        cameras,
        ..Dataset::default()
    };
    let single_camera = opts.camera.is_some();
    let mut expect_points = false;
    let mut rows = 0usize;
    loop {
        check.within_limit(&images_file)?;
        let points_allowed = expect_points.then_some(limits.max_points_line_bytes);
        let raw = match lines.next_line(points_allowed)? {
            None => break,
            Some(Line::Long { numeric }) => {
                // Only the line after an image row may be this long, and only with numbers.
                expect_points = false;
                if numeric {
                    continue;
                }
                return Err(lines.too_large(format!(
                    "a line longer than {} bytes that is not a POINTS2D[] line",
                    limits.max_line_bytes
                )));
            }
            Some(Line::Text(raw)) => raw,
        };
        let lineno = lines.number;
        let line = raw.trim();
        if line.starts_with('#') {
            continue;
        }
        if expect_points {
            expect_points = false;
            if is_points_line(line) {
                continue;
            }
        }
        if line.is_empty() {
            continue;
        }
        expect_points = true;
        rows += 1;
        if rows > limits.max_images {
            return Err(lines.too_large(format!("more than {} images", limits.max_images)));
        }
        match parse_image_line(line) {
            Ok((camera_id, name, pose, renormalized)) => {
                let camera_id = if single_camera { 1 } else { camera_id };
                if !dataset.cameras.contains_key(&camera_id) {
                    check.bad(
                        &images_file,
                        lineno,
                        format!("camera id {camera_id} is not in cameras.txt"),
                    );
                    continue;
                }
                // The name is checked (and refused) before it is looked up or remembered.
                let path = match resolve_image(dir, &name, opts) {
                    Ok(path) => path,
                    Err(message) => {
                        check.bad(&images_file, lineno, message);
                        continue;
                    }
                };
                if !check.unique_name(&images_file, lineno, &name) {
                    continue;
                }
                if renormalized {
                    dataset.warnings.push(format!(
                        "{}:{lineno}: quaternion renormalized",
                        images_file.display()
                    ));
                }
                if opts.require_images && path.is_none() {
                    check.bad(
                        &images_file,
                        lineno,
                        format!("image file {name:?} not found beside the model or under images/"),
                    );
                    continue;
                }
                dataset.images.push(PosedImage {
                    name,
                    camera_id,
                    pose,
                    path,
                });
            }
            Err(message) => check.bad(&images_file, lineno, message),
        }
    }
    for w in &dataset.warnings {
        tracing::warn!("{w}");
    }
    check.finish(dataset, opts)
}

fn parse_image_line(line: &str) -> Result<(u32, String, Pose, bool), String> {
    let t: Vec<&str> = line.split_whitespace().collect();
    if t.len() < 10 {
        return Err(format!(
            "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {} fields",
            t.len()
        ));
    }
    t[0].parse::<u64>()
        .map_err(|_| format!("image id {:?} is not a non-negative integer", t[0]))?;
    let v = parse_floats(&t[1..8], &["QW", "QX", "QY", "QZ", "TX", "TY", "TZ"])?;
    let camera_id: u32 = t[8]
        .parse()
        .map_err(|_| format!("camera id {:?} is not a non-negative integer", t[8]))?;
    // NAME is the rest of the line (names may contain spaces).
    let name = rest_after_fields(line, 9).unwrap_or_else(|| t[9].to_string());
    let (q_cw, renormalized) =
        unit_quaternion_checked([v[0], v[1], v[2], v[3]], QUATERNION_TOLERANCE)
            .map_err(|e| e.to_string())?;
    let pose = Pose::from_colmap(q_cw, Vector3::new(v[4], v[5], v[6]));
    Ok((camera_id, name, pose, renormalized))
}

/// The text after the first `n` whitespace-separated fields, trimmed.
fn rest_after_fields(line: &str, n: usize) -> Option<String> {
    let mut rest = line.trim_start();
    for _ in 0..n {
        let end = rest.find(char::is_whitespace)?;
        rest = rest[end..].trim_start();
    }
    let rest = rest.trim_end();
    (!rest.is_empty()).then(|| rest.to_string())
}

/// Renders `cameras.txt`.
pub fn cameras_txt(cameras: &BTreeMap<u32, Camera>) -> String {
    let mut s = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    let _ = writeln!(s, "# Number of cameras: {}", cameras.len());
    for (id, c) in cameras {
        let params: Vec<String> = c.colmap_params().iter().map(|p| format!("{p}")).collect();
        let _ = writeln!(
            s,
            "{id} {} {} {} {}",
            c.colmap_model(),
            c.width,
            c.height,
            params.join(" ")
        );
    }
    s
}

/// Writes the dataset as a COLMAP text model in `dir` (cameras.txt, images.txt, empty points3D.txt).
/// Image ids are 1, 2, … in dataset order; poses are written with full `f64` precision.
pub fn write(dir: &Path, dataset: &Dataset) -> Result<(), DatasetError> {
    if dataset.cameras.is_empty() {
        return Err(DatasetError::invalid(
            dir,
            "the dataset has no camera intrinsics; COLMAP needs them (pass --camera)",
        ));
    }
    for image in &dataset.images {
        if !dataset.cameras.contains_key(&image.camera_id) {
            return Err(DatasetError::invalid(
                dir,
                format!(
                    "image {:?} refers to camera {} which has no intrinsics",
                    image.name, image.camera_id
                ),
            ));
        }
        if image.name.chars().any(|c| c == '\n' || c == '\r') || image.name.trim() != image.name {
            return Err(DatasetError::invalid(
                dir,
                format!(
                    "image name {:?} cannot be written in images.txt",
                    image.name
                ),
            ));
        }
    }
    let mut images = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(
        images,
        "# Number of images: {}, mean observations per image: 0",
        dataset.images.len()
    );
    for (i, image) in dataset.images.iter().enumerate() {
        let (q, t) = image.pose.to_colmap();
        let _ = writeln!(
            images,
            "{} {} {} {} {} {} {} {} {} {}\n",
            i + 1,
            q.w,
            q.i,
            q.j,
            q.k,
            t.x,
            t.y,
            t.z,
            image.camera_id,
            image.name
        );
    }
    write_atomic(&dir.join("cameras.txt"), &cameras_txt(&dataset.cameras))?;
    write_atomic(
        &dir.join("points3D.txt"),
        "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: 0, mean track length: 0\n",
    )?;
    write_atomic(&dir.join("images.txt"), &images)
}
