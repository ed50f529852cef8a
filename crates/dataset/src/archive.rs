//! Safe extraction of uploaded archives (tar, gzip-compressed tar, zip) into a folder: every entry
//! must be a plain file or folder with a relative path that stays inside the destination (no `..`,
//! no absolute paths, no links), and the number of entries and the bytes written are bounded (an
//! archive bomb fails instead of filling the disk). Blocking: call it from a blocking thread.

use std::fs::File;
use std::io::{BufReader, Read, Seek, Write};
use std::path::{Component, Path, PathBuf};

/// The archive formats accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArchiveKind {
    /// POSIX / GNU tar.
    Tar,
    /// tar compressed with gzip (`.tar.gz`, `.tgz`).
    TarGz,
    /// zip (stored or deflated entries).
    Zip,
}

impl ArchiveKind {
    /// The format of an archive from its first bytes (at least 262 for a tar), if it is one.
    pub fn sniff(head: &[u8]) -> Option<Self> {
        if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
            Some(Self::Zip)
        } else if head.starts_with(&[0x1f, 0x8b]) {
            Some(Self::TarGz)
        } else if head.len() >= 262 && &head[257..262] == b"ustar" {
            Some(Self::Tar)
        } else {
            None
        }
    }
}

/// Bounds on what one archive may unpack to.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Entries (files and folders).
    pub max_entries: usize,
    /// Bytes written, all files together.
    pub max_bytes: u64,
}

impl Default for Limits {
    /// 100 000 entries, 4 GiB.
    fn default() -> Self {
        Self {
            max_entries: 100_000,
            max_bytes: 4 << 30,
        }
    }
}

/// Why an archive was refused. Every variant names the entry when there is one.
#[derive(Debug, thiserror::Error)]
pub enum ArchiveError {
    /// Not a tar, tar.gz or zip file.
    #[error("not a tar, tar.gz or zip archive")]
    UnknownFormat,
    /// An entry whose path is absolute or leaves the archive (`..`).
    #[error("entry {0:?}: the path escapes the archive")]
    UnsafePath(String),
    /// A symbolic or hard link (refused: it could point outside).
    #[error("entry {0:?}: links are not accepted")]
    Link(String),
    /// More entries or bytes than the limits allow.
    #[error("the archive unpacks to more than the limit ({0})")]
    TooLarge(String),
    /// The archive is truncated or corrupt.
    #[error("corrupt archive: {0}")]
    Corrupt(String),
    /// A local failure writing the files (not the client's fault).
    #[error("writing {path}: {source}")]
    Io {
        /// The file being written.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// What was unpacked.
#[derive(Debug, Clone, Default)]
pub struct Extracted {
    /// Files written, relative to the destination.
    pub files: Vec<PathBuf>,
    /// Bytes written.
    pub bytes: u64,
}

/// The relative path of entry `name`, or [`ArchiveError::UnsafePath`]. `./` components are
/// dropped; an empty path (the archive root itself) is `None`.
pub fn safe_path(name: &str) -> Result<Option<PathBuf>, ArchiveError> {
    let unsafe_path = || ArchiveError::UnsafePath(name.to_owned());
    if name.starts_with('/') || name.starts_with('\\') || name.contains('\0') {
        return Err(unsafe_path());
    }
    let mut out = PathBuf::new();
    for c in Path::new(name).components() {
        match c {
            Component::Normal(p) => {
                // A Windows-style `..\x` or `C:` hidden in one component.
                let s = p.to_string_lossy();
                if s.contains('\\') || s.contains(':') {
                    return Err(unsafe_path());
                }
                out.push(p);
            }
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                return Err(unsafe_path());
            }
        }
    }
    Ok((!out.as_os_str().is_empty()).then_some(out))
}

struct Sink<'a> {
    dest: &'a Path,
    limits: Limits,
    out: Extracted,
    entries: usize,
}

impl Sink<'_> {
    fn entry(&mut self) -> Result<(), ArchiveError> {
        self.entries += 1;
        if self.entries > self.limits.max_entries {
            return Err(ArchiveError::TooLarge(format!(
                "{} entries",
                self.limits.max_entries
            )));
        }
        Ok(())
    }

    fn dir(&mut self, rel: &Path) -> Result<(), ArchiveError> {
        let path = self.dest.join(rel);
        std::fs::create_dir_all(&path).map_err(|source| ArchiveError::Io { path, source })
    }

    fn file(&mut self, name: &str, rel: &Path, reader: &mut dyn Read) -> Result<(), ArchiveError> {
        let path = self.dest.join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|source| ArchiveError::Io {
                path: parent.to_owned(),
                source,
            })?;
        }
        if path.is_dir() {
            return Err(ArchiveError::Corrupt(format!(
                "entry {name:?} is both a file and a folder"
            )));
        }
        let mut file = File::create(&path).map_err(|source| ArchiveError::Io {
            path: path.clone(),
            source,
        })?;
        let room = self.limits.max_bytes - self.out.bytes;
        let mut limited = reader.take(room + 1);
        let mut buf = vec![0u8; 64 * 1024];
        let mut written = 0u64;
        loop {
            let n = limited
                .read(&mut buf)
                .map_err(|e| ArchiveError::Corrupt(format!("entry {name:?}: {e}")))?;
            if n == 0 {
                break;
            }
            written += n as u64;
            if written > room {
                return Err(ArchiveError::TooLarge(format!(
                    "{} bytes",
                    self.limits.max_bytes
                )));
            }
            file.write_all(&buf[..n])
                .map_err(|source| ArchiveError::Io {
                    path: path.clone(),
                    source,
                })?;
        }
        self.out.bytes += written;
        self.out.files.push(rel.to_owned());
        Ok(())
    }
}

/// Unpacks the archive file `archive` (format sniffed from its content) into `dest`.
pub fn extract(archive: &Path, dest: &Path, limits: Limits) -> Result<Extracted, ArchiveError> {
    let io = |source| ArchiveError::Io {
        path: archive.to_owned(),
        source,
    };
    let mut file = File::open(archive).map_err(io)?;
    let mut head = Vec::with_capacity(512);
    (&mut file).take(512).read_to_end(&mut head).map_err(io)?;
    file.rewind().map_err(io)?;
    let kind = ArchiveKind::sniff(&head).ok_or(ArchiveError::UnknownFormat)?;
    let mut sink = Sink {
        dest,
        limits,
        out: Extracted::default(),
        entries: 0,
    };
    match kind {
        ArchiveKind::Tar => extract_tar(BufReader::new(file), &mut sink)?,
        ArchiveKind::TarGz => extract_tar(
            flate2::read::GzDecoder::new(BufReader::new(file)),
            &mut sink,
        )?,
        ArchiveKind::Zip => extract_zip(file, &mut sink)?,
    }
    Ok(sink.out)
}

fn extract_tar(reader: impl Read, sink: &mut Sink<'_>) -> Result<(), ArchiveError> {
    let corrupt = |e: std::io::Error| ArchiveError::Corrupt(e.to_string());
    let mut archive = tar::Archive::new(reader);
    for entry in archive.entries().map_err(corrupt)? {
        let mut entry = entry.map_err(corrupt)?;
        let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        sink.entry()?;
        let rel = safe_path(&name)?;
        let kind = entry.header().entry_type();
        if kind.is_symlink() || kind.is_hard_link() {
            return Err(ArchiveError::Link(name));
        }
        let Some(rel) = rel else { continue };
        if kind.is_dir() {
            sink.dir(&rel)?;
        } else if kind.is_file() || kind.is_contiguous() {
            sink.file(&name, &rel, &mut entry)?;
        }
        // Other entry types (pax and GNU extension headers are consumed by the reader; fifos and
        // devices) are skipped.
    }
    Ok(())
}

fn extract_zip<R: Read + Seek>(reader: R, sink: &mut Sink<'_>) -> Result<(), ArchiveError> {
    let corrupt = |e: zip::result::ZipError| ArchiveError::Corrupt(e.to_string());
    let mut archive = zip::ZipArchive::new(reader).map_err(corrupt)?;
    for i in 0..archive.len() {
        let mut entry = archive.by_index(i).map_err(corrupt)?;
        let name = String::from_utf8_lossy(entry.name_raw()).into_owned();
        sink.entry()?;
        let rel = safe_path(&name)?;
        if entry.is_symlink() {
            return Err(ArchiveError::Link(name));
        }
        let Some(rel) = rel else { continue };
        if entry.is_dir() {
            sink.dir(&rel)?;
        } else {
            sink.file(&name, &rel, &mut entry)?;
        }
    }
    Ok(())
}

/// Builds archives in memory (for tests and tools): `(path, bytes)` pairs as a tar.
pub fn tar_of(files: &[(&str, &[u8])]) -> Vec<u8> {
    let mut builder = tar::Builder::new(Vec::new());
    for (name, data) in files {
        let mut header = tar::Header::new_gnu();
        header.set_size(data.len() as u64);
        header.set_mode(0o644);
        header.set_entry_type(tar::EntryType::Regular);
        builder
            .append_data(&mut header, name, *data)
            .expect("writing a tar into memory");
    }
    builder.into_inner().expect("finishing a tar in memory")
}

/// `(path, bytes)` pairs as a zip (deflated), in memory.
pub fn zip_of(files: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, data) in files {
        w.start_file(*name, options).expect("zip entry");
        w.write_all(data).expect("zip data");
    }
    w.finish().expect("finishing a zip").into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_that_leave_the_archive_are_refused() {
        for bad in [
            "../x",
            "a/../../x",
            "/etc/passwd",
            "a/..\\..\\x",
            "C:/x",
            "\\x",
        ] {
            assert!(
                matches!(safe_path(bad), Err(ArchiveError::UnsafePath(_))),
                "{bad}"
            );
        }
        assert_eq!(
            safe_path("./a/b.txt").unwrap(),
            Some(PathBuf::from("a/b.txt"))
        );
        assert_eq!(safe_path("./").unwrap(), None);
    }

    #[test]
    fn tar_and_zip_unpack_and_a_bomb_is_stopped() {
        let files: &[(&str, &[u8])] = &[("d/a.txt", b"hello"), ("b.bin", &[0u8; 1000])];
        for (what, bytes) in [("tar", tar_of(files)), ("zip", zip_of(files))] {
            let dir = tempfile::tempdir().unwrap();
            let archive = dir.path().join("upload");
            std::fs::write(&archive, &bytes).unwrap();
            let out = dir.path().join("out");
            let x = extract(&archive, &out, Limits::default()).unwrap();
            assert_eq!(x.bytes, 1005, "{what}");
            assert_eq!(std::fs::read(out.join("d/a.txt")).unwrap(), b"hello");
            let small = Limits {
                max_entries: 10,
                max_bytes: 100,
            };
            let out2 = dir.path().join("out2");
            assert!(
                matches!(
                    extract(&archive, &out2, small),
                    Err(ArchiveError::TooLarge(_))
                ),
                "{what}"
            );
        }
    }

    #[test]
    fn an_escaping_tar_entry_is_refused_and_garbage_is_not_an_archive() {
        // tar::Builder refuses `..` itself, so the header is written by hand.
        let mut header = tar::Header::new_gnu();
        header.as_gnu_mut().unwrap().name[..9].copy_from_slice(b"../evil\0\0");
        header.set_size(1);
        header.set_entry_type(tar::EntryType::Regular);
        header.set_cksum();
        let mut bytes = header.as_bytes().to_vec();
        bytes.extend_from_slice(&[b'x'; 512]);
        bytes.extend_from_slice(&[0u8; 1024]);
        let dir = tempfile::tempdir().unwrap();
        let archive = dir.path().join("upload");
        std::fs::write(&archive, &bytes).unwrap();
        let r = extract(&archive, &dir.path().join("out"), Limits::default());
        assert!(matches!(r, Err(ArchiveError::UnsafePath(_))), "{r:?}");
        assert!(!dir.path().join("evil").exists());
        std::fs::write(&archive, b"not an archive at all").unwrap();
        let r = extract(&archive, &dir.path().join("out"), Limits::default());
        assert!(matches!(r, Err(ArchiveError::UnknownFormat)), "{r:?}");
    }
}
