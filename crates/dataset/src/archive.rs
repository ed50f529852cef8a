//! Safe extraction of uploaded archives (tar, gzip-compressed tar, zip) into a folder: every entry
//! must be a plain file or folder with a relative path that stays inside the destination (no `..`,
//! no absolute paths, no links, no devices), names are bounded in length and depth, one path is
//! written once (a file where a folder must be, as `x` then `x/y`, is the client's error, not a
//! failed write), and the entries, the bytes of each file, all bytes and the headers between
//! entries are bounded on what is actually read (an archive bomb or a lying header fails instead of
//! filling the disk or the memory). The limits are [`Limits`] ([`crate::limits::ArchiveLimits`]).
//! Blocking: call it from a blocking thread.

use std::cell::Cell;
use std::fs::File;
use std::io::{BufReader, Read, Seek, Write};
use std::path::{Component, Path, PathBuf};
use std::rc::Rc;

pub use crate::limits::ArchiveLimits as Limits;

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

/// Why an archive was refused. Every variant names the entry when there is one (shortened to its
/// first 100 characters when longer). All but [`ArchiveError::Io`] are the archive's fault.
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
    /// An entry that is neither a file nor a folder (a device, a fifo, …).
    #[error("entry {name:?}: {kind} entries are not accepted, only files and folders")]
    Unsupported {
        /// The entry.
        name: String,
        /// What it is.
        kind: String,
    },
    /// A path over the length or depth limits, or with control characters in it.
    #[error("entry {name:?}: {reason}")]
    BadName {
        /// The entry.
        name: String,
        /// What is wrong with the name.
        reason: String,
    },
    /// An entry that collides with an earlier one: a file under a path that is a file (`x`, then
    /// `x/y`), a file where a folder is, or the same file twice.
    #[error("entry {name:?}: {reason}")]
    Conflict {
        /// The entry.
        name: String,
        /// With what it collides.
        reason: String,
    },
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

/// An entry name for an error message: at most its first 100 characters.
fn shown(name: &str) -> String {
    match name.char_indices().nth(100) {
        Some((i, _)) => format!("{}…", &name[..i]),
        None => name.to_owned(),
    }
}

/// The relative path of entry `name`, or [`ArchiveError::UnsafePath`]. `./` components are
/// dropped; an empty path (the archive root itself) is `None`.
pub fn safe_path(name: &str) -> Result<Option<PathBuf>, ArchiveError> {
    let unsafe_path = || ArchiveError::UnsafePath(shown(name));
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

/// [`safe_path`], and the name limits: total length, length of each component, depth, no control
/// characters (a newline in a name would split a line of the pose files that name it).
fn checked_path(name: &str, limits: &Limits) -> Result<Option<PathBuf>, ArchiveError> {
    let bad = |reason: String| ArchiveError::BadName {
        name: shown(name),
        reason,
    };
    if name.len() > limits.max_name_bytes {
        return Err(bad(format!(
            "the path is {} bytes long, more than the {} accepted",
            name.len(),
            limits.max_name_bytes
        )));
    }
    if name.chars().any(char::is_control) {
        return Err(bad("the path has control characters in it".into()));
    }
    let rel = safe_path(name)?;
    if let Some(rel) = &rel {
        if let Some(long) = rel
            .components()
            .find(|c| c.as_os_str().len() > limits.max_component_bytes)
        {
            return Err(bad(format!(
                "a name in the path is {} bytes long, more than the {} accepted",
                long.as_os_str().len(),
                limits.max_component_bytes
            )));
        }
        let depth = rel.components().count();
        if depth > limits.max_depth {
            return Err(bad(format!(
                "the path is {depth} levels deep, more than the {} accepted",
                limits.max_depth
            )));
        }
    }
    Ok(rel)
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

    /// Refuses a file whose declared size is over the limits before reading any of it (the bytes
    /// read are counted all the same: a declared size may lie).
    fn declared(&self, name: &str, size: u64) -> Result<(), ArchiveError> {
        if size > self.limits.max_entry_bytes {
            return Err(ArchiveError::TooLarge(format!(
                "{} bytes for one file; entry {:?} declares {size}",
                self.limits.max_entry_bytes,
                shown(name)
            )));
        }
        if size > self.limits.max_bytes - self.out.bytes {
            return Err(ArchiveError::TooLarge(format!(
                "{} bytes",
                self.limits.max_bytes
            )));
        }
        Ok(())
    }

    /// Checks that `rel` can be created as a folder (`dir`) or a new file: every folder above it
    /// is a folder or not there yet, nothing on the way is a link, and a file is not there yet.
    fn check_place(&self, name: &str, rel: &Path, dir: bool) -> Result<PathBuf, ArchiveError> {
        let conflict = |reason: String| ArchiveError::Conflict {
            name: shown(name),
            reason,
        };
        let n = rel.components().count();
        let mut path = self.dest.to_path_buf();
        let mut here = PathBuf::new();
        for (k, c) in rel.components().enumerate() {
            path.push(c);
            here.push(c);
            let meta = match std::fs::symlink_metadata(&path) {
                Ok(m) => m,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => break,
                Err(source) => return Err(ArchiveError::Io { path, source }),
            };
            let last = k + 1 == n;
            if meta.file_type().is_symlink() {
                return Err(conflict(format!("{} is a link", here.display())));
            }
            if !last && !meta.is_dir() {
                return Err(conflict(format!(
                    "{} is a file in the archive, not a folder",
                    here.display()
                )));
            }
            if last && dir && !meta.is_dir() {
                return Err(conflict(
                    "is a file in the archive, and a folder here".into(),
                ));
            }
            if last && !dir {
                return Err(conflict(if meta.is_dir() {
                    "is a folder in the archive, and a file here".into()
                } else {
                    "appears twice in the archive".into()
                }));
            }
        }
        Ok(self.dest.join(rel))
    }

    fn dir(&mut self, name: &str, rel: &Path) -> Result<(), ArchiveError> {
        let path = self.check_place(name, rel, true)?;
        std::fs::create_dir_all(&path).map_err(|source| ArchiveError::Io { path, source })
    }

    fn file(&mut self, name: &str, rel: &Path, reader: &mut dyn Read) -> Result<(), ArchiveError> {
        let path = self.check_place(name, rel, false)?;
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|source| ArchiveError::Io {
                path: parent.to_owned(),
                source,
            })?;
        }
        // A new file, never one that is there (and never through a link).
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|source| ArchiveError::Io {
                path: path.clone(),
                source,
            })?;
        let total_room = self.limits.max_bytes - self.out.bytes;
        let room = total_room.min(self.limits.max_entry_bytes);
        let mut limited = reader.take(room + 1);
        let mut buf = vec![0u8; 64 * 1024];
        let mut written = 0u64;
        let result = loop {
            let n = match limited.read(&mut buf) {
                Ok(0) => break Ok(()),
                Ok(n) => n,
                Err(e) => {
                    break Err(ArchiveError::Corrupt(format!(
                        "entry {:?}: {e}",
                        shown(name)
                    )));
                }
            };
            written += n as u64;
            if written > room {
                break Err(ArchiveError::TooLarge(if room < total_room {
                    format!(
                        "{} bytes for one file, entry {:?}",
                        self.limits.max_entry_bytes,
                        shown(name)
                    )
                } else {
                    format!("{} bytes", self.limits.max_bytes)
                }));
            }
            if let Err(source) = file.write_all(&buf[..n]) {
                break Err(ArchiveError::Io {
                    path: path.clone(),
                    source,
                });
            }
        };
        if let Err(e) = result {
            drop(file);
            let _ = std::fs::remove_file(&path);
            return Err(e);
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
    // What a decompression bomb unpacks to is bounded by the archive's own size.
    let size = file.metadata().map_err(io)?.len();
    let limits = Limits {
        max_bytes: limits.unpack_budget(size),
        ..limits
    };
    let mut head = Vec::with_capacity(512);
    (&mut file).take(512).read_to_end(&mut head).map_err(io)?;
    file.rewind().map_err(io)?;
    let kind = ArchiveKind::sniff(&head).ok_or(ArchiveError::UnknownFormat)?;
    std::fs::create_dir_all(dest).map_err(|source| ArchiveError::Io {
        path: dest.to_owned(),
        source,
    })?;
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

/// What [`Metered`] counted, shared with the extraction loop.
#[derive(Default)]
struct Meter {
    /// Whether the reads are an entry's data (read by us) rather than headers or skipped data
    /// (read by the `tar` crate while it looks for the next entry).
    in_entry: Cell<bool>,
    /// Header bytes since the last entry was handed out.
    gap: Cell<u64>,
    /// Header bytes in all.
    headers: Cell<u64>,
    /// Set when a limit was passed (the error the `tar` crate reports is then this one).
    tripped: Cell<Option<&'static str>>,
}

/// The tar stream, counting what the `tar` crate reads between entries: it holds GNU long names
/// and pax records in memory whole, whatever size their header declares, so those bytes are
/// bounded here ([`Limits::max_header_bytes`] between two entries, 4 KiB per entry on average).
struct Metered<R> {
    inner: R,
    meter: Rc<Meter>,
    max_gap: u64,
    max_headers: u64,
}

impl<R: Read> Read for Metered<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        if !self.meter.in_entry.get() {
            let gap = self.meter.gap.get() + n as u64;
            let headers = self.meter.headers.get() + n as u64;
            self.meter.gap.set(gap);
            self.meter.headers.set(headers);
            let over = if gap > self.max_gap {
                Some("bytes of headers or skipped data before one entry")
            } else if headers > self.max_headers {
                Some("bytes of headers in all")
            } else {
                None
            };
            if let Some(what) = over {
                self.meter.tripped.set(Some(what));
                return Err(std::io::Error::other(format!(
                    "more than the limit of {what}"
                )));
            }
        }
        Ok(n)
    }
}

fn extract_tar(reader: impl Read, sink: &mut Sink<'_>) -> Result<(), ArchiveError> {
    let meter = Rc::new(Meter::default());
    let max_gap = sink.limits.max_header_bytes;
    let max_headers = (sink.limits.max_entries as u64)
        .saturating_mul(4096)
        .max(max_gap);
    let metered = Metered {
        inner: reader,
        meter: Rc::clone(&meter),
        max_gap,
        max_headers,
    };
    let fail = |e: std::io::Error| match meter.tripped.get() {
        Some(what) => ArchiveError::TooLarge(format!(
            "{} {what}",
            if what.ends_with("in all") {
                max_headers
            } else {
                max_gap
            }
        )),
        None => ArchiveError::Corrupt(e.to_string()),
    };
    let mut archive = tar::Archive::new(metered);
    let mut entries = archive.entries().map_err(fail)?;
    loop {
        meter.in_entry.set(false);
        meter.gap.set(0);
        let Some(entry) = entries.next() else { break };
        let mut entry = entry.map_err(fail)?;
        meter.in_entry.set(true);
        let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        sink.entry()?;
        let rel = checked_path(&name, &sink.limits)?;
        use tar::EntryType as T;
        let kind = entry.header().entry_type();
        match kind {
            T::Symlink | T::Link => return Err(ArchiveError::Link(shown(&name))),
            T::Char | T::Block | T::Fifo => {
                return Err(ArchiveError::Unsupported {
                    name: shown(&name),
                    kind: match kind {
                        T::Fifo => "fifo",
                        _ => "device",
                    }
                    .into(),
                });
            }
            // Metadata for the reader (a pax global header: `git archive` writes one).
            T::XGlobalHeader | T::XHeader | T::GNULongName | T::GNULongLink => continue,
            T::Directory | T::Regular | T::Continuous | T::GNUSparse => {}
            other => {
                return Err(ArchiveError::Unsupported {
                    name: shown(&name),
                    kind: format!("{other:?}"),
                });
            }
        }
        let Some(rel) = rel else { continue };
        // Old tars mark folders with a trailing slash on a regular entry.
        if kind.is_dir() || (name.ends_with('/') && entry.size() == 0) {
            sink.dir(&name, &rel)?;
        } else {
            sink.declared(&name, entry.size())?;
            sink.file(&name, &rel, &mut entry)?;
        }
    }
    Ok(())
}

/// Unix file types in a zip entry's mode (`S_IFMT` bits).
const S_IFMT: u32 = 0o170_000;
const S_IFREG: u32 = 0o100_000;
const S_IFDIR: u32 = 0o040_000;
const S_IFLNK: u32 = 0o120_000;

fn extract_zip<R: Read + Seek>(reader: R, sink: &mut Sink<'_>) -> Result<(), ArchiveError> {
    let corrupt = |e: zip::result::ZipError| ArchiveError::Corrupt(e.to_string());
    let mut archive = zip::ZipArchive::new(reader).map_err(corrupt)?;
    if archive.len() > sink.limits.max_entries {
        return Err(ArchiveError::TooLarge(format!(
            "{} entries",
            sink.limits.max_entries
        )));
    }
    for i in 0..archive.len() {
        let mut entry = archive.by_index(i).map_err(corrupt)?;
        let name = String::from_utf8_lossy(entry.name_raw()).into_owned();
        sink.entry()?;
        let rel = checked_path(&name, &sink.limits)?;
        let file_type = entry.unix_mode().map_or(0, |m| m & S_IFMT);
        if entry.is_symlink() || file_type == S_IFLNK {
            return Err(ArchiveError::Link(shown(&name)));
        }
        if !matches!(file_type, 0 | S_IFREG | S_IFDIR) {
            return Err(ArchiveError::Unsupported {
                name: shown(&name),
                kind: format!("unix file type {file_type:o}"),
            });
        }
        let Some(rel) = rel else { continue };
        if entry.is_dir() || file_type == S_IFDIR {
            sink.dir(&name, &rel)?;
        } else {
            sink.declared(&name, entry.size())?;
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

    fn tar_gz_of(files: &[(&str, &[u8])]) -> Vec<u8> {
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        gz.write_all(&tar_of(files)).unwrap();
        gz.finish().unwrap()
    }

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
                ..Limits::default()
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
    fn a_decompression_bomb_is_refused_by_its_expansion() {
        let limits = Limits {
            expansion_floor: 1 << 20,
            ..Limits::default()
        };
        // 4 MiB of zeros deflate to a few KiB: far beyond 100 times the archive's size.
        let zeros = vec![0u8; 4 << 20];
        // The same size of incompressible bytes unpacks (the archive is as large as its content).
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let noise: Vec<u8> = (0..4 << 20)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 24) as u8
            })
            .collect();
        for (what, bytes) in [
            ("zip", zip_of(&[("images/a.jpg", &zeros)])),
            ("tar.gz", tar_gz_of(&[("images/a.jpg", &zeros)])),
        ] {
            let dir = tempfile::tempdir().unwrap();
            let archive = dir.path().join("upload");
            std::fs::write(&archive, &bytes).unwrap();
            assert!(bytes.len() < 64 << 10, "{what}: {}", bytes.len());
            let r = extract(&archive, &dir.path().join("out"), limits);
            assert!(
                matches!(&r, Err(ArchiveError::TooLarge(m)) if m.contains(&(1u64 << 20).to_string())),
                "{what}: {r:?}"
            );
            assert!(!dir.path().join("out/images/a.jpg").exists(), "{what}");
        }
        let dir = tempfile::tempdir().unwrap();
        let archive = dir.path().join("upload");
        std::fs::write(&archive, zip_of(&[("images/a.jpg", &noise)])).unwrap();
        let x = extract(&archive, &dir.path().join("out"), limits).unwrap();
        assert_eq!(x.bytes, 4 << 20);
        assert_eq!(limits.unpack_budget(10), 1 << 20);
        assert_eq!(limits.unpack_budget(1 << 40), limits.max_bytes);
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
