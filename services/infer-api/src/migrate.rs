//! `migrate` (of `squeezepose` and of `squeezepose-infer-api`): runs the database migrations
//! once, before the replicas start (the standalone API and worker binaries wait for them unless
//! started with `--migrate`; `squeezepose serve` runs them itself), and adds a deployment's
//! bootstrap admin key when one is given. Prints one JSON line: the database (password
//! redacted), the migrations it has applied and what became of the bootstrap key.

use anyhow::Context;
use squeezepose_store::keys::Role;
use squeezepose_store::{Migrations, Store, StoreConfig};

use crate::config::DatabaseUrl;

/// The arguments of `migrate`.
#[derive(Debug, Clone, clap::Args)]
pub struct MigrateArgs {
    /// Database URL (sqlite://FILE or postgres://…).
    #[arg(long, env = "SQUEEZEPOSE_DATABASE_URL", default_value = squeezepose_store::DEFAULT_DATABASE_URL)]
    pub database_url: DatabaseUrl,
    /// An admin API key to add unless it is there already (`sp_` + 12 hex + `_` + 40 hex, e.g.
    /// `sp_$(openssl rand -hex 6)_$(openssl rand -hex 20)`), so that a new deployment has a key to
    /// start with; kept in a secret. Running migrate again with it changes nothing.
    #[arg(long, env = "SQUEEZEPOSE_BOOTSTRAP_ADMIN_KEY", hide_env_values = true)]
    pub bootstrap_admin_key: Option<String>,
}

/// Runs `migrate` and answers its JSON report.
pub async fn run(args: &MigrateArgs) -> anyhow::Result<serde_json::Value> {
    let url = args.database_url.to_string();
    let store = Store::open(StoreConfig {
        migrations: Migrations::Run,
        ..StoreConfig::new(args.database_url.expose())
    })
    .await
    .with_context(|| format!("migrating {url}"))?;
    let applied = store.applied_migrations().await?;
    let admin_key = match args.bootstrap_admin_key.as_deref().map(str::trim) {
        None | Some("") => serde_json::Value::Null,
        Some(key) => {
            let added = store
                .api_keys()
                .import(key, Role::Admin, "bootstrap")
                .await
                .context("adding the bootstrap admin key")?;
            serde_json::json!({
                "prefix": &key[..15],
                "added": added,
            })
        }
    };
    Ok(serde_json::json!({"database": url, "applied": applied, "bootstrap_admin_key": admin_key}))
}
