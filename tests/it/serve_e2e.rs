//! Acceptance test of the service: `squeezepose serve` on port 0 over a temporary
//! database and blob folder, driven as a client would: create an environment, import a training
//! and a test dataset archive and a scene, run a retrain job through the workers to completion,
//! activate the model, and localize over HTTP and gRPC (unary and stream) with the same answers
//! as `squeezepose predict` on the downloaded model file. On SQLite always; on PostgreSQL when
//! `SQUEEZEPOSE_TEST_POSTGRES` names a server (skipped loudly otherwise).

use std::path::Path;
use std::time::Instant;

use squeezepose_proto::v1::localizer_client::LocalizerClient;
use squeezepose_proto::v1::{LocalizeRequest, localize_stream_response};

use crate::common;
// The store's test harness: a fresh database per test on either backend (dropped afterwards), and
// the loud skip when PostgreSQL is not configured.
use squeezepose_store::testsuite as store_harness;

use common::server::{Server, http_get};
use common::{grid_obj, ok, p, squeezepose};

#[test]
fn serve_retrains_through_its_workers_and_localizes_like_predict_on_sqlite() {
    let tmp = tempfile::tempdir().unwrap();
    let db = store_harness::TestDb::sqlite();
    acceptance(tmp.path(), &db.url);
}

#[test]
fn serve_retrains_through_its_workers_and_localizes_like_predict_on_postgres() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let Some(db) = rt.block_on(store_harness::TestDb::postgres("serve_e2e postgres")) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    acceptance(tmp.path(), &db.url);
}

fn acceptance(root: &Path, database_url: &str) {
    let prepared = common::environment::prepare(root, 24, 6);
    let archives = prepared.archives.clone();

    let storage = format!("file://{}/blobs", root.display());
    let server = Server::start(database_url, &storage);
    let admin = server.admin_key.clone();
    let client_args = |args: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        v.extend([
            "--server".into(),
            server.http.clone(),
            "--key".into(),
            admin.clone(),
        ]);
        v
    };
    let run = |args: &[&str]| -> serde_json::Value {
        let args = client_args(args);
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        serde_json::from_str(&ok(&refs)).unwrap()
    };

    // The client subcommands: environment, datasets, scene.
    let env = run(&["env", "create", "atrium", "--description", "e2e"]);
    assert_eq!(env["name"], "atrium");
    let train = run(&[
        "env",
        "import",
        "atrium",
        p(&archives.join("train.tar")),
        "--format",
        "colmap",
        "--split",
        "train",
    ]);
    assert_eq!(train["imported"], 24, "{train}");
    let test = run(&[
        "env",
        "import",
        "atrium",
        p(&archives.join("test.tar")),
        "--split",
        "test",
    ]);
    assert_eq!(test["imported"], 6, "{test}");
    let scene_answer = run(&["env", "scene", "atrium", p(&archives.join("scene.zip"))]);
    assert!(
        scene_answer["triangles"].as_i64().unwrap() > 0,
        "{scene_answer}"
    );

    // A retrain through the workers: render → train → evaluate → promote.
    let params = r#"{"render": {"count": 8, "max_width": 48}, "train": {"mode": "head", "epochs": 3, "input": "48x36", "batch_size": 8, "patience": 0}}"#;
    let started = Instant::now();
    let job = run(&[
        "jobs", "start", "atrium", "retrain", "--params", params, "--wait",
    ]);
    eprintln!("retrain took {:.1} s", started.elapsed().as_secs_f64());
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["result"]["promoted"], true, "{job}");
    let version = job["result"]["model_version"].as_i64().unwrap();
    assert_eq!(version, 1);
    let rendered = run(&["env", "images", "atrium", "--source", "rendered"]);
    assert_eq!(rendered.as_array().unwrap().len(), 8);
    let jobs = run(&["jobs", "list", "--env", "atrium", "--status", "succeeded"]);
    assert_eq!(jobs.as_array().unwrap().len(), 4, "{jobs}");
    // The four jobs' run times are on /metrics (read from the store when scraped).
    let metrics = http_get(&server.http, "/metrics");
    for kind in ["render", "train", "evaluate", "retrain"] {
        let series = format!(
            r#"squeezepose_job_duration_seconds_count{{kind="{kind}",status="succeeded"}} 1"#
        );
        assert!(metrics.contains(&series), "{series} in {metrics}");
    }
    let model = run(&["models", "get", "atrium", "1"]);
    assert_eq!(model["status"], "active", "{model}");
    assert_eq!(model["metrics"]["count"], 6, "{model}");
    // Activate it (again: it was promoted) as an operator would after a roll-back.
    let activated = run(&["models", "activate", "atrium", "1"]);
    assert_eq!(activated["status"], "active");

    // The same answers as `squeezepose predict` on the downloaded file.
    let onnx = root.join("model.onnx");
    let args = client_args(&["models", "download", "atrium", "1", "--out", p(&onnx)]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&refs);
    let test_images = &prepared.test_images;
    assert_eq!(test_images.len(), 6, "{test_images:?}");
    let mut predict_args = vec!["predict".to_owned(), "--model".into(), p(&onnx).into()];
    predict_args.extend(test_images.iter().map(|i| p(i).to_owned()));
    let refs: Vec<&str> = predict_args.iter().map(String::as_str).collect();
    let predicted: Vec<serde_json::Value> = ok(&refs)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(predicted.len(), test_images.len());

    // A reader key of this environment, made with `keys create`.
    let out = ok(&[
        "keys",
        "create",
        "--role",
        "reader",
        "--environment",
        "atrium",
        "--database-url",
        database_url,
    ]);
    let reader = out.lines().last().unwrap().trim().to_owned();
    assert!(reader.starts_with("sp_"), "{out}");

    let close = |a: &serde_json::Value, b: &serde_json::Value, what: &str| {
        for (part, fields) in [
            ("position", &["x", "y", "z"][..]),
            ("orientation", &["w", "x", "y", "z"]),
        ] {
            for f in fields {
                let (x, y) = (a[part][f].as_f64().unwrap(), b[part][f].as_f64().unwrap());
                assert!((x - y).abs() < 1e-4, "{what} {part}.{f}: {x} vs {y}");
            }
        }
    };
    // HTTP, through the `localize` client subcommand.
    let mut localize_args = vec![
        "localize".to_owned(),
        "atrium".into(),
        "--server".into(),
        server.http.clone(),
        "--key".into(),
        reader.clone(),
    ];
    localize_args.extend(test_images.iter().map(|i| p(i).to_owned()));
    let refs: Vec<&str> = localize_args.iter().map(String::as_str).collect();
    let http: Vec<serde_json::Value> = ok(&refs)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for (h, want) in http.iter().zip(&predicted) {
        assert_eq!(h["model_version"], 1, "{h}");
        close(&h["pose"], want, "http");
    }

    // gRPC, unary and stream.
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut client = LocalizerClient::connect(server.grpc.clone()).await.unwrap();
        let request = |i: usize| {
            let mut r = tonic::Request::new(LocalizeRequest {
                environment: "atrium".into(),
                image: std::fs::read(&test_images[i]).unwrap(),
                content_type: "image/jpeg".into(),
                frame_id: i as u64,
            });
            r.metadata_mut()
                .insert("authorization", format!("Bearer {reader}").parse().unwrap());
            r
        };
        let as_json = |pose: &squeezepose_proto::v1::Pose| {
            let (t, q) = (pose.position.unwrap(), pose.orientation.unwrap());
            serde_json::json!({"position": {"x": t.x, "y": t.y, "z": t.z}, "orientation": {"w": q.w, "x": q.x, "y": q.y, "z": q.z}})
        };
        for (i, want) in predicted.iter().enumerate() {
            let answer = client.localize(request(i)).await.unwrap().into_inner();
            close(&as_json(answer.pose.as_ref().unwrap()), want, "grpc unary");
        }
        let frames: Vec<LocalizeRequest> =
            (0..test_images.len()).map(|i| request(i).into_inner()).collect();
        let mut outbound = tonic::Request::new(tokio_stream::iter(frames));
        outbound
            .metadata_mut()
            .insert("authorization", format!("Bearer {reader}").parse().unwrap());
        let mut inbound = client.localize_stream(outbound).await.unwrap().into_inner();
        let mut n = 0;
        while let Some(msg) = inbound.message().await.unwrap() {
            let i = msg.frame_id as usize;
            match msg.result.unwrap() {
                localize_stream_response::Result::Pose(r) => {
                    close(&as_json(r.pose.as_ref().unwrap()), &predicted[i], "grpc stream")
                }
                other => panic!("frame {i}: {other:?}"),
            }
            n += 1;
        }
        assert_eq!(n, test_images.len());
    });
    server.stop();
}

use squeezepose_dataset::archive::zip_of;

/// Scene validation runs in a child process with limits: a mesh that needs more memory than
/// the check may use is a 400 that says so, and the server (the parent) goes on serving and
/// validating.
#[test]
fn a_mesh_beyond_the_scene_check_limits_is_a_400_and_the_server_lives_on() {
    let root = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}/db.sqlite", root.path().display());
    let storage = format!("file://{}/blobs", root.path().display());
    let server = Server::start_with_env(
        &url,
        &storage,
        &[("SQUEEZEPOSE_SCENE_CHECK_MEMORY_MB", "48")],
    );
    let client = |args: &[&str]| {
        let mut v: Vec<&str> = args.to_vec();
        v.extend(["--server", &server.http, "--key", &server.admin_key]);
        squeezepose(&v)
    };
    assert!(client(&["env", "create", "yard"]).status.success());
    // 1.1 M triangles: 30 MB of OBJ, several times that once loaded.
    let big = root.path().join("big.zip");
    std::fs::write(&big, zip_of(&[("big.obj", grid_obj(750).as_bytes())])).unwrap();
    let out = client(&["env", "scene", "yard", p(&big)]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a mesh beyond the limits was accepted"
    );
    assert!(
        stderr.contains("the mesh could not be loaded within the server's limits")
            && stderr.contains("48 MiB of memory"),
        "{stderr}"
    );
    // The server lives on and validates (and stores) a mesh that fits.
    assert!(http_get(&server.http, "/healthz").contains("ok"));
    let small = root.path().join("small.zip");
    std::fs::write(&small, zip_of(&[("small.obj", grid_obj(4).as_bytes())])).unwrap();
    let answer: serde_json::Value =
        serde_json::from_slice(&client(&["env", "scene", "yard", p(&small)]).stdout).unwrap();
    assert_eq!(answer["triangles"], 32, "{answer}");
    server.stop();
}
