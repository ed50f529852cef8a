//! Small helpers shared by the repositories.

use serde::Serialize;
use serde::de::DeserializeOwned;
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

/// Where a typed column is read from: the kind of row, and its id and name for the error.
pub(crate) struct RowRef<'a> {
    pub(crate) table: &'static str,
    pub(crate) id: i64,
    pub(crate) name: &'a str,
}

impl RowRef<'_> {
    fn error(&self, column: &'static str, source: serde_json::Error) -> Error {
        Error::StoredValue {
            table: self.table,
            row: format!("{} ({:?})", self.id, self.name),
            column,
            source,
        }
    }

    /// Reads a NOT NULL JSON TEXT column as `T`; [`Error::StoredValue`] when it does not parse.
    pub(crate) fn typed<T: DeserializeOwned>(
        &self,
        row: &AnyRow,
        column: &'static str,
    ) -> Result<T> {
        let s: String = row.try_get(column)?;
        serde_json::from_str(&s).map_err(|e| self.error(column, e))
    }

    /// Reads a nullable JSON TEXT column as `T`; [`Error::StoredValue`] when it does not parse.
    pub(crate) fn typed_opt<T: DeserializeOwned>(
        &self,
        row: &AnyRow,
        column: &'static str,
    ) -> Result<Option<T>> {
        let s: Option<String> = row.try_get(column)?;
        s.map(|s| serde_json::from_str(&s).map_err(|e| self.error(column, e)))
            .transpose()
    }
}

/// The JSON text of a typed value, encoded as the columns always were: through a
/// `serde_json::Value`, so object keys are sorted (byte-compatible with rows written before the
/// columns were typed).
pub(crate) fn typed_text<T: Serialize>(v: &T, column: &'static str) -> Result<String> {
    serde_json::to_value(v)
        .map(|v| v.to_string())
        .map_err(|source| Error::Json { column, source })
}

/// [`typed_text`] of an optional value.
pub(crate) fn typed_text_opt<T: Serialize>(
    v: Option<&T>,
    column: &'static str,
) -> Result<Option<String>> {
    v.map(|v| typed_text(v, column)).transpose()
}

/// The JSON text of a camera to store, after [`Camera::validate`](squeezepose_geom::Camera::validate)
/// (positive finite intrinsics, a bounded image size): every writer of a camera column goes
/// through here, so no route can store one a render job could not allocate.
pub(crate) fn camera_text(v: Option<&squeezepose_geom::Camera>) -> Result<Option<String>> {
    if let Some(c) = v {
        c.validate()
            .map_err(|e| Error::InvalidArgument(format!("camera: {e}")))?;
    }
    typed_text_opt(v, "camera")
}

/// `serialize_with` for the typed fields of a record: the same JSON as the column holds (keys
/// sorted, as when the fields were `serde_json::Value`s).
pub(crate) fn as_stored<T: Serialize, S: serde::Serializer>(
    v: &T,
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    serde_json::to_value(v)
        .map_err(serde::ser::Error::custom)?
        .serialize(s)
}
