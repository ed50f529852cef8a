//! The job queue: enqueue (idempotent), claim with a lease, heartbeat, complete, fail with
//! backoff, cancel, reclaim expired leases, parent/child pipelines, listing and counts.
//!
//! Delivery is at-least-once: a job whose worker dies is re-run once its lease expires, so a
//! handler's effects must be keyed by the job id (see [`crate::models::Models::create_for_job`]).
//! Every state change that a worker makes names its [`Lease`]; when the lease is no longer its
//! own (expired and reclaimed, cancelled, finished elsewhere) the change is refused with
//! [`Error::LeaseLost`] and the worker drops its result.

use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use rand::Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::Row;
use sqlx::any::AnyRow;

use crate::db::{Backend, Store};
use crate::error::{Error, Result};

/// What a job does. Stored as text; the database also checks the list.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    /// Render augmentation views from the environment's scene.
    Render,
    /// Train a model.
    Train,
    /// Evaluate a model on a test split.
    Evaluate,
    /// A pipeline parent: render → train → evaluate → promote when better.
    Retrain,
}

impl JobKind {
    /// Every kind, in a stable order.
    pub const ALL: [JobKind; 4] = [
        JobKind::Render,
        JobKind::Train,
        JobKind::Evaluate,
        JobKind::Retrain,
    ];

    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Render => "render",
            JobKind::Train => "train",
            JobKind::Evaluate => "evaluate",
            JobKind::Retrain => "retrain",
        }
    }
}

impl fmt::Display for JobKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for JobKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "render" => Ok(JobKind::Render),
            "train" => Ok(JobKind::Train),
            "evaluate" => Ok(JobKind::Evaluate),
            "retrain" => Ok(JobKind::Retrain),
            other => Err(Error::UnknownJobKind(other.to_owned())),
        }
    }
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    /// Waiting to be claimed (possibly not before `run_after`, or until its parent succeeds).
    Queued,
    /// Claimed by a worker that holds a lease.
    Running,
    /// Finished with a result.
    Succeeded,
    /// Finished with a permanent error (bad payload, failed parent): not retried.
    Failed,
    /// Cancelled before or while running.
    Cancelled,
    /// Failed `max_attempts` times (or its lease expired on the last attempt).
    Dead,
}

impl JobStatus {
    /// Every status, in a stable order.
    pub const ALL: [JobStatus; 6] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
        JobStatus::Dead,
    ];

    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
            JobStatus::Dead => "dead",
        }
    }

    /// Whether the job will not change any more.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled | JobStatus::Dead
        )
    }
}

impl fmt::Display for JobStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for JobStatus {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        JobStatus::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| Error::UnknownValue {
                what: "job status",
                value: s.to_owned(),
            })
    }
}

/// A job to enqueue; built with [`NewJob::new`] and the setters.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// What it does.
    pub kind: JobKind,
    /// Its input, handed to the handler as is.
    pub payload: Value,
    /// The environment it belongs to, if any.
    pub environment_id: Option<i64>,
    /// Higher runs first.
    pub priority: i64,
    /// Attempts before it is `dead` (at least 1).
    pub max_attempts: i64,
    /// Same key → same job: a second enqueue returns the first job.
    pub idempotency_key: Option<String>,
    /// The job runs only after this one succeeds, and fails when it fails.
    pub parent_id: Option<i64>,
    /// Not before this time (epoch ms); `None` is now.
    pub run_after: Option<i64>,
}

impl NewJob {
    /// A job with priority 0, 3 attempts, no key, no parent, runnable now.
    pub fn new(kind: JobKind, payload: Value) -> Self {
        Self {
            kind,
            payload,
            environment_id: None,
            priority: 0,
            max_attempts: 3,
            idempotency_key: None,
            parent_id: None,
            run_after: None,
        }
    }

    /// A job from untrusted text (an API request): rejects an unknown kind with
    /// [`Error::UnknownJobKind`] and malformed JSON with [`Error::InvalidPayload`].
    pub fn from_json(kind: &str, payload: &str) -> Result<Self> {
        let kind: JobKind = kind.parse()?;
        let payload: Value =
            serde_json::from_str(payload).map_err(|e| Error::InvalidPayload(e.to_string()))?;
        Ok(Self::new(kind, payload))
    }

    /// Sets the environment.
    pub fn environment(mut self, id: i64) -> Self {
        self.environment_id = Some(id);
        self
    }
    /// Sets the priority (higher first).
    pub fn priority(mut self, p: i64) -> Self {
        self.priority = p;
        self
    }
    /// Sets the number of attempts before `dead`.
    pub fn max_attempts(mut self, n: i64) -> Self {
        self.max_attempts = n;
        self
    }
    /// Sets the idempotency key.
    pub fn idempotency_key(mut self, key: impl Into<String>) -> Self {
        self.idempotency_key = Some(key.into());
        self
    }

    /// The key as the `idempotency_key` column holds it: prefixed by the job's environment id
    /// (`-` for none) and a colon, so a key is unique per environment and one environment's key
    /// never answers another's job ([`public_key`] takes the prefix off again).
    fn stored_key(&self) -> Option<String> {
        self.idempotency_key.as_deref().map(|k| {
            let scope = self
                .environment_id
                .map_or_else(|| "-".to_owned(), |id| id.to_string());
            format!("{scope}:{k}")
        })
    }
    /// Makes this job a child of `parent`.
    pub fn parent(mut self, parent: i64) -> Self {
        self.parent_id = Some(parent);
        self
    }
    /// Delays the first run until `at_ms` (epoch ms).
    pub fn run_after(mut self, at_ms: i64) -> Self {
        self.run_after = Some(at_ms);
        self
    }
}

/// A job as stored.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Job {
    /// Its id.
    pub id: i64,
    /// What it does.
    pub kind: JobKind,
    /// The environment, if any.
    pub environment_id: Option<i64>,
    /// Where it is in its life.
    pub status: JobStatus,
    /// Higher runs first.
    pub priority: i64,
    /// Its input.
    pub payload: Value,
    /// Claims so far (the current one included while running).
    pub attempts: i64,
    /// Attempts before `dead`.
    pub max_attempts: i64,
    /// Not claimable before this time (epoch ms).
    pub run_after: i64,
    /// The worker holding (or that last held) the lease.
    pub lease_owner: Option<String>,
    /// When the current lease runs out (epoch ms); `None` unless running.
    pub lease_expires_at: Option<i64>,
    /// The last heartbeat (epoch ms).
    pub heartbeat_at: Option<i64>,
    /// Progress 0–1 reported by the worker.
    pub progress: f64,
    /// The worker's last progress message.
    pub progress_message: Option<String>,
    /// The result of a succeeded job.
    pub result: Option<Value>,
    /// The last error (`{"message", "attempt", "retryable"}`).
    pub error: Option<Value>,
    /// The idempotency key it was enqueued with.
    pub idempotency_key: Option<String>,
    /// Its parent in a pipeline.
    pub parent_id: Option<i64>,
    /// A cancel was asked while it was running; the worker learns it at its next heartbeat.
    pub cancel_requested: bool,
    /// When it was enqueued (epoch ms).
    pub created_at: i64,
    /// Its last change (epoch ms).
    pub updated_at: i64,
    /// Its first claim (epoch ms).
    pub started_at: Option<i64>,
    /// When it reached a terminal status (epoch ms).
    pub finished_at: Option<i64>,
}

impl Job {
    /// The payload decoded into the handler's own type.
    pub fn payload_as<T: serde::de::DeserializeOwned>(&self) -> Result<T, serde_json::Error> {
        T::deserialize(&self.payload)
    }
}

/// The answer of [`Jobs::enqueue`].
#[derive(Debug, Clone, PartialEq)]
pub struct Enqueued {
    /// The job (the existing one when the idempotency key was already used).
    pub job: Job,
    /// Whether this call created it.
    pub created: bool,
}

/// Proof that a worker holds a job: names the job, the worker and the attempt.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    /// The job.
    pub job_id: i64,
    /// The worker.
    pub worker_id: String,
    /// The attempt this lease belongs to (the job's `attempts` when it was claimed).
    pub attempt: i64,
    /// When the lease runs out unless renewed (epoch ms).
    pub expires_at: i64,
}

/// A job claimed by a worker, with its lease.
#[derive(Debug, Clone, PartialEq)]
pub struct Claimed {
    /// The job, status `running`.
    pub job: Job,
    /// The lease to name in heartbeats and in the final call.
    pub lease: Lease,
}

/// The answer of a heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heartbeat {
    /// Keep going; the lease now runs until this time (epoch ms).
    Continue {
        /// The new expiry.
        expires_at: i64,
    },
    /// The job was cancelled: stop; the job is now `cancelled` and the lease released.
    Cancelled,
}

/// Whether a failure may be retried.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// Transient (a crash, a timeout, a full disk): retry with backoff until `max_attempts`,
    /// then `dead`.
    Retryable,
    /// The job can never succeed (malformed payload, missing input): `failed` at once.
    Permanent,
}

/// A filter for [`Jobs::list`]; the default lists the newest 100 jobs.
#[derive(Debug, Clone, Default)]
pub struct JobFilter {
    /// Only this status.
    pub status: Option<JobStatus>,
    /// Only this kind.
    pub kind: Option<JobKind>,
    /// Only this environment.
    pub environment_id: Option<i64>,
    /// Only children of this job.
    pub parent_id: Option<i64>,
    /// Only ids below this (pagination: pass the last id of the previous page).
    pub before_id: Option<i64>,
    /// At most this many (default 100, at most 1000).
    pub limit: Option<u32>,
}

/// Job counts by kind and status.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct JobCounts {
    /// `(kind, status, count)` for every pair with at least one job.
    pub rows: Vec<(JobKind, JobStatus, i64)>,
}

impl JobCounts {
    /// Jobs of this kind in this status.
    pub fn get(&self, kind: JobKind, status: JobStatus) -> i64 {
        self.rows
            .iter()
            .filter(|r| r.0 == kind && r.1 == status)
            .map(|r| r.2)
            .sum()
    }
    /// Jobs in this status, any kind.
    pub fn by_status(&self, status: JobStatus) -> i64 {
        self.rows
            .iter()
            .filter(|r| r.1 == status)
            .map(|r| r.2)
            .sum()
    }
    /// Jobs of this kind, any status.
    pub fn by_kind(&self, kind: JobKind) -> i64 {
        self.rows.iter().filter(|r| r.0 == kind).map(|r| r.2).sum()
    }
    /// All jobs.
    pub fn total(&self) -> i64 {
        self.rows.iter().map(|r| r.2).sum()
    }
}

/// One job that reached a terminal status, as the job-duration metric reads it
/// ([`Jobs::finished_after`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FinishedJob {
    /// Its id.
    pub id: i64,
    /// What it did.
    pub kind: JobKind,
    /// How it ended (`succeeded`, `failed`, `cancelled` or `dead`).
    pub status: JobStatus,
    /// When it was first claimed (epoch ms); `None` when it was cancelled before it ever ran.
    pub started_at: Option<i64>,
    /// When it ended (epoch ms).
    pub finished_at: i64,
}

impl FinishedJob {
    /// From its first claim to its end, seconds; `None` when it never ran.
    pub fn run_seconds(&self) -> Option<f64> {
        self.started_at
            .map(|s| (self.finished_at - s).max(0) as f64 / 1000.0)
    }
}

const COLUMNS: &str = "id, kind, environment_id, status, priority, payload, attempts, max_attempts, \
    run_after, lease_owner, lease_expires_at, heartbeat_at, progress, progress_message, result, error, \
    idempotency_key, parent_id, cancel_requested, created_at, updated_at, started_at, finished_at";

/// The outcome of decoding a row: a job, or a job whose payload column is not JSON.
enum Decoded {
    Job(Box<Job>),
    BadPayload { id: i64, error: String },
}

fn decode_row(row: &AnyRow) -> Result<Decoded> {
    let id: i64 = row.try_get("id")?;
    let payload_text: String = row.try_get("payload")?;
    let payload = match serde_json::from_str(&payload_text) {
        Ok(v) => v,
        Err(e) => {
            return Ok(Decoded::BadPayload {
                id,
                error: e.to_string(),
            });
        }
    };
    let json_opt = |col: &'static str| -> Result<Option<Value>> {
        let s: Option<String> = row.try_get(col)?;
        s.map(|s| {
            serde_json::from_str(&s).map_err(|source| Error::Json {
                column: col,
                source,
            })
        })
        .transpose()
    };
    let kind: String = row.try_get("kind")?;
    let status: String = row.try_get("status")?;
    Ok(Decoded::Job(Box::new(Job {
        id,
        kind: kind.parse().map_err(|_| Error::UnknownValue {
            what: "job kind",
            value: kind.clone(),
        })?,
        environment_id: row.try_get("environment_id")?,
        status: status.parse()?,
        priority: row.try_get("priority")?,
        payload,
        attempts: row.try_get("attempts")?,
        max_attempts: row.try_get("max_attempts")?,
        run_after: row.try_get("run_after")?,
        lease_owner: row.try_get("lease_owner")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
        heartbeat_at: row.try_get("heartbeat_at")?,
        progress: row.try_get("progress")?,
        progress_message: row.try_get("progress_message")?,
        result: json_opt("result")?,
        error: json_opt("error")?,
        idempotency_key: row
            .try_get::<Option<String>, _>("idempotency_key")?
            .map(|k| public_key(&k).to_owned()),
        parent_id: row.try_get("parent_id")?,
        cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
        started_at: row.try_get("started_at")?,
        finished_at: row.try_get("finished_at")?,
    })))
}

/// The idempotency key a client gave, from the column's `{environment id or -}:{key}`
/// ([`NewJob::stored_key`]).
fn public_key(stored: &str) -> &str {
    match stored.split_once(':') {
        Some((scope, key))
            if scope == "-" || (!scope.is_empty() && scope.bytes().all(|b| b.is_ascii_digit())) =>
        {
            key
        }
        _ => stored,
    }
}

fn job_from_row(row: &AnyRow) -> Result<Job> {
    match decode_row(row)? {
        Decoded::Job(j) => Ok(*j),
        Decoded::BadPayload { id, error } => {
            Err(Error::InvalidPayload(format!("job {id}: {error}")))
        }
    }
}

fn error_json(message: &str, attempt: i64, retryable: bool) -> String {
    serde_json::json!({"message": message, "attempt": attempt, "retryable": retryable}).to_string()
}

fn lease_ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX / 4).max(1)
}

/// `$first, $first+1, …` for `n` values.
fn placeholders(first: usize, n: usize) -> String {
    (first..first + n)
        .map(|i| format!("${i}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The job queue; get it with [`Store::jobs`].
#[derive(Debug, Clone, Copy)]
pub struct Jobs<'a> {
    store: &'a Store,
}

impl Store {
    /// The job queue.
    pub fn jobs(&self) -> Jobs<'_> {
        Jobs { store: self }
    }
}

impl Jobs<'_> {
    fn pool(&self) -> &sqlx::AnyPool {
        &self.store.inner.pool
    }

    /// The delay before retry number `attempt` (1-based): `base · 2^(attempt−1)` capped at the
    /// configured maximum, times a jitter factor in [0.5, 1).
    pub fn backoff_ms(&self, attempt: i64) -> i64 {
        let base = self.store.inner.backoff_base_ms.max(1);
        let max = self.store.inner.backoff_max_ms.max(base);
        let exp = attempt.clamp(1, 40) - 1;
        let raw = base.saturating_mul(1i64 << exp.min(40)).min(max);
        let factor: f64 = rand::rng().random_range(0.5..1.0);
        ((raw as f64) * factor).round() as i64
    }

    /// Enqueues a job. With an idempotency key that is already taken it returns the existing job
    /// (`created: false`), or [`Error::IdempotencyConflict`] when that job is of another kind.
    /// A child of a parent that already failed is failed at once.
    pub async fn enqueue(&self, new: NewJob) -> Result<Enqueued> {
        if new.max_attempts < 1 {
            return Err(Error::InvalidArgument(
                "max_attempts must be at least 1".into(),
            ));
        }
        let parent = match new.parent_id {
            Some(pid) => Some(self.get(pid).await?.ok_or(Error::NotFound {
                what: "parent job",
                id: pid.to_string(),
            })?),
            None => None,
        };
        let now = self.store.now_ms();
        let sql = format!(
            "INSERT INTO jobs (kind, environment_id, status, priority, payload, max_attempts, run_after, \
             idempotency_key, parent_id, created_at, updated_at) \
             VALUES ($1, $2, 'queued', $3, $4, $5, $6, $7, $8, $9, $9) \
             ON CONFLICT (idempotency_key) DO NOTHING RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(new.kind.as_str())
            .bind(new.environment_id)
            .bind(new.priority)
            .bind(new.payload.to_string())
            .bind(new.max_attempts)
            .bind(new.run_after.unwrap_or(now))
            .bind(new.stored_key())
            .bind(new.parent_id)
            .bind(now)
            .fetch_optional(self.pool())
            .await?;
        match row {
            Some(row) => {
                let mut job = job_from_row(&row)?;
                if let Some(p) = parent
                    && matches!(
                        p.status,
                        JobStatus::Failed | JobStatus::Dead | JobStatus::Cancelled
                    )
                {
                    self.cascade(p.id, p.status).await?;
                    job = self.get(job.id).await?.ok_or(Error::NotFound {
                        what: "job",
                        id: job.id.to_string(),
                    })?;
                }
                tracing::debug!(job_id = job.id, kind = %job.kind, "job enqueued");
                self.store.wake_workers(job.kind.as_str()).await;
                Ok(Enqueued { job, created: true })
            }
            None => {
                let sql = format!("SELECT {COLUMNS} FROM jobs WHERE idempotency_key = $1");
                let row = sqlx::query(&sql)
                    .bind(new.stored_key())
                    .fetch_one(self.pool())
                    .await?;
                let key = new.idempotency_key.unwrap_or_default();
                let job = job_from_row(&row)?;
                if job.kind != new.kind {
                    return Err(Error::IdempotencyConflict {
                        key,
                        existing_job: job.id,
                        existing_kind: job.kind.to_string(),
                    });
                }
                Ok(Enqueued {
                    job,
                    created: false,
                })
            }
        }
    }

    /// Enqueues many jobs in one transaction with one wake-up (bulk imports, benchmarks).
    /// Idempotency keys are honoured as in [`Jobs::enqueue`]; jobs with a parent go through
    /// [`Jobs::enqueue`] one by one.
    pub async fn enqueue_many(&self, batch: Vec<NewJob>) -> Result<Vec<Enqueued>> {
        if batch.iter().any(|j| j.parent_id.is_some()) {
            let mut out = Vec::with_capacity(batch.len());
            for j in batch {
                out.push(self.enqueue(j).await?);
            }
            return Ok(out);
        }
        if let Some(bad) = batch.iter().find(|j| j.max_attempts < 1) {
            return Err(Error::InvalidArgument(format!(
                "max_attempts must be at least 1, got {}",
                bad.max_attempts
            )));
        }
        let now = self.store.now_ms();
        let insert = format!(
            "INSERT INTO jobs (kind, environment_id, status, priority, payload, max_attempts, run_after, \
             idempotency_key, created_at, updated_at) VALUES ($1, $2, 'queued', $3, $4, $5, $6, $7, $8, $8) \
             ON CONFLICT (idempotency_key) DO NOTHING RETURNING {COLUMNS}"
        );
        let existing = format!("SELECT {COLUMNS} FROM jobs WHERE idempotency_key = $1");
        let mut tx = self.pool().begin().await?;
        let mut out = Vec::with_capacity(batch.len());
        for new in &batch {
            let row = sqlx::query(&insert)
                .bind(new.kind.as_str())
                .bind(new.environment_id)
                .bind(new.priority)
                .bind(new.payload.to_string())
                .bind(new.max_attempts)
                .bind(new.run_after.unwrap_or(now))
                .bind(new.stored_key())
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?;
            let (row, created) = match row {
                Some(r) => (r, true),
                None => (
                    sqlx::query(&existing)
                        .bind(new.stored_key())
                        .fetch_one(&mut *tx)
                        .await?,
                    false,
                ),
            };
            let job = job_from_row(&row)?;
            if !created && job.kind != new.kind {
                return Err(Error::IdempotencyConflict {
                    key: new.idempotency_key.clone().unwrap_or_default(),
                    existing_job: job.id,
                    existing_kind: job.kind.to_string(),
                });
            }
            out.push(Enqueued { job, created });
        }
        tx.commit().await?;
        self.store.wake_workers("").await;
        Ok(out)
    }

    /// Enqueues a pipeline: each job becomes the child of the one before it (render → train →
    /// evaluate), so each runs only after the previous succeeded and a failure fails the rest.
    /// A `parent_id` already set on the first job is kept.
    pub async fn enqueue_chain(&self, chain: Vec<NewJob>) -> Result<Vec<Enqueued>> {
        let mut out: Vec<Enqueued> = Vec::with_capacity(chain.len());
        for mut new in chain {
            if let Some(prev) = out.last() {
                new.parent_id = Some(prev.job.id);
            }
            out.push(self.enqueue(new).await?);
        }
        Ok(out)
    }

    /// One job by id.
    pub async fn get(&self, id: i64) -> Result<Option<Job>> {
        let sql = format!("SELECT {COLUMNS} FROM jobs WHERE id = $1");
        let row = sqlx::query(&sql)
            .bind(id)
            .fetch_optional(self.pool())
            .await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// One job by id, or [`Error::NotFound`].
    pub async fn require(&self, id: i64) -> Result<Job> {
        self.get(id).await?.ok_or(Error::NotFound {
            what: "job",
            id: id.to_string(),
        })
    }

    /// Claims the most urgent runnable job of one of `kinds` (highest priority, then oldest
    /// `run_after`, then lowest id) for `worker_id`, leasing it for `lease`. Runnable: queued,
    /// `run_after` passed, and no parent or a parent that succeeded. A job whose stored payload
    /// is not JSON is failed permanently on the way and never handed out.
    pub async fn claim(
        &self,
        worker_id: &str,
        kinds: &[JobKind],
        lease: Duration,
    ) -> Result<Option<Claimed>> {
        if kinds.is_empty() {
            return Ok(None);
        }
        let lock = match self.store.backend() {
            Backend::Postgres => "FOR UPDATE OF j SKIP LOCKED",
            // SQLite runs one writer at a time: the UPDATE's sub-select and its write are atomic.
            Backend::Sqlite => "",
        };
        let sql = format!(
            "UPDATE jobs SET status = 'running', lease_owner = $1, lease_expires_at = $2, heartbeat_at = $3, \
             attempts = attempts + 1, started_at = COALESCE(started_at, $3), updated_at = $3, \
             progress = 0, progress_message = NULL, cancel_requested = 0 \
             WHERE status = 'queued' AND id = (SELECT j.id FROM jobs j WHERE j.status = 'queued' \
             AND j.run_after <= $3 AND j.kind IN ({kinds}) AND NOT EXISTS \
             (SELECT 1 FROM jobs p WHERE p.id = j.parent_id AND p.status <> 'succeeded') \
             ORDER BY j.priority DESC, j.run_after, j.id LIMIT 1 {lock}) RETURNING {COLUMNS}",
            kinds = placeholders(4, kinds.len()),
        );
        loop {
            let now = self.store.now_ms();
            let expires_at = now.saturating_add(lease_ms(lease));
            let mut q = sqlx::query(&sql).bind(worker_id).bind(expires_at).bind(now);
            for k in kinds {
                q = q.bind(k.as_str());
            }
            let Some(row) = q.fetch_optional(self.pool()).await? else {
                return Ok(None);
            };
            match decode_row(&row)? {
                Decoded::Job(job) => {
                    let job = *job;
                    let lease = Lease {
                        job_id: job.id,
                        worker_id: worker_id.to_owned(),
                        attempt: job.attempts,
                        expires_at,
                    };
                    tracing::debug!(job_id = job.id, kind = %job.kind, worker_id, attempt = job.attempts, "job claimed");
                    return Ok(Some(Claimed { job, lease }));
                }
                Decoded::BadPayload { id, error } => {
                    tracing::warn!(job_id = id, error = %error, "job payload is not json, failing it");
                    let attempt: i64 = row.try_get("attempts")?;
                    sqlx::query(
                        "UPDATE jobs SET status = 'failed', error = $1, lease_expires_at = NULL, \
                         finished_at = $2, updated_at = $2 WHERE id = $3",
                    )
                    .bind(error_json(
                        &format!("malformed payload JSON: {error}"),
                        attempt,
                        false,
                    ))
                    .bind(now)
                    .bind(id)
                    .execute(self.pool())
                    .await?;
                    self.cascade(id, JobStatus::Failed).await?;
                }
            }
        }
    }

    /// Renews the lease for `extend` from now and records progress (clamped to 0–1) and a
    /// message. Answers [`Heartbeat::Cancelled`] when a cancel was asked (the job is then
    /// `cancelled`), or [`Error::LeaseLost`] when the lease is no longer this worker's.
    pub async fn heartbeat(
        &self,
        lease: &Lease,
        progress: f64,
        message: Option<&str>,
        extend: Duration,
    ) -> Result<Heartbeat> {
        let progress = if progress.is_finite() {
            progress.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let now = self.store.now_ms();
        let expires_at = now.saturating_add(lease_ms(extend));
        let row = sqlx::query(
            "UPDATE jobs SET heartbeat_at = $1, lease_expires_at = $2, progress = $3, progress_message = $4, \
             updated_at = $1 WHERE id = $5 AND status = 'running' AND lease_owner = $6 AND attempts = $7 \
             RETURNING cancel_requested",
        )
        .bind(now)
        .bind(expires_at)
        .bind(progress)
        .bind(message)
        .bind(lease.job_id)
        .bind(&lease.worker_id)
        .bind(lease.attempt)
        .fetch_optional(self.pool())
        .await?;
        let Some(row) = row else {
            return Err(self.lease_lost(lease));
        };
        if row.try_get::<i64, _>("cancel_requested")? == 0 {
            return Ok(Heartbeat::Continue { expires_at });
        }
        let done = sqlx::query(
            "UPDATE jobs SET status = 'cancelled', lease_expires_at = NULL, finished_at = $1, updated_at = $1, \
             error = $2 WHERE id = $3 AND status = 'running' AND lease_owner = $4 AND attempts = $5",
        )
        .bind(now)
        .bind(error_json("cancelled while running", lease.attempt, false))
        .bind(lease.job_id)
        .bind(&lease.worker_id)
        .bind(lease.attempt)
        .execute(self.pool())
        .await?;
        if done.rows_affected() == 0 {
            return Err(self.lease_lost(lease));
        }
        self.cascade(lease.job_id, JobStatus::Cancelled).await?;
        tracing::info!(job_id = lease.job_id, worker_id = %lease.worker_id, "running job cancelled at heartbeat");
        Ok(Heartbeat::Cancelled)
    }

    fn lease_lost(&self, lease: &Lease) -> Error {
        Error::LeaseLost {
            job_id: lease.job_id,
            worker_id: lease.worker_id.clone(),
        }
    }

    /// Marks the job `succeeded` with `result`. Safe to repeat after a lost reply: when the job
    /// already succeeded under this very lease, the stored job is returned.
    pub async fn complete(&self, lease: &Lease, result: &Value) -> Result<Job> {
        let now = self.store.now_ms();
        let sql = format!(
            "UPDATE jobs SET status = 'succeeded', result = $1, progress = 1, lease_expires_at = NULL, \
             finished_at = $2, updated_at = $2 WHERE id = $3 AND status = 'running' AND lease_owner = $4 \
             AND attempts = $5 RETURNING {COLUMNS}, \
             (SELECT COUNT(*) FROM jobs c WHERE c.parent_id = jobs.id AND c.status = 'queued') AS waiting_children"
        );
        let row = sqlx::query(&sql)
            .bind(result.to_string())
            .bind(now)
            .bind(lease.job_id)
            .bind(&lease.worker_id)
            .bind(lease.attempt)
            .fetch_optional(self.pool())
            .await?;
        match row {
            Some(row) => {
                let job = job_from_row(&row)?;
                tracing::debug!(job_id = job.id, worker_id = %lease.worker_id, "job succeeded");
                if row.try_get::<i64, _>("waiting_children")? > 0 {
                    // Children waiting on this job are now runnable.
                    self.store.wake_workers(job.kind.as_str()).await;
                }
                Ok(job)
            }
            None => match self.get(lease.job_id).await? {
                Some(job)
                    if job.status == JobStatus::Succeeded
                        && job.lease_owner.as_deref() == Some(&lease.worker_id)
                        && job.attempts == lease.attempt =>
                {
                    Ok(job)
                }
                _ => Err(self.lease_lost(lease)),
            },
        }
    }

    /// Records a failure of the current attempt. [`Failure::Retryable`]: queued again after
    /// [`Jobs::backoff_ms`] while attempts remain, else `dead`. [`Failure::Permanent`]: `failed`.
    /// A job whose cancel is pending ends `cancelled` instead. A job that ends here fails (or
    /// cancels) its queued descendants.
    pub async fn fail(&self, lease: &Lease, message: &str, failure: Failure) -> Result<Job> {
        let now = self.store.now_ms();
        let retryable = i64::from(failure == Failure::Retryable);
        let retry_at = now.saturating_add(self.backoff_ms(lease.attempt));
        let sql = format!(
            "UPDATE jobs SET \
             status = CASE WHEN cancel_requested = 1 THEN 'cancelled' \
                 WHEN $1 = 1 AND attempts < max_attempts THEN 'queued' WHEN $1 = 1 THEN 'dead' ELSE 'failed' END, \
             run_after = CASE WHEN cancel_requested = 0 AND $1 = 1 AND attempts < max_attempts THEN $2 ELSE run_after END, \
             finished_at = CASE WHEN cancel_requested = 0 AND $1 = 1 AND attempts < max_attempts THEN NULL ELSE $3 END, \
             error = $4, lease_expires_at = NULL, updated_at = $3 \
             WHERE id = $5 AND status = 'running' AND lease_owner = $6 AND attempts = $7 RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(retryable)
            .bind(retry_at)
            .bind(now)
            .bind(error_json(
                message,
                lease.attempt,
                failure == Failure::Retryable,
            ))
            .bind(lease.job_id)
            .bind(&lease.worker_id)
            .bind(lease.attempt)
            .fetch_optional(self.pool())
            .await?;
        let Some(row) = row else {
            return Err(self.lease_lost(lease));
        };
        let job = job_from_row(&row)?;
        tracing::info!(job_id = job.id, attempt = lease.attempt, status = %job.status, error = message, "job attempt failed");
        if job.status.is_terminal() {
            self.cascade(job.id, job.status).await?;
        }
        Ok(job)
    }

    /// Gives a claimed job back without counting the attempt (a worker shutting down): queued,
    /// runnable at once (or `cancelled` when a cancel is pending).
    pub async fn release(&self, lease: &Lease) -> Result<Job> {
        let now = self.store.now_ms();
        let sql = format!(
            "UPDATE jobs SET status = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'queued' END, \
             finished_at = CASE WHEN cancel_requested = 1 THEN $1 ELSE NULL END, \
             attempts = attempts - 1, lease_expires_at = NULL, run_after = $1, \
             updated_at = $1 WHERE id = $2 AND status = 'running' AND lease_owner = $3 AND attempts = $4 \
             RETURNING {COLUMNS}"
        );
        let row = sqlx::query(&sql)
            .bind(now)
            .bind(lease.job_id)
            .bind(&lease.worker_id)
            .bind(lease.attempt)
            .fetch_optional(self.pool())
            .await?;
        let Some(row) = row else {
            return Err(self.lease_lost(lease));
        };
        let job = job_from_row(&row)?;
        if job.status == JobStatus::Cancelled {
            self.cascade(job.id, JobStatus::Cancelled).await?;
        }
        tracing::info!(job_id = job.id, worker_id = %lease.worker_id, status = %job.status, "job released");
        self.store.wake_workers(job.kind.as_str()).await;
        Ok(job)
    }

    /// Cancels a job: a queued one (and its queued descendants) at once; a running one is
    /// flagged and its worker stops at its next heartbeat. A finished job is left as it is.
    /// Answers the job as it now stands.
    pub async fn cancel(&self, id: i64) -> Result<Job> {
        let now = self.store.now_ms();
        let queued = sqlx::query(
            "UPDATE jobs SET status = 'cancelled', finished_at = $1, updated_at = $1, error = $2 \
             WHERE id = $3 AND status = 'queued'",
        )
        .bind(now)
        .bind(error_json("cancelled", 0, false))
        .bind(id)
        .execute(self.pool())
        .await?;
        if queued.rows_affected() == 1 {
            self.cascade(id, JobStatus::Cancelled).await?;
        } else {
            sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_at = $1 WHERE id = $2 AND status = 'running'")
                .bind(now)
                .bind(id)
                .execute(self.pool())
                .await?;
        }
        self.require(id).await
    }

    /// Puts the queued descendants of a job that ended without success into `failed` (or
    /// `cancelled` when the ancestor was cancelled).
    async fn cascade(&self, ancestor: i64, ancestor_status: JobStatus) -> Result<u64> {
        let (status, msg) = match ancestor_status {
            JobStatus::Cancelled => ("cancelled", format!("parent job {ancestor} was cancelled")),
            other => ("failed", format!("parent job {ancestor} ended {other}")),
        };
        let now = self.store.now_ms();
        let r = sqlx::query(
            "UPDATE jobs SET status = $1, error = $2, finished_at = $3, updated_at = $3 \
             WHERE status = 'queued' AND id IN (WITH RECURSIVE d(id) AS \
             (SELECT id FROM jobs WHERE parent_id = $4 UNION SELECT c.id FROM jobs c JOIN d ON c.parent_id = d.id) \
             SELECT id FROM d)",
        )
        .bind(status)
        .bind(error_json(&msg, 0, false))
        .bind(now)
        .bind(ancestor)
        .execute(self.pool())
        .await?;
        Ok(r.rows_affected())
    }

    /// Reclaims running jobs whose lease has expired (their worker died or hung): queued again
    /// while attempts remain, `dead` after the last one, `cancelled` when a cancel was pending.
    /// Answers how many jobs were reclaimed.
    pub async fn reclaim_expired(&self) -> Result<u64> {
        let now = self.store.now_ms();
        let rows = sqlx::query(
            "UPDATE jobs SET \
             status = CASE WHEN cancel_requested = 1 THEN 'cancelled' WHEN attempts < max_attempts THEN 'queued' ELSE 'dead' END, \
             finished_at = CASE WHEN cancel_requested = 0 AND attempts < max_attempts THEN NULL ELSE $1 END, \
             run_after = $1, lease_expires_at = NULL, updated_at = $1, error = $2 \
             WHERE status = 'running' AND lease_expires_at < $1 RETURNING id, status, lease_owner",
        )
        .bind(now)
        .bind(serde_json::json!({"message": "lease expired (worker died or hung)", "retryable": true}).to_string())
        .fetch_all(self.pool())
        .await?;
        let mut requeued = false;
        for row in &rows {
            let id: i64 = row.try_get("id")?;
            let status: JobStatus = row.try_get::<String, _>("status")?.parse()?;
            let owner: Option<String> = row.try_get("lease_owner")?;
            tracing::warn!(job_id = id, previous_owner = owner.as_deref().unwrap_or(""), status = %status, "expired lease reclaimed");
            if status == JobStatus::Queued {
                requeued = true;
            } else {
                self.cascade(id, status).await?;
            }
        }
        if requeued {
            self.store.wake_workers("").await;
        }
        Ok(rows.len() as u64)
    }

    /// Jobs matching `filter`, newest first.
    pub async fn list(&self, filter: &JobFilter) -> Result<Vec<Job>> {
        let mut conds: Vec<String> = Vec::new();
        let mut n = 0usize;
        let mut next = || {
            n += 1;
            format!("${n}")
        };
        if filter.status.is_some() {
            conds.push(format!("status = {}", next()));
        }
        if filter.kind.is_some() {
            conds.push(format!("kind = {}", next()));
        }
        if filter.environment_id.is_some() {
            conds.push(format!("environment_id = {}", next()));
        }
        if filter.parent_id.is_some() {
            conds.push(format!("parent_id = {}", next()));
        }
        if filter.before_id.is_some() {
            conds.push(format!("id < {}", next()));
        }
        let limit = i64::from(filter.limit.unwrap_or(100).clamp(1, 1000));
        let sql = format!(
            "SELECT {COLUMNS} FROM jobs {where_} ORDER BY id DESC LIMIT {limit}",
            where_ = if conds.is_empty() {
                String::new()
            } else {
                format!("WHERE {}", conds.join(" AND "))
            }
        );
        let mut q = sqlx::query(&sql);
        if let Some(s) = filter.status {
            q = q.bind(s.as_str());
        }
        if let Some(k) = filter.kind {
            q = q.bind(k.as_str());
        }
        if let Some(e) = filter.environment_id {
            q = q.bind(e);
        }
        if let Some(p) = filter.parent_id {
            q = q.bind(p);
        }
        if let Some(b) = filter.before_id {
            q = q.bind(b);
        }
        let rows = q.fetch_all(self.pool()).await?;
        rows.iter().map(job_from_row).collect()
    }

    /// Jobs that ended after the watermark `(finished_at, id)` (exclusive), in the order they
    /// ended, at most `limit` (1–1000). Pass the last row's `(finished_at, id)` to read on; a job
    /// retried after a failure counts again when it ends again.
    pub async fn finished_after(
        &self,
        finished_at: i64,
        id: i64,
        limit: u32,
    ) -> Result<Vec<FinishedJob>> {
        let limit = i64::from(limit.clamp(1, 1000));
        let rows = sqlx::query(&format!(
            "SELECT id, kind, status, started_at, finished_at FROM jobs \
             WHERE finished_at IS NOT NULL AND status IN ('succeeded', 'failed', 'cancelled', 'dead') \
             AND (finished_at > $1 OR (finished_at = $1 AND id > $2)) \
             ORDER BY finished_at, id LIMIT {limit}"
        ))
        .bind(finished_at)
        .bind(id)
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|row| {
                let kind: String = row.try_get("kind")?;
                Ok(FinishedJob {
                    id: row.try_get("id")?,
                    kind: kind.parse().map_err(|_| Error::UnknownValue {
                        what: "job kind",
                        value: kind,
                    })?,
                    status: row.try_get::<String, _>("status")?.parse()?,
                    started_at: row.try_get("started_at")?,
                    finished_at: row.try_get("finished_at")?,
                })
            })
            .collect()
    }

    /// Counts by kind and status, over all jobs or one environment's.
    pub async fn counts(&self, environment_id: Option<i64>) -> Result<JobCounts> {
        let rows = match environment_id {
            Some(env) => {
                sqlx::query("SELECT kind, status, COUNT(*) AS n FROM jobs WHERE environment_id = $1 GROUP BY kind, status")
                    .bind(env)
                    .fetch_all(self.pool())
                    .await?
            }
            None => {
                sqlx::query("SELECT kind, status, COUNT(*) AS n FROM jobs GROUP BY kind, status")
                    .fetch_all(self.pool())
                    .await?
            }
        };
        let mut out = JobCounts::default();
        for row in rows {
            let kind: String = row.try_get("kind")?;
            let kind = kind.parse().map_err(|_| Error::UnknownValue {
                what: "job kind",
                value: kind,
            })?;
            let status: JobStatus = row.try_get::<String, _>("status")?.parse()?;
            out.rows.push((kind, status, row.try_get::<i64, _>("n")?));
        }
        out.rows.sort();
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_and_statuses_round_trip_through_text() {
        for k in JobKind::ALL {
            assert_eq!(k.as_str().parse::<JobKind>().unwrap(), k);
            assert_eq!(
                serde_json::to_value(k).unwrap(),
                Value::String(k.to_string())
            );
        }
        for s in JobStatus::ALL {
            assert_eq!(s.as_str().parse::<JobStatus>().unwrap(), s);
        }
        assert!(matches!(
            "Train".parse::<JobKind>(),
            Err(Error::UnknownJobKind(_))
        ));
        assert_eq!(
            JobStatus::ALL.iter().filter(|s| s.is_terminal()).count(),
            4,
            "succeeded, failed, cancelled, dead"
        );
    }

    #[test]
    fn placeholders_are_numbered_from_the_first() {
        assert_eq!(placeholders(4, 3), "$4, $5, $6");
        assert_eq!(placeholders(1, 1), "$1");
    }
}
