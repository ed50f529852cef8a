//! Connecting, migrating and the [`Store`] handle.

use std::sync::{Arc, Once};
use std::time::Duration;

use rand::Rng;
use sqlx::any::{AnyPoolOptions, install_default_drivers};
use sqlx::migrate::Migrator;
use sqlx::{AnyConnection, AnyPool, Connection, Executor};
use tokio::sync::Notify;

use crate::clock::{Clock, SystemClock};
use crate::error::{Error, Result};
use crate::models::MODELS_CHANNEL;

static SQLITE_MIGRATOR: Migrator = sqlx::migrate!("../../migrations/sqlite");
static POSTGRES_MIGRATOR: Migrator = sqlx::migrate!("../../migrations/postgres");

/// The PostgreSQL `NOTIFY` channel on which enqueues and state changes wake idle workers.
pub(crate) const JOBS_CHANNEL: &str = "squeezepose_jobs";

/// Which database a [`Store`] talks to, chosen from the URL scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// `sqlite://PATH` (embedded; the default).
    Sqlite,
    /// `postgres://…` or `postgresql://…`.
    Postgres,
}

impl Backend {
    /// The backend a URL names, or [`Error::UnsupportedUrl`].
    pub fn from_url(url: &str) -> Result<Self> {
        if url.starts_with("sqlite:") {
            Ok(Backend::Sqlite)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Backend::Postgres)
        } else {
            Err(Error::UnsupportedUrl(redact_url(url)))
        }
    }
}

/// How [`Store::open`] retries a database that is not reachable at start-up.
#[derive(Debug, Clone)]
pub struct ConnectRetry {
    /// The first delay; it doubles (with jitter) after every failure.
    pub initial_delay: Duration,
    /// The longest delay between two attempts.
    pub max_delay: Duration,
    /// Give up after this many attempts; `None` keeps trying (each failure logged), which is what
    /// a long-running service wants instead of a crash loop.
    pub max_attempts: Option<u32>,
}

impl Default for ConnectRetry {
    fn default() -> Self {
        Self {
            initial_delay: Duration::from_millis(250),
            max_delay: Duration::from_secs(10),
            max_attempts: None,
        }
    }
}

/// Everything [`Store::open`] needs.
#[derive(Debug, Clone)]
pub struct StoreConfig {
    /// `sqlite://PATH` (the file and its folder are created when missing) or `postgres://…`.
    pub url: String,
    /// Pool size.
    pub max_connections: u32,
    /// How long a query waits for a pooled connection before failing.
    pub acquire_timeout: Duration,
    /// How long one start-up connection attempt may take (each failure is logged and retried
    /// per `connect_retry`).
    pub connect_timeout: Duration,
    /// SQLite only: how long a writer waits for the database lock.
    pub sqlite_busy_timeout: Duration,
    /// Retries when the database is down at start-up.
    pub connect_retry: ConnectRetry,
    /// Backoff of a failed job: `base · 2^(attempt−1)`, capped at `backoff_max`, times a jitter
    /// factor in [0.5, 1).
    pub backoff_base: Duration,
    /// The cap of a failed job's backoff.
    pub backoff_max: Duration,
    /// Whether opening runs the migrations (the default, and `squeezepose migrate`) or only
    /// requires them to have run (replicas, so that they never race to migrate).
    pub migrations: Migrations,
}

/// What a store does about the schema when it opens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Migrations {
    /// Runs the migrations not applied yet (serialized across processes).
    #[default]
    Run,
    /// Runs none: opening fails with [`Error::SchemaBehind`] (retried while `connect_retry`
    /// allows) until every migration of this build has been applied.
    Require,
}

impl StoreConfig {
    /// Defaults for `url`: 10 connections, 10 s acquire timeout, retry forever at start-up, job
    /// backoff 2 s doubling up to 10 min.
    pub fn new(url: impl Into<String>) -> Self {
        Self {
            url: url.into(),
            max_connections: 10,
            acquire_timeout: Duration::from_secs(10),
            connect_timeout: Duration::from_secs(5),
            sqlite_busy_timeout: Duration::from_secs(10),
            connect_retry: ConnectRetry::default(),
            backoff_base: Duration::from_secs(2),
            backoff_max: Duration::from_secs(600),
            migrations: Migrations::Run,
        }
    }
}

pub(crate) struct Inner {
    pub(crate) pool: AnyPool,
    pub(crate) backend: Backend,
    pub(crate) url: String,
    pub(crate) wake: Notify,
    /// PostgreSQL: the feeds of the one shared `LISTEN` task (started on first use).
    pub(crate) pg_feeds: std::sync::OnceLock<PgFeeds>,
    pub(crate) backoff_base_ms: i64,
    pub(crate) backoff_max_ms: i64,
}

/// A handle on the metadata database and the job queue; cheap to clone (an `Arc` inside).
#[derive(Clone)]
pub struct Store {
    pub(crate) inner: Arc<Inner>,
    pub(crate) clock: Arc<dyn Clock>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("backend", &self.inner.backend)
            .field("url", &redact_url(&self.inner.url))
            .finish()
    }
}

impl Store {
    /// Connects with [`StoreConfig::new`]'s defaults (retrying while the database is down) and
    /// runs the migrations.
    pub async fn connect(url: &str) -> Result<Self> {
        Self::open(StoreConfig::new(url)).await
    }

    /// Connects and runs the migrations. While the database is unreachable (connection refused,
    /// locked, not yet created) it retries with exponential backoff and jitter, logging one
    /// `warn` line per failure, until `connect_retry.max_attempts` is reached.
    pub async fn open(config: StoreConfig) -> Result<Self> {
        let retry = &config.connect_retry;
        let mut delay = retry.initial_delay;
        let mut attempt = 1u32;
        loop {
            match Self::try_open(&config).await {
                Ok(store) => {
                    if attempt > 1 {
                        tracing::info!(attempt, url = %redact_url(&config.url), "database reachable, store open");
                    }
                    return Ok(store);
                }
                Err(e) if e.is_transient() && retry.max_attempts.is_none_or(|m| attempt < m) => {
                    let wait = jitter(delay);
                    let what = if matches!(e, Error::SchemaBehind(_)) {
                        "waiting for the database migrations"
                    } else {
                        "database unavailable at start-up, retrying"
                    };
                    tracing::warn!(
                        attempt,
                        retry_in_ms = wait.as_millis() as u64,
                        url = %redact_url(&config.url),
                        error = %e,
                        "{what}"
                    );
                    tokio::time::sleep(wait).await;
                    delay = (delay * 2).min(retry.max_delay);
                    attempt += 1;
                }
                Err(e) => {
                    tracing::error!(attempt, url = %redact_url(&config.url), error = %e, "cannot open the store");
                    return Err(e);
                }
            }
        }
    }

    async fn try_open(config: &StoreConfig) -> Result<Self> {
        static DRIVERS: Once = Once::new();
        DRIVERS.call_once(install_default_drivers);
        let backend = Backend::from_url(&config.url)?;
        let url = match backend {
            Backend::Sqlite => prepare_sqlite_url(&config.url)?,
            Backend::Postgres => config.url.clone(),
        };
        // One plain connection first: the pool would retry a refused connection silently until
        // its acquire timeout, and start-up wants one log line per failed attempt instead.
        let probe = tokio::time::timeout(config.connect_timeout, AnyConnection::connect(&url))
            .await
            .map_err(|_| Error::ConnectTimeout(config.connect_timeout))??;
        let _ = probe.close().await;
        let busy_ms = config.sqlite_busy_timeout.as_millis();
        let pool = AnyPoolOptions::new()
            .max_connections(config.max_connections)
            .acquire_timeout(config.acquire_timeout)
            .after_connect(move |conn, _meta| {
                Box::pin(async move {
                    if conn.backend_name().eq_ignore_ascii_case("sqlite") {
                        conn.execute(
                            format!(
                                "PRAGMA busy_timeout = {busy_ms}; PRAGMA foreign_keys = ON; \
                                 PRAGMA synchronous = NORMAL;"
                            )
                            .as_str(),
                        )
                        .await?;
                    }
                    Ok(())
                })
            })
            .connect(&url)
            .await?;
        let result = async {
            if backend == Backend::Sqlite {
                // WAL lets readers run beside the single writer; it is a property of the file.
                pool.execute("PRAGMA journal_mode = WAL").await?;
            }
            match (config.migrations, backend) {
                (Migrations::Run, Backend::Sqlite) => migrate_sqlite(&pool).await?,
                // The PostgreSQL migrator holds an advisory lock while it runs, so concurrent
                // start-ups serialize.
                (Migrations::Run, Backend::Postgres) => POSTGRES_MIGRATOR.run(&pool).await?,
                (Migrations::Require, _) => {
                    let missing = missing_migrations(&pool, backend).await;
                    if !missing.is_empty() {
                        return Err(Error::SchemaBehind(missing));
                    }
                }
            }
            Ok::<_, Error>(())
        }
        .await;
        if let Err(e) = result {
            pool.close().await;
            return Err(e);
        }
        Ok(Store {
            inner: Arc::new(Inner {
                pool,
                backend,
                url,
                wake: Notify::new(),
                pg_feeds: std::sync::OnceLock::new(),
                backoff_base_ms: config.backoff_base.as_millis() as i64,
                backoff_max_ms: config.backoff_max.as_millis() as i64,
            }),
            clock: Arc::new(SystemClock),
        })
    }

    /// The same store seen through another clock (tests use a [`crate::ManualClock`]).
    pub fn with_clock(&self, clock: Arc<dyn Clock>) -> Self {
        Self {
            inner: self.inner.clone(),
            clock,
        }
    }

    /// The current time of this store's clock, in epoch milliseconds.
    pub fn now_ms(&self) -> i64 {
        self.clock.now_ms()
    }

    /// Which backend this store talks to.
    pub fn backend(&self) -> Backend {
        self.inner.backend
    }

    /// The URL the pool connects to (with the password, if any: do not log it; see
    /// [`redact_url`]).
    pub fn url(&self) -> &str {
        &self.inner.url
    }

    /// The connection pool, for queries this crate does not offer.
    pub fn pool(&self) -> &AnyPool {
        &self.inner.pool
    }

    /// Checks that the database answers (for `/readyz`).
    pub async fn ping(&self) -> Result<()> {
        sqlx::query("SELECT 1").execute(&self.inner.pool).await?;
        Ok(())
    }

    /// Closes the pool: waits for checked-out connections to come back.
    pub async fn close(&self) {
        self.inner.pool.close().await;
    }

    /// Wakes idle workers: in this process always, in other processes through PostgreSQL
    /// `NOTIFY` (SQLite workers in other processes poll).
    pub(crate) async fn wake_workers(&self, kind: &str) {
        self.inner.wake.notify_waiters();
        if self.inner.backend == Backend::Postgres {
            let r = sqlx::query("SELECT pg_notify($1, $2)")
                .bind(JOBS_CHANNEL)
                .bind(kind)
                .execute(&self.inner.pool)
                .await;
            if let Err(e) = r {
                // Only a wake-up is lost: idle workers also poll.
                tracing::debug!(error = %e, "pg_notify failed");
            }
        }
    }
}

/// What the one `LISTEN` connection of a store hands on: job wake-ups to the workers, model
/// activations to the registry.
pub(crate) struct PgFeeds {
    /// Bumped on every job notification (a burst is one bump), and once per (re)connection.
    jobs: tokio::sync::watch::Receiver<u64>,
    /// Every activation announced on [`MODELS_CHANNEL`], and [`ModelNotice::Resync`] once per
    /// (re)connection.
    models: tokio::sync::broadcast::Sender<ModelNotice>,
}

/// A model announcement from the store's `LISTEN` connection ([`Store::model_notices`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelNotice {
    /// The active model of this environment (by name) changed, or its settings did.
    Activated {
        /// The environment's name, as announced.
        environment: String,
    },
    /// The connection was (re)established: announcements made meanwhile are lost, so look at
    /// everything once.
    Resync,
}

impl Store {
    /// The feeds of the shared `LISTEN` task, starting it on first use (PostgreSQL only).
    fn pg_feeds(&self) -> Option<&PgFeeds> {
        if self.inner.backend != Backend::Postgres {
            return None;
        }
        Some(self.inner.pg_feeds.get_or_init(|| {
            let (jobs_tx, jobs) = tokio::sync::watch::channel(0u64);
            let (models, _) = tokio::sync::broadcast::channel(256);
            tokio::spawn(listen_loop(self.inner.url.clone(), jobs_tx, models.clone()));
            PgFeeds { jobs, models }
        }))
    }

    /// PostgreSQL only: a receiver that changes whenever a job notification arrives. One
    /// `LISTEN` connection per store serves all its workers and its model listeners
    /// ([`Store::model_notices`]); it reconnects by itself and ends when the store and every
    /// job receiver are gone.
    pub(crate) fn pg_wakeups(&self) -> Option<tokio::sync::watch::Receiver<u64>> {
        self.pg_feeds().map(|f| f.jobs.clone())
    }

    /// PostgreSQL only (`None` on SQLite, whose replicas poll): the model activations announced
    /// on [`MODELS_CHANNEL`] by any process ([`crate::models::Models::activate`]), through the
    /// same `LISTEN` connection the job workers use. A receiver that falls behind gets
    /// `Lagged` and should look at everything, as for [`ModelNotice::Resync`].
    pub fn model_notices(&self) -> Option<tokio::sync::broadcast::Receiver<ModelNotice>> {
        self.pg_feeds().map(|f| f.models.subscribe())
    }
}

async fn listen_loop(
    url: String,
    tx: tokio::sync::watch::Sender<u64>,
    models: tokio::sync::broadcast::Sender<ModelNotice>,
) {
    let bump = |tx: &tokio::sync::watch::Sender<u64>| tx.send_modify(|n| *n = n.wrapping_add(1));
    let mut delay = Duration::from_millis(100);
    loop {
        let connect = async {
            let mut l = sqlx::postgres::PgListener::connect(&url).await?;
            l.listen_all([JOBS_CHANNEL, MODELS_CHANNEL]).await?;
            Ok::<_, sqlx::Error>(l)
        };
        let listener = tokio::select! {
            r = connect => r,
            _ = tx.closed() => return,
        };
        match listener {
            Ok(mut l) => {
                delay = Duration::from_millis(100);
                // Notifications sent while we were not listening are lost: look once anyway.
                bump(&tx);
                // No receiver yet is fine: a registry subscribes when it starts listening.
                let _ = models.send(ModelNotice::Resync);
                loop {
                    tokio::select! {
                        r = l.recv() => match r {
                            Ok(n) => {
                                let mut jobs = false;
                                let mut note = |n: &sqlx::postgres::PgNotification| {
                                    if n.channel() == MODELS_CHANNEL {
                                        let _ = models.send(ModelNotice::Activated {
                                            environment: n.payload().to_owned(),
                                        });
                                    } else {
                                        jobs = true;
                                    }
                                };
                                note(&n);
                                // A burst of enqueues is one wake-up.
                                while let Some(n) = l.next_buffered() {
                                    note(&n);
                                }
                                if jobs {
                                    bump(&tx);
                                }
                            }
                            Err(e) => {
                                tracing::debug!(error = %e, "store listener lost its connection, reconnecting");
                                break;
                            }
                        },
                        _ = tx.closed() => return,
                    }
                }
            }
            Err(e) => {
                tracing::debug!(error = %e, retry_in_ms = delay.as_millis() as u64, "store listener cannot connect, workers and registries poll meanwhile");
                tokio::select! {
                    _ = tokio::time::sleep(jitter(delay)) => {}
                    _ = tx.closed() => return,
                }
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        }
    }
}

/// SQLite: two processes may race to apply the first migration; the loser's statement fails
/// (table exists) after the winner commits, and a second run then finds everything applied.
/// The migrator of a backend.
fn migrator(backend: Backend) -> &'static Migrator {
    match backend {
        Backend::Sqlite => &SQLITE_MIGRATOR,
        Backend::Postgres => &POSTGRES_MIGRATOR,
    }
}

/// The versions of this build's migrations that the database has not applied (all of them when
/// it has no migrations table).
async fn missing_migrations(pool: &AnyPool, backend: Backend) -> Vec<i64> {
    let applied: Vec<i64> = sqlx::query("SELECT version FROM _sqlx_migrations")
        .fetch_all(pool)
        .await
        .map(|rows| {
            rows.iter()
                .filter_map(|r| sqlx::Row::try_get::<i64, _>(r, "version").ok())
                .collect()
        })
        .unwrap_or_default();
    migrator(backend)
        .iter()
        .map(|m| m.version)
        .filter(|v| !applied.contains(v))
        .collect()
}

impl Store {
    /// The migrations the database has applied, by version (what `squeezepose migrate`
    /// reports).
    pub async fn applied_migrations(&self) -> Result<Vec<i64>> {
        let rows = sqlx::query("SELECT version FROM _sqlx_migrations ORDER BY version")
            .fetch_all(self.pool())
            .await?;
        rows.iter()
            .map(|r| Ok(sqlx::Row::try_get::<i64, _>(r, "version")?))
            .collect()
    }
}

async fn migrate_sqlite(pool: &AnyPool) -> Result<()> {
    let mut tries = 0;
    loop {
        match SQLITE_MIGRATOR.run(pool).await {
            Ok(()) => return Ok(()),
            Err(e) if tries < 5 => {
                tries += 1;
                tracing::debug!(error = %e, tries, "sqlite migration raced, retrying");
                tokio::time::sleep(Duration::from_millis(20 * tries)).await;
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Adds `mode=rwc` (create when missing) and creates the database file's folder.
fn prepare_sqlite_url(url: &str) -> Result<String> {
    let rest = url
        .strip_prefix("sqlite://")
        .or_else(|| url.strip_prefix("sqlite:"))
        .ok_or_else(|| Error::UnsupportedUrl(url.to_owned()))?;
    let (path, query) = match rest.split_once('?') {
        Some((p, q)) => (p, Some(q)),
        None => (rest, None),
    };
    if path.is_empty() || path.contains(":memory:") {
        return Err(Error::InvalidArgument(
            "an in-memory SQLite database is private to one connection; use a file".into(),
        ));
    }
    if let Some(parent) = std::path::Path::new(path).parent()
        && !parent.as_os_str().is_empty()
    {
        std::fs::create_dir_all(parent)?;
    }
    Ok(match query {
        Some(q) if q.split('&').any(|kv| kv.starts_with("mode=")) => url.to_owned(),
        Some(_) => format!("{url}&mode=rwc"),
        None => format!("{url}?mode=rwc"),
    })
}

/// The URL with any password replaced by `***`, for logs.
pub fn redact_url(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut u) if u.password().is_some() => {
            let _ = u.set_password(Some("***"));
            u.to_string()
        }
        _ => url.to_owned(),
    }
}

/// `d` times a random factor in [0.5, 1).
pub(crate) fn jitter(d: Duration) -> Duration {
    d.mul_f64(rand::rng().random_range(0.5..1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_backend_follows_the_url_scheme() {
        assert_eq!(Backend::from_url("sqlite://a.db").unwrap(), Backend::Sqlite);
        assert_eq!(Backend::from_url("sqlite:a.db").unwrap(), Backend::Sqlite);
        assert_eq!(
            Backend::from_url("postgres://u@h/db").unwrap(),
            Backend::Postgres
        );
        assert_eq!(
            Backend::from_url("postgresql://u@h/db").unwrap(),
            Backend::Postgres
        );
        assert!(
            matches!(Backend::from_url("mysql://u:pw@h/db"), Err(Error::UnsupportedUrl(u)) if !u.contains("pw"))
        );
    }

    #[test]
    fn sqlite_urls_create_the_file_and_its_folder() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/a/b/x.db", dir.path().display());
        assert_eq!(prepare_sqlite_url(&url).unwrap(), format!("{url}?mode=rwc"));
        assert!(dir.path().join("a/b").is_dir());
        let ro = format!("sqlite://{}/x.db?mode=ro", dir.path().display());
        assert_eq!(prepare_sqlite_url(&ro).unwrap(), ro);
        let other = format!("sqlite://{}/x.db?cache=shared", dir.path().display());
        assert_eq!(
            prepare_sqlite_url(&other).unwrap(),
            format!("{other}&mode=rwc")
        );
        assert!(matches!(
            prepare_sqlite_url("sqlite::memory:"),
            Err(Error::InvalidArgument(_))
        ));
    }

    #[test]
    fn passwords_never_reach_the_logs() {
        assert_eq!(
            redact_url("postgres://u:secret@h:5432/db"),
            "postgres://u:***@h:5432/db"
        );
        assert_eq!(redact_url("postgres://u@h/db"), "postgres://u@h/db");
        assert_eq!(redact_url("sqlite://x.db"), "sqlite://x.db");
    }

    #[test]
    fn jitter_stays_within_half_to_full() {
        for _ in 0..1000 {
            let d = jitter(Duration::from_millis(1000));
            assert!(
                d >= Duration::from_millis(500) && d < Duration::from_millis(1000),
                "{d:?}"
            );
        }
    }
}
