//! The training defaults on the Puzzle protocol's scene, on a small budget of steps: they fit a
//! small training set, rendered views lower the errors where the training flight has no coverage
//! (the paper's point), and they do not depend on the scene's size (the same scene at 1×, 10× and
//! 100× gives the same errors in units of the scene's size). The full budget's figures are
//! `squeezepose bench accuracy`'s (docs/build.md).

use std::path::Path;
use std::sync::OnceLock;

use squeezepose_dataset::Dataset;
use squeezepose_demo::{capture, puzzle};
use squeezepose_geom::ErrorSummary;
use squeezepose_model::{ModelSpec, Preprocessor, ResizePolicy};
use squeezepose_render::{LoadOptions, load_scene};
use squeezepose_train::pipeline::{default_sampler, rendered_views};
use squeezepose_train::{EvalReport, Init, Recipe, evaluate_file, load_samples};

/// The Puzzle at `scale`: its mesh, training flight and the first `tests` oblique test views.
fn puzzle_at(
    dir: &Path,
    scale: f64,
    tests: usize,
) -> (squeezepose_render::Scene, Dataset, Dataset) {
    let obj = puzzle::generate(&dir.join("scene"), 5, scale).unwrap();
    let mesh = load_scene(&obj, &LoadOptions::default()).unwrap();
    let f = puzzle::flights(5, scale);
    let camera = capture::demo_camera();
    let effects = capture::camera_effects();
    let train = capture::capture(
        &mesh,
        &camera,
        &f.train,
        &dir.join("train"),
        5,
        Some(&effects),
        "train",
    )
    .unwrap();
    let test = capture::capture(
        &mesh,
        &camera,
        &f.test_oblique[..tests],
        &dir.join("test"),
        6,
        Some(&effects),
        "test",
    )
    .unwrap();
    (mesh, train, test)
}

/// Trains with `recipe` (plus `renders` views from the mesh) and evaluates on each dataset.
fn train_and_eval(
    dir: &Path,
    recipe: &Recipe,
    mesh: &squeezepose_render::Scene,
    train: &Dataset,
    renders: usize,
    evals: &[&Dataset],
) -> Vec<EvalReport> {
    let (w, h) = recipe.input;
    let pre = Preprocessor::new(w as u32, h as u32, ResizePolicy::CoverCenterCrop);
    let real = load_samples(train, &pre).unwrap();
    let poses: Vec<_> = train.images.iter().map(|i| i.pose).collect();
    let rendered = if renders > 0 {
        let camera = *train.cameras.values().next().unwrap();
        rendered_views(mesh, &camera, &poses, &default_sampler(), renders, 9, &pre)
            .unwrap()
            .0
    } else {
        Vec::new()
    };
    let data = recipe.data(&pre, real, None, rendered, None).unwrap();
    let outcome = squeezepose_train::train(
        &ModelSpec::squeezenet11(w, h),
        &recipe.train,
        &data,
        &Init::Scratch,
    )
    .unwrap();
    let model = dir.join("model.onnx");
    std::fs::write(&model, outcome.to_onnx().unwrap()).unwrap();
    evals
        .iter()
        .map(|d| evaluate_file(&model, d).unwrap())
        .collect()
}

/// Steps of the small budget the Puzzle's plain and augmented models train for here (the recipe's
/// is 2000): enough for the direction of the effects, not for the paper's figures.
const SMALL_BUDGET: usize = 400;

/// Views rendered for the augmented model (the quick demo's third of the protocol's 479).
const RENDERS: usize = 160;

/// The Puzzle at 1×, its plain model's fit to the training images and both models' errors on the
/// oblique views, trained once on the small budget for the tests that judge them.
struct Puzzle {
    fit: EvalReport,
    plain_oblique: EvalReport,
    augmented_oblique: EvalReport,
}

fn puzzle() -> &'static Puzzle {
    static PUZZLE: OnceLock<Puzzle> = OnceLock::new();
    PUZZLE.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let (mesh, train, oblique) = puzzle_at(tmp.path(), 1.0, 24);
        let mut recipe = Recipe::default();
        recipe.train.set_length(None, Some(SMALL_BUDGET));
        // The two trainings run side by side, each in its own folder.
        let (plain_dir, augmented_dir) = (tmp.path().join("plain"), tmp.path().join("augmented"));
        let (mut plain, augmented) = std::thread::scope(|scope| {
            let (recipe, mesh, train, oblique) = (&recipe, &mesh, &train, &oblique);
            let (plain_dir, augmented_dir) = (&plain_dir, &augmented_dir);
            let plain = scope.spawn(move || {
                std::fs::create_dir_all(plain_dir).unwrap();
                train_and_eval(plain_dir, recipe, mesh, train, 0, &[train, oblique])
            });
            let augmented = scope.spawn(move || {
                std::fs::create_dir_all(augmented_dir).unwrap();
                train_and_eval(augmented_dir, recipe, mesh, train, RENDERS, &[oblique]).remove(0)
            });
            (plain.join().unwrap(), augmented.join().unwrap())
        });
        let plain_oblique = plain.remove(1);
        Puzzle {
            fit: plain.remove(0),
            plain_oblique,
            augmented_oblique: augmented,
        }
    })
}

#[test]
fn the_defaults_fit_the_puzzles_19_training_images() {
    let fit = &puzzle().fit.summary;
    let (p, r) = (fit.position_error_m.mean, fit.rotation_error_deg.mean);
    eprintln!("fit on the 19 training images after {SMALL_BUDGET} steps: {p:.4} m, {r:.3}°");
    // The Puzzle is 1.1 m across and a model that has not fit errs tens of centimetres and
    // degrees; 400 steps fit to 0.077 m / 1.1° (the full budget to 0.02 m / 0.6°, `bench
    // accuracy`), and the bound leaves room for other machines' kernels.
    assert!(
        p <= 0.12 && r <= 4.0,
        "the defaults do not fit: {p} m, {r}°"
    );
}

#[test]
fn rendered_views_lower_the_errors_on_the_oblique_views_the_flight_does_not_cover() {
    let t = puzzle();
    let (plain, augmented) = (&t.plain_oblique.summary, &t.augmented_oblique.summary);
    let pair = |s: &ErrorSummary| (s.position_error_m.mean, s.rotation_error_deg.mean);
    let ((pp, pr), (ap, ar)) = (pair(plain), pair(augmented));
    eprintln!("oblique views: plain {pp:.4} m / {pr:.2}°, augmented {ap:.4} m / {ar:.2}°");
    // At the full budget the renders cut both errors by more than 80 %; on this small budget
    // (measured: 0.54 m / 34° → 0.16 m / 9.9°) they must at least cut both by a third.
    assert!(
        ap <= 0.67 * pp && ar <= 0.67 * pr,
        "renders did not help: plain {pp} m / {pr}°, augmented {ap} m / {ar}°"
    );
}

#[test]
fn the_same_scene_at_1_10_and_100_times_gives_the_same_errors_in_scene_units() {
    let mut recipe = Recipe {
        input: (64, 48),
        ..Recipe::default()
    };
    recipe.train.steps = None;
    recipe.train.epochs = 40;
    // The step size acts on normalized positions and unit quaternions, so it cannot depend on the
    // scene's size; but at the recipe's 2e-3 these short runs amplify the renders' float rounding
    // into a spread of 1.6× between the scales (train 0.156 / 0.099 / 0.093 scene units at 1× /
    // 10× / 100×, rotation within 20 %), which would hide the multiples a size-dependent default
    // causes. At 1e-3 the rounding spread stays under 1.3× (train 0.147 / 0.119 / 0.138, not
    // ordered by scale, as noise is not).
    recipe.train.lr = 1e-3;
    // The three trainings run side by side (each alone leaves part of the cores idle).
    let results: Vec<_> = std::thread::scope(|scope| {
        let recipe = &recipe;
        let runs: Vec<_> = [1.0, 10.0, 100.0]
            .map(|scale| {
                scope.spawn(move || {
                    let tmp = tempfile::tempdir().unwrap();
                    let (mesh, train, test) = puzzle_at(tmp.path(), scale, 12);
                    let r = train_and_eval(tmp.path(), recipe, &mesh, &train, 48, &[&train, &test]);
                    let unit = |e: &EvalReport| {
                        (
                            e.summary.position_error_m.mean / scale,
                            e.summary.rotation_error_deg.mean,
                        )
                    };
                    (scale, unit(&r[0]), unit(&r[1]))
                })
            })
            .into_iter()
            .collect();
        runs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    eprintln!("(scale, train (size units, °), test (size units, °)): {results:?}");
    // Renders of the scaled scenes differ by float rounding, and 200 steps of training amplify
    // that: the errors in scene units differed by up to 27 % between the scales (measured over two
    // runs). A size-dependent default (a jitter or a weighting in metres) changes them by multiples
    // (e.g. a 0.5 m jitter is half the scene at 1× and nothing at 100×), so the errors must agree
    // within a factor of 1.5.
    const FACTOR: f64 = 1.5;
    let agree = |a: f64, b: f64, floor: f64| {
        let (a, b) = (a.max(floor), b.max(floor));
        a.max(b) <= FACTOR * a.min(b)
    };
    let (_, train1, test1) = results[0];
    for &(scale, train, test) in &results[1..] {
        for (a, b, what) in [(train1, train, "train"), (test1, test, "test")] {
            assert!(
                agree(a.0, b.0, 1e-3),
                "{what} position at {scale}×: {} vs {} (scene units)",
                b.0,
                a.0
            );
            assert!(
                agree(a.1, b.1, 0.05),
                "{what} rotation at {scale}×: {}° vs {}°",
                b.1,
                a.1
            );
        }
    }
}
