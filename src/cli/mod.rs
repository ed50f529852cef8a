//! One module per subcommand: argument structs (clap, with env-var twins) and a `run` function that
//! calls the library crates and prints.

pub(crate) mod bench;
pub(crate) mod client;
pub(crate) mod dataset;
pub(crate) mod demo;
pub(crate) mod eval;
pub(crate) mod keys;
pub(crate) mod migrate;
pub(crate) mod model;
pub(crate) mod predict;
pub(crate) mod render;
pub(crate) mod serve;
pub(crate) mod train;
