//! `spawn_app(db)`: the service on 127.0.0.1:0 (HTTP and gRPC) over a fresh database (SQLite in a
//! temporary folder, or a fresh PostgreSQL database on the server `SQUEEZEPOSE_TEST_POSTGRES`
//! names) and blob folder, plus the store and fixtures a client test needs. `both_backends!`
//! runs a test `async fn name(db: Db)` as `name::sqlite` and `name::postgres`; the latter skips
//! loudly when the variable is unset.

use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use bytes::Bytes;
use sqlx::Connection;
use squeezepose_infer_api::{App, Config, Listeners};
use squeezepose_model::{ModelMeta, ModelSpec, PoseModel, Weights, write_onnx};
use squeezepose_proto::v1::localizer_client::LocalizerClient;
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::environments::{Environment, EnvironmentFields};
use squeezepose_store::keys::Role;
use squeezepose_store::models::Model;
use tokio::task::JoinHandle;

/// The environment variable naming the PostgreSQL server of the postgres variants.
pub(crate) const PG_ENV: &str = "SQUEEZEPOSE_TEST_POSTGRES";

/// Which database a test runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Db {
    Sqlite,
    Postgres,
}

/// Runs each `async fn name(db: Db)` on both backends as the tests `name::sqlite` and
/// `name::postgres`.
macro_rules! both_backends {
    ($($name:ident),* $(,)?) => {$(
        mod $name {
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                super::$name($crate::helpers::Db::Sqlite).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgres() {
                if $crate::helpers::postgres_enabled(concat!(module_path!(), "::postgres")) {
                    super::$name($crate::helpers::Db::Postgres).await;
                }
            }
        }
    )*};
}
pub(crate) use both_backends;

/// Whether the PostgreSQL variants run; prints a loud SKIP line when they do not.
pub(crate) fn postgres_enabled(test: &str) -> bool {
    if std::env::var_os(PG_ENV).is_some() {
        return true;
    }
    // Straight to the stderr stream, not eprintln!: the test harness would swallow that.
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "*** SKIP {test}: {PG_ENV} is not set (e.g. postgres://postgres@127.0.0.1:5432/postgres) ***"
    );
    false
}

/// A fresh database and blob folder, removed when the last app using it is dropped.
pub(crate) struct TestDb {
    /// The database URL.
    pub(crate) url: String,
    /// The blob store URL.
    pub(crate) storage: String,
    /// PostgreSQL: the server URL and the database's name, dropped at the end.
    pg: Option<(String, String)>,
    _dir: tempfile::TempDir,
}

static COUNTER: AtomicU32 = AtomicU32::new(0);

impl TestDb {
    async fn new(db: Db) -> TestDb {
        let dir = tempfile::tempdir().unwrap();
        let storage = format!("file://{}/blobs", dir.path().display());
        match db {
            Db::Sqlite => TestDb {
                url: format!("sqlite://{}/squeezepose.db", dir.path().display()),
                storage,
                pg: None,
                _dir: dir,
            },
            Db::Postgres => {
                let server = std::env::var(PG_ENV).expect("postgres_enabled() checked it");
                let name = format!(
                    "sp_infer_test_{}_{}",
                    std::process::id(),
                    COUNTER.fetch_add(1, Ordering::SeqCst)
                );
                let mut admin = sqlx::postgres::PgConnection::connect(&server)
                    .await
                    .unwrap_or_else(|e| panic!("{PG_ENV}={server} is set but unreachable: {e}"));
                sqlx::query(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
                    .execute(&mut admin)
                    .await
                    .unwrap();
                sqlx::query(&format!("CREATE DATABASE {name}"))
                    .execute(&mut admin)
                    .await
                    .unwrap();
                let _ = admin.close().await;
                let mut url = url::Url::parse(&server).unwrap();
                url.set_path(&format!("/{name}"));
                TestDb {
                    url: url.to_string(),
                    storage,
                    pg: Some((server, name)),
                    _dir: dir,
                }
            }
        }
    }
}

impl Drop for TestDb {
    fn drop(&mut self) {
        if let Some((server, name)) = self.pg.take() {
            // Drop may run inside a runtime that must not block: a thread with its own.
            let _ = std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .unwrap();
                rt.block_on(async {
                    if let Ok(mut c) = sqlx::postgres::PgConnection::connect(&server).await {
                        let _ =
                            sqlx::query(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
                                .execute(&mut c)
                                .await;
                    }
                });
            })
            .join();
        }
    }
}

/// A running service and a client's view of it.
pub(crate) struct TestApp {
    /// `http://127.0.0.1:PORT`.
    pub(crate) http: String,
    /// `http://127.0.0.1:PORT` of the gRPC listener.
    pub(crate) grpc: String,
    /// The store the service uses (to set up fixtures as an operator would).
    pub(crate) store: Store,
    /// The blob store the service uses.
    pub(crate) blobs: BlobStore,
    /// An HTTP client.
    pub(crate) client: reqwest::Client,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<JoinHandle<anyhow::Result<()>>>,
    db: Arc<TestDb>,
}

/// Starts the service with the test defaults.
pub(crate) async fn spawn_app(db: Db) -> TestApp {
    spawn_app_with(db, |_| {}).await
}

/// Starts the service with the test defaults changed by `tweak`.
pub(crate) async fn spawn_app_with(db: Db, tweak: impl FnOnce(&mut Config)) -> TestApp {
    init_logs();
    let db = Arc::new(TestDb::new(db).await);
    spawn_on(db, tweak).await
}

/// The test defaults: two workers, a fast registry poll.
fn test_config(db: &TestDb) -> Config {
    let mut config = Config::new(db.url.clone(), db.storage.clone());
    config.workers = 2;
    config.model_poll_interval = Duration::from_millis(100);
    config.migrate = true;
    config
}

async fn spawn_on(db: Arc<TestDb>, tweak: impl FnOnce(&mut Config)) -> TestApp {
    let mut config = test_config(&db);
    tweak(&mut config);
    let app = App::build(config).await.expect("service builds");
    let store = app.store().clone();
    let blobs = BlobStore::open(&db.storage).unwrap();
    let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let http_url = format!("http://{}", http.local_addr().unwrap());
    let grpc_url = format!("http://{}", grpc.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.serve(
        Listeners {
            http,
            grpc: Some(grpc),
        },
        async move {
            let _ = rx.await;
        },
    ));
    let test_app = TestApp {
        http: http_url,
        grpc: grpc_url,
        store,
        blobs,
        client: reqwest::Client::new(),
        shutdown: Some(tx),
        server: Some(server),
        db,
    };
    test_app.wait_ready().await;
    test_app
}

fn init_logs() {
    if std::env::var_os("TEST_LOG").is_some() {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_test_writer()
            .try_init();
    }
}

impl TestApp {
    /// A second replica of the service over the same database and blob store.
    pub(crate) async fn replica(&self, tweak: impl FnOnce(&mut Config)) -> TestApp {
        spawn_on(self.db.clone(), tweak).await
    }

    async fn wait_ready(&self) {
        for _ in 0..200 {
            if let Ok(r) = self
                .client
                .get(format!("{}/readyz", self.http))
                .send()
                .await
                && r.status() == 200
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        panic!("the service did not become ready");
    }

    /// The text of `GET /metrics`.
    pub(crate) async fn metrics_text(&self) -> String {
        let r = self
            .client
            .get(format!("{}/metrics", self.http))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.text().await.unwrap()
    }

    /// Stops the service and waits for it to drain.
    pub(crate) async fn stop(mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(server) = self.server.take() {
            server.await.unwrap().expect("server ends cleanly");
        }
    }

    /// Creates an environment (optionally geo-referenced).
    pub(crate) async fn create_environment(
        &self,
        name: &str,
        origin: Option<squeezepose_geom::Geodetic>,
    ) -> Environment {
        self.store
            .environments()
            .create(
                name,
                EnvironmentFields {
                    description: Some("test".into()),
                    geodetic_origin: origin,
                    ..Default::default()
                },
            )
            .await
            .unwrap()
    }

    /// Stores `onnx` as a new candidate version of `env`, then activates it when asked.
    pub(crate) async fn register_model(
        &self,
        env: &Environment,
        onnx: &[u8],
        activate: bool,
    ) -> Model {
        self.register_model_with_metrics(env, onnx, &serde_json::json!({}), activate)
            .await
    }

    /// Stores a model version with these metrics (e.g. `report_files`), activated if asked.
    pub(crate) async fn register_model_with_metrics(
        &self,
        env: &Environment,
        onnx: &[u8],
        metrics: &serde_json::Value,
        activate: bool,
    ) -> Model {
        let key = self.put_blob(onnx).await;
        let model = self
            .store
            .models()
            .create_for_job(env.id, &key, metrics, None)
            .await
            .unwrap();
        if activate {
            self.store
                .models()
                .activate(env.id, model.version)
                .await
                .unwrap()
        } else {
            model
        }
    }

    /// Stores `bytes` in the service's blob store; their key.
    pub(crate) async fn put_blob(&self, bytes: &[u8]) -> String {
        self.blobs
            .put_bytes(Bytes::copy_from_slice(bytes))
            .await
            .unwrap()
            .key
    }

    /// Stores a real training image of `env` (bytes as given), as an import would; its id.
    pub(crate) async fn add_real_image(&self, env: &Environment, name: &str, bytes: &[u8]) -> i64 {
        use squeezepose_store::images::{NewImage, Source, Split};
        let blob_key = self.put_blob(bytes).await;
        self.store
            .images()
            .create(&NewImage {
                environment_id: env.id,
                name: name.to_owned(),
                split: Split::Train,
                source: Source::Real,
                pose: squeezepose_geom::Pose::identity(),
                camera: None,
                blob_key,
                produced_by_job: None,
            })
            .await
            .unwrap()
            .id
    }

    /// Stores a scene archive for `env` without the upload's checks (a fixture).
    pub(crate) async fn put_scene_directly(&self, env: &Environment, zip: &[u8]) {
        let key = self.put_blob(zip).await;
        self.store
            .scenes()
            .create(env.id, &key, squeezepose_store::scenes::SceneFormat::Zip)
            .await
            .unwrap();
    }

    /// A new API key.
    pub(crate) async fn key(&self, role: Role, environment: Option<i64>) -> String {
        self.store
            .api_keys()
            .create(role, environment, "test")
            .await
            .unwrap()
            .0
    }

    /// `POST /v1/environments/{env}/localize` with `body` as `content_type`.
    pub(crate) async fn localize(
        &self,
        env: &str,
        key: Option<&str>,
        content_type: Option<&str>,
        body: Vec<u8>,
    ) -> reqwest::Response {
        let mut req = self
            .client
            .post(format!("{}/v1/environments/{env}/localize", self.http))
            .body(body);
        if let Some(k) = key {
            req = req.bearer_auth(k);
        }
        if let Some(ct) = content_type {
            req = req.header("content-type", ct);
        }
        req.send().await.unwrap()
    }

    /// A gRPC client.
    pub(crate) async fn grpc_client(&self) -> LocalizerClient<tonic::transport::Channel> {
        LocalizerClient::connect(self.grpc.clone()).await.unwrap()
    }
}

/// An untrained (Kaiming) model file; different seeds give different predictions.
pub(crate) fn model_file(seed: u64) -> Vec<u8> {
    let spec = ModelSpec::squeezenet11(96, 96);
    let weights = Weights::kaiming(&spec, seed);
    write_onnx(&spec, &weights, &ModelMeta::default()).unwrap()
}

/// What the model crate's engine predicts for `image` (canonical quaternion), as
/// `squeezepose predict` would print it.
pub(crate) fn engine_prediction(onnx: &[u8], image: &[u8]) -> ([f64; 3], [f64; 4]) {
    let model = PoseModel::load(onnx, &Default::default()).unwrap();
    let p = model.predict(image).unwrap();
    let q = if p.orientation[0] < 0.0 {
        p.orientation.map(|v| -v)
    } else {
        p.orientation
    };
    (p.position.map(f64::from), q.map(f64::from))
}

/// A `width`×`height` RGB test pattern.
fn pattern(width: u32, height: u32, seed: u32) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            rgb.push(((x * 255) / width.max(1)) as u8 ^ seed as u8);
            rgb.push(((y * 255) / height.max(1)) as u8);
            rgb.push(((x + y + seed) % 256) as u8);
        }
    }
    rgb
}

/// A JPEG test image.
pub(crate) fn jpeg(width: u32, height: u32, seed: u32) -> Vec<u8> {
    let rgb = pattern(width, height, seed);
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(
            &rgb,
            width as u16,
            height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .unwrap();
    out
}

/// A PNG test image.
pub(crate) fn png(width: u32, height: u32, seed: u32) -> Vec<u8> {
    let rgb = pattern(width, height, seed);
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&rgb).unwrap();
    }
    out
}

/// A PNG whose header claims `width`×`height` (with a correct CRC) and holds no real pixel data.
pub(crate) fn png_header_only(width: u32, height: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = b"IHDR".to_vec();
    chunk.extend_from_slice(&width.to_be_bytes());
    chunk.extend_from_slice(&height.to_be_bytes());
    chunk.extend_from_slice(&[8, 2, 0, 0, 0]);
    out.extend_from_slice(&13u32.to_be_bytes());
    out.extend_from_slice(&chunk);
    out.extend_from_slice(&crc32(&chunk).to_be_bytes());
    out
}

/// A JPEG of a start-of-frame claiming `width`×`height` and nothing else (no tables, no scan).
pub(crate) fn jpeg_header_only(width: u16, height: u16) -> Vec<u8> {
    let mut out = vec![0xFF, 0xD8, 0xFF, 0xC0, 0x00, 17, 8];
    out.extend_from_slice(&height.to_be_bytes());
    out.extend_from_slice(&width.to_be_bytes());
    out.push(3);
    for id in 1..=3u8 {
        out.extend_from_slice(&[id, 0x11, 0]);
    }
    out.extend_from_slice(&[0xFF, 0xD9]);
    out
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// The status and `error.code` of an error answer, after checking it has the JSON error shape.
pub(crate) async fn error_code(response: reqwest::Response) -> (u16, String) {
    let status = response.status().as_u16();
    let url = response.url().clone();
    let ct = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned();
    let text = response.text().await.unwrap();
    let body: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("{status} from {url}: not JSON ({e}): {text}"));
    assert!(ct.starts_with("application/json"), "content-type {ct}");
    let code = body["error"]["code"]
        .as_str()
        .unwrap_or_else(|| panic!("{status} from {url}: no error.code in {body}"))
        .to_owned();
    assert!(body["error"]["message"].is_string(), "{body}");
    (status, code)
}

/// A COLMAP model of `n` posed 64×48 JPEG images named `{prefix}{i}.jpg` (beside `images/`),
/// as a tar archive.
pub(crate) fn colmap_archive(prefix: &str, n: usize) -> Vec<u8> {
    let (cameras, images, files) = colmap_files(prefix, n);
    let mut entries: Vec<(String, Vec<u8>)> = vec![
        ("model/cameras.txt".into(), cameras.into_bytes()),
        ("model/images.txt".into(), images.into_bytes()),
    ];
    entries.extend(
        files
            .into_iter()
            .map(|(n, b)| (format!("model/images/{n}"), b)),
    );
    let refs: Vec<(&str, &[u8])> = entries
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    squeezepose_dataset::archive::tar_of(&refs)
}

/// `cameras.txt`, `images.txt` and the image files of [`colmap_archive`].
pub(crate) fn colmap_files(prefix: &str, n: usize) -> (String, String, Vec<(String, Vec<u8>)>) {
    let cameras = "# one camera\n1 PINHOLE 64 48 50 50 32 24\n".to_owned();
    let mut images = "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME\n".to_owned();
    let mut files = Vec::new();
    for i in 0..n {
        let name = format!("{prefix}{i}.jpg");
        images.push_str(&format!(
            "{} 1 0 0 0 {} 0.5 2 1 {name}\n\n",
            i + 1,
            i as f64 * 0.1
        ));
        files.push((name, jpeg(64, 48, i as u32)));
    }
    (cameras, images, files)
}

/// A `multipart/form-data` body with one image, its pose and its name: `(content type, body)`.
pub(crate) fn image_form(name: &str, image: &[u8]) -> (String, Vec<u8>) {
    let pose = br#"{"position":{"x":1,"y":2,"z":3},"orientation":{"w":1,"x":0,"y":0,"z":0}}"#;
    let body = squeezepose_infer_api::multipart::build(
        "sp-boundary-1234",
        &[
            ("pose", None, pose),
            ("name", None, name.as_bytes()),
            ("image", Some("x.jpg"), image),
        ],
    );
    (
        "multipart/form-data; boundary=sp-boundary-1234".to_owned(),
        body,
    )
}

/// A zip holding a unit square as an OBJ (no material).
pub(crate) fn plane_scene_zip() -> Vec<u8> {
    let obj = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n";
    squeezepose_dataset::archive::zip_of(&[("plane/plane.obj", obj)])
}
