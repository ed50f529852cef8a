//! `squeezepose-render-worker`: runs the render worker alone against a database and blob store
//! (scale-out next to the API and the trainers). `--help` lists every flag and its
//! `SQUEEZEPOSE_*` environment twin.

use clap::Parser;
use squeezepose_store::worker::{self, WorkerConfig};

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
    let (store, blobs) = worker::connect(&cli.database_url, &cli.storage).await?;
    let shutdown = worker::shutdown_token();
    squeezepose_render_worker::run(
        store,
        blobs,
        WorkerConfig::new(WorkerConfig::unique_id("render")),
        shutdown,
    )
    .await;
    Ok(())
}
