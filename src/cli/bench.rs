//! `squeezepose bench`: inference and preprocessing latency, printed as JSON (last line), for side by
//! side comparison with `../shared/bench/ort_bench.py` in the same run; and `bench accuracy`, the
//! paper's two protocols end to end (plain vs augmented, Table-3 style).

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use squeezepose_model::bench::{bench_infer, bench_preprocess};
use squeezepose_model::{EngineKind, EngineOptions};

/// Subcommands of `squeezepose bench`.
#[derive(Debug, Subcommand)]
pub(crate) enum BenchCommand {
    /// Latency of one inference (random input) with the chosen engine.
    Infer(InferArgs),
    /// Latency of decode + preprocess of one image file.
    Preprocess(PreprocessArgs),
    /// The paper's protocols end to end: generate the environment and its flights, train without
    /// and with rendered views (the defaults of `squeezepose train`), evaluate, and print the
    /// Table-3 line (mean over seeds); the JSON report is written beside.
    Accuracy(AccuracyArgs),
}

/// Flags of `squeezepose bench accuracy`.
#[derive(Debug, Args)]
pub(crate) struct AccuracyArgs {
    /// puzzle (a 1.14 × 0.83 m plane: 19 nadir training views, oblique and all-round test
    /// splits) or atrium (a 39 × 36 × 18 m hall: ground-level training flight, medium- and
    /// low-coverage test flights).
    #[arg(long, value_parser = ["puzzle", "atrium"])]
    protocol: String,
    /// Number of seeds (each its own environment textures, flights and training run): 1, 2, …
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    first_seed: u64,
    /// Views rendered for the augmented model (default: 479 for puzzle, as the paper, 1800 for
    /// atrium).
    #[arg(long)]
    renders: Option<usize>,
    /// A shorter run (a quarter of the training steps, a third of the renders, half the Atrium's
    /// flights).
    #[arg(long)]
    quick: bool,
    /// Optimizer steps of every model, in place of the recipe's budget and its epoch bounds (as
    /// `train --steps`). A small number runs the whole pipeline as a smoke test; its errors then
    /// say little about the method.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    steps: Option<u64>,
    /// Regenerate environments and flights that already exist under --dir.
    #[arg(long)]
    fresh: bool,
    /// Where environments, models and reports are written (default:
    /// squeezepose-data/bench/PROTOCOL).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Also write the JSON report here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Hide progress output.
    #[arg(long)]
    quiet: bool,
}

/// Engine selection shared by `predict` and `bench infer`.
#[derive(Debug, Args)]
pub(crate) struct EngineArgs {
    /// Inference engine: tract (pure Rust), ort (onnxruntime shared library) or auto (ort when it
    /// loads, else tract).
    #[arg(long, env = "SQUEEZEPOSE_ENGINE", default_value = "auto")]
    engine: String,
    /// Path of libonnxruntime.so for --engine ort|auto (the PyPI wheel has it in onnxruntime/capi/).
    #[arg(long, env = "ORT_DYLIB_PATH")]
    ort_library: Option<PathBuf>,
}

impl EngineArgs {
    pub(crate) fn options(&self, threads: usize) -> anyhow::Result<EngineOptions> {
        let kind = EngineKind::parse(&self.engine)
            .with_context(|| format!("unknown engine {:?} (tract, ort, auto)", self.engine))?;
        Ok(EngineOptions {
            kind,
            threads,
            workers: 1,
            ort_library: self.ort_library.clone(),
        })
    }
}

/// Flags of `squeezepose bench infer`.
#[derive(Debug, Args)]
pub(crate) struct InferArgs {
    /// ONNX model file.
    #[arg(long, env = "SQUEEZEPOSE_MODEL")]
    model: PathBuf,
    #[command(flatten)]
    engine: EngineArgs,
    /// Threads per inference.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Images per call.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Timed iterations (after 5 warm-up calls).
    #[arg(long, default_value_t = 50)]
    iters: usize,
}

/// Flags of `squeezepose bench preprocess`.
#[derive(Debug, Args)]
pub(crate) struct PreprocessArgs {
    /// Image file (JPEG or PNG).
    image: PathBuf,
    /// Target size WxH.
    #[arg(long, default_value = "224x224", value_parser = super::model::parse_size)]
    input: (usize, usize),
    /// Timed iterations (after 3 warm-up calls).
    #[arg(long, default_value_t = 30)]
    iters: usize,
}

pub(crate) fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Infer(args) => infer(args),
        BenchCommand::Preprocess(args) => preprocess(args),
        BenchCommand::Accuracy(args) => accuracy(args),
    }
}

fn accuracy(args: AccuracyArgs) -> anyhow::Result<()> {
    use squeezepose_demo::protocol::{Protocol, ProtocolConfig, format_report, run};
    anyhow::ensure!(args.seeds >= 1, "--seeds must be at least 1");
    let protocol = Protocol::parse(&args.protocol).context("--protocol puzzle|atrium")?;
    let dir = args
        .dir
        .unwrap_or_else(|| PathBuf::from("squeezepose-data/bench").join(protocol.as_str()));
    let config = ProtocolConfig {
        protocol,
        dir: dir.clone(),
        seeds: (args.first_seed..args.first_seed + args.seeds).collect(),
        renders: args.renders,
        quick: args.quick,
        steps: args.steps.map(|s| s as usize),
        fresh: args.fresh,
        progress: !args.quiet,
    };
    let report = run(&config)?;
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(path) = &args.json {
        std::fs::write(path, &json).with_context(|| format!("writing {}", path.display()))?;
    }
    print!("{}", format_report(&report));
    println!("report: {}", dir.join("report.json").display());
    Ok(())
}

fn infer(args: InferArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.batch >= 1 && args.iters >= 1 && args.threads >= 1,
        "batch, iters and threads must be >= 1"
    );
    let bytes =
        std::fs::read(&args.model).with_context(|| format!("reading {}", args.model.display()))?;
    let mut options = args.engine.options(args.threads)?;
    options.workers = args.threads;
    let r = bench_infer(&bytes, &options, args.batch, args.iters)?;
    eprintln!(
        "{} on {} thread(s), batch {}, {} iterations",
        r.engine, r.threads, r.batch, args.iters
    );
    println!("{}", serde_json::to_string(&r)?);
    Ok(())
}

fn preprocess(args: PreprocessArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.iters >= 1, "iters must be >= 1");
    let bytes =
        std::fs::read(&args.image).with_context(|| format!("reading {}", args.image.display()))?;
    let r = bench_preprocess(&bytes, args.input.0 as u32, args.input.1 as u32, args.iters)?;
    eprintln!(
        "{}: {}x{} decoded at {}x{}",
        args.image.display(),
        r.original[0],
        r.original[1],
        r.decoded[0],
        r.decoded[1]
    );
    println!("{}", serde_json::to_string(&r)?);
    Ok(())
}
