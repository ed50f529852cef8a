//! `squeezepose migrate`: runs the database migrations, once, before the replicas start (the
//! standalone API and worker binaries wait for them unless started with `--migrate`; `serve`
//! runs them itself). Prints one JSON line: the database (password redacted) and the migrations
//! it has applied.

use anyhow::Context;
use clap::Args;
use squeezepose_store::{Migrations, Store, StoreConfig};

/// `squeezepose migrate`.
#[derive(Debug, Args)]
pub(crate) struct MigrateArgs {
    /// Database URL (sqlite://FILE or postgres://…).
    #[arg(long, env = "SQUEEZEPOSE_DATABASE_URL", default_value = squeezepose_store::DEFAULT_DATABASE_URL)]
    database_url: String,
}

pub(crate) fn run(args: MigrateArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let url = squeezepose_store::redact_url(&args.database_url);
        let store = Store::open(StoreConfig {
            migrations: Migrations::Run,
            ..StoreConfig::new(&args.database_url)
        })
        .await
        .with_context(|| format!("migrating {url}"))?;
        let applied = store.applied_migrations().await?;
        println!(
            "{}",
            serde_json::json!({"database": url, "applied": applied})
        );
        Ok(())
    })
}
