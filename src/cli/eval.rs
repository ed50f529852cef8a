//! `squeezepose eval`: errors of a model file on a posed test set — a printed summary, the DESIGN §9
//! JSON (`--json`) and plots (`--plots`: error histograms, top and side views of the cameras).

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use squeezepose_dataset::LoadOptions;
use squeezepose_geom::Vector3;

/// Flags of `squeezepose eval`.
#[derive(Debug, Args)]
pub(crate) struct EvalArgs {
    /// ONNX model file.
    #[arg(long, env = "SQUEEZEPOSE_MODEL")]
    model: PathBuf,
    /// Test dataset (COLMAP folder, Cambridge dataset_*.txt or 7-Scenes sequence).
    #[arg(long, env = "SQUEEZEPOSE_EVAL_TEST")]
    test: PathBuf,
    /// Write the JSON report (summary and per-image errors) here.
    #[arg(long, env = "SQUEEZEPOSE_EVAL_JSON")]
    json: Option<PathBuf>,
    /// Write plots (PNG and SVG) into this folder.
    #[arg(long, env = "SQUEEZEPOSE_EVAL_PLOTS")]
    plots: Option<PathBuf>,
    /// Training dataset whose camera positions the position plots show in green.
    #[arg(long = "train", env = "SQUEEZEPOSE_EVAL_TRAIN")]
    train: Option<PathBuf>,
    /// TrueType font for plot text (default: a system font).
    #[arg(long, env = "SQUEEZEPOSE_PLOT_FONT")]
    font: Option<PathBuf>,
}

pub(crate) fn run(args: EvalArgs) -> anyhow::Result<()> {
    let train_positions = match &args.train {
        Some(p) => {
            let opts = LoadOptions {
                require_images: false,
                ..Default::default()
            };
            let ds = squeezepose_dataset::load(p, &opts)
                .with_context(|| format!("loading {}", p.display()))?;
            ds.images.iter().map(|i| i.pose.position).collect()
        }
        None => Vec::new(),
    };
    if let Some(font) = &args.font {
        squeezepose_train::plots::init_font(Some(font.as_path()));
    }
    evaluate_and_report(
        &args.model,
        &args.test,
        args.json.as_deref(),
        args.plots.as_deref(),
        &train_positions,
    )
}

/// Evaluates `model` on the dataset at `test`, prints the summary, writes the JSON and plots.
pub(crate) fn evaluate_and_report(
    model: &Path,
    test: &Path,
    json: Option<&Path>,
    plots: Option<&Path>,
    train_positions: &[Vector3<f64>],
) -> anyhow::Result<()> {
    let ds = squeezepose_dataset::load(test, &LoadOptions::default())
        .with_context(|| format!("loading the test set {}", test.display()))?;
    let report = squeezepose_train::evaluate_file(model, &ds)
        .with_context(|| format!("evaluating {}", model.display()))?;
    println!("{}", report.describe());
    if let Some(path) = json {
        squeezepose_train::eval::write_json(&report, path)?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(dir) = plots {
        let files = squeezepose_train::plots::write_plots(&report, train_positions, dir, None)?;
        eprintln!("wrote {} plot files into {}", files.len(), dir.display());
    }
    Ok(())
}
