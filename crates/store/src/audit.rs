//! The audit log: who did what to which target, append-only.

use serde::Serialize;
use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::db::Store;
use crate::error::Result;
use crate::util::json;

/// One audit entry as stored.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AuditEntry {
    /// Its id (increasing).
    pub id: i64,
    /// When (epoch ms).
    pub at: i64,
    /// Who: an API key prefix, `cli`, or a worker id.
    pub actor: String,
    /// What, as `noun.verb` (`environment.create`, `model.activate`, `key.revoke`).
    pub action: String,
    /// Which (`env:3`, `model:3/7`, …).
    pub target: String,
    /// Anything else, as JSON.
    pub details: Value,
}

fn from_row(row: &AnyRow) -> Result<AuditEntry> {
    Ok(AuditEntry {
        id: row.try_get("id")?,
        at: row.try_get("at")?,
        actor: row.try_get("actor")?,
        action: row.try_get("action")?,
        target: row.try_get("target")?,
        details: json(row, "details")?,
    })
}

/// The audit log; get it with [`Store::audit_log`].
#[derive(Debug, Clone, Copy)]
pub struct AuditLog<'a> {
    store: &'a Store,
}

impl Store {
    /// The audit log.
    pub fn audit_log(&self) -> AuditLog<'_> {
        AuditLog { store: self }
    }
}

impl AuditLog<'_> {
    /// Appends an entry; answers it.
    pub async fn append(
        &self,
        actor: &str,
        action: &str,
        target: &str,
        details: &Value,
    ) -> Result<AuditEntry> {
        let row = sqlx::query(
            "INSERT INTO audit_log (at, actor, action, target, details) VALUES ($1, $2, $3, $4, $5) \
             RETURNING id, at, actor, action, target, details",
        )
        .bind(self.store.now_ms())
        .bind(actor)
        .bind(action)
        .bind(target)
        .bind(details.to_string())
        .fetch_one(self.store.pool())
        .await?;
        from_row(&row)
    }

    /// The newest entries (optionally of one action), below `before_id` when paging.
    pub async fn list(
        &self,
        action: Option<&str>,
        before_id: Option<i64>,
        limit: u32,
    ) -> Result<Vec<AuditEntry>> {
        let limit = i64::from(limit.clamp(1, 1000));
        let sql = format!(
            "SELECT id, at, actor, action, target, details FROM audit_log WHERE ($1 IS NULL OR action = $1) \
             AND id < $2 ORDER BY id DESC LIMIT {limit}"
        );
        sqlx::query(&sql)
            .bind(action)
            .bind(before_id.unwrap_or(i64::MAX))
            .fetch_all(self.store.pool())
            .await?
            .iter()
            .map(from_row)
            .collect()
    }
}
