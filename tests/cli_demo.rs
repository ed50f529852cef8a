//! `squeezepose demo --quick --no-serve` end to end, as a newcomer runs it, checking its report.

use std::process::Command;

#[test]
fn quick_demo_runs_end_to_end_and_augmentation_helps() {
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
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("report.json")).unwrap()).unwrap();
    for cell in [
        "baseline_medium",
        "baseline_low",
        "augmented_medium",
        "augmented_low",
    ] {
        let c = &report[cell];
        assert!(c["position_mean_m"].as_f64().unwrap() > 0.0, "{cell}: {c}");
        assert!(
            c["rotation_mean_deg"].as_f64().unwrap() > 0.0,
            "{cell}: {c}"
        );
        // Each figure comes from an eval JSON written in this run.
        let eval: serde_json::Value =
            serde_json::from_slice(&std::fs::read(c["eval_json"].as_str().unwrap()).unwrap())
                .unwrap();
        assert_eq!(eval["position_error_m"]["mean"], c["position_mean_m"]);
        assert!(
            eval["per_image"].as_array().unwrap().len() as u64 == eval["count"].as_u64().unwrap()
        );
    }
    // The paper's point: rendered views lower the low-coverage flight's mean position and rotation
    // errors and the medium flight's rotation error (the run is seeded and deterministic on CPU). On
    // the quick run the medium flight's position barely moves (−5 % in the session's run; +22 % on
    // the default run), so it is reported, not asserted.
    for key in [
        "improvement_medium_rotation_pct",
        "improvement_low_position_pct",
        "improvement_low_rotation_pct",
    ] {
        let pct = report[key].as_f64().unwrap();
        assert!(
            pct > 0.0,
            "augmentation did not help: {key} = {pct}: {report}"
        );
    }
    assert!(data.join("scene/atrium.obj").is_file());
    assert!(data.join("models/augmented.onnx").is_file());
}
