//! `squeezepose keys create|list|revoke`: API keys, straight in the store (keys are stored hashed;
//! `create` prints the new key alone on its last line, the only time it is shown).

use anyhow::Context;
use clap::{Args, Subcommand};
use squeezepose_store::Store;
use squeezepose_store::keys::Role;

/// The database flag every `keys` subcommand takes.
#[derive(Debug, Args)]
pub(crate) struct DatabaseArgs {
    /// Database URL (sqlite://FILE or postgres://…).
    #[arg(long, env = "SQUEEZEPOSE_DATABASE_URL", default_value = squeezepose_store::DEFAULT_DATABASE_URL)]
    database_url: String,
}

/// `squeezepose keys …`.
#[derive(Debug, Subcommand)]
pub(crate) enum KeysCommand {
    /// Create a key and print it (alone on the last line).
    Create {
        /// reader, operator or admin.
        #[arg(long, env = "SQUEEZEPOSE_KEY_ROLE", value_parser = parse_role)]
        role: Role,
        /// Scope the key to this environment (by name).
        #[arg(long, env = "SQUEEZEPOSE_KEY_ENVIRONMENT")]
        environment: Option<String>,
        /// A label to recognize the key by.
        #[arg(long, env = "SQUEEZEPOSE_KEY_LABEL", default_value = "")]
        label: String,
        #[command(flatten)]
        db: DatabaseArgs,
    },
    /// List keys (prefix, role, scope, label, revoked; never the secret).
    List {
        #[command(flatten)]
        db: DatabaseArgs,
    },
    /// Revoke a key by id or by prefix.
    Revoke {
        /// The key's id or public prefix (`sp_…`).
        key: String,
        #[command(flatten)]
        db: DatabaseArgs,
    },
}

fn parse_role(s: &str) -> Result<Role, String> {
    s.parse()
        .map_err(|_| format!("unknown role {s:?} (reader, operator, admin)"))
}

async fn connect(db: &DatabaseArgs) -> anyhow::Result<Store> {
    Store::connect(&db.database_url).await.with_context(|| {
        format!(
            "connecting to {}",
            squeezepose_store::redact_url(&db.database_url)
        )
    })
}

pub(crate) fn run(cmd: KeysCommand) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(run_async(cmd))
}

async fn run_async(cmd: KeysCommand) -> anyhow::Result<()> {
    match cmd {
        KeysCommand::Create {
            role,
            environment,
            label,
            db,
        } => {
            let store = connect(&db).await?;
            let env_id = match &environment {
                Some(name) => Some(
                    store
                        .environments()
                        .get_by_name(name)
                        .await?
                        .with_context(|| format!("no environment named {name:?}"))?
                        .id,
                ),
                None => None,
            };
            let (key, record) = store.api_keys().create(role, env_id, &label).await?;
            eprintln!(
                "created key {} (id {}, role {}{}); it is shown only once:",
                record.prefix,
                record.id,
                role.as_str(),
                environment
                    .map(|e| format!(", environment {e}"))
                    .unwrap_or_default()
            );
            println!("{key}");
        }
        KeysCommand::List { db } => {
            let store = connect(&db).await?;
            let names: std::collections::HashMap<i64, String> = store
                .environments()
                .list()
                .await?
                .into_iter()
                .map(|e| (e.id, e.name))
                .collect();
            for k in store.api_keys().list().await? {
                println!(
                    "{}",
                    serde_json::json!({
                        "id": k.id,
                        "prefix": k.prefix,
                        "role": k.role.as_str(),
                        "environment": k.environment_id.map(|id| names.get(&id).cloned().unwrap_or_else(|| id.to_string())),
                        "label": k.label,
                        "created_at": k.created_at,
                        "last_used_at": k.last_used_at,
                        "revoked": k.revoked_at.is_some(),
                    })
                );
            }
        }
        KeysCommand::Revoke { key, db } => {
            let store = connect(&db).await?;
            let id = match key.parse::<i64>() {
                Ok(id) => id,
                Err(_) => {
                    store
                        .api_keys()
                        .list()
                        .await?
                        .into_iter()
                        .find(|k| k.prefix == key || key.starts_with(&format!("{}_", k.prefix)))
                        .with_context(|| format!("no key {key:?}"))?
                        .id
                }
            };
            let k = store.api_keys().revoke(id).await?;
            println!("revoked {} (id {})", k.prefix, k.id);
        }
    }
    Ok(())
}
