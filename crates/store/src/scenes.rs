//! Scenes: the textured meshes of an environment (the newest is current).

use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::db::Store;
use crate::error::{Error, Result};
use crate::images::text_enum;

/// The mesh file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneFormat {
    /// Wavefront OBJ (+ MTL, textures).
    Obj,
    /// glTF with external buffers.
    Gltf,
    /// Binary glTF.
    Glb,
    /// Stanford PLY.
    Ply,
    /// A zip of OBJ + MTL + textures.
    Zip,
}

text_enum!(SceneFormat, "scene format", Obj => "obj", Gltf => "gltf", Glb => "glb", Ply => "ply", Zip => "zip");

/// A scene as stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Scene {
    /// Its id.
    pub id: i64,
    /// Its environment.
    pub environment_id: i64,
    /// The blob with the mesh (or archive).
    pub blob_key: String,
    /// The format.
    pub format: SceneFormat,
    /// Upload time (epoch ms).
    pub created_at: i64,
}

fn from_row(row: &AnyRow) -> Result<Scene> {
    Ok(Scene {
        id: row.try_get("id")?,
        environment_id: row.try_get("environment_id")?,
        blob_key: row.try_get("blob_key")?,
        format: row.try_get::<String, _>("format")?.parse()?,
        created_at: row.try_get("created_at")?,
    })
}

/// The scenes repository; get it with [`Store::scenes`].
#[derive(Debug, Clone, Copy)]
pub struct Scenes<'a> {
    store: &'a Store,
}

impl Store {
    /// The scenes repository.
    pub fn scenes(&self) -> Scenes<'_> {
        Scenes { store: self }
    }
}

impl Scenes<'_> {
    /// Records a new scene for an environment; it becomes the current one.
    pub async fn create(
        &self,
        environment_id: i64,
        blob_key: &str,
        format: SceneFormat,
    ) -> Result<Scene> {
        let row = sqlx::query(
            "INSERT INTO scenes (environment_id, blob_key, format, created_at) VALUES ($1, $2, $3, $4) \
             RETURNING id, environment_id, blob_key, format, created_at",
        )
        .bind(environment_id)
        .bind(blob_key)
        .bind(format.as_str())
        .bind(self.store.now_ms())
        .fetch_one(self.store.pool())
        .await?;
        from_row(&row)
    }

    /// The environment's current (newest) scene.
    pub async fn current(&self, environment_id: i64) -> Result<Option<Scene>> {
        sqlx::query(
            "SELECT id, environment_id, blob_key, format, created_at FROM scenes WHERE environment_id = $1 \
             ORDER BY id DESC LIMIT 1",
        )
        .bind(environment_id)
        .fetch_optional(self.store.pool())
        .await?
        .as_ref()
        .map(from_row)
        .transpose()
    }

    /// All of an environment's scenes, newest first.
    pub async fn list(&self, environment_id: i64) -> Result<Vec<Scene>> {
        sqlx::query(
            "SELECT id, environment_id, blob_key, format, created_at FROM scenes WHERE environment_id = $1 ORDER BY id DESC",
        )
        .bind(environment_id)
        .fetch_all(self.store.pool())
        .await?
        .iter()
        .map(from_row)
        .collect()
    }

    /// One scene by id, or [`Error::NotFound`].
    pub async fn require(&self, id: i64) -> Result<Scene> {
        sqlx::query(
            "SELECT id, environment_id, blob_key, format, created_at FROM scenes WHERE id = $1",
        )
        .bind(id)
        .fetch_optional(self.store.pool())
        .await?
        .as_ref()
        .map(from_row)
        .transpose()?
        .ok_or(Error::NotFound {
            what: "scene",
            id: id.to_string(),
        })
    }
}
