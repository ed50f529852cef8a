//! `squeezepose-infer-api`: the inference API of squeezepose (DESIGN §8).
//!
//! - HTTP on axum ([`http::router`]): `POST /v1/environments/{env}/localize` (body `image/jpeg`
//!   or `image/png`, `Authorization: Bearer <key>`), `/healthz`, `/readyz`, Prometheus `/metrics`,
//!   OpenAPI 3 at `/openapi.json` and a self-contained docs page at `/docs`.
//! - Operator endpoints: environments ([`manage`]) and model versions ([`models`]); dataset
//!   archives, posed images and the scene mesh ([`data`]); render, train, evaluate and retrain jobs
//!   ([`jobs`], run by `services/render-worker` and `services/trainer-worker`); localization
//!   ([`localize`]) and operations ([`ops`]). Each feature module declares its routes once, with
//!   their documentation, in one `OpenApiRouter`; [`openapi::routes`] merges them and
//!   [`http::router`] adds the layers. Handlers share [`state::AppState`] (and its `FromRef`
//!   parts) and the extractors of [`extract`]; none imports the router.
//! - gRPC on tonic ([`grpc::GrpcLocalizer`]): `squeezepose.v1.Localizer` (`Localize`,
//!   `LocalizeStream`), `grpc.health.v1.Health` and reflection.
//! - Both are thin adapters over one trait, [`service::PoseService`], implemented by
//!   [`service::InferService`] over the store, the [`registry::ModelRegistry`] (the active model of
//!   each environment, swapped atomically) and a bounded pool of blocking workers.
//! - Errors: one [`error::ErrorCode`] maps to the HTTP status and the gRPC code; bodies are
//!   `{"error":{"code","message"}}` and never carry internals.
//!
//! Run it with `squeezepose-infer-api --listen 127.0.0.1:8080 --grpc-listen 127.0.0.1:50051
//! --database-url sqlite://squeezepose-data/squeezepose.db --storage file://squeezepose-data/blobs`;
//! embed it with [`App::build`] and [`App::serve`] (or [`run`]), passing listeners bound by the
//! caller (tests bind `127.0.0.1:0`) and a shutdown future.

pub mod auth;
pub mod config;
pub mod console;
pub mod data;
pub mod error;
pub mod extract;
pub mod grpc;
pub mod http;
pub mod jobs;
pub mod localize;
pub mod manage;
pub mod metrics;
pub mod migrate;
pub mod models;
pub mod multipart;
pub mod openapi;
pub mod ops;
pub mod registry;
pub mod scene_check;
pub mod service;
pub mod state;
pub mod transport;

use std::future::Future;
use std::sync::Arc;

use anyhow::Context;
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

pub use config::{Config, DatabaseUrl, ListenAddrs};
pub use error::{ApiError, ErrorCode};
pub use service::{InferService, Localization, PoseService};

/// Uploads take less than this; staged blobs and temporary upload objects older than it are
/// leftovers of a process that died mid-upload.
pub const LEFTOVER_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Deletes what interrupted uploads left behind: the blobs of imports killed before their
/// commit ([`squeezepose_store::staging`]) and temporary objects of cut-off streaming uploads,
/// older than [`LEFTOVER_AGE`]. Failures are logged (the next start tries again).
pub async fn collect_leftovers(store: Store, blobs: BlobStore) {
    match store.staging().collect(&blobs, LEFTOVER_AGE).await {
        Ok(n) => tracing::debug!(deleted = n, "staged blobs collected"),
        Err(e) => tracing::warn!(error = %e, "collecting staged blobs failed"),
    }
    match blobs.remove_stale_uploads(LEFTOVER_AGE).await {
        Ok(n) => tracing::debug!(deleted = n, "stale upload objects removed"),
        Err(e) => tracing::warn!(error = %e, "removing stale upload objects failed"),
    }
}

/// The sandbox tasks of the API (scene validation), for [`squeezepose_sandbox::dispatch`] in
/// `main`.
pub const TASKS: [squeezepose_sandbox::Task; 1] = [scene_check::TASK];

/// The sockets to serve on, bound by the caller.
#[derive(Debug)]
pub struct Listeners {
    /// HTTP.
    pub http: TcpListener,
    /// gRPC; `None` serves HTTP only.
    pub grpc: Option<TcpListener>,
}

/// A built service: store, registry and the service, not yet serving.
pub struct App {
    config: Config,
    store: Store,
    metrics: Arc<metrics::Metrics>,
    service: Arc<InferService>,
    manager: Arc<manage::Manager>,
}

impl std::fmt::Debug for App {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("App")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl App {
    /// Connects to the database (running the migrations when `config.migrate`, else waiting
    /// until they have run) and the blob store of `config`.
    pub async fn build(config: Config) -> anyhow::Result<Self> {
        let migrations = if config.migrate {
            squeezepose_store::Migrations::Run
        } else {
            squeezepose_store::Migrations::Require
        };
        let store = Store::open(squeezepose_store::StoreConfig {
            migrations,
            ..squeezepose_store::StoreConfig::new(config.database_url.expose())
        })
        .await
        .with_context(|| format!("connecting to {}", config.database_url))?;
        let blobs = BlobStore::open(&config.storage)
            .with_context(|| format!("opening blob store {}", config.storage))?;
        Self::with_store(config, store, blobs)
    }

    /// A service over an existing store and blob store (to share them with workers in one
    /// process, as `squeezepose serve` does).
    /// Settles the inference engine first (`--engine auto` looks for onnxruntime's library), and
    /// fails when an explicit `ort` cannot load it.
    pub fn with_store(config: Config, store: Store, blobs: BlobStore) -> anyhow::Result<Self> {
        let metrics = Arc::new(metrics::Metrics::new());
        let engine = squeezepose_model::choose_engine(&config.engine_options())
            .context("choosing the inference engine")?;
        tracing::info!(engine = engine.name, detail = %engine.detail, "inference engine");
        metrics.set_engine(engine.name);
        let registry = Arc::new(registry::ModelRegistry::new(
            store.clone(),
            blobs.clone(),
            engine.options,
            metrics.clone(),
        ));
        let service = Arc::new(InferService::new(
            store.clone(),
            engine.name,
            registry,
            metrics.clone(),
            service::Limits {
                max_pixels: config.max_pixels,
                timeout: config.request_timeout,
            },
            config.workers,
            config.effective_max_in_flight(),
        ));
        let manager = Arc::new(manage::Manager::new(
            store.clone(),
            blobs,
            service.registry().clone(),
            service.authenticator().clone(),
        ));
        Ok(Self {
            config,
            store,
            metrics,
            service,
            manager,
        })
    }

    /// The store the service uses.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The service (to activate models through the registry, for instance).
    pub fn service(&self) -> &Arc<InferService> {
        &self.service
    }

    /// The HTTP router of this service.
    pub fn router(&self) -> axum::Router {
        http::router(state::AppState {
            service: self.service.clone(),
            manager: self.manager.clone(),
            metrics: self.metrics.clone(),
            max_body_bytes: self.config.max_body_bytes,
            request_timeout: self.config.request_timeout,
            max_upload_bytes: self.config.max_upload_bytes,
            upload_timeout: self.config.upload_timeout,
            max_pixels: self.config.max_pixels,
            openapi_json: openapi::spec_json().into(),
        })
    }

    /// Serves HTTP (and gRPC) until `shutdown` resolves, then drains requests in flight and
    /// returns. Loads every active model in the background (readiness waits for it) and polls the
    /// store for activations made elsewhere.
    pub async fn serve(
        self,
        listeners: Listeners,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let token = CancellationToken::new();
        let trigger = token.clone();
        let (draining, delay) = (self.service.clone(), self.config.shutdown_delay);
        tokio::spawn(async move {
            shutdown.await;
            // Not ready at once, still serving for `delay` while load balancers take this
            // replica out; then no new connections, and the requests in flight finish.
            draining.mark_draining();
            if !delay.is_zero() {
                tracing::info!(
                    delay_ms = delay.as_millis() as u64,
                    "shutting down: not ready, still serving"
                );
                tokio::time::sleep(delay).await;
            }
            trigger.cancel();
        });

        // What interrupted uploads left behind, in the background.
        tokio::spawn(collect_leftovers(
            self.store.clone(),
            self.manager.blobs.clone(),
        ));

        let registry_task = {
            let service = self.service.clone();
            let token = token.clone();
            let interval = self.config.model_poll_interval;
            tokio::spawn(async move {
                if let Err(e) = service.registry().load_all().await {
                    tracing::warn!(error = %e, "start-up model load failed");
                }
                service.mark_models_loaded();
                loop {
                    tokio::select! {
                        () = token.cancelled() => break,
                        () = tokio::time::sleep(interval) => {}
                    }
                    if let Err(e) = service.registry().poll().await {
                        tracing::warn!(error = %e, "model registry poll failed");
                    }
                }
            })
        };

        let listen_task = tokio::spawn(self.service.registry().clone().listen(token.clone()));

        let http_addr = listeners.http.local_addr()?;
        tracing::info!(%http_addr, "http listening");
        let router = self.router();
        let limits = transport::TransportLimits {
            header_read_timeout: self.config.header_read_timeout,
            idle_timeout: self.config.idle_timeout,
            max_connections: self.config.max_connections,
        };
        let http = transport::serve(listeners.http, router, limits, token.clone());

        let grpc = match listeners.grpc {
            None => None,
            Some(listener) => {
                let grpc_addr = listener.local_addr()?;
                tracing::info!(%grpc_addr, "grpc listening");
                let (health_reporter, health_service) = tonic_health::server::health_reporter();
                health_reporter
                    .set_serving::<squeezepose_proto::v1::localizer_server::LocalizerServer<grpc::GrpcLocalizer>>()
                    .await;
                let reflection = tonic_reflection::server::Builder::configure()
                    .register_encoded_file_descriptor_set(squeezepose_proto::FILE_DESCRIPTOR_SET)
                    .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
                    .build_v1()
                    .context("building the reflection service")?;
                let localizer =
                    grpc::GrpcLocalizer::new(self.service.clone(), self.metrics.clone())
                        .into_server(self.config.max_body_bytes);
                let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener);
                let token = token.clone();
                // Bounded per connection: streams at once, requests in flight (more wait for
                // HTTP/2 flow control instead of being decoded), and a peer that stops answering
                // pings is dropped. Message size is bounded by the localizer itself.
                let in_flight = self.config.effective_max_in_flight();
                Some(
                    tonic::transport::Server::builder()
                        .max_concurrent_streams(Some(GRPC_MAX_STREAMS))
                        .concurrency_limit_per_connection(in_flight.max(1))
                        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
                        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(10)))
                        .add_service(health_service)
                        .add_service(reflection)
                        .add_service(localizer)
                        .serve_with_incoming_shutdown(incoming, token.cancelled_owned()),
                )
            }
        };

        let http = async {
            http.await;
            Ok::<(), anyhow::Error>(())
        };
        let grpc = async {
            match grpc {
                Some(g) => g.await.context("grpc server"),
                None => Ok(()),
            }
        };
        let result = tokio::try_join!(http, grpc);
        token.cancel();
        let _ = registry_task.await;
        let _ = listen_task.await;
        result.map(|_| ())
    }
}

/// HTTP/2 streams one gRPC connection may have open at once.
const GRPC_MAX_STREAMS: u32 = 64;

/// Builds the service from `config` and serves it on `listeners` until `shutdown` resolves.
pub async fn run(
    config: Config,
    listeners: Listeners,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    App::build(config).await?.serve(listeners, shutdown).await
}

/// Resolves on ctrl-c or SIGTERM (for binaries): [`squeezepose_store::worker::shutdown_signal`].
pub async fn shutdown_signal() {
    squeezepose_store::worker::shutdown_signal().await;
}
