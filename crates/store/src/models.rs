//! Model versions of an environment: the ONNX blob, metrics, and which one is active.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::db::{Backend, Store};
use crate::error::{Error, Result};
use crate::images::text_enum;
use crate::util::{is_unique_violation, json};

/// Where a model version is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelStatus {
    /// Trained, not serving.
    Candidate,
    /// Serving (at most one per environment).
    Active,
    /// Served before, replaced.
    Retired,
}

text_enum!(ModelStatus, "model status", Candidate => "candidate", Active => "active", Retired => "retired");

/// A model version as stored.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Model {
    /// Its id.
    pub id: i64,
    /// Its environment.
    pub environment_id: i64,
    /// 1, 2, … within the environment.
    pub version: i64,
    /// The blob with the ONNX file.
    pub blob_key: String,
    /// Evaluation metrics (DESIGN §9's `eval --json` shape).
    pub metrics: Value,
    /// Candidate, active or retired.
    pub status: ModelStatus,
    /// The job that trained it (unique: a re-run of that job finds this row).
    pub trained_by_job: Option<i64>,
    /// Creation time (epoch ms).
    pub created_at: i64,
    /// When it was last activated (epoch ms).
    pub activated_at: Option<i64>,
}

const COLUMNS: &str = "id, environment_id, version, blob_key, metrics, status, trained_by_job, created_at, activated_at";

fn from_row(row: &AnyRow) -> Result<Model> {
    Ok(Model {
        id: row.try_get("id")?,
        environment_id: row.try_get("environment_id")?,
        version: row.try_get("version")?,
        blob_key: row.try_get("blob_key")?,
        metrics: json(row, "metrics")?,
        status: row.try_get::<String, _>("status")?.parse()?,
        trained_by_job: row.try_get("trained_by_job")?,
        created_at: row.try_get("created_at")?,
        activated_at: row.try_get("activated_at")?,
    })
}

/// The PostgreSQL `NOTIFY` channel of model changes; the payload is the environment's name.
/// [`Models::activate`] announces on it (and [`Models::announce`] for other changes); every API
/// replica's model registry listens on it. SQLite replicas poll.
pub const MODELS_CHANNEL: &str = "squeezepose_models";

/// The models repository; get it with [`Store::models`].
#[derive(Debug, Clone, Copy)]
pub struct Models<'a> {
    store: &'a Store,
}

impl Store {
    /// The models repository.
    pub fn models(&self) -> Models<'_> {
        Models { store: self }
    }
}

impl Models<'_> {
    /// Records a new candidate version (the next number in the environment). With
    /// `trained_by_job` set this is idempotent: a second call for the same job returns the first
    /// row, so a job re-run after a crash never publishes two versions.
    pub async fn create_for_job(
        &self,
        environment_id: i64,
        blob_key: &str,
        metrics: &Value,
        trained_by_job: Option<i64>,
    ) -> Result<Model> {
        let sql = format!(
            "INSERT INTO models (environment_id, version, blob_key, metrics, status, trained_by_job, created_at) \
             VALUES ($1, (SELECT COALESCE(MAX(version), 0) + 1 FROM models WHERE environment_id = $1), $2, $3, \
             'candidate', $4, $5) ON CONFLICT (trained_by_job) DO NOTHING RETURNING {COLUMNS}"
        );
        for _ in 0..10 {
            let r = sqlx::query(&sql)
                .bind(environment_id)
                .bind(blob_key)
                .bind(metrics.to_string())
                .bind(trained_by_job)
                .bind(self.store.now_ms())
                .fetch_optional(self.store.pool())
                .await;
            match r {
                Ok(Some(row)) => return from_row(&row),
                Ok(None) => {
                    let job = trained_by_job.unwrap_or_default();
                    let sql = format!("SELECT {COLUMNS} FROM models WHERE trained_by_job = $1");
                    let row = sqlx::query(&sql)
                        .bind(job)
                        .fetch_one(self.store.pool())
                        .await?;
                    return from_row(&row);
                }
                // Two writers took the same next version number: take the next one.
                Err(e) if is_unique_violation(&e) => continue,
                Err(e) => return Err(e.into()),
            }
        }
        Err(Error::InvalidArgument(
            "could not allocate a model version after 10 tries".into(),
        ))
    }

    /// One model by id.
    pub async fn get(&self, id: i64) -> Result<Option<Model>> {
        let sql = format!("SELECT {COLUMNS} FROM models WHERE id = $1");
        sqlx::query(&sql)
            .bind(id)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// One version of an environment's model.
    pub async fn get_version(&self, environment_id: i64, version: i64) -> Result<Option<Model>> {
        let sql =
            format!("SELECT {COLUMNS} FROM models WHERE environment_id = $1 AND version = $2");
        sqlx::query(&sql)
            .bind(environment_id)
            .bind(version)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// The model trained by a job, if it recorded one.
    pub async fn get_by_job(&self, job_id: i64) -> Result<Option<Model>> {
        let sql = format!("SELECT {COLUMNS} FROM models WHERE trained_by_job = $1");
        sqlx::query(&sql)
            .bind(job_id)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// An environment's versions, newest first.
    pub async fn list(&self, environment_id: i64) -> Result<Vec<Model>> {
        let sql =
            format!("SELECT {COLUMNS} FROM models WHERE environment_id = $1 ORDER BY version DESC");
        sqlx::query(&sql)
            .bind(environment_id)
            .fetch_all(self.store.pool())
            .await?
            .iter()
            .map(from_row)
            .collect()
    }

    /// The environment's active version.
    pub async fn active(&self, environment_id: i64) -> Result<Option<Model>> {
        let sql =
            format!("SELECT {COLUMNS} FROM models WHERE environment_id = $1 AND status = 'active'");
        sqlx::query(&sql)
            .bind(environment_id)
            .fetch_optional(self.store.pool())
            .await?
            .as_ref()
            .map(from_row)
            .transpose()
    }

    /// Makes `version` the active one (promote or roll back); the previous active version is
    /// retired in the same transaction. On PostgreSQL the activation is announced on
    /// [`MODELS_CHANNEL`] by that transaction (delivered when it commits, never for a rollback),
    /// so whoever activates (the API, a worker, `squeezepose serve --publish`) reaches every
    /// replica.
    pub async fn activate(&self, environment_id: i64, version: i64) -> Result<Model> {
        let now = self.store.now_ms();
        let mut tx = self.store.pool().begin().await?;
        sqlx::query(
            "UPDATE models SET status = 'retired' WHERE environment_id = $1 AND status = 'active' AND version <> $2",
        )
        .bind(environment_id)
        .bind(version)
        .execute(&mut *tx)
        .await?;
        let sql = format!(
            "UPDATE models SET status = 'active', activated_at = $1 WHERE environment_id = $2 AND version = $3 \
             RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(now)
            .bind(environment_id)
            .bind(version)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(row) = row else {
            tx.rollback().await?;
            return Err(Error::NotFound {
                what: "model version",
                id: format!("{environment_id}/{version}"),
            });
        };
        let model = from_row(&row)?;
        if self.store.backend() == Backend::Postgres {
            sqlx::query("SELECT pg_notify($1, name) FROM environments WHERE id = $2")
                .bind(MODELS_CHANNEL)
                .bind(environment_id)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(model)
    }

    /// Tells every replica listening on PostgreSQL that `environment`'s models changed in another
    /// way than [`Models::activate`] (which announces itself); a no-op on SQLite.
    pub async fn announce(&self, environment: &str) -> Result<()> {
        if self.store.backend() == Backend::Postgres {
            sqlx::query("SELECT pg_notify($1, $2)")
                .bind(MODELS_CHANNEL)
                .bind(environment)
                .execute(self.store.pool())
                .await?;
        }
        Ok(())
    }

    /// Replaces a version's metrics (after evaluation).
    pub async fn set_metrics(&self, id: i64, metrics: &Value) -> Result<Model> {
        let sql = format!("UPDATE models SET metrics = $1 WHERE id = $2 RETURNING {COLUMNS}");
        let row = sqlx::query(&sql)
            .bind(metrics.to_string())
            .bind(id)
            .fetch_optional(self.store.pool())
            .await?;
        row.as_ref()
            .map(from_row)
            .transpose()?
            .ok_or(Error::NotFound {
                what: "model",
                id: id.to_string(),
            })
    }
}
