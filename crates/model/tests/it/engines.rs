//! Engines: tract against an independent forward pass, against onnxruntime (Python, via the bench
//! environment) and against the `ort` engine; batches and threads give the same numbers.

use crate::common;

use std::process::Command;

use squeezepose_model::engine::{EngineKind, EngineOptions, TractEngine};
use squeezepose_model::{ModelSpec, Prediction, load_engine, write_onnx};

const TOL: f64 = 1e-4;

fn close(a: &[f32], b: &[f64], what: &str) {
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let tol = TOL * (1.0 + y.abs());
        assert!((x as f64 - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}

fn same(a: &[Prediction], b: &[Prediction], what: &str) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        close(&x.position, &y.position.map(f64::from), what);
        close(&x.orientation, &y.orientation.map(f64::from), what);
    }
}

fn tract(threads: usize, workers: usize) -> EngineOptions {
    EngineOptions {
        kind: EngineKind::Tract,
        threads,
        workers,
        ort_library: None,
    }
}

#[test]
fn tract_matches_an_independent_forward_pass() {
    // Odd sizes exercise the ceil-mode pooling pads: 75 -> 37 -> 18 -> 9 -> 4, 67 -> 33 -> 16 -> 8 -> 4.
    tract_matches_the_reference(ModelSpec::squeezenet11(75, 67));
}

#[test]
fn tract_matches_an_independent_forward_pass_with_the_spatial_descriptor() {
    // A non-square last map (80 x 60 -> 4 x 3) catches a transposed flattening order.
    let spec = ModelSpec::squeezenet11(80, 60).with_spatial_descriptor();
    assert_eq!(spec.pooled_features(), 512 * 12);
    tract_matches_the_reference(spec);
}

#[test]
fn tract_matches_an_independent_forward_pass_with_the_rotation_columns() {
    tract_matches_the_reference(ModelSpec::squeezenet11(48, 40).with_rotation_columns());
}

/// `q` in the sign of `reference` (`q` and `−q` are one rotation; the columns head's graph
/// leaves the sign to its arithmetic).
fn aligned(q: [f32; 4], reference: &[f64; 4]) -> [f32; 4] {
    let dot: f64 = (0..4).map(|i| q[i] as f64 * reference[i]).sum();
    if dot < 0.0 { q.map(|v| -v) } else { q }
}

fn tract_matches_the_reference(spec: ModelSpec) {
    let weights = common::busy_weights(&spec, 11);
    let meta = common::test_meta();
    let bytes = write_onnx(&spec, &weights, &meta).unwrap();
    let engine = load_engine(&bytes, &tract(1, 1)).unwrap();
    let input = common::random_input(2, &spec, 5);
    let out = engine.infer(&input, 2).unwrap();
    let len = input.len() / 2;
    for (i, p) in out.iter().enumerate() {
        let (pos, q) =
            common::reference_forward(&spec, &weights, &meta, &input[i * len..(i + 1) * len]);
        close(&p.position, &pos, "position");
        close(&aligned(p.orientation, &q), &q, "orientation");
        let norm: f32 = p.orientation.iter().map(|v| v * v).sum();
        assert!((norm - 1.0).abs() < 1e-5);
    }
    // The two images differ, so do their outputs (the test would catch a broadcast bug).
    assert_ne!(out[0].position, out[1].position);
}

#[test]
fn batches_and_threads_give_the_same_numbers() {
    let spec = ModelSpec::squeezenet11(96, 96);
    let bytes = write_onnx(&spec, &common::busy_weights(&spec, 4), &common::test_meta()).unwrap();
    let input = common::random_input(3, &spec, 8);
    let single = TractEngine::load(&bytes, (96, 96), &tract(1, 1)).unwrap();
    let one_by_one: Vec<Prediction> = input
        .chunks(input.len() / 3)
        .map(|img| single.infer_one(img))
        .collect();
    let batched = single.infer_batch(&input, 3);
    same(&batched, &one_by_one, "batch");
    let multi = TractEngine::load(&bytes, (96, 96), &tract(2, 2)).unwrap();
    same(
        &multi.infer_batch(&input, 3),
        &one_by_one,
        "2 threads, batch",
    );
    same(
        &multi.infer_batch(&input[..input.len() / 3], 1),
        &one_by_one[..1],
        "2 threads, one image",
    );
    // Concurrent callers share the pool without mixing results.
    std::thread::scope(|s| {
        for k in 0..4 {
            let (multi, input, expect) = (&multi, &input, &one_by_one);
            s.spawn(move || {
                let len = input.len() / 3;
                let i = k % 3;
                let got = multi.infer_batch(&input[i * len..(i + 1) * len], 1);
                same(&got, &expect[i..i + 1], "concurrent");
            });
        }
    });
    // Wrong input length is an error, not a panic.
    use squeezepose_model::Engine;
    assert!(single.infer(&input[1..], 3).is_err());
    assert!(single.infer(&[], 0).is_err());
}

trait InferExt {
    fn infer_one(&self, img: &[f32]) -> Prediction;
    fn infer_batch(&self, input: &[f32], n: usize) -> Vec<Prediction>;
}

impl<E: squeezepose_model::Engine> InferExt for E {
    fn infer_one(&self, img: &[f32]) -> Prediction {
        self.infer(img, 1).unwrap()[0]
    }
    fn infer_batch(&self, input: &[f32], n: usize) -> Vec<Prediction> {
        self.infer(input, n).unwrap()
    }
}

/// onnxruntime (Python) on the same file and tensors, via `../shared/bench/ort_predict.py`.
fn python_ort(
    py: &std::path::Path,
    model: &std::path::Path,
    npy: &std::path::Path,
) -> Vec<Prediction> {
    let out = Command::new(py)
        .arg(common::bench_dir().join("ort_predict.py"))
        .arg(model)
        .arg(npy)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "ort_predict.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = |k: &str| -> Vec<Vec<f32>> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
                    .collect()
            })
            .collect()
    };
    rows("position")
        .into_iter()
        .zip(rows("orientation"))
        .map(|(p, q)| Prediction {
            position: [p[0], p[1], p[2]],
            orientation: [q[0], q[1], q[2], q[3]],
        })
        .collect()
}

#[test]
fn every_engine_agrees_with_onnxruntime() {
    let Some(py) = common::bench_py("every_engine_agrees_with_onnxruntime") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for (w, h, columns) in [(224, 224, false), (160, 120, false), (80, 60, true)] {
        let spec = ModelSpec::squeezenet11(w, h);
        let spec = if columns {
            spec.with_rotation_columns()
        } else {
            spec
        };
        let bytes = write_onnx(
            &spec,
            &common::busy_weights(&spec, 21),
            &common::test_meta(),
        )
        .unwrap();
        let model = dir.path().join("m.onnx");
        std::fs::write(&model, &bytes).unwrap();
        let n = 2;
        let input = common::random_input(n, &spec, 13);
        let npy = dir.path().join("x.npy");
        common::write_npy(&npy, &[n, 3, h, w], &input);
        let reference = python_ort(&py, &model, &npy);
        assert_eq!(reference.len(), n);
        let t = load_engine(&bytes, &tract(1, 1)).unwrap();
        let from_tract = t.infer(&input, n).unwrap();
        same(&from_tract, &reference, "tract vs onnxruntime");
        match common::ort_library(Some(&py)) {
            Some(lib) => {
                let opts = EngineOptions {
                    kind: EngineKind::Ort,
                    threads: 1,
                    workers: 1,
                    ort_library: Some(lib.clone()),
                };
                let o = load_engine(&bytes, &opts).unwrap();
                assert_eq!(o.name(), "onnxruntime");
                let from_ort = o.infer(&input, n).unwrap();
                same(&from_ort, &reference, "ort crate vs onnxruntime");
                same(&from_ort, &from_tract, "ort crate vs tract");
                let auto = EngineOptions {
                    kind: EngineKind::Auto,
                    ort_library: Some(lib),
                    ..opts
                };
                assert_eq!(load_engine(&bytes, &auto).unwrap().name(), "onnxruntime");
            }
            None => common::skip(
                "every_engine_agrees_with_onnxruntime (ort crate engine)",
                "no libonnxruntime.so in the bench venv (or ORT_DYLIB_PATH)",
            ),
        }
    }
}

#[test]
fn auto_falls_back_to_tract_and_ort_without_a_library_is_a_clear_error() {
    let spec = ModelSpec::squeezenet11(64, 64);
    let bytes = write_onnx(&spec, &common::busy_weights(&spec, 1), &common::test_meta()).unwrap();
    let missing = Some(std::path::PathBuf::from("/nonexistent/libonnxruntime.so"));
    let auto = EngineOptions {
        kind: EngineKind::Auto,
        threads: 1,
        workers: 1,
        ort_library: missing.clone(),
    };
    assert_eq!(load_engine(&bytes, &auto).unwrap().name(), "tract");
    let ort = EngineOptions {
        kind: EngineKind::Ort,
        ..auto
    };
    let err = load_engine(&bytes, &ort).err().expect("no library");
    assert!(
        err.to_string().contains("onnxruntime is not available"),
        "{err}"
    );
    // Not a model at all.
    assert!(load_engine(b"\x00\x01garbage", &tract(1, 1)).is_err());
}

#[test]
fn the_ort_library_is_found_by_its_plain_or_newest_versioned_name_in_folder_order() {
    let tmp = tempfile::tempdir().unwrap();
    let (empty, versioned, plain) = (
        tmp.path().join("empty"),
        tmp.path().join("versioned"),
        tmp.path().join("plain"),
    );
    for d in [&empty, &versioned, &plain] {
        std::fs::create_dir(d).unwrap();
    }
    for name in [
        "libonnxruntime.so.1.20.0",
        "libonnxruntime.so.1.32.0",
        "libonnxruntime_providers_shared.so",
    ] {
        std::fs::write(versioned.join(name), b"").unwrap();
    }
    std::fs::write(plain.join("libonnxruntime.so"), b"").unwrap();
    // A folder named like the library is not it.
    std::fs::create_dir(empty.join("libonnxruntime.so")).unwrap();
    let find = squeezepose_model::find_ort_in;
    assert_eq!(
        find(&[empty.clone(), versioned.clone(), plain.clone()]),
        Some(versioned.join("libonnxruntime.so.1.32.0"))
    );
    assert_eq!(
        find(&[plain.clone(), versioned.clone()]),
        Some(plain.join("libonnxruntime.so"))
    );
    assert_eq!(find(&[empty, tmp.path().join("missing")]), None);
}

#[test]
fn choosing_tract_looks_for_nothing_and_a_configured_library_is_taken_as_given() {
    let chosen = squeezepose_model::choose_engine(&tract(1, 2)).unwrap();
    assert_eq!(
        (chosen.name, chosen.detail.as_str()),
        ("tract", "requested")
    );
    assert_eq!(chosen.options.kind, EngineKind::Tract);
    assert_eq!(chosen.options.workers, 2);
    let given = std::path::Path::new("/somewhere/libonnxruntime.so");
    assert_eq!(
        squeezepose_model::find_ort_library(Some(given)).unwrap(),
        given
    );
}

#[test]
fn the_columns_head_turns_half_turns_and_their_neighbours_into_their_quaternions() {
    // With a zero weight the head outputs its bias whatever the image, so the graph's conversion
    // can be fed chosen columns: half turns (w = 0, where labels kept in the w >= 0 hemisphere
    // flip), rotations a hair from them, and the identity.
    let spec = ModelSpec::squeezenet11(32, 32).with_rotation_columns();
    let mut weights = squeezepose_model::Weights::kaiming(&spec, 2);
    weights
        .get_mut("rotation.weight")
        .unwrap()
        .data
        .iter_mut()
        .for_each(|v| *v = 0.0);
    let input = common::random_input(1, &spec, 3);
    let mut rng = common::Rng::new(9);
    let mut cases: Vec<squeezepose_geom::UnitQuaternion<f64>> = Vec::new();
    for axis in [
        squeezepose_geom::Vector3::new(1.0, 0.0, 0.0),
        squeezepose_geom::Vector3::new(0.0, 0.0, 1.0),
        squeezepose_geom::Vector3::new(0.6, -0.48, 0.64),
    ] {
        for angle in [std::f64::consts::PI, std::f64::consts::PI - 1e-6, 1e-3, 0.0] {
            cases.push(squeezepose_geom::UnitQuaternion::from_scaled_axis(
                axis.normalize() * angle,
            ));
        }
    }
    for _ in 0..8 {
        let q = squeezepose_geom::Quaternion::new(
            rng.range(-1.0, 1.0) as f64,
            rng.range(-1.0, 1.0) as f64,
            rng.range(-1.0, 1.0) as f64,
            rng.range(-1.0, 1.0) as f64,
        );
        cases.push(squeezepose_geom::UnitQuaternion::from_quaternion(q));
    }
    for q in cases {
        let m = q.to_rotation_matrix().into_inner();
        // Columns of another length, the second with a part along the first.
        let a = m.column(0) * 2.5;
        let b = m.column(1) * 0.7 - m.column(0) * 0.3;
        let bias = &mut weights.get_mut("rotation.bias").unwrap().data;
        for (i, v) in [a.x, a.y, a.z, b.x, b.y, b.z].into_iter().enumerate() {
            bias[i] = v as f32;
        }
        let bytes = write_onnx(&spec, &weights, &common::test_meta()).unwrap();
        let out = load_engine(&bytes, &tract(1, 1))
            .unwrap()
            .infer(&input, 1)
            .unwrap();
        let o = out[0].orientation.map(f64::from);
        let got = squeezepose_geom::UnitQuaternion::from_quaternion(
            squeezepose_geom::Quaternion::new(o[0], o[1], o[2], o[3]),
        );
        assert!(got.angle_to(&q) < 1e-5, "{q:?}: {o:?}");
    }
}
