//! Which format a path holds, from its contents.

use std::path::{Path, PathBuf};

use crate::{DatasetError, seven_scenes};

/// The dataset formats squeezepose reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Format {
    /// A COLMAP text model folder (`cameras.txt`, `images.txt`).
    Colmap,
    /// A Cambridge Landmarks `dataset_*.txt` file.
    Cambridge,
    /// A 7-Scenes sequence folder (or a scene folder of `seq-*` sequences).
    SevenScenes,
}

impl Format {
    /// The name used on the command line and in the API.
    pub fn name(self) -> &'static str {
        match self {
            Self::Colmap => "colmap",
            Self::Cambridge => "cambridge",
            Self::SevenScenes => "7scenes",
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "colmap" => Ok(Self::Colmap),
            "cambridge" => Ok(Self::Cambridge),
            "7scenes" | "7-scenes" | "seven-scenes" => Ok(Self::SevenScenes),
            other => Err(format!(
                "unknown dataset format {other:?} (colmap, cambridge, 7scenes)"
            )),
        }
    }
}

/// Detects the format at `path` and returns it with the path to read: the model folder for COLMAP
/// (`sparse/0` and `sparse` are looked into), the file for Cambridge, the folder for 7-Scenes.
pub fn detect(path: &Path) -> Result<(Format, PathBuf), DatasetError> {
    if !path.exists() {
        return Err(DatasetError::UnknownFormat {
            path: path.to_path_buf(),
            message: "no such file or folder".into(),
        });
    }
    if path.is_file() {
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        if name == "images.txt" || name == "cameras.txt" {
            let dir = path
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            return Ok((Format::Colmap, dir.to_path_buf()));
        }
        if name.ends_with(".txt") {
            return Ok((Format::Cambridge, path.to_path_buf()));
        }
        return Err(DatasetError::UnknownFormat {
            path: path.to_path_buf(),
            message: "a dataset file is a Cambridge dataset_*.txt or a COLMAP images.txt".into(),
        });
    }
    for dir in [
        path.to_path_buf(),
        path.join("sparse").join("0"),
        path.join("sparse"),
    ] {
        if dir.join("images.txt").is_file() {
            return Ok((Format::Colmap, dir));
        }
        if dir.join("images.bin").is_file() {
            return Err(DatasetError::UnknownFormat {
                path: dir,
                message: "binary COLMAP models are not read; convert with `colmap model_converter --output_type TXT`".into(),
            });
        }
    }
    if !seven_scenes::pose_files(path)?.is_empty() || !seven_scenes::sequences(path)?.is_empty() {
        return Ok((Format::SevenScenes, path.to_path_buf()));
    }
    let mut cambridge: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| DatasetError::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("dataset_") && n.ends_with(".txt"))
        })
        .collect();
    cambridge.sort();
    match cambridge.as_slice() {
        [one] => Ok((Format::Cambridge, one.clone())),
        [] => Err(DatasetError::UnknownFormat {
            path: path.to_path_buf(),
            message: "not a dataset: no COLMAP images.txt (here, sparse/0 or sparse), no 7-Scenes frame-*.pose.txt, no Cambridge dataset_*.txt".into(),
        }),
        many => Err(DatasetError::UnknownFormat {
            path: path.to_path_buf(),
            message: format!(
                "several Cambridge files ({}); name the one to use",
                many.iter().filter_map(|p| p.file_name()?.to_str()).collect::<Vec<_>>().join(", ")
            ),
        }),
    }
}
