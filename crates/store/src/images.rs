//! Posed images of an environment: split, source, pose, camera and the blob holding the pixels.

use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;
use squeezepose_geom::{Camera, Pose};

use crate::db::Store;
use crate::error::{Error, Result};
use crate::util::{RowRef, as_stored, camera_text, is_unique_violation, typed_text};

/// Which split an image belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training.
    Train,
    /// Validation (early stopping).
    Val,
    /// Test (evaluation only; never rendered images).
    Test,
}

/// Where an image came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// A real photograph.
    Real,
    /// Rendered from the environment's scene (augmentation).
    Rendered,
}

macro_rules! text_enum {
    ($t:ty, $what:literal, $($v:ident => $s:literal),+) => {
        impl $t {
            /// The stored name.
            pub fn as_str(self) -> &'static str {
                match self { $(Self::$v => $s),+ }
            }
        }
        impl ::std::fmt::Display for $t {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.write_str(self.as_str())
            }
        }
        impl ::std::str::FromStr for $t {
            type Err = Error;
            fn from_str(s: &str) -> Result<Self> {
                match s {
                    $($s => Ok(Self::$v),)+
                    other => Err(Error::UnknownValue { what: $what, value: other.to_owned() }),
                }
            }
        }
    };
}
pub(crate) use text_enum;

text_enum!(Split, "split", Train => "train", Val => "val", Test => "test");
text_enum!(Source, "image source", Real => "real", Rendered => "rendered");

/// A new image.
#[derive(Debug, Clone)]
pub struct NewImage {
    /// Its environment.
    pub environment_id: i64,
    /// Unique within the environment (e.g. the dataset's relative path, or `render/<job>/<n>.png`).
    pub name: String,
    /// Its split.
    pub split: Split,
    /// Real or rendered.
    pub source: Source,
    /// The camera-to-world pose (stored as DESIGN §3 JSON).
    pub pose: Pose,
    /// Intrinsics, when they differ from the environment's.
    pub camera: Option<Camera>,
    /// The blob holding the encoded image.
    pub blob_key: String,
    /// The render job that produced it.
    pub produced_by_job: Option<i64>,
}

/// An image as stored.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Image {
    /// Its id.
    pub id: i64,
    /// Its environment.
    pub environment_id: i64,
    /// Unique within the environment.
    pub name: String,
    /// Its split.
    pub split: Split,
    /// Real or rendered.
    pub source: Source,
    /// Camera-to-world pose.
    #[serde(serialize_with = "as_stored")]
    pub pose: Pose,
    /// Intrinsics override.
    #[serde(serialize_with = "as_stored")]
    pub camera: Option<Camera>,
    /// The blob with the pixels.
    pub blob_key: String,
    /// The render job that produced it.
    pub produced_by_job: Option<i64>,
    /// Creation time (epoch ms).
    pub created_at: i64,
}

/// A filter for [`Images::list`].
#[derive(Debug, Clone, Default)]
pub struct ImageFilter {
    /// Only this split.
    pub split: Option<Split>,
    /// Only this source.
    pub source: Option<Source>,
    /// Only ids above this (pagination, ascending).
    pub after_id: Option<i64>,
    /// At most this many (default 1000, at most 10000).
    pub limit: Option<u32>,
}

const COLUMNS: &str =
    "id, environment_id, name, split, source, pose, camera, blob_key, produced_by_job, created_at";

/// Pose and camera are parsed here, once; a stored value that does not parse is
/// [`Error::StoredValue`] naming the image.
fn from_row(row: &AnyRow) -> Result<Image> {
    let id: i64 = row.try_get("id")?;
    let name: String = row.try_get("name")?;
    let at = RowRef {
        table: "image",
        id,
        name: &name,
    };
    Ok(Image {
        pose: at.typed(row, "pose")?,
        camera: at.typed_opt(row, "camera")?,
        id,
        name,
        environment_id: row.try_get("environment_id")?,
        split: row.try_get::<String, _>("split")?.parse()?,
        source: row.try_get::<String, _>("source")?.parse()?,
        blob_key: row.try_get("blob_key")?,
        produced_by_job: row.try_get("produced_by_job")?,
        created_at: row.try_get("created_at")?,
    })
}

/// The `INSERT` of one image, returning its row; with `ignore_conflict`, a taken name inserts
/// nothing.
fn insert_sql(ignore_conflict: bool) -> String {
    format!(
        "INSERT INTO images (environment_id, name, split, source, pose, camera, blob_key, produced_by_job, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) {} RETURNING {COLUMNS}",
        if ignore_conflict {
            "ON CONFLICT (environment_id, name) DO NOTHING"
        } else {
            ""
        }
    )
}

/// [`insert_sql`] bound to `new`, after the checks every stored image passes (rendered images
/// never enter the test split; the camera is validated).
fn insert_query<'q>(
    sql: &'q str,
    new: &'q NewImage,
    now: i64,
) -> Result<sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments<'q>>> {
    if new.source == Source::Rendered && new.split == Split::Test {
        return Err(Error::InvalidArgument(
            "rendered images never enter the test split".into(),
        ));
    }
    Ok(sqlx::query(sql)
        .bind(new.environment_id)
        .bind(&new.name)
        .bind(new.split.as_str())
        .bind(new.source.as_str())
        .bind(typed_text(&new.pose, "pose")?)
        .bind(camera_text(new.camera.as_ref())?)
        .bind(&new.blob_key)
        .bind(new.produced_by_job)
        .bind(now))
}

/// What [`Images::import`] stored.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    /// The images, in the order given.
    pub images: Vec<Image>,
    /// Whether the import's camera became the environment's (it had none).
    pub camera_set: bool,
}

/// The images repository; get it with [`Store::images`].
#[derive(Debug, Clone, Copy)]
pub struct Images<'a> {
    store: &'a Store,
}

impl Store {
    /// The images repository.
    pub fn images(&self) -> Images<'_> {
        Images { store: self }
    }
}

impl Images<'_> {
    /// Adds an image; [`Error::AlreadyExists`] when the name is taken in the environment.
    /// Rendered images never enter the test split ([`Error::InvalidArgument`]).
    pub async fn create(&self, new: &NewImage) -> Result<Image> {
        self.insert(new, false)
            .await?
            .ok_or_else(|| Error::AlreadyExists {
                what: "image",
                value: new.name.clone(),
            })
    }

    /// Adds an image, or returns the one already stored under that name: the idempotent form
    /// for job effects.
    pub async fn create_or_get(&self, new: &NewImage) -> Result<Image> {
        match self.insert(new, true).await? {
            Some(img) => Ok(img),
            None => self
                .get_by_name(new.environment_id, &new.name)
                .await?
                .ok_or_else(|| Error::NotFound {
                    what: "image",
                    id: new.name.clone(),
                }),
        }
    }

    /// Adds a whole dataset in one transaction, all or nothing: either every image is stored
    /// (and, when the environment had no camera, `camera` becomes its camera) or nothing is,
    /// whatever happens on the way, a crash of this process included (the database never
    /// commits a transaction its client did not finish). [`Error::AlreadyExists`] names the first
    /// taken name. Answers the images, in order, and whether the camera was set.
    pub async fn import(
        &self,
        environment_id: i64,
        images: &[NewImage],
        camera: Option<&Camera>,
    ) -> Result<Imported> {
        let now = self.store.now_ms();
        let sql = insert_sql(false);
        let mut tx = self.store.pool().begin().await?;
        let mut out = Vec::with_capacity(images.len());
        for new in images {
            if new.environment_id != environment_id {
                return Err(Error::InvalidArgument(format!(
                    "image {:?} is of another environment than the import's",
                    new.name
                )));
            }
            let r = insert_query(&sql, new, now)?.fetch_one(&mut *tx).await;
            match r {
                Ok(row) => out.push(from_row(&row)?),
                // Dropping the transaction rolls it back.
                Err(e) if is_unique_violation(&e) => {
                    return Err(Error::AlreadyExists {
                        what: "image",
                        value: new.name.clone(),
                    });
                }
                Err(e) => return Err(e.into()),
            }
        }
        let camera_set = match camera {
            None => false,
            Some(c) => {
                sqlx::query(
                    "UPDATE environments SET camera = $1, updated_at = $2 WHERE id = $3 AND camera IS NULL",
                )
                .bind(camera_text(Some(c))?)
                .bind(now)
                .bind(environment_id)
                .execute(&mut *tx)
                .await?
                .rows_affected()
                    == 1
            }
        };
        tx.commit().await?;
        Ok(Imported {
            images: out,
            camera_set,
        })
    }

    async fn insert(&self, new: &NewImage, ignore_conflict: bool) -> Result<Option<Image>> {
        let sql = insert_sql(ignore_conflict);
        let r = insert_query(&sql, new, self.store.now_ms())?
            .fetch_optional(self.store.pool())
            .await;
        match r {
            Ok(row) => row.as_ref().map(from_row).transpose(),
            Err(e) if is_unique_violation(&e) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    /// One image by id.
    pub async fn get(&self, id: i64) -> Result<Option<Image>> {
        let sql = format!("SELECT {COLUMNS} FROM images WHERE id = $1");
        sqlx::query(&sql)
            .bind(id)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// One image by environment and name.
    pub async fn get_by_name(&self, environment_id: i64, name: &str) -> Result<Option<Image>> {
        let sql = format!("SELECT {COLUMNS} FROM images WHERE environment_id = $1 AND name = $2");
        sqlx::query(&sql)
            .bind(environment_id)
            .bind(name)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// An environment's images matching `filter`, by ascending id.
    pub async fn list(&self, environment_id: i64, filter: &ImageFilter) -> Result<Vec<Image>> {
        let limit = i64::from(filter.limit.unwrap_or(1000).clamp(1, 10_000));
        let sql = format!(
            "SELECT {COLUMNS} FROM images WHERE environment_id = $1 AND ($2 IS NULL OR split = $2) \
             AND ($3 IS NULL OR source = $3) AND id > $4 ORDER BY id LIMIT {limit}"
        );
        sqlx::query(&sql)
            .bind(environment_id)
            .bind(filter.split.map(Split::as_str))
            .bind(filter.source.map(Source::as_str))
            .bind(filter.after_id.unwrap_or(0))
            .fetch_all(self.store.pool())
            .await?
            .iter()
            .map(from_row)
            .collect()
    }

    /// How many images an environment has in a split (all splits when `None`).
    pub async fn count(&self, environment_id: i64, split: Option<Split>) -> Result<i64> {
        let row = sqlx::query("SELECT COUNT(*) AS n FROM images WHERE environment_id = $1 AND ($2 IS NULL OR split = $2)")
            .bind(environment_id)
            .bind(split.map(Split::as_str))
            .fetch_one(self.store.pool())
            .await?;
        Ok(row.try_get("n")?)
    }

    /// Deletes an image; answers whether it existed. The blob is left to the caller.
    pub async fn delete(&self, id: i64) -> Result<bool> {
        let r = sqlx::query("DELETE FROM images WHERE id = $1")
            .bind(id)
            .execute(self.store.pool())
            .await?;
        Ok(r.rows_affected() == 1)
    }
}
