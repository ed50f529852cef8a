//! The store's test harness, shared by every crate whose tests need a database: a fresh database
//! per test on either backend (SQLite in a temporary folder, or a fresh PostgreSQL database on the
//! server `SQUEEZEPOSE_TEST_POSTGRES` names, dropped afterwards), a store opened on it, quiet
//! tracing unless `RUST_LOG` asks, and [`both_backends!`](crate::both_backends) to run a suite
//! function on each. Enabled by the `testsuite` feature, as a dev-dependency:
//! `squeezepose-store = { workspace = true, features = ["testsuite"] }`.

use std::sync::Once;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use sqlx::Connection;

use crate::{ConnectRetry, Store, StoreConfig};

/// The environment variable naming the PostgreSQL server the postgres tests use.
pub const PG_ENV: &str = "SQUEEZEPOSE_TEST_POSTGRES";

/// Installs a test-writer tracing subscriber once, silent unless `RUST_LOG` asks for more.
pub fn init_tracing() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let filter = tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("off"));
        let _ = tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_test_writer()
            .try_init();
    });
}

/// Which backend a [`TestDb`] runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// An SQLite file in a temporary folder.
    Sqlite,
    /// A fresh database on the server `SQUEEZEPOSE_TEST_POSTGRES` names.
    Postgres,
}

/// A fresh, empty database that is dropped with this value.
pub struct TestDb {
    /// The backend.
    pub kind: Kind,
    /// The database URL.
    pub url: String,
    /// PostgreSQL: the server URL (admin database) and the test database's name.
    pg: Option<(String, String)>,
    _dir: Option<tempfile::TempDir>,
}

impl std::fmt::Debug for TestDb {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TestDb({})", self.url)
    }
}

static COUNTER: AtomicU32 = AtomicU32::new(0);

impl TestDb {
    /// A fresh SQLite database in its own temporary folder.
    pub fn sqlite() -> TestDb {
        init_tracing();
        let dir = tempfile::tempdir().expect("temp dir");
        let url = format!("sqlite://{}/squeezepose.db", dir.path().display());
        TestDb {
            kind: Kind::Sqlite,
            url,
            pg: None,
            _dir: Some(dir),
        }
    }

    /// A fresh PostgreSQL database, or `None` (after a loud SKIP line on stderr) when
    /// `SQUEEZEPOSE_TEST_POSTGRES` is unset.
    pub async fn postgres(test: &str) -> Option<TestDb> {
        init_tracing();
        let Ok(server) = std::env::var(PG_ENV) else {
            // Straight to the stderr stream, not eprintln!: the test harness would swallow that.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "\n*** SKIP {test}: {PG_ENV} is not set; set it (e.g. postgres://postgres@127.0.0.1:5432/postgres) \
                 to run the PostgreSQL tests ***\n"
            );
            return None;
        };
        let name = format!(
            "sp_test_{}_{}_{}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::SeqCst),
            rand_suffix()
        );
        let mut admin = sqlx::postgres::PgConnection::connect(&server)
            .await
            .unwrap_or_else(|e| {
                panic!("{PG_ENV}={server} is set but the server is unreachable: {e}")
            });
        sqlx::query(&format!("CREATE DATABASE {name}"))
            .execute(&mut admin)
            .await
            .expect("create database");
        admin.close().await.ok();
        let url = with_database(&server, &name);
        Some(TestDb {
            kind: Kind::Postgres,
            url,
            pg: Some((server, name)),
            _dir: None,
        })
    }

    /// A fresh database of the given kind; `None` when that backend is skipped.
    pub async fn new(kind: Kind, test: &str) -> Option<TestDb> {
        match kind {
            Kind::Sqlite => Some(TestDb::sqlite()),
            Kind::Postgres => TestDb::postgres(test).await,
        }
    }

    /// A store configuration for this database with short timeouts and retries.
    pub fn config(&self) -> StoreConfig {
        let mut c = StoreConfig::new(self.url.clone());
        c.max_connections = 12;
        c.connect_timeout = Duration::from_secs(2);
        c.acquire_timeout = Duration::from_secs(5);
        c.connect_retry = ConnectRetry {
            initial_delay: Duration::from_millis(50),
            max_delay: Duration::from_millis(500),
            max_attempts: Some(5),
        };
        c.backoff_base = Duration::from_secs(1);
        c.backoff_max = Duration::from_secs(60);
        c
    }

    /// A store opened (and migrated) on this database.
    pub async fn store(&self) -> Store {
        Store::open(self.config()).await.expect("open store")
    }

    /// PostgreSQL: the test database's name.
    pub fn pg_database(&self) -> Option<&str> {
        self.pg.as_ref().map(|(_, n)| n.as_str())
    }
    /// PostgreSQL: the server URL (its admin database).
    pub fn pg_server(&self) -> Option<&str> {
        self.pg.as_ref().map(|(s, _)| s.as_str())
    }
}

impl Drop for TestDb {
    fn drop(&mut self) {
        if let Some((server, name)) = self.pg.take() {
            // Drop runs outside any runtime we may block: use a thread with its own.
            let _ = std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .expect("runtime");
                rt.block_on(async {
                    if let Ok(mut c) = sqlx::postgres::PgConnection::connect(&server).await {
                        let _ =
                            sqlx::query(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
                                .execute(&mut c)
                                .await;
                        let _ = c.close().await;
                    }
                });
            })
            .join();
        }
    }
}

/// The server URL with its database replaced by `db`.
pub fn with_database(server: &str, db: &str) -> String {
    let mut u = url::Url::parse(server).expect("postgres url");
    u.set_path(&format!("/{db}"));
    u.to_string()
}

/// Eight random hexadecimal digits, for unique names.
pub fn rand_suffix() -> String {
    use rand::Rng;
    let n: u32 = rand::rng().random();
    format!("{n:08x}")
}

/// Generates `$sqlite` and `$postgres` tests that run the async suite function `$suite` with
/// a fresh [`TestDb`](crate::testsuite::TestDb) of each backend; the PostgreSQL test skips
/// loudly when `SQUEEZEPOSE_TEST_POSTGRES` is unset. The calling crate needs `tokio`.
#[macro_export]
macro_rules! both_backends {
    ($( $suite:ident => $sqlite:ident, $postgres:ident; )+) => {
        $(
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn $sqlite() {
                let db = $crate::testsuite::TestDb::sqlite();
                $suite(&db).await;
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn $postgres() {
                let Some(db) = $crate::testsuite::TestDb::postgres(stringify!($postgres)).await else { return };
                $suite(&db).await;
            }
        )+
    };
}

/// A running `moto_server` (a local S3, PyPI `moto[server]`, installed by
/// `crates/store/tests/setup_moto.sh`) on a free loopback port, killed on drop.
pub struct Moto {
    child: std::process::Child,
    /// Its port on 127.0.0.1.
    pub port: u16,
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Moto {
    /// The server: `$SQUEEZEPOSE_MOTO_SERVER`, the setup script's venv, or `moto_server` on
    /// `PATH`; `None` after a loud SKIP line when none starts, and a panic instead when
    /// `SQUEEZEPOSE_REQUIRE_S3=1` (CI).
    pub fn start_or_skip(test: &str) -> Option<Moto> {
        match Self::start() {
            Ok(m) => Some(m),
            Err(why) if std::env::var("SQUEEZEPOSE_REQUIRE_S3").as_deref() == Ok("1") => {
                panic!("SQUEEZEPOSE_REQUIRE_S3=1 but the S3 server could not start: {why}")
            }
            Err(why) => {
                // Straight to the stderr stream, not eprintln!: the test harness would swallow that.
                use std::io::Write;
                let _ = writeln!(std::io::stderr(), "\n*** SKIP {test}: {why} ***\n");
                None
            }
        }
    }

    fn binary() -> Option<String> {
        use std::process::{Command, Stdio};
        if let Ok(p) = std::env::var("SQUEEZEPOSE_MOTO_SERVER") {
            return Some(p);
        }
        if let Ok(home) = std::env::var("HOME") {
            let p = format!("{home}/.cache/squeezepose-moto-venv/bin/moto_server");
            if std::path::Path::new(&p).is_file() {
                return Some(p);
            }
        }
        let on_path = Command::new("moto_server")
            .arg("--help")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
        on_path
            .ok()
            .filter(|s| s.success())
            .map(|_| "moto_server".to_owned())
    }

    /// Starts the server and waits until it listens.
    pub fn start() -> Result<Moto, String> {
        use std::process::{Command, Stdio};
        let bin =
            Self::binary().ok_or("no moto_server found (run crates/store/tests/setup_moto.sh)")?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(|e| format!("no free port: {e}"))?
            .port();
        let child = Command::new(&bin)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot run {bin}: {e}"))?;
        let mut moto = Moto { child, port };
        let t = std::time::Instant::now();
        loop {
            if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return Ok(moto);
            }
            if let Ok(Some(status)) = moto.child.try_wait() {
                return Err(format!("{bin} exited at start: {status}"));
            }
            if t.elapsed() > Duration::from_secs(30) {
                return Err(format!("{bin} did not listen on port {port} within 30 s"));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Creates a bucket with a bare HTTP PUT (moto does not check signatures).
    pub fn create_bucket(&self, bucket: &str) {
        use std::io::{Read, Write};
        let port = self.port;
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        write!(s, "PUT /{bucket} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n").unwrap();
        let mut resp = String::new();
        s.read_to_string(&mut resp).unwrap();
        assert!(
            resp.starts_with("HTTP/1.1 200") || resp.starts_with("HTTP/1.0 200"),
            "create bucket: {resp}"
        );
    }

    /// The storage URL of `bucket_and_prefix` on this server (credentials from the environment,
    /// or appended by the caller as `&access_key_id=…&secret_access_key=…`).
    pub fn url(&self, bucket_and_prefix: &str) -> String {
        format!(
            "s3://{bucket_and_prefix}?endpoint=http://127.0.0.1:{}&region=us-east-1&allow_http=true",
            self.port
        )
    }
}
