//! Report plots with plotters, each as PNG (bitmap backend) and SVG: histograms of the position and
//! rotation errors, and top (x–y) and side (x–z) views of the training (green), ground-truth (blue)
//! and estimated (red) camera positions, each estimate joined to its ground truth by a grey line.
//!
//! Text needs a TrueType font (plotters' `ab_glyph`, no system font library): the first of
//! `SQUEEZEPOSE_PLOT_FONT` (passed in by the CLI) and a few usual system paths that exists is used;
//! without one the plots are drawn without text.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use squeezepose_geom::Vector3;

use crate::TrainError;
use crate::eval::EvalReport;

/// Fonts tried when none is given.
pub const SYSTEM_FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Registers the first readable font of `preferred` then [`SYSTEM_FONTS`] as plotters'
/// `sans-serif` (once per process); returns whether text can be drawn.
pub fn init_font(preferred: Option<&Path>) -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let candidates = preferred
            .map(Path::to_path_buf)
            .into_iter()
            .chain(SYSTEM_FONTS.iter().map(PathBuf::from));
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!(
            "no TrueType font found; plots are drawn without text (set SQUEEZEPOSE_PLOT_FONT)"
        );
        false
    })
}

enum Plot<'a> {
    Histogram {
        title: &'a str,
        xlabel: &'a str,
        values: Vec<f64>,
    },
    Positions {
        title: &'a str,
        axes: (usize, usize),
        labels: (&'a str, &'a str),
        train: &'a [Vector3<f64>],
        truth: Vec<Vector3<f64>>,
        estimate: Vec<Vector3<f64>>,
    },
}

/// Writes the four plots as PNG and SVG into `dir` (created if needed); returns the files written.
/// `train` are the training camera positions (may be empty).
pub fn write_plots(
    report: &EvalReport,
    train: &[Vector3<f64>],
    dir: &Path,
    font: Option<&Path>,
) -> Result<Vec<PathBuf>, TrainError> {
    let out_err = |path: &Path, message: String| TrainError::Output {
        path: path.to_path_buf(),
        message,
    };
    std::fs::create_dir_all(dir).map_err(|e| out_err(dir, e.to_string()))?;
    let text = init_font(font);
    let truth: Vec<_> = report.per_image.iter().map(|r| r.truth.position).collect();
    let estimate: Vec<_> = report
        .per_image
        .iter()
        .map(|r| r.estimate.position)
        .collect();
    let plots = [
        (
            "position_error_hist",
            Plot::Histogram {
                title: "Position error",
                xlabel: "position error (m)",
                values: report
                    .per_image
                    .iter()
                    .map(|r| r.position_error_m)
                    .collect(),
            },
        ),
        (
            "rotation_error_hist",
            Plot::Histogram {
                title: "Rotation error",
                xlabel: "rotation error (deg)",
                values: report
                    .per_image
                    .iter()
                    .map(|r| r.rotation_error_deg)
                    .collect(),
            },
        ),
        (
            "positions_top",
            Plot::Positions {
                title: "Camera positions, top view (x-y)",
                axes: (0, 1),
                labels: ("x (m)", "y (m)"),
                train,
                truth: truth.clone(),
                estimate: estimate.clone(),
            },
        ),
        (
            "positions_side",
            Plot::Positions {
                title: "Camera positions, side view (x-z)",
                axes: (0, 2),
                labels: ("x (m)", "z (m)"),
                train,
                truth,
                estimate,
            },
        ),
    ];
    let mut written = Vec::new();
    for (stem, plot) in &plots {
        let png = dir.join(format!("{stem}.png"));
        let root = BitMapBackend::new(&png, (800, 640)).into_drawing_area();
        draw(&root, plot, text).map_err(|e| out_err(&png, e))?;
        root.present().map_err(|e| out_err(&png, e.to_string()))?;
        drop(root);
        written.push(png);
        let svg = dir.join(format!("{stem}.svg"));
        let root = SVGBackend::new(&svg, (800, 640)).into_drawing_area();
        draw(&root, plot, text).map_err(|e| out_err(&svg, e))?;
        root.present().map_err(|e| out_err(&svg, e.to_string()))?;
        drop(root);
        written.push(svg);
    }
    Ok(written)
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    plot: &Plot<'_>,
    text: bool,
) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    match plot {
        Plot::Histogram {
            title,
            xlabel,
            values,
        } => {
            let max = values.iter().copied().fold(0.0f64, f64::max);
            let top = if max > 0.0 { max * 1.05 } else { 1.0 };
            let bins = ((values.len() as f64).sqrt().ceil() as usize).clamp(5, 40);
            let width = top / bins as f64;
            let mut counts = vec![0usize; bins];
            for v in values {
                counts[((v / width) as usize).min(bins - 1)] += 1;
            }
            let ymax = counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 1.1;
            let mut builder = ChartBuilder::on(root);
            builder.margin(20);
            if text {
                builder
                    .caption(*title, ("sans-serif", 26))
                    .x_label_area_size(45)
                    .y_label_area_size(55);
            }
            let mut chart = builder.build_cartesian_2d(0.0..top, 0.0..ymax).map_err(e)?;
            let mut mesh = chart.configure_mesh();
            if text {
                mesh.x_desc(*xlabel)
                    .y_desc("images")
                    .label_style(("sans-serif", 16));
            } else {
                mesh.x_labels(0).y_labels(0);
            }
            mesh.draw().map_err(e)?;
            chart
                .draw_series(counts.iter().enumerate().map(|(i, &c)| {
                    Rectangle::new(
                        [(i as f64 * width, 0.0), ((i + 1) as f64 * width, c as f64)],
                        RGBColor(70, 110, 200).filled(),
                    )
                }))
                .map_err(e)?;
        }
        Plot::Positions {
            title,
            axes,
            labels,
            train,
            truth,
            estimate,
        } => {
            let (a, b) = *axes;
            let all: Vec<(f64, f64)> = train
                .iter()
                .chain(truth.iter())
                .chain(estimate.iter())
                .map(|p| (p[a], p[b]))
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for (x, y) in &all {
                x0 = x0.min(*x);
                x1 = x1.max(*x);
                y0 = y0.min(*y);
                y1 = y1.max(*y);
            }
            if all.is_empty() {
                (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
            }
            // Equal scale on both axes, 5 % margin.
            let span = ((x1 - x0).max(y1 - y0) * 1.1).max(1e-3);
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            // The plot area is about 1.25 times wider than high.
            let xr = cx - span * 0.625..cx + span * 0.625;
            let yr = cy - span / 2.0..cy + span / 2.0;
            let mut builder = ChartBuilder::on(root);
            builder.margin(20);
            if text {
                builder
                    .caption(*title, ("sans-serif", 26))
                    .x_label_area_size(45)
                    .y_label_area_size(60);
            }
            let mut chart = builder.build_cartesian_2d(xr, yr).map_err(e)?;
            let mut mesh = chart.configure_mesh();
            if text {
                mesh.x_desc(labels.0)
                    .y_desc(labels.1)
                    .label_style(("sans-serif", 16));
            } else {
                mesh.x_labels(0).y_labels(0);
            }
            mesh.draw().map_err(e)?;
            let green = RGBColor(30, 160, 60);
            let blue = RGBColor(40, 80, 220);
            let red = RGBColor(220, 40, 40);
            chart
                .draw_series(truth.iter().zip(estimate.iter()).map(|(t, s)| {
                    PathElement::new(vec![(t[a], t[b]), (s[a], s[b])], RGBColor(170, 170, 170))
                }))
                .map_err(e)?;
            let train_series = chart
                .draw_series(
                    train
                        .iter()
                        .map(|p| Circle::new((p[a], p[b]), 3, green.filled())),
                )
                .map_err(e)?;
            if text {
                train_series
                    .label("training")
                    .legend(move |(x, y)| Circle::new((x, y), 4, green.filled()));
            }
            let truth_series = chart
                .draw_series(
                    truth
                        .iter()
                        .map(|p| Circle::new((p[a], p[b]), 4, blue.filled())),
                )
                .map_err(e)?;
            if text {
                truth_series
                    .label("ground truth")
                    .legend(move |(x, y)| Circle::new((x, y), 4, blue.filled()));
            }
            let est_series = chart
                .draw_series(
                    estimate
                        .iter()
                        .map(|p| Cross::new((p[a], p[b]), 5, red.stroke_width(2))),
                )
                .map_err(e)?;
            if text {
                est_series
                    .label("estimate")
                    .legend(move |(x, y)| Cross::new((x, y), 5, red.stroke_width(2)));
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 16))
                    .draw()
                    .map_err(e)?;
            }
        }
    }
    Ok(())
}
