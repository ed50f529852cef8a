//! Authentication: `Authorization: Bearer <key>` verified against the store's hashed API keys,
//! with a short cache so the hot localize path does not hit the database on every request.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};
use squeezepose_store::Store;
use squeezepose_store::environments::Environment;
use squeezepose_store::keys::Role;

use crate::error::{ApiError, ErrorCode};

/// Who is calling: a verified key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    /// The key's id.
    pub key_id: i64,
    /// The key's public prefix (safe to log).
    pub prefix: String,
    /// What it may do.
    pub role: Role,
    /// The only environment it may touch, when scoped.
    pub environment_id: Option<i64>,
}

impl Principal {
    /// [`ErrorCode::PermissionDenied`] unless the key's role includes `role`.
    pub fn require_role(&self, role: Role) -> Result<(), ApiError> {
        if self.role.allows(role) {
            Ok(())
        } else {
            Err(ApiError::new(
                ErrorCode::PermissionDenied,
                format!(
                    "this key's role {} does not allow this ({} needed)",
                    self.role.as_str(),
                    role.as_str()
                ),
            ))
        }
    }

    /// [`ErrorCode::NotFound`], worded as for an environment that does not exist, unless the key
    /// may touch environment `id` (named `name`): a scoped key learns nothing about the names of
    /// the environments it may not touch.
    pub fn require_environment(&self, id: i64, name: &str) -> Result<(), ApiError> {
        match self.environment_id {
            Some(scope) if scope != id => Err(environment_not_found(name)),
            _ => Ok(()),
        }
    }

    /// The environment `name` when this key may touch it with `role`: 403 for a missing role,
    /// 404 when there is no such environment or it is not this key's.
    pub(crate) async fn environment(
        &self,
        store: &Store,
        name: &str,
        role: Role,
    ) -> Result<Environment, ApiError> {
        self.require_role(role)?;
        let env = store
            .environments()
            .get_by_name(name)
            .await?
            .ok_or_else(|| environment_not_found(name))?;
        self.require_environment(env.id, name)?;
        Ok(env)
    }
}

/// The answer for an environment that does not exist, and for one a scoped key may not touch.
pub(crate) fn environment_not_found(name: &str) -> ApiError {
    ApiError::new(
        ErrorCode::NotFound,
        format!("environment {name:?} not found"),
    )
}

/// How long a verified key is trusted without asking the store again (a revocation takes effect
/// within this time).
pub const KEY_CACHE_TTL: Duration = Duration::from_secs(10);

/// Verifies bearer keys against the store.
#[derive(Debug)]
pub struct Authenticator {
    store: Store,
    /// SHA-256 of the presented key → principal and when it was verified.
    cache: Mutex<HashMap<[u8; 32], (Principal, Instant)>>,
}

impl Authenticator {
    /// An authenticator over the store's `api_keys`.
    pub fn new(store: Store) -> Self {
        Self {
            store,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// Forgets the cached keys scoped to environment `id` (deleted with it), so they stop
    /// working at once rather than after [`KEY_CACHE_TTL`].
    pub fn forget_environment(&self, id: i64) {
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        cache.retain(|_, (p, _)| p.environment_id != Some(id));
    }

    /// The principal of an `Authorization` header value; [`ErrorCode::Unauthenticated`] when it
    /// is missing, not `Bearer`, or not a valid unrevoked key.
    pub async fn authenticate(&self, authorization: Option<&str>) -> Result<Principal, ApiError> {
        let key = authorization
            .and_then(|h| {
                let (scheme, rest) = h.trim().split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
            })
            .filter(|k| !k.is_empty())
            .ok_or_else(|| {
                ApiError::new(
                    ErrorCode::Unauthenticated,
                    "missing or malformed Authorization: Bearer <key> header",
                )
            })?;
        let digest: [u8; 32] = Sha256::digest(key.as_bytes()).into();
        {
            let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            match cache.get(&digest) {
                Some((p, at)) if at.elapsed() < KEY_CACHE_TTL => return Ok(p.clone()),
                Some(_) => {
                    cache.remove(&digest);
                }
                None => {}
            }
        }
        let Some(record) = self.store.api_keys().verify(key).await? else {
            return Err(ApiError::new(
                ErrorCode::Unauthenticated,
                "invalid or revoked API key",
            ));
        };
        let principal = Principal {
            key_id: record.id,
            prefix: record.prefix,
            role: record.role,
            environment_id: record.environment_id,
        };
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        if cache.len() > 10_000 {
            cache.clear();
        }
        cache.insert(digest, (principal.clone(), Instant::now()));
        Ok(principal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn principal(role: Role, env: Option<i64>) -> Principal {
        Principal {
            key_id: 1,
            prefix: "sp_000000000000".into(),
            role,
            environment_id: env,
        }
    }

    #[test]
    fn roles_include_the_ones_below_them() {
        assert!(
            principal(Role::Admin, None)
                .require_role(Role::Operator)
                .is_ok()
        );
        assert!(
            principal(Role::Operator, None)
                .require_role(Role::Reader)
                .is_ok()
        );
        let e = principal(Role::Reader, None)
            .require_role(Role::Operator)
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::PermissionDenied);
    }

    #[test]
    fn a_scoped_key_touches_only_its_environment() {
        let p = principal(Role::Reader, Some(7));
        assert!(p.require_environment(7, "mine").is_ok());
        // Another environment's answer is a missing environment's, word for word.
        let other = p.require_environment(8, "theirs").unwrap_err();
        assert_eq!(other.code, ErrorCode::NotFound);
        assert_eq!(other.message, environment_not_found("theirs").message);
        assert!(
            principal(Role::Reader, None)
                .require_environment(8, "theirs")
                .is_ok()
        );
    }
}
