//! The store's error type.

/// Everything that can go wrong in the store, the queue or the blob store.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The database URL names no backend this crate supports.
    #[error("unsupported database url {0:?}: expected sqlite://… or postgres://…")]
    UnsupportedUrl(String),
    /// The storage URL names no blob store this crate supports, or is malformed.
    #[error("invalid storage url {url:?}: {reason}")]
    InvalidStorageUrl {
        /// The URL as given.
        url: String,
        /// Why it was rejected.
        reason: String,
    },
    /// A job kind that the queue does not know.
    #[error("unknown job kind {0:?}: expected one of render, train, evaluate, retrain")]
    UnknownJobKind(String),
    /// A value of an enumerated column that this version does not know (a newer schema wrote it).
    #[error("unknown {what} {value:?}")]
    UnknownValue {
        /// Which enumeration.
        what: &'static str,
        /// The value found.
        value: String,
    },
    /// A job payload that is not valid JSON.
    #[error("malformed job payload: {0}")]
    InvalidPayload(String),
    /// Some other argument was out of range or inconsistent.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// An idempotency key was reused for a different kind of job.
    #[error("idempotency key {key:?} already names job {existing_job} of kind {existing_kind}")]
    IdempotencyConflict {
        /// The reused key.
        key: String,
        /// The job that already holds it.
        existing_job: i64,
        /// That job's kind.
        existing_kind: String,
    },
    /// A row that was looked up by id or name does not exist.
    #[error("{what} {id} not found")]
    NotFound {
        /// What was looked up ("job", "environment", …).
        what: &'static str,
        /// The id or name.
        id: String,
    },
    /// A unique name or key is already taken.
    #[error("{what} {value:?} already exists")]
    AlreadyExists {
        /// What kind of row.
        what: &'static str,
        /// The clashing value.
        value: String,
    },
    /// The worker no longer holds the job's lease (it expired and the job was reclaimed, the job
    /// was cancelled, or it finished elsewhere): its result must be dropped.
    #[error("lease on job {job_id} lost by worker {worker_id}")]
    LeaseLost {
        /// The job.
        job_id: i64,
        /// The worker that thought it held it.
        worker_id: String,
    },
    /// A JSON column could not be read or written.
    #[error("json column {column}: {source}")]
    Json {
        /// Which column.
        column: &'static str,
        /// The serde error.
        #[source]
        source: serde_json::Error,
    },
    /// A stored value (a pose, camera or geodetic origin column) that does not parse as its
    /// type: the row was written by something other than this store, or damaged. Never skipped.
    #[error("{table} {row}: stored {column} does not parse: {source}")]
    StoredValue {
        /// Which kind of row ("image", "environment").
        table: &'static str,
        /// The row: its id and name.
        row: String,
        /// Which column.
        column: &'static str,
        /// The serde error.
        #[source]
        source: serde_json::Error,
    },
    /// Connecting to the database took longer than the configured timeout.
    #[error("timed out connecting to the database after {0:?}")]
    ConnectTimeout(std::time::Duration),
    /// The database failed.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying migrations failed.
    #[error("migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),

    /// The database lacks migrations this build needs (a store opened with
    /// [`crate::Migrations::Require`]); retried at start-up, so a replica waits for the migration.
    #[error(
        "the database schema lacks migrations {0:?}: run `squeezepose migrate --database-url URL` \
         (or start with --migrate)"
    )]
    SchemaBehind(Vec<i64>),
    /// The blob store failed.
    #[error("blob store error: {0}")]
    Blob(#[from] object_store::Error),
    /// Local I/O failed (reading an upload, creating a directory).
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
}

impl Error {
    /// Whether the error is a transient infrastructure failure (connection refused or dropped,
    /// pool timeout, busy database) that a retry may cure, as opposed to a logic error.
    pub fn is_transient(&self) -> bool {
        match self {
            Error::Database(e) => is_transient_sqlx(e),
            Error::Migrate(sqlx::migrate::MigrateError::Execute(e)) => is_transient_sqlx(e),
            Error::Blob(_) | Error::Io(_) | Error::ConnectTimeout(_) | Error::SchemaBehind(_) => {
                true
            }
            _ => false,
        }
    }
}

fn is_transient_sqlx(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed
        | sqlx::Error::Protocol(_) => true,
        sqlx::Error::Database(db) => {
            let code = db.code().map(|c| c.into_owned()).unwrap_or_default();
            // SQLite: 5 SQLITE_BUSY, 6 SQLITE_LOCKED (and extended codes of those); PostgreSQL
            // class 08 (connection exception), 57P01..57P03 (admin shutdown, crash, cannot
            // connect now), 40001 / 40P01 (serialization failure, deadlock).
            if code.len() == 5 {
                code.starts_with("08")
                    || code.starts_with("57P")
                    || code == "40001"
                    || code == "40P01"
                    || code == "3D000" // database does not exist (yet)
                    || code == "53300" // too many connections
            } else {
                // SQLite result codes: the primary code is the low byte of an extended one.
                code.parse::<u32>().is_ok_and(|c| matches!(c & 0xff, 5 | 6)) // SQLITE_BUSY, SQLITE_LOCKED
            }
        }
        _ => false,
    }
}

/// The store's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
