//! `squeezepose serve --publish` of a new version reaches a replica that is already running on the
//! same PostgreSQL database at once, through the store's `NOTIFY` of the activation, not at the
//! replica's next poll (set to an hour here). PostgreSQL only (`SQUEEZEPOSE_TEST_POSTGRES`;
//! skipped loudly when unset): SQLite replicas poll.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use squeezepose_model::{ModelMeta, ModelSpec, Weights, write_onnx};
use squeezepose_store::testsuite::TestDb;

/// `squeezepose serve` in a child process, killed on drop.
struct Server {
    child: Child,
    http: String,
    admin_key: Option<String>,
}

impl Server {
    /// Starts a replica and waits until it listens (after any `--publish`).
    fn start(database_url: &str, storage: &str, extra: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_squeezepose"))
            .args([
                "serve",
                "--listen",
                "127.0.0.1:0",
                "--grpc-listen",
                "127.0.0.1:0",
                "--database-url",
                database_url,
                "--storage",
                storage,
                "--infer-workers",
                "1",
            ])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let (mut http, mut admin_key) = (None, None);
        let deadline = Instant::now() + Duration::from_secs(60);
        // The admin key (printed on a new store only) follows the addresses at once.
        while let Ok(line) = rx.recv_timeout(match http {
            None => deadline.saturating_duration_since(Instant::now()),
            Some(_) => Duration::from_millis(500),
        }) {
            if let Some(v) = line.strip_prefix("http: ") {
                http = Some(v.to_owned());
            } else if let Some(v) = line.strip_prefix("admin key: ") {
                admin_key = Some(v.to_owned());
                break;
            }
        }
        Server {
            child,
            http: http.expect("serve printed its address"),
            admin_key,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn jpeg(width: u16, height: u16) -> Vec<u8> {
    let mut rgb = Vec::new();
    for y in 0..u32::from(height) {
        for x in 0..u32::from(width) {
            rgb.extend_from_slice(&[(x * 3) as u8, (y * 5) as u8, ((x + y) * 7) as u8]);
        }
    }
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(&rgb, width, height, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    out
}

#[test]
fn a_version_published_by_one_replica_is_served_by_another_at_once_on_postgres() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let Some(db) = rt.block_on(TestDb::postgres(
        "a_version_published_by_one_replica_is_served_by_another_at_once_on_postgres",
    )) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let storage = format!("file://{}/blobs", tmp.path().display());
    let spec = ModelSpec::squeezenet11(64, 64);
    let model = |version: u64| {
        let path = tmp.path().join(format!("site-{version}.onnx"));
        let weights = Weights::kaiming(&spec, version);
        std::fs::write(
            &path,
            write_onnx(&spec, &weights, &ModelMeta::default()).unwrap(),
        )
        .unwrap();
        format!("site={}", path.display())
    };

    // Replica A publishes and serves version 1, and would poll for new versions only after an
    // hour.
    let a = Server::start(
        &db.url,
        &storage,
        &["--publish", &model(1), "--model-poll-ms", "3600000"],
    );
    let key = a.admin_key.clone().expect("a new store gets an admin key");
    let client = reqwest::Client::new();
    let served = || {
        let r = rt
            .block_on(
                client
                    .post(format!("{}/v1/environments/site/localize", a.http))
                    .bearer_auth(&key)
                    .header("content-type", "image/jpeg")
                    .body(jpeg(80, 60))
                    .send(),
            )
            .unwrap();
        assert_eq!(r.status(), 200);
        let body: serde_json::Value = rt.block_on(r.json()).unwrap();
        body["model_version"].as_i64().unwrap()
    };
    assert_eq!(served(), 1);

    // Replica B publishes version 2 as it starts; A serves it within seconds, not in an hour.
    let _b = Server::start(&db.url, &storage, &["--publish", &model(2)]);
    let deadline = Instant::now() + Duration::from_secs(20);
    while served() != 2 {
        assert!(
            Instant::now() < deadline,
            "replica A still serves version 1 20 s after the publication of version 2"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}
