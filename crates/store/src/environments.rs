//! Environments: a mapped place with its camera, geodetic origin and extent.

use serde::Serialize;
use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;
use squeezepose_geom::{Camera, Geodetic};

use crate::db::Store;
use crate::error::{Error, Result};
use crate::util::{
    RowRef, as_stored, camera_text, is_unique_violation, json_opt, json_text, typed_text_opt,
};

/// An environment as stored. Camera and origin are typed (`squeezepose-geom`), parsed once as the
/// row is read; a stored value that does not parse is [`Error::StoredValue`]. The extent is
/// free-form JSON.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Environment {
    /// Its id.
    pub id: i64,
    /// Unique name, used in URLs.
    pub name: String,
    /// Free text.
    pub description: String,
    /// Camera intrinsics.
    #[serde(serialize_with = "as_stored")]
    pub camera: Option<Camera>,
    /// WGS84 origin of the local ENU frame, when geo-referenced.
    #[serde(serialize_with = "as_stored")]
    pub geodetic_origin: Option<Geodetic>,
    /// Bounding box of the mapped area in world metres.
    pub extent: Option<Value>,
    /// Creation time (epoch ms).
    pub created_at: i64,
    /// Last change (epoch ms).
    pub updated_at: i64,
}

/// The fields of a new environment, or of an update (where `None` leaves a field as it is).
#[derive(Debug, Clone, Default)]
pub struct EnvironmentFields {
    /// Free text.
    pub description: Option<String>,
    /// Camera intrinsics.
    pub camera: Option<Camera>,
    /// Geodetic origin.
    pub geodetic_origin: Option<Geodetic>,
    /// Extent.
    pub extent: Option<Value>,
}

const COLUMNS: &str =
    "id, name, description, camera, geodetic_origin, extent, created_at, updated_at";

fn from_row(row: &AnyRow) -> Result<Environment> {
    let id: i64 = row.try_get("id")?;
    let name: String = row.try_get("name")?;
    let at = RowRef {
        table: "environment",
        id,
        name: &name,
    };
    Ok(Environment {
        camera: at.typed_opt(row, "camera")?,
        geodetic_origin: at.typed_opt(row, "geodetic_origin")?,
        id,
        name,
        description: row.try_get("description")?,
        extent: json_opt(row, "extent")?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
    })
}

/// The environments repository; get it with [`Store::environments`].
#[derive(Debug, Clone, Copy)]
pub struct Environments<'a> {
    store: &'a Store,
}

impl Store {
    /// The environments repository.
    pub fn environments(&self) -> Environments<'_> {
        Environments { store: self }
    }
}

/// An environment name: 1–128 characters of `[A-Za-z0-9._-]`, the first a letter or digit, so that
/// no name reads as a path (`.`, `..`), a hidden file (`.x`) or a command-line flag (`-x`).
pub fn valid_name(name: &str) -> bool {
    name.len() <= 128
        && name.starts_with(|c: char| c.is_ascii_alphanumeric())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

/// The longest description an environment may have, bytes.
pub const MAX_DESCRIPTION_BYTES: usize = 4096;

fn check_description(fields: &EnvironmentFields) -> Result<()> {
    match &fields.description {
        Some(d) if d.len() > MAX_DESCRIPTION_BYTES => Err(Error::InvalidArgument(format!(
            "description must be at most {MAX_DESCRIPTION_BYTES} bytes (got {})",
            d.len()
        ))),
        _ => Ok(()),
    }
}

impl Environments<'_> {
    /// Creates an environment; [`Error::AlreadyExists`] when the name is taken.
    pub async fn create(&self, name: &str, fields: EnvironmentFields) -> Result<Environment> {
        if !valid_name(name) {
            return Err(Error::InvalidArgument(format!(
                "environment name {name:?} must be 1–128 characters of [A-Za-z0-9._-] starting \
                 with a letter or digit"
            )));
        }
        check_description(&fields)?;
        let now = self.store.now_ms();
        let sql = format!(
            "INSERT INTO environments (name, description, camera, geodetic_origin, extent, created_at, updated_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $6) RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(name)
            .bind(fields.description.unwrap_or_default())
            .bind(camera_text(fields.camera.as_ref())?)
            .bind(typed_text_opt(
                fields.geodetic_origin.as_ref(),
                "geodetic_origin",
            )?)
            .bind(json_text(&fields.extent))
            .bind(now)
            .fetch_one(self.store.pool())
            .await
            .map_err(|e| {
                if is_unique_violation(&e) {
                    Error::AlreadyExists {
                        what: "environment",
                        value: name.to_owned(),
                    }
                } else {
                    e.into()
                }
            })?;
        from_row(&row)
    }

    /// One environment by id.
    pub async fn get(&self, id: i64) -> Result<Option<Environment>> {
        let sql = format!("SELECT {COLUMNS} FROM environments WHERE id = $1");
        sqlx::query(&sql)
            .bind(id)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// One environment by name.
    pub async fn get_by_name(&self, name: &str) -> Result<Option<Environment>> {
        let sql = format!("SELECT {COLUMNS} FROM environments WHERE name = $1");
        sqlx::query(&sql)
            .bind(name)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// All environments by name.
    pub async fn list(&self) -> Result<Vec<Environment>> {
        let sql = format!("SELECT {COLUMNS} FROM environments ORDER BY name");
        sqlx::query(&sql)
            .fetch_all(self.store.pool())
            .await?
            .iter()
            .map(from_row)
            .collect()
    }

    /// Changes the given fields; [`Error::NotFound`] when there is no such environment.
    pub async fn update(&self, id: i64, fields: EnvironmentFields) -> Result<Environment> {
        check_description(&fields)?;
        let now = self.store.now_ms();
        let sql = format!(
            "UPDATE environments SET description = COALESCE($1, description), camera = COALESCE($2, camera), \
             geodetic_origin = COALESCE($3, geodetic_origin), extent = COALESCE($4, extent), updated_at = $5 \
             WHERE id = $6 RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(fields.description)
            .bind(camera_text(fields.camera.as_ref())?)
            .bind(typed_text_opt(
                fields.geodetic_origin.as_ref(),
                "geodetic_origin",
            )?)
            .bind(json_text(&fields.extent))
            .bind(now)
            .bind(id)
            .fetch_optional(self.store.pool())
            .await?;
        row.as_ref()
            .map(from_row)
            .transpose()?
            .ok_or(Error::NotFound {
                what: "environment",
                id: id.to_string(),
            })
    }

    /// Deletes an environment and, by cascade, its images, scenes, models, jobs and scoped keys.
    /// Answers whether it existed.
    pub async fn delete(&self, id: i64) -> Result<bool> {
        let r = sqlx::query("DELETE FROM environments WHERE id = $1")
            .bind(id)
            .execute(self.store.pool())
            .await?;
        Ok(r.rows_affected() == 1)
    }
}
