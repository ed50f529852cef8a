//! `squeezepose demo`: the paper's two protocols end to end on generated environments, then the
//! Atrium's augmented model served.

use std::path::{Path, PathBuf};

use clap::Args;
use squeezepose_demo::experiment::{DemoConfig, format_report, run as run_demo};
use squeezepose_infer_api::ListenAddrs;
use squeezepose_store::keys::Role;

use crate::cli::serve::{Ready, ServeArgs, WorkerSet, print_ready, serve_until_ctrl_c};

/// The environment the demo serves its model as.
const ENVIRONMENT: &str = "demo-atrium";

/// Flags of `squeezepose demo`.
#[derive(Debug, Args)]
pub(crate) struct DemoArgs {
    /// A smaller run (a quarter of the training steps, a third of the renders, half the Atrium's
    /// flights).
    #[arg(long, env = "SQUEEZEPOSE_DEMO_QUICK")]
    quick: bool,
    /// Optimizer steps of every model, in place of the recipe's budget and its epoch bounds (as
    /// `train --steps`). A small number runs the whole pipeline as a smoke test; its errors then
    /// say little about the method.
    #[arg(long, env = "SQUEEZEPOSE_DEMO_STEPS", value_parser = clap::value_parser!(u64).range(1..))]
    steps: Option<u64>,
    /// Stop after the report instead of serving the trained model (with rendered views) as
    /// environment `demo-atrium` of `squeezepose serve`'s default store (./squeezepose-data).
    #[arg(long, env = "SQUEEZEPOSE_DEMO_NO_SERVE")]
    no_serve: bool,
    /// Where the demo serves its model.
    #[command(flatten)]
    addrs: ListenAddrs,
    /// Regenerate everything instead of reusing what exists under the data folder.
    #[arg(long, env = "SQUEEZEPOSE_DEMO_FRESH")]
    fresh: bool,
    /// Seed of the generated environment, the flights, rendering and training.
    #[arg(long, env = "SQUEEZEPOSE_DEMO_SEED", default_value_t = 1)]
    seed: u64,
    /// Where the environment, flights, models and report are written.
    #[arg(
        long,
        env = "SQUEEZEPOSE_DEMO_DIR",
        default_value = "squeezepose-data/demo"
    )]
    dir: PathBuf,
}

pub(crate) fn run(args: DemoArgs) -> anyhow::Result<()> {
    let config = DemoConfig {
        dir: args.dir,
        quick: args.quick,
        steps: args.steps.map(|s| s as usize),
        fresh: args.fresh,
        seed: args.seed,
    };
    let report = run_demo(&config)?;
    println!("{}", format_report(&report));
    println!("report: {}", report.report_txt.display());
    println!("report JSON: {}", config.dir.join("report.json").display());
    println!(
        "eval JSON per protocol, seed, model and split: {}/*/seed-{}/reports",
        config.dir.display(),
        config.seed
    );
    if args.no_serve {
        return Ok(());
    }
    let Some(model) = report.models.last().cloned() else {
        anyhow::bail!("the demo trained no model to serve");
    };
    let image = first_image(&report.low_flight.join("images"));
    let mut serve = ServeArgs::new(
        squeezepose_store::DEFAULT_DATABASE_URL,
        squeezepose_store::DEFAULT_STORAGE_URL,
    );
    serve.addrs = args.addrs;
    serve.publish = vec![(ENVIRONMENT.to_owned(), model)];
    // Only localization: the demo's model is already trained.
    serve.run_workers = WorkerSet {
        render: false,
        train: false,
    };
    std::fs::create_dir_all("squeezepose-data")?;
    serve_until_ctrl_c(serve, async |ready: Ready| {
        print_ready(&ready);
        let env = ready
            .store
            .environments()
            .get_by_name(ENVIRONMENT)
            .await?
            .ok_or_else(|| anyhow::anyhow!("environment {ENVIRONMENT} was not published"))?;
        let (key, _) = ready
            .store
            .api_keys()
            .create(Role::Reader, Some(env.id), "squeezepose demo")
            .await?;
        println!(
            "serving the augmented model as environment {ENVIRONMENT}; localize a test image with:"
        );
        println!(
            "curl -s -X POST -H 'Authorization: Bearer {key}' -H 'Content-Type: image/jpeg' \\\n     --data-binary @{} http://{}/v1/environments/{ENVIRONMENT}/localize",
            image
                .as_deref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| "IMAGE.jpg".into()),
            ready.http
        );
        println!(
            "or open the console at http://{}/console with that key (a reader: it sees, it cannot change)",
            ready.http
        );
        println!(
            "(ctrl-c stops serving; `squeezepose serve` serves it again from ./squeezepose-data)"
        );
        Ok(())
    })
}

/// The first image (by name) of a folder, made absolute for the printed command.
fn first_image(dir: &Path) -> Option<PathBuf> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    names.sort();
    names
        .into_iter()
        .next()
        .and_then(|p| std::path::absolute(p).ok())
}
