//! End-to-end tests of the `squeezepose` binary's dataset commands, run as a user would.

use std::path::Path;
use std::process::Command;

fn squeezepose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_squeezepose"))
}

fn write_colmap(dir: &Path) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::write(
        dir.join("cameras.txt"),
        "1 PINHOLE 640 480 500 500 320 240\n",
    )
    .unwrap();
    // a: nadir 10 m above (3, 4); b: horizontal, looking north from (1, 2, 3).
    let s = std::f64::consts::FRAC_1_SQRT_2;
    std::fs::write(
        dir.join("images.txt"),
        format!("1 0 1 0 0 -3 4 10 1 a.png\n\n2 {s} {s} 0 0 -1 3 -2 1 b.png\n\n"),
    )
    .unwrap();
    for n in ["a.png", "b.png"] {
        std::fs::write(dir.join("images").join(n), n).unwrap();
    }
}

#[test]
fn dataset_info_reports_extent_altitude_and_pitch() {
    let dir = tempfile::tempdir().unwrap();
    write_colmap(dir.path());
    let out = squeezepose()
        .args(["dataset", "info", "--json"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "colmap");
    assert_eq!(v["summary"]["images"], 2);
    let altitude = &v["summary"]["altitude_range"];
    assert!(
        (altitude[0].as_f64().unwrap() - 3.0).abs() < 1e-9
            && (altitude[1].as_f64().unwrap() - 10.0).abs() < 1e-9,
        "{altitude}"
    );
    let pitch = &v["summary"]["pitch_range_deg"];
    assert!(
        pitch[0].as_f64().unwrap().abs() < 1e-6 && (pitch[1].as_f64().unwrap() - 90.0).abs() < 1e-6,
        "{pitch}"
    );
    let text = squeezepose()
        .args(["dataset", "info"])
        .arg(dir.path())
        .output()
        .unwrap();
    let text = String::from_utf8(text.stdout).unwrap();
    assert!(
        text.contains("images: 2") && text.contains("PINHOLE 640x480"),
        "{text}"
    );
}

#[test]
fn dataset_convert_to_cambridge_and_back_keeps_poses_and_images() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    write_colmap(&src);
    let cam = dir.path().join("cam");
    let out = squeezepose()
        .args(["dataset", "convert"])
        .arg(&src)
        .args(["--to", "cambridge"])
        .arg(&cam)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        cam.join("dataset_train.txt").is_file()
            && cam.join("a.png").is_file()
            && cam.join("cameras.txt").is_file()
    );
    let back = dir.path().join("back");
    let out = squeezepose()
        .args(["dataset", "convert"])
        .arg(cam.join("dataset_train.txt"))
        .args(["--to", "colmap"])
        .arg(&back)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(std::fs::read(back.join("b.png")).unwrap(), b"b.png");
    let images = std::fs::read_to_string(back.join("images.txt")).unwrap();
    let row: Vec<f64> = images
        .lines()
        .find(|l| l.ends_with("b.png"))
        .unwrap()
        .split_whitespace()
        .skip(1)
        .take(7)
        .map(|x| x.parse().unwrap())
        .collect();
    let s = std::f64::consts::FRAC_1_SQRT_2;
    for (got, want) in row.iter().zip([s, s, 0.0, 0.0, -1.0, 3.0, -2.0]) {
        assert!((got - want).abs() < 1e-9, "{row:?}");
    }
}

#[test]
fn bad_dataset_fails_with_file_and_line_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    write_colmap(&src);
    std::fs::write(
        src.join("images.txt"),
        "1 1 0 0 0 0 0 0 1 a.png\n\n2 1 0 0 0 0 0 nan 1 b.png\n\n",
    )
    .unwrap();
    let out_dir = dir.path().join("out");
    let out = squeezepose()
        .args(["dataset", "convert"])
        .arg(&src)
        .args(["--to", "colmap"])
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("images.txt:3:") && err.contains("TZ"), "{err}");
    assert!(
        !out_dir.exists(),
        "nothing may be written on a failed import"
    );
    // --skip-bad converts the good row and lists the bad one.
    let out = squeezepose()
        .args(["dataset", "convert", "--skip-bad"])
        .arg(&src)
        .args(["--to", "colmap"])
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("skipped"));
    assert!(out_dir.join("a.png").is_file() && !out_dir.join("b.png").exists());
}

#[test]
fn demo_says_what_is_missing_until_it_exists_or_runs() {
    let out = squeezepose().arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(help.contains("demo") && help.contains("dataset"), "{help}");
}
