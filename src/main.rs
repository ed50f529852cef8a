//! `squeezepose`: the command-line interface of squeezepose, GNSS-free 6-DoF camera localization.
//!
//! Run `squeezepose --help` for the subcommands. This binary only parses arguments and prints; the work
//! lives in the library crates (`crates/*`) and services (`services/*`).

mod cli;

use clap::{Parser, Subcommand};

/// GNSS-free 6-DoF camera localization: train SqueezePoseNet per environment, render augmentation
/// views from a textured mesh, and serve poses over HTTP and gRPC.
#[derive(Debug, Parser)]
#[command(name = "squeezepose", version, about, long_about = None)]
struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `info` or `squeezepose=debug`.
    #[arg(long, global = true, env = "SQUEEZEPOSE_LOG", default_value = "warn")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the paper's experiment end to end on a generated environment.
    Demo(cli::demo::DemoArgs),
    /// Inspect and convert posed-image datasets (COLMAP, Cambridge, 7-Scenes).
    #[command(subcommand)]
    Dataset(cli::dataset::DatasetCommand),
    /// Render views of a textured mesh at given or sampled poses (images + a COLMAP model).
    Render(cli::render::RenderArgs),
    /// Create and inspect SqueezePoseNet ONNX files.
    #[command(subcommand)]
    Model(cli::model::ModelCommand),
    /// Predict camera poses of images with a model file (one JSON object per line).
    Predict(cli::predict::PredictArgs),
    /// Measure inference and preprocessing latency (JSON on the last line).
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
    /// Run the database migrations (once, before starting API and worker replicas).
    Migrate(cli::migrate::MigrateArgs),
    /// Train SqueezePoseNet on a posed dataset and write the ONNX model.
    Train(Box<cli::train::TrainArgs>),
    /// Evaluate a model file on a posed test set (summary, JSON report, plots).
    Eval(cli::eval::EvalArgs),
    /// Serve the HTTP and gRPC API with the render and trainer workers in one process.
    Serve(Box<cli::serve::ServeArgs>),
    /// Create, list and revoke API keys (in the database).
    #[command(subcommand)]
    Keys(cli::keys::KeysCommand),
    /// Manage environments, their datasets and scenes on a running server.
    #[command(subcommand)]
    Env(cli::client::EnvCommand),
    /// Start, follow and cancel jobs on a running server.
    #[command(subcommand)]
    Jobs(cli::client::JobsCommand),
    /// List, activate and download model versions on a running server.
    #[command(subcommand)]
    Models(cli::client::ModelsCommand),
    /// Localize images with a running server (one JSON answer per line).
    Localize(cli::client::LocalizeArgs),
}

fn main() -> std::process::ExitCode {
    // A sandbox child (scene validation, a render or train job) runs its task and exits here.
    let tasks: Vec<squeezepose_sandbox::Task> = [
        &squeezepose_infer_api::TASKS[..],
        &squeezepose_render_worker::TASKS[..],
        &squeezepose_trainer_worker::TASKS[..],
    ]
    .concat();
    squeezepose_sandbox::dispatch(&tasks);
    // `serve --config FILE`: the file's `[serve]` keys under the environment and the flags.
    let cli: Cli = squeezepose_config::parse("serve");
    init_tracing(&cli.log);
    let result = match cli.command {
        Command::Demo(args) => cli::demo::run(args),
        Command::Dataset(cmd) => cli::dataset::run(cmd),
        Command::Render(args) => cli::render::run(args),
        Command::Model(cmd) => cli::model::run(cmd),
        Command::Predict(args) => cli::predict::run(args),
        Command::Bench(cmd) => cli::bench::run(cmd),
        Command::Train(args) => cli::train::run(*args),
        Command::Eval(args) => cli::eval::run(args),
        Command::Serve(args) => cli::serve::run(*args),
        Command::Keys(cmd) => cli::keys::run(cmd),
        Command::Migrate(args) => cli::migrate::run(args),
        Command::Env(cmd) => cli::client::run_env(cmd),
        Command::Jobs(cmd) => cli::client::run_jobs(cmd),
        Command::Models(cmd) => cli::client::run_models(cmd),
        Command::Localize(args) => cli::client::run_localize(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn init_tracing(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_subcommand_has_consistent_flags() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
