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
    /// Run the database migrations at start (else wait until `squeezepose migrate` has run
    /// them, so that replicas never race to migrate).
    #[arg(long, env = "SQUEEZEPOSE_MIGRATE")]
    migrate: bool,
    #[command(flatten)]
    file: squeezepose_config::ConfigFile,
}

fn main() -> anyhow::Result<()> {
    // A sandbox child runs its task and exits here, before any runtime or logging starts.
    squeezepose_sandbox::dispatch(&squeezepose_render_worker::TASKS);
    tokio::runtime::Runtime::new()?.block_on(serve())
}

async fn serve() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        // Colours on a terminal only: a container's log collector gets plain lines.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stdout()))
        .init();
    let cli: Cli = squeezepose_config::parse("render-worker");
    let migrations = if cli.migrate {
        squeezepose_store::Migrations::Run
    } else {
        squeezepose_store::Migrations::Require
    };
    let (store, blobs) = worker::connect_with(&cli.database_url, &cli.storage, migrations).await?;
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
