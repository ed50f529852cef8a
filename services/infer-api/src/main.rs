//! `squeezepose-infer-api`: runs the inference API alone (HTTP and gRPC) against a database and
//! blob store, e.g. several replicas over one PostgreSQL. `--help` lists every flag and its
//! `SQUEEZEPOSE_*` environment twin.

use std::net::SocketAddr;

use anyhow::Context;
use clap::Parser;
use squeezepose_infer_api::{Config, Listeners};

/// The squeezepose inference API.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// HTTP address.
    #[arg(long, env = "SQUEEZEPOSE_LISTEN", default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// gRPC address.
    #[arg(
        long,
        env = "SQUEEZEPOSE_GRPC_LISTEN",
        default_value = "127.0.0.1:50051"
    )]
    grpc_listen: SocketAddr,
    #[command(flatten)]
    config: Config,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let http = tokio::net::TcpListener::bind(cli.listen)
        .await
        .with_context(|| format!("binding {}", cli.listen))?;
    let grpc = tokio::net::TcpListener::bind(cli.grpc_listen)
        .await
        .with_context(|| format!("binding {}", cli.grpc_listen))?;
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
