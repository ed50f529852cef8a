//! `squeezepose demo --quick --no-serve` end to end, as a newcomer runs it, checking its report.

use std::process::Command;

#[test]
fn quick_demo_runs_both_protocols_and_augmentation_helps_where_coverage_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demo");
    let out = Command::new(env!("CARGO_BIN_EXE_squeezepose"))
        .args(["demo", "--quick", "--no-serve", "--dir"])
        .arg(&data)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "demo failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("report:") && stdout.contains("paper"),
        "{stdout}"
    );
    assert!(
        stdout.contains("puzzle protocol") && stdout.contains("atrium protocol"),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("report.json")).unwrap()).unwrap();
    for (protocol, splits) in [
        ("puzzle", ["train", "oblique", "all_round"]),
        ("atrium", ["train", "medium", "low"]),
    ] {
        let r = &report[protocol];
        let run = &r["runs"][0];
        assert!(run["rendered_images"].as_u64().unwrap() > 0, "{run}");
        for (k, split) in splits.iter().enumerate() {
            let s = &r["mean"][k];
            assert_eq!(s["split"], *split, "{s}");
            for model in ["plain", "augmented"] {
                let c = &s[model];
                assert!(c["position_mean_m"].as_f64().unwrap() > 0.0, "{c}");
                assert!(c["rotation_mean_deg"].as_f64().unwrap() > 0.0, "{c}");
                // Each figure comes from an eval JSON written in this run.
                let json = data
                    .join(protocol)
                    .join("seed-1/reports")
                    .join(format!("{model}_{split}.json"));
                let eval: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
                assert_eq!(eval["position_error_m"]["mean"], c["position_mean_m"]);
                assert_eq!(
                    eval["per_image"].as_array().unwrap().len() as u64,
                    eval["count"].as_u64().unwrap()
                );
            }
        }
    }
    // The paper's point: rendered views lower the errors where the training flight has no
    // coverage (the Puzzle's oblique views, the Atrium's high flight); the run is seeded and
    // deterministic on CPU.
    for (protocol, k) in [("puzzle", 1), ("atrium", 2)] {
        let s = &report[protocol]["mean"][k];
        for key in ["position_improvement_pct", "rotation_improvement_pct"] {
            let pct = s[key].as_f64().unwrap();
            assert!(
                pct > 0.0,
                "augmentation did not help {protocol}: {key} = {pct}: {s}"
            );
        }
    }
    assert!(data.join("atrium/seed-1/scene/atrium.obj").is_file());
    assert!(data.join("atrium/seed-1/models/augmented.onnx").is_file());
    assert!(data.join("puzzle/seed-1/scene/puzzle.obj").is_file());
}
