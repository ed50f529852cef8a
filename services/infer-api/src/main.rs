//! `squeezepose-infer-api`: runs the inference API alone (HTTP and gRPC) against a database and
//! blob store, e.g. several replicas over one PostgreSQL. `--help` lists every flag and its
//! `SQUEEZEPOSE_*` environment twin.

use clap::Parser;
use squeezepose_infer_api::{Config, ListenAddrs, Listeners};

/// The squeezepose inference API.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(flatten)]
    addrs: ListenAddrs,
    #[command(flatten)]
    config: Config,
}

fn main() -> anyhow::Result<()> {
    // A sandbox child runs its task and exits here, before any runtime or logging starts.
    squeezepose_sandbox::dispatch(&squeezepose_infer_api::TASKS);
    tokio::runtime::Runtime::new()?.block_on(serve())
}

async fn serve() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let (http, grpc) = cli.addrs.bind().await?;
    squeezepose_infer_api::run(
        cli.config,
        Listeners {
            http,
            grpc: Some(grpc),
        },
        squeezepose_infer_api::shutdown_signal(),
    )
    .await
}
