//! `squeezepose-infer-api`: runs the inference API alone (HTTP and gRPC) against a database and
//! blob store, e.g. several replicas over one PostgreSQL. `--help` lists every flag and its
//! `SQUEEZEPOSE_*` environment twin; `--config FILE` reads them from a TOML file too (its
//! `[infer-api]` table). `squeezepose-infer-api migrate` runs the database migrations and exits
//! (the migration Job of a deployment, from the same image).

use clap::{Parser, Subcommand};
use squeezepose_infer_api::migrate::MigrateArgs;
use squeezepose_infer_api::{Config, ListenAddrs, Listeners};

/// The squeezepose inference API.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<ApiCommand>,
    #[command(flatten)]
    addrs: ListenAddrs,
    #[command(flatten)]
    config: Config,
    #[command(flatten)]
    file: squeezepose_config::ConfigFile,
}

#[derive(Debug, Subcommand)]
enum ApiCommand {
    /// Run the database migrations (and add the bootstrap admin key), print a JSON line, exit.
    Migrate(MigrateArgs),
    /// Exit 0 when the server at `--url` answers its liveness probe with 200, else 1 (the
    /// container image's HEALTHCHECK: the image has no curl).
    Healthcheck {
        /// The liveness URL (plain http).
        #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
        url: String,
    },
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
        // Colours on a terminal only: a container's log collector gets plain lines.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stdout()))
        .init();
    let cli: Cli = squeezepose_config::parse("infer-api");
    match &cli.command {
        Some(ApiCommand::Migrate(args)) => {
            println!("{}", squeezepose_infer_api::migrate::run(args).await?);
            return Ok(());
        }
        Some(ApiCommand::Healthcheck { url }) => {
            let status =
                squeezepose_infer_api::ops::probe(url, std::time::Duration::from_secs(3)).await?;
            anyhow::ensure!(status == 200, "{url} answered {status}");
            return Ok(());
        }
        None => {}
    }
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
