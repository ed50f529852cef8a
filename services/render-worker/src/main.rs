//! `squeezepose-render-worker`: runs the render worker alone against a database and blob store
//! (scale-out next to the API and the trainers). `--help` lists every flag and its
//! `SQUEEZEPOSE_*` environment twin.

use anyhow::Context;
use clap::Parser;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::worker::WorkerConfig;

/// The squeezepose render worker.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Database URL (sqlite://FILE or postgres://…).
    #[arg(long, env = "SQUEEZEPOSE_DATABASE_URL", default_value = squeezepose_store::DEFAULT_DATABASE_URL)]
    database_url: String,
    /// Blob store URL (file://DIR or s3://BUCKET?endpoint=…).
    #[arg(long, env = "SQUEEZEPOSE_STORAGE", default_value = squeezepose_store::DEFAULT_STORAGE_URL)]
    storage: String,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let store = squeezepose_store::Store::connect(&cli.database_url)
        .await
        .with_context(|| {
            format!(
                "connecting to {}",
                squeezepose_store::redact_url(&cli.database_url)
            )
        })?;
    let blobs =
        BlobStore::open(&cli.storage).with_context(|| format!("opening {}", cli.storage))?;
    let shutdown = tokio_util::sync::CancellationToken::new();
    let trigger = shutdown.clone();
    tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        trigger.cancel();
    });
    squeezepose_render_worker::run(
        store,
        blobs,
        WorkerConfig::new(WorkerConfig::unique_id("render")),
        shutdown,
    )
    .await;
    Ok(())
}
