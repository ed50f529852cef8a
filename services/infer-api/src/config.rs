//! The service's typed configuration, filled from flags and their `SQUEEZEPOSE_*` environment
//! twins (clap), or built in code by tests and by `squeezepose serve`.

use std::fmt;
use std::time::Duration;

use squeezepose_model::{EngineKind, EngineOptions};

/// A database URL that may hold a password: `Debug` and `Display` print it redacted.
#[derive(Clone, PartialEq, Eq)]
pub struct DatabaseUrl(String);

impl DatabaseUrl {
    /// Wraps a URL.
    pub fn new(url: impl Into<String>) -> Self {
        Self(url.into())
    }

    /// The URL itself, for connecting only.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for DatabaseUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", squeezepose_store::redact_url(&self.0))
    }
}

impl fmt::Display for DatabaseUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&squeezepose_store::redact_url(&self.0))
    }
}

impl std::str::FromStr for DatabaseUrl {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Self(s.to_owned()))
    }
}

fn parse_duration_ms(s: &str) -> Result<Duration, String> {
    s.parse::<u64>()
        .map(Duration::from_millis)
        .map_err(|_| format!("expected milliseconds, got {s:?}"))
}

fn parse_engine(s: &str) -> Result<EngineKind, String> {
    EngineKind::parse(s).ok_or_else(|| format!("unknown engine {s:?} (tract, ort, auto)"))
}

fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Configuration of the inference API (the addresses to listen on are not part of it: the caller
/// binds the listeners, see [`crate::run`]).
#[derive(Debug, Clone, clap::Args)]
pub struct Config {
    /// Database URL (sqlite://FILE or postgres://…).
    #[arg(long, env = "SQUEEZEPOSE_DATABASE_URL", default_value = squeezepose_store::DEFAULT_DATABASE_URL)]
    pub database_url: DatabaseUrl,
    /// Blob store URL (file://DIR or s3://BUCKET?endpoint=…).
    #[arg(long, env = "SQUEEZEPOSE_STORAGE", default_value = squeezepose_store::DEFAULT_STORAGE_URL)]
    pub storage: String,
    /// Blocking workers that decode and run inference (default: one per core).
    #[arg(long = "infer-workers", env = "SQUEEZEPOSE_INFER_WORKERS", default_value_t = default_workers())]
    pub workers: usize,
    /// Localize requests admitted at once (running or waiting for a worker); more are shed with
    /// 503 and Retry-After. 0 means four per worker.
    #[arg(long, env = "SQUEEZEPOSE_MAX_IN_FLIGHT", default_value_t = 0)]
    pub max_in_flight: usize,
    /// Largest request body, bytes.
    #[arg(long, env = "SQUEEZEPOSE_MAX_BODY_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Largest upload (dataset archive or scene mesh), bytes.
    #[arg(long, env = "SQUEEZEPOSE_MAX_UPLOAD_BYTES", default_value_t = 4 * 1024 * 1024 * 1024)]
    pub max_upload_bytes: usize,
    /// Time limit of an upload and its import, milliseconds.
    #[arg(long = "upload-timeout-ms", env = "SQUEEZEPOSE_UPLOAD_TIMEOUT_MS", default_value = "900000", value_parser = parse_duration_ms)]
    pub upload_timeout: Duration,
    /// Largest image, pixels (from the header, before decoding; at most 2^26 = 67 megapixels).
    #[arg(long, env = "SQUEEZEPOSE_MAX_PIXELS", default_value_t = squeezepose_model::preprocess::MAX_PIXELS)]
    pub max_pixels: u64,
    /// Time limit of one request, milliseconds.
    #[arg(long = "request-timeout-ms", env = "SQUEEZEPOSE_REQUEST_TIMEOUT_MS", default_value = "30000", value_parser = parse_duration_ms)]
    pub request_timeout: Duration,
    /// Time a client has to send a request's headers (from the connection's start, or from the
    /// end of the previous response), milliseconds; a slower client is disconnected.
    #[arg(long = "header-read-timeout-ms", env = "SQUEEZEPOSE_HEADER_READ_TIMEOUT_MS", default_value = "10000", value_parser = parse_duration_ms)]
    pub header_read_timeout: Duration,
    /// A connection with no request in flight that sends and receives nothing for this long is
    /// closed, milliseconds.
    #[arg(long = "idle-timeout-ms", env = "SQUEEZEPOSE_IDLE_TIMEOUT_MS", default_value = "60000", value_parser = parse_duration_ms)]
    pub idle_timeout: Duration,
    /// HTTP connections served at once; further ones wait in the listen backlog until one closes.
    #[arg(long, env = "SQUEEZEPOSE_MAX_CONNECTIONS", default_value_t = 4096)]
    pub max_connections: usize,
    /// How often the registry looks for activations made by other replicas, milliseconds.
    #[arg(long = "model-poll-ms", env = "SQUEEZEPOSE_MODEL_POLL_MS", default_value = "2000", value_parser = parse_duration_ms)]
    pub model_poll_interval: Duration,
    /// Inference engine: auto (onnxruntime when its library is found and loads: ORT_DYLIB_PATH,
    /// beside the executable, /usr/lib/squeezepose, the system's library folders, or Python's
    /// onnxruntime package; else tract), ort or tract. The choice is logged at start and reported
    /// by /readyz and /metrics.
    #[arg(long, env = "SQUEEZEPOSE_ENGINE", default_value = "auto", value_parser = parse_engine)]
    pub engine: EngineKind,
    /// Path of libonnxruntime.so for the ort and auto engines.
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_library: Option<std::path::PathBuf>,
    /// On SIGTERM, how long to go on serving while /readyz answers 503, so that load balancers
    /// stop sending requests before the listener closes (then the requests in flight finish),
    /// milliseconds. Kubernetes: a few seconds, within terminationGracePeriodSeconds.
    #[arg(long = "shutdown-delay-ms", env = "SQUEEZEPOSE_SHUTDOWN_DELAY_MS", default_value = "0", value_parser = parse_duration_ms)]
    pub shutdown_delay: Duration,
    /// Run the database migrations at start. Without it a replica waits (logging) until
    /// `squeezepose migrate` has run them, so that replicas never race to migrate (`serve`, the
    /// single-node command, always runs them).
    #[arg(long, env = "SQUEEZEPOSE_MIGRATE")]
    pub migrate: bool,
}

impl Config {
    /// The defaults with the given database and storage URLs.
    pub fn new(database_url: impl Into<String>, storage: impl Into<String>) -> Self {
        Self {
            database_url: DatabaseUrl::new(database_url),
            storage: storage.into(),
            workers: default_workers(),
            max_in_flight: 0,
            max_body_bytes: 64 * 1024 * 1024,
            max_upload_bytes: 4 * 1024 * 1024 * 1024,
            upload_timeout: Duration::from_secs(900),
            max_pixels: squeezepose_model::preprocess::MAX_PIXELS,
            request_timeout: Duration::from_secs(30),
            header_read_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            max_connections: 4096,
            model_poll_interval: Duration::from_secs(2),
            engine: EngineKind::Auto,
            ort_library: None,
            migrate: false,
            shutdown_delay: Duration::ZERO,
        }
    }

    /// Requests admitted at once ([`Config::max_in_flight`], or four per worker when 0).
    pub fn effective_max_in_flight(&self) -> usize {
        if self.max_in_flight == 0 {
            4 * self.workers.max(1)
        } else {
            self.max_in_flight
        }
    }

    /// The engine options of every loaded model: one intra-op thread, one run state per worker.
    pub fn engine_options(&self) -> EngineOptions {
        EngineOptions {
            kind: self.engine,
            threads: 1,
            workers: self.workers.max(1),
            ort_library: self.ort_library.clone(),
        }
    }
}

/// The two addresses a server listens on: the flags `squeezepose serve`, `squeezepose demo` and
/// `squeezepose-infer-api` share.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct ListenAddrs {
    /// HTTP address (port 0: any free port, printed on start).
    #[arg(long, env = "SQUEEZEPOSE_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: std::net::SocketAddr,
    /// gRPC address (port 0: any free port, printed on start).
    #[arg(
        long,
        env = "SQUEEZEPOSE_GRPC_LISTEN",
        default_value = "127.0.0.1:50051"
    )]
    pub grpc_listen: std::net::SocketAddr,
}

impl Default for ListenAddrs {
    fn default() -> Self {
        Self {
            listen: std::net::SocketAddr::from(([127, 0, 0, 1], 8080)),
            grpc_listen: std::net::SocketAddr::from(([127, 0, 0, 1], 50051)),
        }
    }
}

impl ListenAddrs {
    /// Binds both addresses: `(http, grpc)`; an error names the address that could not be bound.
    pub async fn bind(&self) -> anyhow::Result<(tokio::net::TcpListener, tokio::net::TcpListener)> {
        use anyhow::Context;
        let bind = |addr: std::net::SocketAddr| async move {
            tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding {addr}"))
        };
        Ok((bind(self.listen).await?, bind(self.grpc_listen).await?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn debug_output_redacts_the_database_password() {
        let c = Config::new("postgres://app:s3cret@db:5432/sp", "file:///tmp/b");
        let printed = format!("{c:?}");
        assert!(!printed.contains("s3cret"), "{printed}");
        assert_eq!(c.database_url.expose(), "postgres://app:s3cret@db:5432/sp");
    }

    #[test]
    fn zero_in_flight_means_four_per_worker() {
        let mut c = Config::new("sqlite://x.db", "file:///tmp/b");
        c.workers = 3;
        assert_eq!(c.effective_max_in_flight(), 12);
        c.max_in_flight = 5;
        assert_eq!(c.effective_max_in_flight(), 5);
    }
}
