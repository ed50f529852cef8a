//! `squeezepose demo`: the paper's experiment end to end on a generated environment.

use std::path::PathBuf;

use clap::Args;
use squeezepose_demo::experiment::{DemoConfig, format_report, run as run_demo};

/// Flags of `squeezepose demo`.
#[derive(Debug, Args)]
pub(crate) struct DemoArgs {
    /// A smaller run (under 3 minutes on 2 cores).
    #[arg(long, env = "SQUEEZEPOSE_DEMO_QUICK")]
    quick: bool,
    /// Stop after the report instead of serving the trained model (serving is not built yet, so the
    /// demo always stops after the report for now).
    #[arg(long, env = "SQUEEZEPOSE_DEMO_NO_SERVE")]
    no_serve: bool,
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
        fresh: args.fresh,
        seed: args.seed,
    };
    let report = run_demo(&config)?;
    println!("{}", format_report(&report));
    println!("report: {}", report.report_txt.display());
    println!("report JSON: {}", config.dir.join("report.json").display());
    println!(
        "eval JSON and plots: {}",
        config.dir.join("reports").display()
    );
    if !args.no_serve {
        println!(
            "(serving the trained model comes with the service issue; the model is at {})",
            report
                .models
                .last()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        );
    }
    Ok(())
}
