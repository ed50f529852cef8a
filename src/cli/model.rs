//! `squeezepose model`: create and inspect SqueezePoseNet ONNX files.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use squeezepose_model::{ModelMeta, ModelSpec, ResizePolicy, Weights, onnx};

/// Subcommands of `squeezepose model`.
#[derive(Debug, Subcommand)]
pub(crate) enum ModelCommand {
    /// Write a freshly initialized (Kaiming, untrained) model to an ONNX file.
    Init(InitArgs),
    /// Print a model file's metadata as JSON.
    Info(InfoArgs),
}

/// Flags of `squeezepose model init`.
#[derive(Debug, Args)]
pub(crate) struct InitArgs {
    /// Output ONNX file.
    #[arg(long, env = "SQUEEZEPOSE_MODEL_OUT")]
    out: PathBuf,
    /// Input size WxH.
    #[arg(long, env = "SQUEEZEPOSE_MODEL_INPUT", default_value = "224x224", value_parser = parse_size)]
    input: (usize, usize),
    /// Seed of the weight initialization.
    #[arg(long, env = "SQUEEZEPOSE_MODEL_SEED", default_value_t = 0)]
    seed: u64,
    /// Resize policy recorded in the model: cover_center_crop or stretch.
    #[arg(long, env = "SQUEEZEPOSE_MODEL_RESIZE", default_value = "cover_center_crop", value_parser = parse_policy)]
    resize: ResizePolicy,
    /// Initialize the trunk from a SqueezeNet 1.0/1.1 classification ONNX file (e.g. the model
    /// zoo's squeezenet1.1-7.onnx).
    #[arg(long, env = "SQUEEZEPOSE_MODEL_TRUNK")]
    trunk: Option<PathBuf>,
}

/// Flags of `squeezepose model info`.
#[derive(Debug, Args)]
pub(crate) struct InfoArgs {
    /// ONNX file.
    model: PathBuf,
}

/// Parses `WxH` (e.g. `224x224`).
pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got {s:?}"))?;
    let w = w
        .trim()
        .parse()
        .map_err(|_| format!("bad width in {s:?}"))?;
    let h = h
        .trim()
        .parse()
        .map_err(|_| format!("bad height in {s:?}"))?;
    Ok((w, h))
}

fn parse_policy(s: &str) -> Result<ResizePolicy, String> {
    ResizePolicy::parse(s)
        .ok_or_else(|| format!("unknown resize policy {s:?} (cover_center_crop, stretch)"))
}

pub(crate) fn run(cmd: ModelCommand) -> anyhow::Result<()> {
    match cmd {
        ModelCommand::Init(args) => init(args),
        ModelCommand::Info(args) => info(args),
    }
}

fn init(args: InitArgs) -> anyhow::Result<()> {
    let spec = ModelSpec::squeezenet11(args.input.0, args.input.1);
    spec.validate().map_err(anyhow::Error::msg)?;
    let mut weights = Weights::kaiming(&spec, args.seed);
    if let Some(path) = &args.trunk {
        let import = onnx::read_squeezenet_trunk_file(path, &spec)
            .with_context(|| format!("reading the trunk of {}", path.display()))?;
        import.apply(&spec, &mut weights)?;
        eprintln!(
            "trunk: {} convolutions mapped, {} left initialized ({})",
            import.mapped.len(),
            import.unmapped.len(),
            import.unmapped.join(", ")
        );
    }
    let meta = ModelMeta {
        resize: args.resize,
        ..ModelMeta::default()
    };
    onnx::write_onnx_file(&args.out, &spec, &weights, &meta)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}",
        serde_json::json!({
            "out": args.out.display().to_string(),
            "input": format!("{}x{}", spec.input_width, spec.input_height),
            "parameters": spec.num_params(),
            "multiply_adds": spec.multiply_adds(),
            "seed": args.seed,
        })
    );
    Ok(())
}

fn info(args: InfoArgs) -> anyhow::Result<()> {
    let m = onnx::read_model_file(&args.model)?;
    println!(
        "{}",
        serde_json::json!({
            "input": format!("{}x{}", m.spec.input_width, m.spec.input_height),
            "resize_policy": m.meta.resize.as_str(),
            "position_centre": m.meta.position_centre,
            "position_scale": m.meta.position_scale,
            "environment": m.meta.environment,
            "version": m.meta.version,
            "training_summary": serde_json::from_str::<serde_json::Value>(&m.meta.training_summary)
                .unwrap_or(serde_json::Value::Null),
            "parameters": m.spec.num_params(),
        })
    );
    Ok(())
}
