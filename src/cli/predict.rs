//! `squeezepose predict`: poses of images from a model file, one JSON object per line.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use squeezepose_model::PoseModel;

use super::bench::EngineArgs;

/// Flags of `squeezepose predict`.
#[derive(Debug, Args)]
pub(crate) struct PredictArgs {
    /// ONNX model file.
    #[arg(long, env = "SQUEEZEPOSE_MODEL")]
    model: PathBuf,
    #[command(flatten)]
    engine: EngineArgs,
    /// Images (JPEG or PNG).
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

pub(crate) fn run(args: PredictArgs) -> anyhow::Result<()> {
    let options = args.engine.options(1)?;
    let model = PoseModel::load_file(&args.model, &options)
        .with_context(|| format!("loading {}", args.model.display()))?;
    let mut failed = 0usize;
    for path in &args.images {
        let result = std::fs::read(path)
            .with_context(|| format!("reading {}", path.display()))
            .and_then(|bytes| model.predict(&bytes).map_err(anyhow::Error::from));
        match result {
            Ok(p) => {
                // Canonical hemisphere (w >= 0), DESIGN §3.
                let q = if p.orientation[0] < 0.0 {
                    p.orientation.map(|v| -v)
                } else {
                    p.orientation
                };
                println!(
                    "{}",
                    serde_json::json!({
                        "image": path.display().to_string(),
                        "position": {"x": p.position[0], "y": p.position[1], "z": p.position[2]},
                        "orientation": {"w": q[0], "x": q[1], "y": q[2], "z": q[3]},
                    })
                );
            }
            Err(e) => {
                failed += 1;
                eprintln!("error: {}: {e:#}", path.display());
            }
        }
    }
    if failed > 0 {
        anyhow::bail!("{failed} of {} images failed", args.images.len());
    }
    Ok(())
}
