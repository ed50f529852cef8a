//! `squeezepose-store`: what the API and the workers share.
//!
//! - [`Store`]: metadata in SQLite (embedded default) or PostgreSQL (scale-out) through one sqlx
//!   [`AnyPool`](sqlx::AnyPool) chosen from the URL; migrations from `migrations/sqlite` or
//!   `migrations/postgres` run at start-up (safe when several processes start at once).
//! - Repositories: [`Store::environments`], [`Store::images`], [`Store::scenes`],
//!   [`Store::models`], [`Store::api_keys`], [`Store::audit_log`] and the job queue
//!   [`Store::jobs`].
//! - [`worker::Worker`]: `run_once(kinds, handler) -> Outcome` and a loop around it that heartbeats
//!   while the handler runs and finishes or releases its job on shutdown.
//! - [`blobs::BlobStore`]: SHA-256 content-addressed, atomic, streaming blobs through
//!   `object_store` (`file://DIR` or `s3://BUCKET?endpoint=…`).
//!
//! Conventions (DESIGN §7): times are epoch milliseconds ([`Clock`]), ids are 64-bit integers,
//! JSON is stored as TEXT, and the SQL is portable with `$1`-style placeholders (which SQLite also
//! accepts); per-backend strings appear only where the dialects differ (the claim query). Poses,
//! cameras and geodetic origins are typed in the records (`squeezepose-geom` types, parsed once
//! as a row is read); a stored one that does not parse is [`Error::StoredValue`], never skipped.
//!
//! ```no_run
//! # async fn demo() -> squeezepose_store::Result<()> {
//! use squeezepose_store::{Store, jobs::{JobKind, NewJob}};
//! let store = Store::connect("sqlite://squeezepose-data/squeezepose.db").await?;
//! let job = store.jobs().enqueue(NewJob::new(JobKind::Train, serde_json::json!({"epochs": 10}))).await?;
//! # Ok(()) }
//! ```

//! ## Tests
//!
//! `cargo test -p squeezepose-store` runs the conformance suite on SQLite always, and on
//! PostgreSQL when `SQUEEZEPOSE_TEST_POSTGRES=postgres://postgres@127.0.0.1:5432/postgres` names a
//! server (each test creates and drops its own database; without the variable those tests print
//! a `*** SKIP` line). The S3 blob test starts `moto_server` (install it with
//! `bash crates/store/tests/setup_moto.sh`) on a free loopback port and skips loudly without it,
//! or fails when `SQUEEZEPOSE_REQUIRE_S3=1`. The harness those tests use is [`testsuite`] (feature
//! `testsuite`), which the other crates' tests use too.

pub mod audit;
pub mod blobs;
mod clock;
mod db;
pub mod environments;
mod error;
pub mod images;
pub mod jobs;
pub mod keys;
pub mod models;
pub mod scenes;
pub mod staging;
#[cfg(feature = "testsuite")]
pub mod testsuite;
mod util;
pub mod worker;

pub use clock::{Clock, ManualClock, SystemClock};

/// The embedded default database (DESIGN §7).
pub const DEFAULT_DATABASE_URL: &str = "sqlite://squeezepose-data/squeezepose.db";
/// The default blob store: a local directory (DESIGN §7).
pub const DEFAULT_STORAGE_URL: &str = "file://squeezepose-data/blobs";
pub use db::{Backend, ConnectRetry, Migrations, ModelNotice, Store, StoreConfig, redact_url};
pub use error::{Error, Result};
