//! The worker helper: [`Worker::run_once`] claims one job of the given kinds and runs a handler
//! on it while heartbeating; [`Worker::run`] loops around it, waits for work (PostgreSQL
//! `LISTEN/NOTIFY`, SQLite polling with backoff), rides out database outages, and on shutdown
//! lets the running handler finish within a grace period or releases its job.
//!
//! ```no_run
//! # async fn demo(store: squeezepose_store::Store) {
//! use squeezepose_store::jobs::JobKind;
//! use squeezepose_store::worker::{JobContext, JobError, Worker, WorkerConfig};
//! let mut worker = Worker::new(store, WorkerConfig::new("render-1"));
//! let handler = |ctx: JobContext| async move {
//!     ctx.set_progress(0.5, "halfway");
//!     Ok::<_, JobError>(serde_json::json!({"views": 100}))
//! };
//! let shutdown = tokio_util::sync::CancellationToken::new();
//! worker.run(&[JobKind::Render], &handler, shutdown).await;
//! # }
//! ```

use std::future::Future;
use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures::FutureExt;
use serde_json::Value;
use tokio_util::sync::CancellationToken;

use crate::blobs::BlobStore;
use crate::db::{Store, jitter, redact_url};
use crate::error::{Error, Result};
use crate::jobs::{Claimed, Failure, Heartbeat, Job, JobKind, JobStatus, Lease};

/// How a worker claims, heartbeats, waits and shuts down.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Names the worker in leases and logs; unique per process (e.g. `host:pid:n`).
    pub worker_id: String,
    /// How long a claim or heartbeat holds the job. A worker that dies loses its job to another
    /// this long after its last heartbeat.
    pub lease: Duration,
    /// How often the running handler's lease is renewed (well below `lease`).
    pub heartbeat_every: Duration,
    /// The first idle wait; it doubles while the queue stays empty…
    pub poll_min: Duration,
    /// …up to this.
    pub poll_max: Duration,
    /// How often this worker reclaims expired leases (any worker may do it for all).
    pub reclaim_every: Duration,
    /// On shutdown, how long the running handler may still take before its job is released.
    pub shutdown_grace: Duration,
    /// The longest wait between retries while the database is unreachable.
    pub error_backoff_max: Duration,
}

impl WorkerConfig {
    /// Defaults: lease 30 s, heartbeat every 10 s, idle poll 50 ms doubling to 2 s, reclaim every
    /// 5 s, 10 s shutdown grace, database retries up to 10 s apart.
    pub fn new(worker_id: impl Into<String>) -> Self {
        Self {
            worker_id: worker_id.into(),
            lease: Duration::from_secs(30),
            heartbeat_every: Duration::from_secs(10),
            poll_min: Duration::from_millis(50),
            poll_max: Duration::from_secs(2),
            reclaim_every: Duration::from_secs(5),
            shutdown_grace: Duration::from_secs(10),
            error_backoff_max: Duration::from_secs(10),
        }
    }

    /// A worker id unique to this process: `PREFIX:HOST:PID:N`, N counting the ids made here.
    pub fn unique_id(prefix: &str) -> String {
        static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let host = std::env::var("HOSTNAME")
            .ok()
            .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
            .map(|h| h.trim().to_owned())
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into());
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        format!("{prefix}:{host}:{}:{n}", std::process::id())
    }

    /// Sets the lease and a heartbeat interval of a third of it.
    pub fn lease(mut self, lease: Duration) -> Self {
        self.lease = lease;
        self.heartbeat_every = lease / 3;
        self
    }
}

/// What one step of a worker did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// A job was claimed and handled; `status` is where it ended up (`succeeded`; `queued`
    /// again after a retryable failure; `failed`, `dead` or `cancelled`).
    Completed {
        /// The job.
        job_id: i64,
        /// Its status afterwards.
        status: JobStatus,
    },
    /// No runnable job of those kinds.
    Empty,
    /// Shutdown came while a job ran and its handler did not finish within the grace period:
    /// the job was given back to the queue without counting the attempt.
    Released {
        /// The job.
        job_id: i64,
    },
}

/// How a handler failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JobError {
    /// Worth retrying (with backoff, until `max_attempts`).
    #[error("retryable: {0}")]
    Retryable(String),
    /// Never worth retrying (bad payload, missing input): the job is `failed` at once.
    #[error("permanent: {0}")]
    Permanent(String),
}

impl JobError {
    /// A retryable error from anything printable.
    pub fn retryable(e: impl std::fmt::Display) -> Self {
        JobError::Retryable(e.to_string())
    }
    /// A permanent error from anything printable.
    pub fn permanent(e: impl std::fmt::Display) -> Self {
        JobError::Permanent(e.to_string())
    }
}

/// A store error while handling a job: a stored value that does not parse
/// ([`crate::Error::StoredValue`]) is permanent (a retry reads the same row), anything else
/// retryable.
impl From<crate::Error> for JobError {
    fn from(e: crate::Error) -> Self {
        match e {
            crate::Error::StoredValue { .. } => JobError::Permanent(e.to_string()),
            e => JobError::Retryable(e.to_string()),
        }
    }
}

/// A payload that does not match the handler's type is a permanent failure.
impl From<serde_json::Error> for JobError {
    fn from(e: serde_json::Error) -> Self {
        JobError::Permanent(format!("malformed payload: {e}"))
    }
}

/// What a handler gets: the job, a way to report progress, and the cancel and shutdown signals.
#[derive(Debug, Clone)]
pub struct JobContext {
    job: Arc<Job>,
    lease: Lease,
    progress: Arc<Mutex<(f64, Option<String>)>>,
    cancel: CancellationToken,
    shutdown: CancellationToken,
}

impl JobContext {
    /// The claimed job (status `running`).
    pub fn job(&self) -> &Job {
        &self.job
    }
    /// The lease under which it runs (its `attempt` numbers this run).
    pub fn lease(&self) -> &Lease {
        &self.lease
    }
    /// Records progress (0–1) and a message; sent with the next heartbeat.
    pub fn set_progress(&self, fraction: f64, message: impl Into<String>) {
        let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
        *p = (fraction, Some(message.into()));
    }
    /// Whether the job was cancelled (or its lease lost): the handler's result will be dropped.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
    /// Resolves when the job is cancelled or its lease lost.
    pub async fn cancelled(&self) {
        self.cancel.cancelled().await
    }
    /// Whether the worker is shutting down: finish soon or be released after the grace period.
    pub fn is_shutting_down(&self) -> bool {
        self.shutdown.is_cancelled()
    }
}

/// Runs one job. Implemented for every `Fn(JobContext) -> impl Future<Output = Result<Value,
/// JobError>>`. Handlers must not block the async runtime: CPU work goes to a blocking pool.
pub trait JobHandler: Send + Sync {
    /// Handles the job; the value is stored as its result.
    fn handle(&self, ctx: JobContext) -> impl Future<Output = Result<Value, JobError>> + Send;
}

impl<F, Fut> JobHandler for F
where
    F: Fn(JobContext) -> Fut + Send + Sync,
    Fut: Future<Output = Result<Value, JobError>> + Send,
{
    fn handle(&self, ctx: JobContext) -> impl Future<Output = Result<Value, JobError>> + Send {
        self(ctx)
    }
}

/// How the heartbeat loop ended.
enum HeartbeatEnd {
    HandlerDone,
    Cancelled,
    LeaseLost,
}

/// One worker: claims jobs for a handler. Several may run in one process (each its own id).
pub struct Worker {
    store: Store,
    config: WorkerConfig,
    last_reclaim: Option<Instant>,
}

impl std::fmt::Debug for Worker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Worker")
            .field("config", &self.config)
            .finish()
    }
}

impl Worker {
    /// A worker on `store`.
    pub fn new(store: Store, config: WorkerConfig) -> Self {
        Self {
            store,
            config,
            last_reclaim: None,
        }
    }

    /// Its configuration.
    pub fn config(&self) -> &WorkerConfig {
        &self.config
    }

    /// One step: reclaims expired leases when due, claims one job of `kinds`, runs `handler`
    /// while heartbeating, and records the result. Errors are database failures (the job, if
    /// one was claimed, is then finished by its lease expiring).
    pub async fn run_once<H: JobHandler>(
        &mut self,
        kinds: &[JobKind],
        handler: &H,
    ) -> Result<Outcome> {
        self.step(kinds, handler, &CancellationToken::new()).await
    }

    async fn step<H: JobHandler>(
        &mut self,
        kinds: &[JobKind],
        handler: &H,
        shutdown: &CancellationToken,
    ) -> Result<Outcome> {
        let due = self
            .last_reclaim
            .is_none_or(|t| t.elapsed() >= self.config.reclaim_every);
        if due {
            self.store.jobs().reclaim_expired().await?;
            self.last_reclaim = Some(Instant::now());
        }
        let Some(claimed) = self
            .store
            .jobs()
            .claim(&self.config.worker_id, kinds, self.config.lease)
            .await?
        else {
            return Ok(Outcome::Empty);
        };
        self.process(claimed, handler, shutdown).await
    }

    async fn process<H: JobHandler>(
        &mut self,
        claimed: Claimed,
        handler: &H,
        shutdown: &CancellationToken,
    ) -> Result<Outcome> {
        let Claimed { job, lease } = claimed;
        let job_id = job.id;
        tracing::info!(job_id, kind = job.kind.as_str(), attempt = job.attempts, worker_id = %lease.worker_id, "job claimed");
        let ctx = JobContext {
            job: Arc::new(job),
            lease: lease.clone(),
            progress: Arc::new(Mutex::new((0.0, None))),
            cancel: CancellationToken::new(),
            shutdown: shutdown.clone(),
        };
        let handler_done = CancellationToken::new();
        let heartbeats = {
            let (store, ctx, done) = (self.store.clone(), ctx.clone(), handler_done.clone());
            let (every, extend) = (self.config.heartbeat_every, self.config.lease);
            async move {
                loop {
                    tokio::select! {
                        _ = done.cancelled() => return HeartbeatEnd::HandlerDone,
                        _ = tokio::time::sleep(every) => {}
                    }
                    let (p, msg) = ctx
                        .progress
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .clone();
                    match store
                        .jobs()
                        .heartbeat(&ctx.lease, p, msg.as_deref(), extend)
                        .await
                    {
                        Ok(Heartbeat::Continue { .. }) => {}
                        Ok(Heartbeat::Cancelled) => {
                            ctx.cancel.cancel();
                            return HeartbeatEnd::Cancelled;
                        }
                        Err(Error::LeaseLost { .. }) => {
                            tracing::warn!(
                                job_id = ctx.lease.job_id,
                                "lease lost while running, abandoning job"
                            );
                            ctx.cancel.cancel();
                            return HeartbeatEnd::LeaseLost;
                        }
                        Err(e) => {
                            tracing::warn!(job_id = ctx.lease.job_id, error = %e, "heartbeat failed, will retry")
                        }
                    }
                }
            }
        };
        let work = {
            let ctx = ctx.clone();
            let done = handler_done.clone();
            async move {
                let cancel = ctx.cancel.clone();
                let r = tokio::select! {
                    r = AssertUnwindSafe(handler.handle(ctx)).catch_unwind() => Some(r),
                    _ = cancel.cancelled() => None,
                };
                done.cancel();
                r
            }
        };
        let grace = {
            let shutdown = shutdown.clone();
            let grace = self.config.shutdown_grace;
            async move {
                shutdown.cancelled().await;
                tokio::time::sleep(grace).await;
            }
        };
        let (result, hb_end) = tokio::select! {
            pair = async { tokio::join!(work, heartbeats) } => pair,
            _ = grace => {
                tracing::warn!(job_id, "shutdown grace period over, releasing job");
                let jobs = self.store.jobs();
                return match self.retry_final(|| jobs.release(&lease)).await {
                    Ok(_) | Err(Error::LeaseLost { .. }) => Ok(Outcome::Released { job_id }),
                    Err(e) => Err(e),
                };
            }
        };
        let jobs = self.store.jobs();
        let finished = match (result, hb_end) {
            (_, HeartbeatEnd::Cancelled) | (None, _) => {
                return Ok(Outcome::Completed {
                    job_id,
                    status: jobs.require(job_id).await?.status,
                });
            }
            (Some(Ok(Ok(value))), _) => self.retry_final(|| jobs.complete(&lease, &value)).await,
            (Some(Ok(Err(JobError::Permanent(m)))), _) => {
                self.retry_final(|| jobs.fail(&lease, &m, Failure::Permanent))
                    .await
            }
            (Some(Ok(Err(JobError::Retryable(m)))), _) => {
                self.retry_final(|| jobs.fail(&lease, &m, Failure::Retryable))
                    .await
            }
            (Some(Err(panic)), _) => {
                let msg = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string panic".into());
                tracing::error!(job_id, panic = %msg, "job handler panicked");
                let msg = format!("handler panicked: {msg}");
                self.retry_final(|| jobs.fail(&lease, &msg, Failure::Retryable))
                    .await
            }
        };
        match finished {
            Ok(job) => {
                tracing::info!(job_id, status = job.status.as_str(), worker_id = %lease.worker_id, "job finished");
                Ok(Outcome::Completed {
                    job_id,
                    status: job.status,
                })
            }
            Err(Error::LeaseLost { .. }) => {
                tracing::warn!(job_id, worker_id = %lease.worker_id, "lease lost before the result was recorded, dropping it");
                Ok(Outcome::Completed {
                    job_id,
                    status: jobs.require(job_id).await?.status,
                })
            }
            Err(e) => Err(e),
        }
    }

    /// Retries a final state change through transient database failures, for at most a lease
    /// (after that the job is someone else's anyway).
    async fn retry_final<'a, F, Fut>(&'a self, f: F) -> Result<Job>
    where
        F: Fn() -> Fut + 'a,
        Fut: Future<Output = Result<Job>> + 'a,
    {
        let deadline = Instant::now() + self.config.lease;
        let mut delay = Duration::from_millis(50);
        loop {
            match f().await {
                Err(e) if e.is_transient() && Instant::now() + delay < deadline => {
                    tracing::warn!(error = %e, retry_in_ms = delay.as_millis() as u64, "recording job result failed, retrying");
                    tokio::time::sleep(jitter(delay)).await;
                    // Short steps: the whole budget is one lease, and the outage may end any moment.
                    delay = (delay * 2).min(Duration::from_millis(500));
                }
                other => return other,
            }
        }
    }

    /// Runs until `shutdown` is cancelled: steps, waits for work when the queue is empty, backs
    /// off (with a log line per failure) while the database is unreachable. On shutdown the
    /// running handler may finish within `shutdown_grace`; otherwise its job is released.
    pub async fn run<H: JobHandler>(
        &mut self,
        kinds: &[JobKind],
        handler: &H,
        shutdown: CancellationToken,
    ) {
        let mut idle = self.config.poll_min;
        let mut backoff = Duration::from_millis(100);
        tracing::info!(worker_id = %self.config.worker_id, kinds = ?kinds, "worker started");
        while !shutdown.is_cancelled() {
            // Registered before the claim, so an enqueue in this process between an empty claim
            // and the wait still wakes us.
            let wake = self.store.clone();
            let mut local = std::pin::pin!(wake.inner.wake.notified());
            local.as_mut().enable();
            let mut pg = self.store.pg_wakeups();
            if let Some(rx) = pg.as_mut() {
                rx.mark_unchanged();
            }
            match self.step(kinds, handler, &shutdown).await {
                Ok(Outcome::Completed { .. }) => {
                    idle = self.config.poll_min;
                    backoff = Duration::from_millis(100);
                }
                Ok(Outcome::Released { .. }) => break,
                Ok(Outcome::Empty) => {
                    backoff = Duration::from_millis(100);
                    self.wait_for_work(idle, local, pg, &shutdown).await;
                    idle = (idle * 2).min(self.config.poll_max);
                }
                Err(e) => {
                    let wait = jitter(backoff);
                    tracing::warn!(
                        worker_id = %self.config.worker_id,
                        error = %e,
                        retry_in_ms = wait.as_millis() as u64,
                        "queue unavailable, retrying"
                    );
                    tokio::select! {
                        _ = shutdown.cancelled() => {}
                        _ = tokio::time::sleep(wait) => {}
                    }
                    backoff = (backoff * 2).min(self.config.error_backoff_max);
                }
            }
        }
        tracing::info!(worker_id = %self.config.worker_id, "worker stopped");
    }

    /// Waits up to `max` for a wake-up: an enqueue in this process, a PostgreSQL notification,
    /// or shutdown.
    async fn wait_for_work(
        &mut self,
        max: Duration,
        local: std::pin::Pin<&mut tokio::sync::futures::Notified<'_>>,
        pg: Option<tokio::sync::watch::Receiver<u64>>,
        shutdown: &CancellationToken,
    ) {
        let notified = async move {
            match pg {
                Some(mut rx) => {
                    if rx.changed().await.is_err() {
                        std::future::pending::<()>().await;
                    }
                }
                None => std::future::pending::<()>().await,
            }
        };
        tokio::select! {
            _ = local => {}
            _ = notified => {}
            _ = tokio::time::sleep(max) => {}
            _ = shutdown.cancelled() => {}
        }
    }
}

/// Why [`connect`] failed: which of the two URLs, and the store's error underneath.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    /// The database could not be opened or migrated.
    #[error("connecting to the database {url}")]
    Database {
        /// The database URL, its password redacted.
        url: String,
        /// What went wrong.
        #[source]
        source: Error,
    },
    /// The blob store URL was rejected.
    #[error("opening the blob store {url}")]
    Blobs {
        /// The storage URL, its password redacted.
        url: String,
        /// What went wrong.
        #[source]
        source: Error,
    },
}

/// What a worker binary starts from: the store on `database_url` (connected and migrated) and
/// the blob store on `storage_url`; errors name the URL (passwords redacted).
pub async fn connect(
    database_url: &str,
    storage_url: &str,
) -> Result<(Store, BlobStore), ConnectError> {
    connect_with(database_url, storage_url, crate::Migrations::Run).await
}

/// [`connect`], running the migrations or only requiring them (a replica that was not told to
/// migrate waits, logging, until `squeezepose migrate` has run).
pub async fn connect_with(
    database_url: &str,
    storage_url: &str,
    migrations: crate::Migrations,
) -> Result<(Store, BlobStore), ConnectError> {
    let store = Store::open(crate::StoreConfig {
        migrations,
        ..crate::StoreConfig::new(database_url)
    })
    .await
    .map_err(|source| ConnectError::Database {
        url: redact_url(database_url),
        source,
    })?;
    let blobs = BlobStore::open(storage_url).map_err(|source| ConnectError::Blobs {
        url: redact_url(storage_url),
        source,
    })?;
    Ok((store, blobs))
}

/// Resolves on ctrl-c or (unix) SIGTERM and logs "shutting down": what binaries wait on.
pub async fn shutdown_signal() {
    signals().await;
}

/// A token that is cancelled on ctrl-c or SIGTERM ([`shutdown_signal`]), for [`Worker::run`]
/// and the services. The handlers are installed before this returns, so a signal that comes
/// after it is never missed. Must be called within a Tokio runtime.
pub fn shutdown_token() -> CancellationToken {
    let token = CancellationToken::new();
    let trigger = token.clone();
    let signal = signals();
    tokio::spawn(async move {
        signal.await;
        trigger.cancel();
    });
    token
}

/// Installs the signal handlers now (on unix; where one cannot be installed, that signal is
/// just never seen) and returns a future that resolves on the first signal.
fn signals() -> impl Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    let (interrupt, terminate) = {
        use tokio::signal::unix::{SignalKind, signal};
        (
            signal(SignalKind::interrupt()).ok(),
            signal(SignalKind::terminate()).ok(),
        )
    };
    async move {
        #[cfg(unix)]
        {
            async fn recv(s: Option<tokio::signal::unix::Signal>) {
                match s {
                    Some(mut s) => {
                        s.recv().await;
                    }
                    None => std::future::pending::<()>().await,
                }
            }
            tokio::select! {
                () = recv(interrupt) => {}
                () = recv(terminate) => {}
            }
        }
        #[cfg(not(unix))]
        {
            let _ = tokio::signal::ctrl_c().await;
        }
        tracing::info!("shutting down");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unique_ids_differ_and_name_the_process() {
        let a = WorkerConfig::unique_id("render");
        let b = WorkerConfig::unique_id("render");
        assert_ne!(a, b);
        assert!(a.starts_with("render:"));
        assert!(a.contains(&format!(":{}:", std::process::id())));
    }

    #[tokio::test]
    async fn connect_errors_name_the_url_without_its_password() {
        let e = connect("mysql://u:secret@h/db", "file:///tmp")
            .await
            .unwrap_err();
        assert!(matches!(e, ConnectError::Database { .. }), "{e:?}");
        assert_eq!(
            e.to_string(),
            "connecting to the database mysql://u:***@h/db"
        );
        assert!(std::error::Error::source(&e).is_some());
        let dir = tempfile::tempdir().unwrap();
        let db = format!("sqlite://{}/db.sqlite", dir.path().display());
        let e = connect(&db, "ftp://u:secret@h/blobs").await.unwrap_err();
        assert!(matches!(e, ConnectError::Blobs { .. }), "{e:?}");
        assert!(!e.to_string().contains("secret"), "{e}");
    }

    #[test]
    fn a_payload_of_the_wrong_shape_is_a_permanent_error() {
        let e: JobError = serde_json::from_str::<u32>("\"ten\"").unwrap_err().into();
        assert!(matches!(e, JobError::Permanent(m) if m.starts_with("malformed payload")));
    }
}
