//! `squeezepose demo --quick --no-serve` end to end, as a newcomer runs it, checking its report:
//! both protocols generated, rendered, trained, evaluated and reported. A smoke run (a few training
//! steps per model), so its errors say nothing of the method: that rendered views help where the
//! training flight has no coverage is asserted by `crates/demo/tests` on a small budget and
//! measured at the full budget by `squeezepose bench accuracy` (docs/build.md).

use std::process::Command;

#[test]
fn quick_demo_runs_both_protocols_end_to_end_and_reports_every_split() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demo");
    let out = Command::new(env!("CARGO_BIN_EXE_squeezepose"))
        .args(["demo", "--quick", "--steps", "12", "--no-serve", "--dir"])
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
            for key in ["position_improvement_pct", "rotation_improvement_pct"] {
                assert!(s[key].as_f64().is_some_and(f64::is_finite), "{key}: {s}");
            }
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
    assert!(data.join("atrium/seed-1/scene/atrium.obj").is_file());
    assert!(data.join("atrium/seed-1/models/augmented.onnx").is_file());
    assert!(data.join("puzzle/seed-1/scene/puzzle.obj").is_file());
}
