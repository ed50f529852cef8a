//! Which files a mesh may name, and reading them within the limits.
//!
//! A mesh names other files: OBJ `mtllib`, MTL `map_Kd`, glTF buffer and image `uri`s, a PLY
//! `comment TextureFile`. In an upload those names are the attacker's: `/etc/passwd`,
//! `../../secret`, a link planted in a zip, `/dev/zero`. A confined load ([`LoadPolicy::confined`])
//! follows a name only when it stays inside the upload's folder, judged from the name alone and
//! from `symlink_metadata` of each component below the folder (never following a link), so that
//! whether a file exists outside the folder changes nothing, not even the wording of the error.
//! Every file is read only when it is a regular file no larger than its limit.

use std::cell::Cell;
use std::fmt;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

use super::MeshLimits;
use crate::RenderError;

/// Which files a mesh may refer to, and the bounds of loading it (see [`crate::load_scene_with`]).
///
/// The default is for trusted local files: names may be absolute or climb out with `..`, but a
/// glTF `uri` must still be a `data:` URI or a path (no `file:`, `http:` or other scheme), and
/// every file must be a regular file within [`MeshLimits`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadPolicy {
    /// `Some(folder)`: the mesh is untrusted (an upload) and lies inside `folder`; the files it
    /// names must be relative paths without `..` that stay inside it, and no component of their
    /// path below `folder` (nor of the mesh's own path) may be a symbolic link. Error messages then
    /// name paths relative to `folder` only.
    pub confine_to: Option<PathBuf>,
    /// Bounds on sizes and counts, checked before allocating.
    pub limits: MeshLimits,
}

impl LoadPolicy {
    /// The policy for an untrusted mesh inside `folder`, with the default limits.
    pub fn confined(folder: impl Into<PathBuf>) -> Self {
        Self {
            confine_to: Some(folder.into()),
            limits: MeshLimits::default(),
        }
    }
}

/// The reason given for every name that would leave the folder; it depends on the name only.
pub(super) const OUTSIDE: &str = "an upload may only refer to files inside its own folder by relative path \
     (no absolute paths, no `..` above the folder, no URI schemes)";
/// The reason given for a link inside the folder (wherever it points, and whether or not its
/// target exists).
pub(super) const LINK: &str = "an upload may not refer to files through symbolic links";
/// The reason given for a glTF `uri` with a scheme other than `data:`.
pub(super) const SCHEME: &str =
    "only data: URIs and relative paths are accepted (no file:, http: or other URI schemes)";

/// Why a file a mesh names cannot be used.
#[derive(Debug)]
pub(super) enum RefError {
    /// The policy forbids the name. Decided without looking outside the folder: the reason says
    /// nothing about the file system.
    Refused(&'static str),
    /// The name is allowed but the file cannot be used (missing, not a regular file, too large,
    /// unreadable); `path` is the file (made relative to the folder in messages).
    Unusable {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
}

/// Why a file could not be read.
#[derive(Debug)]
pub(super) enum ReadError {
    /// The operating system's error.
    Io(std::io::Error),
    /// Not a regular file (a device, a FIFO, a folder).
    NotRegular,
    /// Larger than a limit (the message says which).
    Limit(String),
}

impl fmt::Display for ReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io(e) => e.fmt(f),
            Self::NotRegular => f.write_str("not a regular file"),
            Self::Limit(m) => f.write_str(m),
        }
    }
}

/// The confinement of an untrusted mesh.
#[derive(Debug)]
struct Confined {
    /// The folder as the caller named it.
    given: PathBuf,
    /// The folder, canonical.
    root: PathBuf,
    /// The mesh's folder, relative to `root`.
    mesh_dir: PathBuf,
}

/// Resolves and reads the files of one mesh under a [`LoadPolicy`].
#[derive(Debug)]
pub(super) struct Files {
    /// The mesh file (as given, or inside the canonical root when confined).
    mesh: PathBuf,
    /// The mesh's folder (for trusted names).
    dir: PathBuf,
    confined: Option<Confined>,
    limits: MeshLimits,
    /// Bytes read so far, all files together.
    read: Cell<u64>,
}

impl Files {
    /// Checks the mesh file itself under `policy`.
    pub(super) fn new(mesh: &Path, policy: &LoadPolicy) -> Result<Self, RenderError> {
        let limits = policy.limits.clone();
        let Some(given) = &policy.confine_to else {
            let meta = std::fs::metadata(mesh).map_err(|source| RenderError::Io {
                path: mesh.to_owned(),
                source,
            })?;
            if !meta.is_file() {
                return Err(RenderError::Io {
                    path: mesh.to_owned(),
                    source: std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        "not a regular file",
                    ),
                });
            }
            return Ok(Self {
                mesh: mesh.to_owned(),
                dir: mesh.parent().unwrap_or(Path::new(".")).to_owned(),
                confined: None,
                limits,
                read: Cell::new(0),
            });
        };
        let root = std::fs::canonicalize(given).map_err(|source| RenderError::Io {
            path: given.clone(),
            source,
        })?;
        let outside = || {
            RenderError::InvalidInput(
                "the mesh is not inside the folder its loading is confined to".into(),
            )
        };
        let rel = mesh
            .strip_prefix(given)
            .or_else(|_| mesh.strip_prefix(&root))
            .map_err(|_| outside())?;
        if !rel.components().all(|c| matches!(c, Component::Normal(_)))
            || rel.as_os_str().is_empty()
        {
            return Err(outside());
        }
        let path = walk(&root, rel).map_err(|e| match e {
            RefError::Refused(reason) => RenderError::Refused {
                mesh: rel.to_owned(),
                reference: "the mesh file".into(),
                reason: reason.into(),
            },
            RefError::Unusable { message, .. } => RenderError::Io {
                path: rel.to_owned(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, message),
            },
        })?;
        Ok(Self {
            dir: path.parent().unwrap_or(&root).to_owned(),
            mesh: path,
            confined: Some(Confined {
                given: given.clone(),
                root,
                mesh_dir: rel.parent().unwrap_or(Path::new("")).to_owned(),
            }),
            limits,
            read: Cell::new(0),
        })
    }

    /// The mesh file to read (inside the canonical folder when confined).
    pub(super) fn mesh(&self) -> &Path {
        &self.mesh
    }

    /// The limits in force.
    pub(super) fn limits(&self) -> &MeshLimits {
        &self.limits
    }

    /// The file a mesh names by `name` (as written in the mesh, relative to the mesh's folder;
    /// backslashes are separators), checked against the policy: confined, a relative path that stays
    /// inside the folder (`..` allowed while it does) reaching a regular file through no link;
    /// trusted, any regular file.
    pub(super) fn reference(&self, name: &str) -> Result<PathBuf, RefError> {
        let name = name.trim().replace('\\', "/");
        if name.is_empty() || name.contains('\0') {
            return Err(RefError::Refused("an empty or invalid file name"));
        }
        let Some(c) = &self.confined else {
            let path = self.dir.join(&name);
            return match std::fs::metadata(&path) {
                Ok(m) if m.is_file() => Ok(path),
                Ok(_) => Err(RefError::Unusable {
                    path,
                    message: ReadError::NotRegular.to_string(),
                }),
                Err(e) => Err(RefError::Unusable {
                    path,
                    message: e.to_string(),
                }),
            };
        };
        // `..` is resolved on the name alone (`textures/../t.png` is `t.png`), and must not climb
        // above the folder: the file read is the resolved path, whose every component `walk`
        // checks for links, so what a link would have resolved to never matters.
        let mut resolved = PathBuf::new();
        for part in c.mesh_dir.join(&name).components() {
            match part {
                Component::Normal(p) => resolved.push(p),
                Component::CurDir => {}
                Component::ParentDir => {
                    if !resolved.pop() {
                        return Err(RefError::Refused(OUTSIDE));
                    }
                }
                Component::RootDir | Component::Prefix(_) => {
                    return Err(RefError::Refused(OUTSIDE));
                }
            }
        }
        walk(&c.root, &resolved)
    }

    /// Reads `path` (a file [`Files::reference`] returned, or the mesh) whole when it is a regular
    /// file of at most `max` bytes and the scene's byte budget allows; `what` names the limit in
    /// the message.
    pub(super) fn read(&self, path: &Path, max: u64, what: &str) -> Result<Vec<u8>, ReadError> {
        let file = std::fs::File::open(path).map_err(ReadError::Io)?;
        let meta = file.metadata().map_err(ReadError::Io)?;
        if !meta.is_file() {
            return Err(ReadError::NotRegular);
        }
        let len = meta.len();
        if len > max {
            return Err(ReadError::Limit(format!(
                "{len} bytes, more than the limit of {max} for {what}"
            )));
        }
        let total = self.limits.max_total_bytes;
        if self.read.get().saturating_add(len) > total {
            return Err(ReadError::Limit(format!(
                "the scene's files together exceed the limit of {total} bytes"
            )));
        }
        // The file may grow after `metadata`: read one byte past the limit at most.
        let mut bytes = Vec::with_capacity(len as usize);
        file.take(max.saturating_add(1))
            .read_to_end(&mut bytes)
            .map_err(ReadError::Io)?;
        if bytes.len() as u64 > max {
            return Err(ReadError::Limit(format!(
                "more than the limit of {max} bytes for {what}"
            )));
        }
        self.read.set(self.read.get() + bytes.len() as u64);
        Ok(bytes)
    }

    /// Rewrites the paths of an error relative to the confinement folder (unchanged when the
    /// load is trusted), so that a message never names a server path.
    pub(super) fn relativize(&self, error: RenderError) -> RenderError {
        let Some(c) = &self.confined else {
            return error;
        };
        let rel = |p: PathBuf| -> PathBuf {
            p.strip_prefix(&c.root)
                .or_else(|_| p.strip_prefix(&c.given))
                .map(Path::to_owned)
                .unwrap_or(p)
        };
        match error {
            RenderError::Io { path, source } => RenderError::Io {
                path: rel(path),
                source,
            },
            RenderError::UnsupportedFormat { path } => {
                RenderError::UnsupportedFormat { path: rel(path) }
            }
            RenderError::InvalidMesh { path, message } => RenderError::InvalidMesh {
                path: rel(path),
                message,
            },
            RenderError::MissingTexture {
                mesh,
                texture,
                message,
            } => RenderError::MissingTexture {
                mesh: rel(mesh),
                texture: rel(texture),
                message,
            },
            RenderError::EmptyMesh { path, stats } => RenderError::EmptyMesh {
                path: rel(path),
                stats,
            },
            RenderError::Refused {
                mesh,
                reference,
                reason,
            } => RenderError::Refused {
                mesh: rel(mesh),
                reference,
                reason,
            },
            RenderError::TooLarge { path, message } => RenderError::TooLarge {
                path: rel(path),
                message,
            },
            other => other,
        }
    }

    /// The path to show for `path` in log lines.
    pub(super) fn shown(&self, path: &Path) -> PathBuf {
        match &self.confined {
            Some(c) => path.strip_prefix(&c.root).unwrap_or(path).to_owned(),
            None => path.to_owned(),
        }
    }
}

/// Follows `rel` (plain components) down from `root` without following links: every component
/// but the last a folder, the last a regular file.
fn walk(root: &Path, rel: &Path) -> Result<PathBuf, RefError> {
    let parts: Vec<&std::ffi::OsStr> = rel
        .components()
        .filter_map(|c| match c {
            Component::Normal(p) => Some(p),
            _ => None,
        })
        .collect();
    let full = parts.iter().fold(root.to_owned(), |p, c| p.join(c));
    if parts.is_empty() {
        return Err(RefError::Refused("an empty or invalid file name"));
    }
    let mut current = root.to_owned();
    for (i, part) in parts.iter().enumerate() {
        current.push(part);
        let last = i + 1 == parts.len();
        let unusable = |message: String| RefError::Unusable {
            path: full.clone(),
            message,
        };
        match std::fs::symlink_metadata(&current) {
            Err(e) => return Err(unusable(e.to_string())),
            Ok(m) if m.file_type().is_symlink() => return Err(RefError::Refused(LINK)),
            Ok(m) if !last && !m.is_dir() => return Err(unusable("not a folder".into())),
            Ok(m) if last && !m.is_file() => {
                return Err(unusable(ReadError::NotRegular.to_string()));
            }
            Ok(_) => {}
        }
    }
    Ok(full)
}
