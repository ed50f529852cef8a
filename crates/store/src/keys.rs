//! API keys: created once (the plaintext is shown only then), stored as a SHA-256 hash, looked
//! up by their public prefix, optionally scoped to one environment, revocable.
//!
//! A key reads `sp_<prefix>_<secret>` (12 and 40 hex digits). Keys are random with 208 bits of
//! entropy, so a plain SHA-256 (no slow password hash) is the right digest.

use rand::RngCore;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::db::Store;
use crate::error::{Error, Result};
use crate::images::text_enum;

/// What a key may do; each role includes the ones below it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Read and localize.
    Reader,
    /// Also write environments, datasets, jobs and models.
    Operator,
    /// Also manage keys.
    Admin,
}

text_enum!(Role, "role", Reader => "reader", Operator => "operator", Admin => "admin");

impl Role {
    /// Whether this role includes `required`.
    pub fn allows(self, required: Role) -> bool {
        self >= required
    }
}

/// A key as stored (without its secret).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ApiKey {
    /// Its id.
    pub id: i64,
    /// The public part (`sp_<prefix>_…`), safe to log.
    pub prefix: String,
    /// Its role.
    pub role: Role,
    /// The only environment it may touch, when scoped.
    pub environment_id: Option<i64>,
    /// A note for humans.
    pub label: String,
    /// Creation time (epoch ms).
    pub created_at: i64,
    /// Last successful verification (epoch ms).
    pub last_used_at: Option<i64>,
    /// When it was revoked (epoch ms).
    pub revoked_at: Option<i64>,
}

const COLUMNS: &str =
    "id, prefix, hash, role, environment_id, label, created_at, last_used_at, revoked_at";

fn from_row(row: &AnyRow) -> Result<ApiKey> {
    Ok(ApiKey {
        id: row.try_get("id")?,
        prefix: row.try_get("prefix")?,
        role: row.try_get::<String, _>("role")?.parse()?,
        environment_id: row.try_get("environment_id")?,
        label: row.try_get("label")?,
        created_at: row.try_get("created_at")?,
        last_used_at: row.try_get("last_used_at")?,
        revoked_at: row.try_get("revoked_at")?,
    })
}

fn digest(key: &str) -> String {
    hex::encode(Sha256::digest(key.as_bytes()))
}

/// Compares two equal-length strings in time independent of where they differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The API keys repository; get it with [`Store::api_keys`].
#[derive(Debug, Clone, Copy)]
pub struct ApiKeys<'a> {
    store: &'a Store,
}

impl Store {
    /// The API keys repository.
    pub fn api_keys(&self) -> ApiKeys<'_> {
        ApiKeys { store: self }
    }
}

impl ApiKeys<'_> {
    /// Creates a key; answers the plaintext (show it once, it is not stored) and the record.
    pub async fn create(
        &self,
        role: Role,
        environment_id: Option<i64>,
        label: &str,
    ) -> Result<(String, ApiKey)> {
        let mut bytes = [0u8; 26];
        rand::rng().fill_bytes(&mut bytes);
        let prefix = format!("sp_{}", hex::encode(&bytes[..6]));
        let plaintext = format!("{prefix}_{}", hex::encode(&bytes[6..]));
        let sql = format!(
            "INSERT INTO api_keys (prefix, hash, role, environment_id, label, created_at) VALUES ($1, $2, $3, $4, $5, $6) \
             RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(&prefix)
            .bind(digest(&plaintext))
            .bind(role.as_str())
            .bind(environment_id)
            .bind(label)
            .bind(self.store.now_ms())
            .fetch_one(self.store.pool())
            .await?;
        Ok((plaintext, from_row(&row)?))
    }

    /// Stores a key chosen outside (the bootstrap admin key of a deployment, from its secret)
    /// unless one with its prefix exists: answers whether it was added, so that running it again
    /// changes nothing. The key must read `sp_<12 hex>_<40 hex>`, as [`ApiKeys::create`] makes them.
    pub async fn import(&self, plaintext: &str, role: Role, label: &str) -> Result<bool> {
        let well_formed = plaintext.len() == 56
            && plaintext.is_ascii()
            && plaintext.starts_with("sp_")
            && plaintext.as_bytes()[15] == b'_'
            && plaintext[3..15]
                .chars()
                .chain(plaintext[16..].chars())
                .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase());
        if !well_formed {
            return Err(Error::InvalidArgument(
                "an API key reads sp_ then 12 lowercase hex digits, _ and 40 more \
                 (e.g. sp_$(openssl rand -hex 6)_$(openssl rand -hex 20))"
                    .into(),
            ));
        }
        let inserted = sqlx::query(
            "INSERT INTO api_keys (prefix, hash, role, environment_id, label, created_at) \
             VALUES ($1, $2, $3, NULL, $4, $5) ON CONFLICT (prefix) DO NOTHING",
        )
        .bind(&plaintext[..15])
        .bind(digest(plaintext))
        .bind(role.as_str())
        .bind(label)
        .bind(self.store.now_ms())
        .execute(self.store.pool())
        .await?
        .rows_affected();
        Ok(inserted == 1)
    }

    /// The key's record when `plaintext` is a valid, unrevoked key; records its use.
    pub async fn verify(&self, plaintext: &str) -> Result<Option<ApiKey>> {
        // sp_ + 12 hex = 15 characters of prefix.
        let Some(prefix) = plaintext.get(..15).filter(|p| p.starts_with("sp_")) else {
            return Ok(None);
        };
        let sql = format!("SELECT {COLUMNS} FROM api_keys WHERE prefix = $1");
        let Some(row) = sqlx::query(&sql)
            .bind(prefix)
            .fetch_optional(self.store.pool())
            .await?
        else {
            return Ok(None);
        };
        let hash: String = row.try_get("hash")?;
        if !constant_time_eq(hash.as_bytes(), digest(plaintext).as_bytes()) {
            return Ok(None);
        }
        let key = from_row(&row)?;
        if key.revoked_at.is_some() {
            return Ok(None);
        }
        sqlx::query("UPDATE api_keys SET last_used_at = $1 WHERE id = $2")
            .bind(self.store.now_ms())
            .bind(key.id)
            .execute(self.store.pool())
            .await?;
        Ok(Some(key))
    }

    /// All keys, oldest first.
    pub async fn list(&self) -> Result<Vec<ApiKey>> {
        let sql = format!("SELECT {COLUMNS} FROM api_keys ORDER BY id");
        sqlx::query(&sql)
            .fetch_all(self.store.pool())
            .await?
            .iter()
            .map(from_row)
            .collect()
    }

    /// Revokes a key (by id); [`Error::NotFound`] when there is none.
    pub async fn revoke(&self, id: i64) -> Result<ApiKey> {
        let sql = format!(
            "UPDATE api_keys SET revoked_at = COALESCE(revoked_at, $1) WHERE id = $2 RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(self.store.now_ms())
            .bind(id)
            .fetch_optional(self.store.pool())
            .await?;
        row.as_ref()
            .map(from_row)
            .transpose()?
            .ok_or(Error::NotFound {
                what: "api key",
                id: id.to_string(),
            })
    }
}
