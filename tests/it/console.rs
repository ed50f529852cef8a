//! The web console in a real headless browser: Debian's Chromium driven by
//! playwright-core (`tests/console/e2e.mjs`) against `squeezepose serve` on a generated
//! environment. Every action goes through the console's pages, which call only the `/v1` API.
//! Screenshots of each page at 1280×800 are written and checked to be non-blank.
//!
//! Needs node, `/usr/bin/chromium` and `tests/console/setup.sh` (npm); skips loudly without
//! them, and fails instead when `SQUEEZEPOSE_REQUIRE_BROWSER=1` (CI).

use crate::common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::server::{Server, http_get_status};
use common::{ok, p};

fn skip_or_fail(why: &str) {
    if std::env::var("SQUEEZEPOSE_REQUIRE_BROWSER").as_deref() == Ok("1") {
        panic!("SQUEEZEPOSE_REQUIRE_BROWSER=1 but {why}");
    }
    let _ = writeln!(
        std::io::stderr(),
        "\n*** SKIP the console's browser test: {why} ***\n"
    );
}

/// playwright-core's node_modules folder, or why there is none.
fn playwright() -> Result<PathBuf, String> {
    if let Ok(dir) = std::env::var("SQUEEZEPOSE_PLAYWRIGHT") {
        return Ok(dir.into());
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/console/setup.sh");
    let out = Command::new("bash")
        .arg(script)
        .output()
        .map_err(|e| e.to_string())?;
    if !out.status.success() {
        return Err(format!(
            "tests/console/setup.sh failed: {}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().into())
}

/// Distinct colours among a sample of the PNG's pixels (a blank page has one or two).
fn colours(png_file: &Path) -> usize {
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(png_file).unwrap(),
    ));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        (info.width, info.height),
        (1280, 800),
        "{}",
        png_file.display()
    );
    let px = info.color_type.samples();
    let mut seen = std::collections::HashSet::new();
    for chunk in buf[..info.buffer_size()].chunks(px).step_by(7) {
        seen.insert(chunk.to_vec());
    }
    seen.len()
}

#[test]
fn an_operator_runs_the_whole_loop_in_the_console_and_a_reader_can_only_look() {
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    if !Path::new(&chromium).is_file() {
        return skip_or_fail(&format!("{chromium} is missing (apt-get install chromium)"));
    }
    if Command::new("node").arg("--version").output().is_err() {
        return skip_or_fail("node is missing");
    }
    let modules = match playwright() {
        Ok(m) => m,
        Err(why) => return skip_or_fail(&why),
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let prepared = common::environment::prepare(&root.join("data"), 16, 4);
    std::fs::copy(
        &prepared.test_images[0],
        prepared.archives.join("image.jpg"),
    )
    .unwrap();
    let db = format!("sqlite://{}/db.sqlite", root.display());
    let server = Server::start(&db, &format!("file://{}/blobs", root.display()));
    // The console is served, with a policy that keeps it to this origin.
    let (status, page) = http_get_status(&server.http, "/console");
    assert_eq!(status, 200);
    assert!(
        page.contains("/console/app.js") && !page.contains("https://"),
        "{page}"
    );
    let reader = ok(&["keys", "create", "--role", "reader", "--database-url", &db]);
    let reader = reader.lines().last().unwrap().trim().to_owned();
    let shots = root.join("shots");
    std::fs::create_dir_all(&shots).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/console/e2e.mjs");
    let out = Command::new("node")
        .arg(&script)
        .args([&server.http, &server.admin_key, &reader])
        .args([
            p(&prepared.archives),
            p(&shots),
            &modules.display().to_string(),
        ])
        .env("CHROMIUM", &chromium)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the browser test failed:\n{stdout}\n{stderr}"
    );
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(report["ok"], true, "{report}");
    assert_eq!(report["steps"].as_array().unwrap().len(), 12, "{report}");
    for name in [
        "environments",
        "environment",
        "models",
        "jobs",
        "try",
        "reader",
    ] {
        let file = shots.join(format!("{name}.png"));
        let n = colours(&file);
        assert!(n > 20, "{name}.png looks blank ({n} colours)");
    }
    if let Ok(dir) = std::env::var("SQUEEZEPOSE_CONSOLE_SHOTS") {
        for e in std::fs::read_dir(&shots).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), Path::new(&dir).join(e.file_name())).unwrap();
        }
    }
    server.stop();
}
