//! `squeezepose demo`: the paper's experiment end to end on a generated environment.

use clap::Args;

/// Flags of `squeezepose demo`.
#[derive(Debug, Args)]
pub(crate) struct DemoArgs {
    /// A smaller run (under 3 minutes on 2 cores).
    #[arg(long, env = "SQUEEZEPOSE_DEMO_QUICK")]
    quick: bool,
    /// Stop after the report instead of serving the trained model.
    #[arg(long, env = "SQUEEZEPOSE_DEMO_NO_SERVE")]
    no_serve: bool,
    /// Regenerate everything instead of reusing what exists under ./squeezepose-data/demo.
    #[arg(long, env = "SQUEEZEPOSE_DEMO_FRESH")]
    fresh: bool,
    /// Seed of the generated environment and of training.
    #[arg(long, env = "SQUEEZEPOSE_DEMO_SEED", default_value_t = 1)]
    seed: u64,
}

pub(crate) fn run(args: DemoArgs) -> anyhow::Result<()> {
    let _ = (args.quick, args.no_serve, args.fresh, args.seed);
    anyhow::bail!(
        "the demo is not built yet: it needs the model, training and rendering crates (issues 3, 4, 5 \
         and 7). What works today: `squeezepose dataset info DATASET` and `squeezepose dataset convert`."
    )
}
