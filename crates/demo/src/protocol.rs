//! The paper's two protocols as reproducible benchmarks (`squeezepose bench accuracy`, and the
//! demo): generate the environment and its "real" flights (rendered supersampled with camera
//! effects, so a domain gap separates them from the augmentation's renders), train SqueezePoseNet
//! on the training flight without and with views rendered from the mesh, with the same defaults
//! as `squeezepose train` ([`Recipe::default`]), evaluate both on the test flights and report the
//! paper's Table-3 line: plain vs augmented, mean and median, improvement in percent.
//!
//! - **Puzzle** ([`crate::puzzle`]): a 114.3 × 82.6 cm textured plane, 19 nadir training views
//!   from about 1 m, 48 oblique test views closer to it (heading within ±35° of training), and an
//!   all-round variant of the test split.
//! - **Atrium** ([`crate::scene`], [`crate::flights`]): a 39 × 36 × 18 m hall, a ground-level
//!   training flight, a medium-coverage test flight near it and a low-coverage flight high above.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;
use squeezepose_dataset::{Dataset, LoadOptions};
use squeezepose_geom::{Camera, Pose};
use squeezepose_model::{Preprocessor, ResizePolicy};
use squeezepose_render::{LoadOptions as MeshOptions, Scene, load_scene};
use squeezepose_train::pipeline::{default_sampler, rendered_views};
use squeezepose_train::{EvalReport, Init, Recipe, evaluate_file, load_samples};

use crate::{capture, flights, puzzle, scene};

/// A mean error `(metres, degrees)` where the paper gives one.
type Figure = Option<(f64, f64)>;

/// Which protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// The paper's Puzzle (a plane on a table).
    Puzzle,
    /// The paper's Atrium (a hall).
    Atrium,
}

impl Protocol {
    /// `puzzle` or `atrium`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Puzzle => "puzzle",
            Self::Atrium => "atrium",
        }
    }

    /// Parses [`Protocol::as_str`]'s names.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "puzzle" => Some(Self::Puzzle),
            "atrium" => Some(Self::Atrium),
            _ => None,
        }
    }

    /// Views rendered for the augmented model by default: the paper's 479 for the Puzzle, 1800 for
    /// the Atrium.
    pub fn default_renders(self) -> usize {
        match self {
            Self::Puzzle => 479,
            Self::Atrium => 1800,
        }
    }

    /// The paper's mean errors `(split, plain (m, °), augmented (m, °))` where it reports them.
    fn paper(self, split: &str) -> Option<(Figure, Figure)> {
        match (self, split) {
            (Self::Puzzle, "oblique") => Some((Some((0.47, 16.07)), Some((0.18, 7.53)))),
            (Self::Atrium, "medium") => Some((Some((5.19, 29.28)), None)),
            (Self::Atrium, "low") => Some((Some((15.18, 65.02)), None)),
            _ => None,
        }
    }
}

/// How to run a protocol.
#[derive(Clone, Debug)]
pub struct ProtocolConfig {
    /// Which protocol.
    pub protocol: Protocol,
    /// Where the environment, flights, models and reports of each seed are written.
    pub dir: PathBuf,
    /// Seeds: each one generates its own environment (textures), flights and training run.
    pub seeds: Vec<u64>,
    /// Views rendered for the augmented model (default: [`Protocol::default_renders`]).
    pub renders: Option<usize>,
    /// A shorter run (a quarter of the steps, a third of the renders; for the quick demo and
    /// tests).
    pub quick: bool,
    /// Optimizer steps of every model, in place of the recipe's budget and its epoch bounds
    /// ([`squeezepose_train::TrainConfig::set_length`]); for smoke runs.
    pub steps: Option<usize>,
    /// Regenerate the environment and flights instead of reusing them.
    pub fresh: bool,
    /// Show progress bars.
    pub progress: bool,
}

/// Errors of one model on one test split.
#[derive(Clone, Debug, Serialize)]
pub struct Cell {
    /// Mean position error, metres.
    pub position_mean_m: f64,
    /// Median position error, metres.
    pub position_median_m: f64,
    /// Mean rotation error, degrees.
    pub rotation_mean_deg: f64,
    /// Median rotation error, degrees.
    pub rotation_median_deg: f64,
}

impl Cell {
    fn of(r: &EvalReport) -> Self {
        let s = &r.summary;
        Self {
            position_mean_m: s.position_error_m.mean,
            position_median_m: s.position_error_m.median,
            rotation_mean_deg: s.rotation_error_deg.mean,
            rotation_median_deg: s.rotation_error_deg.median,
        }
    }

    fn mean(cells: &[&Cell]) -> Self {
        let n = cells.len().max(1) as f64;
        let m = |f: fn(&Cell) -> f64| cells.iter().map(|c| f(c)).sum::<f64>() / n;
        Self {
            position_mean_m: m(|c| c.position_mean_m),
            position_median_m: m(|c| c.position_median_m),
            rotation_mean_deg: m(|c| c.rotation_mean_deg),
            rotation_median_deg: m(|c| c.rotation_median_deg),
        }
    }
}

/// Plain vs augmented on one split.
#[derive(Clone, Debug, Serialize)]
pub struct SplitResult {
    /// The split's name (`train` is the training flight itself: how well the model fits it).
    pub split: String,
    /// Images in it.
    pub images: usize,
    /// Trained on real images only.
    pub plain: Cell,
    /// Trained on real and rendered images.
    pub augmented: Cell,
    /// Improvement of the mean position error by augmentation, percent.
    pub position_improvement_pct: f64,
    /// Improvement of the mean rotation error, percent.
    pub rotation_improvement_pct: f64,
}

impl SplitResult {
    fn new(split: &str, images: usize, plain: Cell, augmented: Cell) -> Self {
        Self {
            split: split.into(),
            images,
            position_improvement_pct: improvement(plain.position_mean_m, augmented.position_mean_m),
            rotation_improvement_pct: improvement(
                plain.rotation_mean_deg,
                augmented.rotation_mean_deg,
            ),
            plain,
            augmented,
        }
    }
}

/// One seed's run.
#[derive(Clone, Debug, Serialize)]
pub struct SeedRun {
    /// The seed.
    pub seed: u64,
    /// Real training images.
    pub train_images: usize,
    /// Rendered views added for the augmented model.
    pub rendered_images: usize,
    /// The envelope the views were rendered in.
    pub envelope: Option<String>,
    /// Results per split.
    pub splits: Vec<SplitResult>,
    /// The two models.
    pub models: Vec<PathBuf>,
    /// Seconds of each step.
    pub seconds: Vec<(String, f64)>,
}

/// The whole report: every seed and the mean over seeds.
#[derive(Clone, Debug, Serialize)]
pub struct ProtocolReport {
    /// Which protocol.
    pub protocol: Protocol,
    /// Model input `[width, height]`.
    pub input: [usize; 2],
    /// Optimizer steps of each training (`None`: [`ProtocolReport::epochs`] epochs).
    pub steps: Option<usize>,
    /// With a step budget, the most epochs a training takes (a small set stops there).
    pub max_epochs: Option<usize>,
    /// With a step budget, the fewest epochs a training takes (a large set takes more steps).
    pub min_epochs: Option<usize>,
    /// Epochs of each training when there is no step budget.
    pub epochs: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Each seed's run.
    pub runs: Vec<SeedRun>,
    /// Mean over seeds, per split.
    pub mean: Vec<SplitResult>,
}

fn improvement(before: f64, after: f64) -> f64 {
    if before > 0.0 {
        100.0 * (before - after) / before
    } else {
        0.0
    }
}

/// The generated environment and flights of one seed.
struct Environment {
    mesh: Scene,
    camera: Camera,
    train: Dataset,
    tests: Vec<(String, Dataset)>,
}

fn load_flight(dir: &Path) -> anyhow::Result<Dataset> {
    Ok(squeezepose_dataset::load(dir, &LoadOptions::default())?)
}

/// Captures a flight ("real" images with camera effects) unless a complete one is already there.
fn flight(
    mesh: &Scene,
    camera: &Camera,
    poses: &[Pose],
    dir: &Path,
    seed: u64,
    fresh: bool,
    what: &str,
) -> anyhow::Result<Dataset> {
    if !fresh
        && let Ok(d) = load_flight(dir)
        && d.len() == poses.len()
        && d.images
            .iter()
            .zip(poses)
            .all(|(i, p)| (i.pose.position - p.position).norm() < 1e-6 * (1.0 + p.position.norm()))
    {
        return Ok(d);
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    capture::capture(
        mesh,
        camera,
        poses,
        dir,
        seed,
        Some(&capture::camera_effects()),
        what,
    )
}

/// The protocol's test splits: (name, poses).
type TestSplits = Vec<(&'static str, Vec<Pose>)>;

fn environment(
    protocol: Protocol,
    dir: &Path,
    seed: u64,
    quick: bool,
    fresh: bool,
) -> anyhow::Result<Environment> {
    let scene_dir = dir.join("scene");
    let camera = capture::demo_camera();
    let (obj, train, tests): (PathBuf, Vec<Pose>, TestSplits) = match protocol {
        Protocol::Puzzle => {
            let obj = scene_dir.join("puzzle.obj");
            if fresh || !obj.is_file() {
                puzzle::generate(&scene_dir, seed, 1.0)?;
            }
            let f = puzzle::flights(seed, 1.0);
            (
                obj,
                f.train,
                vec![("oblique", f.test_oblique), ("all_round", f.test_all_round)],
            )
        }
        Protocol::Atrium => {
            let obj = scene_dir.join("atrium.obj");
            if fresh || !obj.is_file() {
                scene::generate(&scene_dir, seed, 1.0)?;
            }
            let f = flights::flights(seed, if quick { 0.5 } else { 1.0 });
            (
                obj,
                f.train,
                vec![("medium", f.test_medium), ("low", f.test_low)],
            )
        }
    };
    let mesh = load_scene(&obj, &MeshOptions::default())?;
    let flights_dir = dir.join("flights");
    let train_ds = flight(
        &mesh,
        &camera,
        &train,
        &flights_dir.join("train"),
        seed,
        fresh,
        "training flight",
    )?;
    let mut test_ds = Vec::new();
    for (k, (name, poses)) in tests.into_iter().enumerate() {
        let ds = flight(
            &mesh,
            &camera,
            &poses,
            &flights_dir.join(format!("test_{name}")),
            seed.wrapping_add(1 + k as u64),
            fresh,
            &format!("{name} test flight"),
        )?;
        test_ds.push((name.to_string(), ds));
    }
    Ok(Environment {
        mesh,
        camera,
        train: train_ds,
        tests: test_ds,
    })
}

/// The recipe a protocol trains with: the defaults, with a quarter of the steps (epochs) in quick
/// mode.
pub fn recipe(config: &ProtocolConfig, seed: u64) -> Recipe {
    let mut recipe = Recipe::default();
    recipe.train.seed = seed;
    recipe.train.progress = config.progress;
    recipe.train.checkpoint = None;
    if config.quick {
        recipe.train.epochs = recipe.train.epochs.div_ceil(QUICK_STEPS_DIVISOR);
        recipe.train.steps = recipe.train.steps.map(|s| s.div_ceil(QUICK_STEPS_DIVISOR));
        recipe.train.min_epochs = recipe
            .train
            .min_epochs
            .map(|e| e.div_ceil(QUICK_STEPS_DIVISOR));
    }
    recipe.train.set_length(None, config.steps);
    recipe
}

/// Quick mode trains for this fraction of the recipe's steps (measured: the quick demo on 2 cores
/// took 14 min at a third; the augmented models still beat the plain ones where coverage is
/// missing at a quarter).
const QUICK_STEPS_DIVISOR: usize = 4;

/// Runs one seed: environment, plain and augmented training, evaluation.
fn run_seed(config: &ProtocolConfig, seed: u64) -> anyhow::Result<SeedRun> {
    let dir = config.dir.join(format!("seed-{seed}"));
    let mut seconds = Vec::new();
    let t = Instant::now();
    let env = environment(config.protocol, &dir, seed, config.quick, config.fresh)?;
    seconds.push(("environment".to_string(), t.elapsed().as_secs_f64()));

    let recipe = recipe(config, seed);
    let (w, h) = recipe.input;
    let spec = recipe.spec();
    let pre = Preprocessor::new(w as u32, h as u32, ResizePolicy::CoverCenterCrop);
    let real = load_samples(&env.train, &pre)?;
    let training: Vec<Pose> = env.train.images.iter().map(|i| i.pose).collect();
    let count = config.renders.unwrap_or_else(|| {
        let n = config.protocol.default_renders();
        if config.quick { n / 3 } else { n }
    });
    let t = Instant::now();
    let (rendered, envelope) = rendered_views(
        &env.mesh,
        &env.camera,
        &training,
        &default_sampler(),
        count,
        seed ^ 0x7e4d_e75e,
        &pre,
    )?;
    seconds.push(("render".to_string(), t.elapsed().as_secs_f64()));
    if let Some(e) = &envelope
        && config.progress
    {
        eprintln!("{}: {e}", config.protocol.as_str());
    }

    let models_dir = dir.join("models");
    std::fs::create_dir_all(&models_dir)?;
    // The two models train at the same time: one training leaves part of the cores idle (its
    // serial steps), the other fills them; each run's numbers are those it gives alone.
    let rendered_images = rendered.len();
    let trainings = [("plain", Vec::new()), ("augmented", rendered)];
    if config.progress {
        for (label, extra) in &trainings {
            eprintln!(
                "{} seed {seed}: training the {label} model ({} real + {} rendered images)",
                config.protocol.as_str(),
                real.len(),
                extra.len()
            );
        }
    }
    let outcomes: Vec<(&str, anyhow::Result<(f64, squeezepose_train::TrainOutcome)>)> =
        std::thread::scope(|scope| {
            let handles: Vec<_> = trainings
                .into_iter()
                .map(|(label, extra)| {
                    let (recipe, pre, real, spec) = (&recipe, &pre, &real, &spec);
                    let handle = scope.spawn(move || {
                        let t = Instant::now();
                        let data = recipe.data(pre, real.clone(), None, extra, None)?;
                        let mut train_config = recipe.train.clone();
                        train_config.version = label.into();
                        train_config.environment = format!("bench-{}", config.protocol.as_str());
                        let outcome =
                            squeezepose_train::train(spec, &train_config, &data, &Init::Scratch)?;
                        Ok((t.elapsed().as_secs_f64(), outcome))
                    });
                    (label, handle)
                })
                .collect();
            handles
                .into_iter()
                .map(|(label, h)| {
                    let outcome = h.join().unwrap_or_else(|_| {
                        Err(anyhow::anyhow!("training the {label} model panicked"))
                    });
                    (label, outcome)
                })
                .collect()
        });
    let mut models = Vec::new();
    for (label, outcome) in outcomes {
        let (secs, outcome) = outcome?;
        let path = models_dir.join(format!("{label}.onnx"));
        std::fs::write(&path, outcome.to_onnx()?)?;
        models.push(path);
        seconds.push((format!("train {label} (concurrently)"), secs));
    }

    let t = Instant::now();
    let reports_dir = dir.join("reports");
    std::fs::create_dir_all(&reports_dir)?;
    let mut splits = Vec::new();
    let all: Vec<(&str, &Dataset)> = std::iter::once(("train", &env.train))
        .chain(env.tests.iter().map(|(n, d)| (n.as_str(), d)))
        .collect();
    for (name, ds) in all {
        let mut cells = Vec::new();
        for model in &models {
            let report = evaluate_file(model, ds)?;
            let stem = model
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("model");
            squeezepose_train::eval::write_json(
                &report,
                &reports_dir.join(format!("{stem}_{name}.json")),
            )?;
            cells.push(Cell::of(&report));
        }
        let augmented = cells.pop().context("two models")?;
        let plain = cells.pop().context("two models")?;
        splits.push(SplitResult::new(name, ds.len(), plain, augmented));
    }
    seconds.push(("evaluate".to_string(), t.elapsed().as_secs_f64()));
    Ok(SeedRun {
        seed,
        train_images: env.train.len(),
        rendered_images,
        envelope: envelope.map(|e| e.to_string()),
        splits,
        models,
        seconds,
    })
}

/// Runs the protocol for every seed and writes `report.json` and `report.txt` into the folder.
pub fn run(config: &ProtocolConfig) -> anyhow::Result<ProtocolReport> {
    anyhow::ensure!(!config.seeds.is_empty(), "at least one seed");
    let mut runs = Vec::new();
    for &seed in &config.seeds {
        runs.push(run_seed(config, seed)?);
    }
    let names: Vec<String> = runs[0].splits.iter().map(|s| s.split.clone()).collect();
    let mean = names
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let plain: Vec<&Cell> = runs.iter().map(|r| &r.splits[k].plain).collect();
            let aug: Vec<&Cell> = runs.iter().map(|r| &r.splits[k].augmented).collect();
            SplitResult::new(
                name,
                runs[0].splits[k].images,
                Cell::mean(&plain),
                Cell::mean(&aug),
            )
        })
        .collect();
    let recipe = recipe(config, 0);
    let report = ProtocolReport {
        protocol: config.protocol,
        input: [recipe.input.0, recipe.input.1],
        steps: recipe.train.steps,
        max_epochs: recipe
            .train
            .max_epochs
            .filter(|_| recipe.train.steps.is_some()),
        min_epochs: recipe
            .train
            .min_epochs
            .filter(|_| recipe.train.steps.is_some()),
        epochs: recipe.train.epochs,
        batch_size: recipe.train.batch_size,
        runs,
        mean,
    };
    std::fs::create_dir_all(&config.dir)?;
    std::fs::write(
        config.dir.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    std::fs::write(config.dir.join("report.txt"), format_report(&report))?;
    Ok(report)
}

/// The report as the paper's Table 3: per split, plain and augmented mean / median errors, the
/// improvement, and the paper's figures where it has them.
pub fn format_report(r: &ProtocolReport) -> String {
    let bounds: Vec<String> = [
        r.min_epochs.map(|e| format!("at least {e}")),
        r.max_epochs.map(|e| format!("at most {e}")),
    ]
    .into_iter()
    .flatten()
    .collect();
    let length = match r.steps {
        Some(n) if bounds.is_empty() => format!("{n} steps of {}", r.batch_size),
        Some(n) => format!(
            "{n} steps of {} ({} epochs)",
            r.batch_size,
            bounds.join(" and ")
        ),
        None => format!("{} epochs", r.epochs),
    };
    let mut s = format!(
        "{} protocol, {} seed(s) (mean over seeds), input {}×{}, {length}, {} rendered views\n",
        r.protocol.as_str(),
        r.runs.len(),
        r.input[0],
        r.input[1],
        r.runs.first().map_or(0, |x| x.rendered_images)
    );
    s.push_str(&format!(
        "{:<12} {:>25} {:>25} {:>16}\n",
        "split", "plain mean / median", "augmented mean / median", "improvement"
    ));
    for split in &r.mean {
        let c = |c: &Cell| {
            format!(
                "{:.3} m {:.2}° / {:.3} m {:.2}°",
                c.position_mean_m, c.rotation_mean_deg, c.position_median_m, c.rotation_median_deg
            )
        };
        s.push_str(&format!(
            "{:<12} {:>25} {:>25} {:>+6.0} % {:>+6.0} %\n",
            split.split,
            c(&split.plain),
            c(&split.augmented),
            -split.position_improvement_pct,
            -split.rotation_improvement_pct
        ));
        if let Some((plain, aug)) = r.protocol.paper(&split.split) {
            let f = |v: Figure| v.map_or("–".to_string(), |(m, d)| format!("{m:.2} m {d:.2}°"));
            let who = match r.protocol {
                Protocol::Puzzle => "  paper¹",
                Protocol::Atrium => "  paper²",
            };
            s.push_str(&format!("{:<12} {:>25} {:>25}\n", who, f(plain), f(aug)));
        }
    }
    s.push_str("(improvement: change of the mean error by augmentation; negative is better)\n");
    s.push_str(match r.protocol {
        Protocol::Puzzle => "¹ Mueller & Jutzi 2018, PoseNet on the Puzzle, 479 rendered views\n",
        Protocol::Atrium => "² Mueller & Jutzi 2018, SqueezePoseNet on the Atrium (no augmented figure per flight)\n",
    });
    s
}
