//! The render → train → eval → predict pipeline through the real `squeezepose` binary, on a small
//! generated environment, as a user scripts it.

use std::path::Path;

use crate::common;

use common::{ok, p, squeezepose};

/// Image names listed in a COLMAP `images.txt` (every other non-comment line).
fn colmap_names(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("images.txt")).unwrap();
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let fields: Vec<&str> = l.split_whitespace().collect();
            (fields.len() >= 10).then(|| fields[9..].join(" "))
        })
        .collect()
}

#[test]
fn render_train_eval_predict_pipeline() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let scene = squeezepose_demo::scene::generate(&root.join("scene"), 3, 0.25).unwrap();
    let obj = p(&scene.obj).to_string();

    // 1. Sampled views: images and a COLMAP model of them.
    let sampled = root.join("sampled");
    ok(&[
        "render",
        "--scene",
        &obj,
        "--camera",
        "40,40,24,18,48,36",
        "--sampler",
        "volume",
        "--count",
        "12",
        "--seed",
        "5",
        "--quiet",
        "--out",
        p(&sampled),
    ]);
    let names = colmap_names(&sampled);
    assert_eq!(names.len(), 12, "{names:?}");
    for n in &names {
        assert!(sampled.join("images").join(n).is_file() || sampled.join(n).is_file());
    }
    let info: serde_json::Value =
        serde_json::from_str(&ok(&["dataset", "info", "--json", p(&sampled)])).unwrap();
    assert_eq!(info["summary"]["images"], 12, "{info}");

    // 2. Re-rendering at the same poses keeps every image's name and gives the same pixels.
    let again = root.join("again");
    ok(&[
        "render",
        "--scene",
        &obj,
        "--camera",
        p(&sampled),
        "--poses",
        p(&sampled),
        "--quiet",
        "--out",
        p(&again),
    ]);
    assert_eq!(colmap_names(&again), names);
    let find = |dir: &Path, n: &str| {
        let a = dir.join("images").join(n);
        if a.is_file() { a } else { dir.join(n) }
    };
    for n in &names {
        assert_eq!(
            std::fs::read(find(&sampled, n)).unwrap(),
            std::fs::read(find(&again, n)).unwrap(),
            "{n} differs between two renders of the same pose"
        );
    }

    // 3. Training with views rendered on the fly from the mesh, then evaluation and prediction.
    let model = root.join("m.onnx");
    let train_args = [
        "train",
        "--train",
        p(&sampled),
        "--scene",
        &obj,
        "--render",
        "8",
        "--sampler",
        "volume",
        "--epochs",
        "2",
        "--input",
        "48x36",
        "--val-fraction",
        "0.25",
        "--quiet",
        "--out",
        p(&model),
    ];
    let train_err = squeezepose(&train_args);
    assert!(
        train_err.status.success(),
        "{}",
        String::from_utf8_lossy(&train_err.stderr)
    );
    let log = String::from_utf8_lossy(&train_err.stderr);
    assert!(log.contains("rendered 8 views"), "{log}");
    // Rendered views only ever join training: train + validation = 12 real + 8 rendered, and the
    // validation images are real ones held out.
    let line = log
        .lines()
        .find(|l| l.starts_with("training on "))
        .expect("the training summary line");
    let numbers: Vec<usize> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter_map(|t| t.parse().ok())
        .collect();
    let (train_n, val_n) = (numbers[0], numbers[1]);
    assert!((1..12).contains(&val_n), "{line}");
    assert_eq!(train_n + val_n, 20, "{line}");
    assert!(model.is_file());
    assert!(!log.contains("resuming"), "{log}");
    // The same command again continues from the checkpoint beside the model and says so; without
    // the augmentation it is another run, whose checkpoint is refused rather than taken.
    let resumed = squeezepose(&train_args);
    let log = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{log}");
    assert!(log.contains("resuming from the checkpoint"), "{log}");
    let other = squeezepose(&[&train_args[..], &["--no-augment"]].concat());
    let log = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success(), "{log}");
    assert!(
        log.contains("m.ckpt") && log.contains("different run"),
        "{log}"
    );

    let json = root.join("eval.json");
    let plots = root.join("plots");
    ok(&[
        "eval",
        "--model",
        p(&model),
        "--test",
        p(&again),
        "--json",
        p(&json),
        "--plots",
        p(&plots),
    ]);
    let eval: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(eval["count"], 12, "{eval}");
    assert_eq!(eval["per_image"].as_array().unwrap().len(), 12);
    assert!(
        eval["position_error_m"]["mean"]
            .as_f64()
            .unwrap()
            .is_finite()
    );
    assert!(
        std::fs::read_dir(&plots).unwrap().any(|e| e
            .unwrap()
            .path()
            .extension()
            .is_some_and(|x| x == "png"))
    );

    let first = find(&again, &names[0]);
    let line = ok(&["predict", "--model", p(&model), p(&first)]);
    let pred: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    let q = &pred["orientation"];
    let norm: f64 = ["w", "x", "y", "z"]
        .iter()
        .map(|k| q[k].as_f64().unwrap().powi(2))
        .sum::<f64>()
        .sqrt();
    assert!((norm - 1.0).abs() < 1e-4, "{pred}");
    assert!(pred["position"]["x"].as_f64().unwrap().is_finite());

    // 4. Bad input: a scene that does not exist and a non-image to predict.
    let out = squeezepose(&[
        "render",
        "--scene",
        p(&root.join("missing.obj")),
        "--camera",
        "40,40,24,18,48,36",
        "--sampler",
        "volume",
        "--count",
        "2",
        "--out",
        p(&root.join("x")),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.obj"));
    let junk = root.join("junk.jpg");
    std::fs::write(&junk, b"not an image").unwrap();
    let out = squeezepose(&["predict", "--model", p(&model), p(&junk)]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("junk.jpg"));
}
