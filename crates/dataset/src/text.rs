//! Reading a dataset's text files line by line within [`ReadLimits`]: no line longer than the
//! limit is held, no file is read whole, and a file that is a symbolic link is not followed.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use crate::DatasetError;
use crate::limits::ReadLimits;

/// Opens `path` for reading if it is a regular file and not a symbolic link.
///
/// A link is refused rather than followed: it may point anywhere (`/etc/passwd`), and what a
/// reader reads ends up in its error messages.
pub(crate) fn open_regular(path: &Path) -> Result<File, DatasetError> {
    let meta = std::fs::symlink_metadata(path).map_err(|e| DatasetError::io(path, e))?;
    if meta.file_type().is_symlink() {
        return Err(DatasetError::invalid(
            path,
            "is a symbolic link (links in a dataset are not followed)",
        ));
    }
    if !meta.is_file() {
        return Err(DatasetError::invalid(path, "is not a regular file"));
    }
    File::open(path).map_err(|e| DatasetError::io(path, e))
}

/// Reads a whole small file (a 7-Scenes pose file) of at most `max` bytes as UTF-8 text.
pub(crate) fn read_small(path: &Path, max: u64) -> Result<String, DatasetError> {
    let file = open_regular(path)?;
    let mut bytes = Vec::new();
    file.take(max + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| DatasetError::io(path, e))?;
    if bytes.len() as u64 > max {
        return Err(DatasetError::TooLarge {
            path: path.to_path_buf(),
            message: format!("the file is larger than the {max} bytes accepted"),
        });
    }
    String::from_utf8(bytes).map_err(|_| DatasetError::invalid(path, "is not UTF-8 text"))
}

/// One line as [`Lines::next_line`] gives it.
#[derive(Debug)]
pub(crate) enum Line {
    /// The line (without its line ending), at most `max_line_bytes` long.
    Text(String),
    /// A longer line (allowed only where [`Lines::next_line`] was told so), not kept: whether it
    /// holds only the characters of numbers and blanks.
    Long {
        /// Whether every byte is a digit, sign, decimal point, exponent or blank.
        numeric: bool,
    },
}

/// The lines of one text file, numbered from 1.
pub(crate) struct Lines {
    reader: BufReader<File>,
    path: PathBuf,
    /// Number of the line last returned.
    pub(crate) number: usize,
    limits: ReadLimits,
    buf: Vec<u8>,
}

impl Lines {
    /// Opens `path` ([`open_regular`]).
    pub(crate) fn open(path: &Path, limits: &ReadLimits) -> Result<Self, DatasetError> {
        Ok(Self {
            reader: BufReader::with_capacity(64 << 10, open_regular(path)?),
            path: path.to_path_buf(),
            number: 0,
            limits: *limits,
            buf: Vec::new(),
        })
    }

    /// The error for something over a limit at the current line.
    pub(crate) fn too_large(&self, message: impl std::fmt::Display) -> DatasetError {
        DatasetError::TooLarge {
            path: self.path.clone(),
            message: format!("line {}: {message}", self.number),
        }
    }

    /// The next line, or `None` at the end of the file. A line over
    /// [`ReadLimits::max_line_bytes`] is [`DatasetError::TooLarge`], unless `long_up_to` allows
    /// more: then a line up to that many bytes is scanned without being kept ([`Line::Long`]).
    pub(crate) fn next_line(
        &mut self,
        long_up_to: Option<u64>,
    ) -> Result<Option<Line>, DatasetError> {
        let keep = self.limits.max_line_bytes;
        let max = long_up_to.unwrap_or(keep as u64).max(keep as u64);
        self.buf.clear();
        let mut total = 0u64;
        let mut kept = true;
        let mut numeric = true;
        let mut any = false;
        loop {
            let chunk = match self.reader.fill_buf() {
                Ok(c) => c,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(DatasetError::io(&self.path, e)),
            };
            if chunk.is_empty() {
                break;
            }
            any = true;
            let (part, ends) = match chunk.iter().position(|&b| b == b'\n') {
                Some(i) => (&chunk[..i], true),
                None => (chunk, false),
            };
            let used = part.len() + usize::from(ends);
            total += part.len() as u64;
            if total > max {
                self.number += 1;
                return Err(
                    self.too_large(format!("the line is longer than the {max} bytes accepted"))
                );
            }
            if kept && self.buf.len() + part.len() <= keep {
                self.buf.extend_from_slice(part);
            } else {
                if kept {
                    numeric = self.buf.iter().all(|&b| is_numeric_byte(b));
                    self.buf.clear();
                    kept = false;
                }
                numeric = numeric && part.iter().all(|&b| is_numeric_byte(b));
            }
            self.reader.consume(used);
            if ends {
                break;
            }
        }
        if !any {
            return Ok(None);
        }
        self.number += 1;
        if !kept {
            return Ok(Some(Line::Long { numeric }));
        }
        if self.buf.last() == Some(&b'\r') {
            self.buf.pop();
        }
        match std::str::from_utf8(&self.buf) {
            Ok(s) => Ok(Some(Line::Text(s.to_owned()))),
            Err(_) => Err(DatasetError::invalid(
                &self.path,
                format!("line {} is not UTF-8 text", self.number),
            )),
        }
    }

    /// The next line, which must be at most [`ReadLimits::max_line_bytes`] long.
    pub(crate) fn next_text(&mut self) -> Result<Option<String>, DatasetError> {
        match self.next_line(None)? {
            Some(Line::Text(s)) => Ok(Some(s)),
            Some(Line::Long { .. }) => Err(self.too_large("the line is too long")),
            None => Ok(None),
        }
    }
}

/// Bytes of the numbers of a COLMAP `POINTS2D[]` line and the blanks between them.
fn is_numeric_byte(b: u8) -> bool {
    b.is_ascii_digit() || matches!(b, b'+' | b'-' | b'.' | b'e' | b'E' | b' ' | b'\t' | b'\r')
}
