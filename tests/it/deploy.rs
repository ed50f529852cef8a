//! `deploy/`: the Kubernetes manifests validate against the Kubernetes schemas and
//! the project's lints (`deploy/k8s/check.py`), the example configuration files are accepted by
//! the programs they are for and document every key, and the Dockerfiles run the binaries the
//! manifests name. (The topology itself runs in `multi_replica.rs`.)

use crate::common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::server::{Server, http_get_status};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The folder of the built binaries (the service binaries are built beside `squeezepose`).
fn bin(name: &str) -> PathBuf {
    let path = Path::new(env!("CARGO_BIN_EXE_squeezepose"))
        .parent()
        .unwrap()
        .join(name);
    assert!(
        path.is_file(),
        "{} is not built: `cargo build --workspace --bins` (cargo test --workspace builds it)",
        path.display()
    );
    path
}

/// Skips loudly, or fails when `SQUEEZEPOSE_REQUIRE_K8S=1` (CI).
fn skip_or_fail(test: &str, why: &str) {
    if std::env::var("SQUEEZEPOSE_REQUIRE_K8S").as_deref() == Ok("1") {
        panic!("SQUEEZEPOSE_REQUIRE_K8S=1 but {why}");
    }
    let _ = writeln!(std::io::stderr(), "\n*** SKIP {test}: {why} ***\n");
}

#[test]
fn the_kubernetes_manifests_render_and_validate_against_the_schemas_and_lints() {
    const TEST: &str = "the_kubernetes_manifests_render_and_validate";
    if Command::new("kubectl")
        .args(["version", "--client"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_err()
    {
        return skip_or_fail(
            TEST,
            "kubectl is not installed (it renders the kustomizations)",
        );
    }
    // The validator's venv: from .ci/run, or made here (needs PyPI once).
    let python = match std::env::var("SQUEEZEPOSE_K8S_PYTHON") {
        Ok(p) => p,
        Err(_) => {
            let out = Command::new("bash")
                .arg(repo().join("deploy/k8s/setup.sh"))
                .output()
                .unwrap();
            if !out.status.success() {
                return skip_or_fail(
                    TEST,
                    &format!(
                        "deploy/k8s/setup.sh failed: {}",
                        String::from_utf8_lossy(&out.stderr)
                    ),
                );
            }
            String::from_utf8(out.stdout).unwrap().trim().to_owned()
        }
    };
    let out = Command::new(&python)
        .arg(repo().join("deploy/k8s/check.py"))
        .arg(repo())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "deploy/k8s/check.py failed:\n{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // All three targets ran, and many checks passed.
    for target in ["base:", "overlays/dev:", "overlays/production:"] {
        assert!(stdout.contains(target), "{target} missing in\n{stdout}");
    }
    let passed: usize = stdout
        .lines()
        .find_map(|l| l.strip_prefix("k8s: "))
        .and_then(|l| l.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no summary line in\n{stdout}"));
    assert!(passed > 100, "only {passed} checks ran:\n{stdout}");
}

/// The long flags `--help` lists, as config keys.
fn keys_in_help(program: &Path, args: &[&str]) -> Vec<String> {
    let out = Command::new(program)
        .args(args)
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    let mut keys: Vec<String> = help
        .lines()
        .filter_map(|l| {
            // `      --listen <LISTEN>` or `  -q, --quiet`
            let l = l.trim_start();
            let flag = match l.strip_prefix("--") {
                Some(rest) => rest,
                None if l.starts_with('-') => l.split_once(", --")?.1,
                None => return None,
            };
            let name: String = flag
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                .collect();
            (!matches!(name.as_str(), "help" | "version" | "config"))
                .then(|| name.replace('-', "_"))
        })
        .collect();
    keys.dedup();
    keys
}

#[test]
fn every_flag_of_serve_is_a_documented_key_of_the_single_node_example() {
    let example = std::fs::read_to_string(repo().join("deploy/config/single-node.toml")).unwrap();
    let keys = keys_in_help(&bin("squeezepose"), &["serve"]);
    assert!(keys.len() > 15, "{keys:?}");
    for key in keys {
        let set = example.lines().any(|l| {
            let l = l.trim_start_matches('#').trim_start();
            l.starts_with(&format!("{key} ="))
        });
        assert!(set, "`{key}` is not in deploy/config/single-node.toml");
    }
}

#[test]
fn squeezepose_serve_runs_on_the_single_node_example() {
    let tmp = tempfile::tempdir().unwrap();
    let example = repo().join("deploy/config/single-node.toml");
    // The flags Server passes win over the file's addresses and paths; the file's own values
    // (engine, workers…) apply.
    let server = Server::start_with_env(
        &format!("sqlite://{}/db.sqlite", tmp.path().display()),
        &format!("file://{}/blobs", tmp.path().display()),
        &[("SQUEEZEPOSE_CONFIG", example.to_str().unwrap())],
    );
    // Ready once the start-up model load is done.
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let (status, body) = http_get_status(&server.http, "/readyz");
        if status == 200 {
            assert!(body.contains("\"ready\":true"), "{body}");
            break;
        }
        assert!(Instant::now() < deadline, "not ready: {body}");
        std::thread::sleep(Duration::from_millis(100));
    }
    server.stop();
}

#[test]
fn a_config_key_the_program_does_not_know_stops_it_with_the_key_named() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("bad.toml");
    std::fs::write(
        &file,
        "storage = \"file:///x\"\n[render-worker]\nlisten = \"0.0.0.0:1\"\n",
    )
    .unwrap();
    let out = Command::new(bin("squeezepose-render-worker"))
        .arg("--config")
        .arg(&file)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("unknown key `listen`"), "{stderr}");
}

#[test]
fn each_binary_accepts_the_cluster_example_and_waits_for_the_migrations() {
    let example = repo().join("deploy/config/cluster.toml");
    for program in [
        "squeezepose-infer-api",
        "squeezepose-render-worker",
        "squeezepose-trainer-worker",
    ] {
        let tmp = tempfile::tempdir().unwrap();
        // An empty database: the example says `migrate = false`, so the program waits.
        let mut child = Command::new(bin(program))
            .arg("--config")
            .arg(&example)
            .env_clear()
            .env(
                "SQUEEZEPOSE_DATABASE_URL",
                format!("sqlite://{}/db.sqlite", tmp.path().display()),
            )
            .env(
                "SQUEEZEPOSE_STORAGE",
                format!("file://{}/blobs", tmp.path().display()),
            )
            .env("SQUEEZEPOSE_LISTEN", "127.0.0.1:0")
            .env("SQUEEZEPOSE_GRPC_LISTEN", "127.0.0.1:0")
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                let _ = tx.send(line);
            }
        });
        let deadline = Instant::now() + Duration::from_secs(30);
        let mut seen = Vec::new();
        let waited = loop {
            match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) if line.contains("waiting for the database migrations") => break true,
                Ok(line) => seen.push(line),
                Err(_) => break false,
            }
        };
        let _ = child.kill();
        let out = child.wait_with_output().unwrap();
        assert!(
            waited,
            "{program} with {}: {}\n{}",
            example.display(),
            seen.join("\n"),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// The manifests' containers run what the Dockerfile of their image builds, as its entry point.
#[test]
fn each_manifest_runs_the_binary_its_image_is_built_with() {
    let dockerfiles = repo().join("deploy/docker");
    for (manifest, image, dockerfile) in [
        (
            "infer-api.yaml",
            "squeezepose/infer-api",
            "infer-api.Dockerfile",
        ),
        (
            "migrate-job.yaml",
            "squeezepose/infer-api",
            "infer-api.Dockerfile",
        ),
        (
            "render-worker.yaml",
            "squeezepose/render-worker",
            "render-worker.Dockerfile",
        ),
        (
            "trainer-worker.yaml",
            "squeezepose/trainer-worker",
            "trainer-worker.Dockerfile",
        ),
    ] {
        let yaml = std::fs::read_to_string(repo().join("deploy/k8s/base").join(manifest)).unwrap();
        let docker = std::fs::read_to_string(dockerfiles.join(dockerfile)).unwrap();
        assert!(
            yaml.contains(&format!("image: {image}:")),
            "{manifest} uses {image}"
        );
        let command = yaml
            .lines()
            .find_map(|l| l.trim().strip_prefix("command: [\""))
            .and_then(|c| c.split('"').next())
            .unwrap_or_else(|| panic!("{manifest} names its command"));
        bin(command);
        assert!(
            docker.contains(&format!("ENTRYPOINT [\"/usr/local/bin/{command}\"]"))
                && docker.contains(&format!("--bin {command}")),
            "{dockerfile} builds and runs {command}"
        );
    }
    let api = std::fs::read_to_string(dockerfiles.join("infer-api.Dockerfile")).unwrap();
    assert!(api.contains("HEALTHCHECK") && api.contains("/healthz"));
    assert!(api.contains("USER 65532:65532"));
}
