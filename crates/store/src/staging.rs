//! Staged blobs: the content-addressed blobs an upload writes before the transaction that
//! references them. An upload [`Staging::stage`]s its keys first, writes the blobs, commits its
//! rows, then [`Staging::unstage`]s the batch. A process killed anywhere in between leaves
//! unreferenced blobs and their staged keys; [`Staging::collect`] (run at start) deletes the
//! blobs of batches older than any upload takes that no image, scene or model references, and
//! that no newer batch has staged again.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use sqlx::Row;

use crate::blobs::BlobStore;
use crate::db::Store;
use crate::error::Result;

/// The staged-blobs repository.
pub struct Staging<'a> {
    store: &'a Store,
}

impl Store {
    /// The staged-blobs repository.
    pub fn staging(&self) -> Staging<'_> {
        Staging { store: self }
    }
}

impl Staging<'_> {
    /// A new batch name, unique across processes (nothing is written yet).
    pub fn new_batch(&self) -> String {
        static N: AtomicU64 = AtomicU64::new(0);
        format!(
            "{}-{}-{}",
            self.store.now_ms(),
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        )
    }

    /// Records that the blobs `keys` of `batch` are about to be written (call it before
    /// writing them).
    pub async fn add(&self, batch: &str, keys: &[String]) -> Result<()> {
        let now = self.store.now_ms();
        let mut tx = self.store.pool().begin().await?;
        for key in keys {
            sqlx::query(
                "INSERT INTO staged_blobs (batch, blob_key, staged_at) VALUES ($1, $2, $3)",
            )
            .bind(batch)
            .bind(key)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// A new batch with `keys` staged (see [`Staging::add`]).
    pub async fn stage(&self, keys: &[String]) -> Result<String> {
        let batch = self.new_batch();
        self.add(&batch, keys).await?;
        Ok(batch)
    }

    /// Forgets a batch: its blobs are referenced now (or the upload failed cleanly and a later
    /// [`Staging::collect`] may not need them either way).
    pub async fn unstage(&self, batch: &str) -> Result<()> {
        sqlx::query("DELETE FROM staged_blobs WHERE batch = $1")
            .bind(batch)
            .execute(self.store.pool())
            .await?;
        Ok(())
    }

    /// How many keys are staged (all batches).
    pub async fn count(&self) -> Result<i64> {
        let row = sqlx::query("SELECT COUNT(*) AS n FROM staged_blobs")
            .fetch_one(self.store.pool())
            .await?;
        Ok(row.try_get("n")?)
    }

    /// Deletes the blobs of batches staged more than `older_than` ago (longer than any upload
    /// takes) that nothing references and no newer batch stages, and forgets those batches.
    /// Answers how many blobs were deleted.
    pub async fn collect(&self, blobs: &BlobStore, older_than: Duration) -> Result<usize> {
        let cutoff = self
            .store
            .now_ms()
            .saturating_sub(i64::try_from(older_than.as_millis()).unwrap_or(i64::MAX));
        let keys: Vec<String> =
            sqlx::query("SELECT DISTINCT blob_key FROM staged_blobs WHERE staged_at < $1")
                .bind(cutoff)
                .fetch_all(self.store.pool())
                .await?
                .iter()
                .map(|r| r.try_get("blob_key"))
                .collect::<std::result::Result<_, _>>()?;
        let mut deleted = 0;
        for key in keys {
            sqlx::query("DELETE FROM staged_blobs WHERE blob_key = $1 AND staged_at < $2")
                .bind(&key)
                .bind(cutoff)
                .execute(self.store.pool())
                .await?;
            // Still wanted: referenced by a row, or staged again by an upload under way.
            let row = sqlx::query(
                "SELECT (SELECT COUNT(*) FROM images WHERE blob_key = $1) \
                 + (SELECT COUNT(*) FROM scenes WHERE blob_key = $1) \
                 + (SELECT COUNT(*) FROM models WHERE blob_key = $1) \
                 + (SELECT COUNT(*) FROM staged_blobs WHERE blob_key = $1) AS n",
            )
            .bind(&key)
            .fetch_one(self.store.pool())
            .await?;
            let uses: i64 = row.try_get("n")?;
            if uses == 0 {
                blobs.delete(&key).await?;
                deleted += 1;
            }
        }
        if deleted > 0 {
            tracing::info!(deleted, "deleted the blobs of interrupted uploads");
        }
        Ok(deleted)
    }
}
