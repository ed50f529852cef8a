//! `squeezepose dataset`: inspect and convert posed-image datasets.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::{Args, Subcommand, ValueEnum};
use squeezepose_dataset::{
    Dataset, LoadOptions, cambridge, camera_from_arg, colmap, copy_images, load,
};

/// Subcommands of `squeezepose dataset`.
#[derive(Debug, Subcommand)]
pub(crate) enum DatasetCommand {
    /// Print image count, cameras, position extent, altitude and pitch ranges.
    Info {
        /// A COLMAP model folder, a Cambridge dataset_*.txt file or a 7-Scenes sequence folder.
        dataset: PathBuf,
        #[command(flatten)]
        load: LoadArgs,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Convert a dataset to COLMAP or Cambridge format, copying (or hard-linking) its images.
    Convert {
        /// A COLMAP model folder, a Cambridge dataset_*.txt file or a 7-Scenes sequence folder.
        dataset: PathBuf,
        /// Output format.
        #[arg(long, value_enum)]
        to: TargetFormat,
        /// Output: a folder (COLMAP; Cambridge writes dataset_train.txt in it) or, for Cambridge, a
        /// .txt file. Images are stored under it with their names kept.
        out: PathBuf,
        #[command(flatten)]
        load: LoadArgs,
        /// Write only the poses, not the images.
        #[arg(long)]
        no_images: bool,
    },
}

/// Output formats of `dataset convert`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum TargetFormat {
    /// COLMAP text model (cameras.txt, images.txt, points3D.txt).
    Colmap,
    /// Cambridge Landmarks dataset_*.txt (plus cameras.txt beside it).
    Cambridge,
}

/// How datasets are read on the command line.
#[derive(Debug, Args)]
pub(crate) struct LoadArgs {
    /// Camera intrinsics: `fx,fy,cx,cy,width,height`, or a dataset whose first camera is used.
    /// Needed for a Cambridge file without a cameras.txt beside it.
    #[arg(long, env = "SQUEEZEPOSE_CAMERA")]
    camera: Option<String>,
    /// Drop bad rows (and list them) instead of failing.
    #[arg(long, env = "SQUEEZEPOSE_SKIP_BAD")]
    skip_bad: bool,
}

impl LoadArgs {
    pub(crate) fn load(&self, path: &Path) -> anyhow::Result<Dataset> {
        let camera = match &self.camera {
            Some(arg) => Some(camera_from_arg(arg).with_context(|| format!("--camera {arg}"))?),
            None => None,
        };
        let opts = LoadOptions {
            camera,
            skip_bad: self.skip_bad,
            ..LoadOptions::default()
        };
        let dataset = load(path, &opts)?;
        for row in &dataset.skipped {
            eprintln!("skipped: {row}");
        }
        for warning in &dataset.warnings {
            eprintln!("warning: {warning}");
        }
        Ok(dataset)
    }
}

pub(crate) fn run(cmd: DatasetCommand) -> anyhow::Result<()> {
    match cmd {
        DatasetCommand::Info {
            dataset,
            load,
            json,
        } => info(&dataset, &load, json),
        DatasetCommand::Convert {
            dataset,
            to,
            out,
            load,
            no_images,
        } => convert(&dataset, to, &out, &load, no_images),
    }
}

fn info(path: &Path, args: &LoadArgs, json: bool) -> anyhow::Result<()> {
    let (format, _) = squeezepose_dataset::detect(path)?;
    let dataset = args.load(path)?;
    let summary = dataset.summary();
    if json {
        let value = serde_json::json!({
            "format": format.name(),
            "summary": summary,
            "cameras": dataset.cameras.iter().map(|(id, c)| serde_json::json!({"id": id, "camera": c})).collect::<Vec<_>>(),
            "skipped": dataset.skipped.len(),
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    println!("dataset: {} ({format})", path.display());
    println!("images: {}", dataset.images.len());
    println!("cameras: {}", dataset.cameras.len());
    for (id, c) in &dataset.cameras {
        let (hfov, vfov) = c.field_of_view_deg();
        let params: Vec<String> = c.colmap_params().iter().map(|p| format!("{p}")).collect();
        println!(
            "  {id}: {} {}x{} [{}] (field of view {hfov:.1}° × {vfov:.1}°)",
            c.colmap_model(),
            c.width,
            c.height,
            params.join(", ")
        );
    }
    if let Some(s) = summary {
        let [x0, y0, z0] = s.position_min;
        let [x1, y1, z1] = s.position_max;
        println!(
            "position extent: x {x0:.3} … {x1:.3}, y {y0:.3} … {y1:.3}, z {z0:.3} … {z1:.3} ({:.3} × {:.3} × {:.3} m)",
            x1 - x0,
            y1 - y0,
            z1 - z0
        );
        println!(
            "altitude (z): {:.3} … {:.3} m",
            s.altitude_range[0], s.altitude_range[1]
        );
        println!(
            "pitch below horizon: {:.1}° … {:.1}° (0 horizontal, 90 nadir)",
            s.pitch_range_deg[0], s.pitch_range_deg[1]
        );
    }
    if !dataset.skipped.is_empty() {
        println!("skipped rows: {}", dataset.skipped.len());
    }
    Ok(())
}

fn convert(
    path: &Path,
    to: TargetFormat,
    out: &Path,
    args: &LoadArgs,
    no_images: bool,
) -> anyhow::Result<()> {
    let dataset = args.load(path)?;
    if dataset.is_empty() {
        bail!("{}: the dataset has no images", path.display());
    }
    let (poses_written, image_dir) = match to {
        TargetFormat::Colmap => {
            if dataset.cameras.is_empty() {
                bail!(
                    "{}: no camera intrinsics to write cameras.txt; pass --camera",
                    path.display()
                );
            }
            colmap::write(out, &dataset)?;
            (out.to_path_buf(), out.to_path_buf())
        }
        TargetFormat::Cambridge => {
            let file = if out.extension().is_some_and(|e| e == "txt") {
                out.to_path_buf()
            } else {
                out.join("dataset_train.txt")
            };
            cambridge::write(&file, &dataset)?;
            let dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
            (file, dir)
        }
    };
    if !no_images {
        copy_images(&dataset, &image_dir)?;
    }
    println!(
        "wrote {} images to {}{}",
        dataset.images.len(),
        poses_written.display(),
        if no_images { " (poses only)" } else { "" }
    );
    Ok(())
}
