//! Small helpers shared by the repositories.

use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::error::{Error, Result};

/// Whether a database error is a unique-constraint violation.
pub(crate) fn is_unique_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(db) if db.kind() == sqlx::error::ErrorKind::UniqueViolation)
}

/// Reads a nullable JSON TEXT column.
pub(crate) fn json_opt(row: &AnyRow, column: &'static str) -> Result<Option<Value>> {
    let s: Option<String> = row.try_get(column)?;
    s.map(|s| serde_json::from_str(&s).map_err(|source| Error::Json { column, source }))
        .transpose()
}

/// Reads a NOT NULL JSON TEXT column.
pub(crate) fn json(row: &AnyRow, column: &'static str) -> Result<Value> {
    let s: String = row.try_get(column)?;
    serde_json::from_str(&s).map_err(|source| Error::Json { column, source })
}

/// Serializes an optional JSON value for a TEXT column.
pub(crate) fn json_text(v: &Option<Value>) -> Option<String> {
    v.as_ref().map(Value::to_string)
}
