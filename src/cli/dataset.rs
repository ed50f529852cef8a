//! `squeezepose dataset`: inspect and convert posed-image datasets.

use clap::Subcommand;

/// Subcommands of `squeezepose dataset`.
#[derive(Debug, Subcommand)]
pub(crate) enum DatasetCommand {}

pub(crate) fn run(cmd: DatasetCommand) -> anyhow::Result<()> {
    match cmd {}
}
