//! Dataset errors: every one names the file, and the line where there is one.

use std::fmt;
use std::path::{Path, PathBuf};

/// A row that could not be imported.
#[derive(Clone, Debug, PartialEq)]
pub struct BadRow {
    /// The file the row is in.
    pub file: PathBuf,
    /// 1-based line number.
    pub line: usize,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for BadRow {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}: {}", self.file.display(), self.line, self.message)
    }
}

/// Why a dataset could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The path is not a dataset this crate recognizes.
    #[error("{}: {message}", path.display())]
    UnknownFormat {
        /// The path given.
        path: PathBuf,
        /// What was looked for.
        message: String,
    },
    /// The dataset as a whole is unusable (no cameras, no images, an unwritable name…).
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The input is over one of the [`crate::limits`] (a line, a row count, a file size): the
    /// read stopped there.
    #[error("{}: {message}", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Which limit, and where.
        message: String,
    },
    /// One or more rows are bad; nothing was imported.
    #[error("{}", format_bad_rows(.0))]
    BadRows(Vec<BadRow>),
}

impl DatasetError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

fn format_bad_rows(rows: &[BadRow]) -> String {
    const SHOWN: usize = 20;
    let mut s = format!(
        "{} bad row{} (nothing imported; --skip-bad drops them):",
        rows.len(),
        if rows.len() == 1 { "" } else { "s" }
    );
    for row in rows.iter().take(SHOWN) {
        s.push_str("\n  ");
        s.push_str(&row.to_string());
    }
    if rows.len() > SHOWN {
        s.push_str(&format!("\n  … and {} more", rows.len() - SHOWN));
    }
    s
}
