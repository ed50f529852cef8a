//! `squeezepose migrate`: the database migrations, once before the replicas start, and a
//! deployment's bootstrap admin key (see `squeezepose_infer_api::migrate`, which
//! `squeezepose-infer-api migrate` runs too). Prints one JSON line.

pub(crate) use squeezepose_infer_api::migrate::MigrateArgs;

pub(crate) fn run(args: MigrateArgs) -> anyhow::Result<()> {
    let report =
        tokio::runtime::Runtime::new()?.block_on(squeezepose_infer_api::migrate::run(&args))?;
    println!("{report}");
    Ok(())
}
