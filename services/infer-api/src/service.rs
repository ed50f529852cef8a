//! The service trait both APIs adapt ([`PoseService`]), its answer types, and the implementation
//! over the store and the model registry ([`InferService`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bytes::Bytes;
use futures::future::BoxFuture;
use serde::{Deserialize, Serialize};
use squeezepose_geom::Vector3;
use squeezepose_store::Store;
use squeezepose_store::keys::Role;
use squeezepose_store::models::{Model, ModelStatus};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use utoipa::ToSchema;

use crate::auth::{Authenticator, Principal};
use crate::error::{ApiError, ErrorCode};
use crate::metrics::Metrics;
use crate::registry::{ModelRegistry, ServingModel};

/// A position in the environment's world frame (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Position {
    /// x (east in a geo-referenced environment).
    pub x: f64,
    /// y (north).
    pub y: f64,
    /// z (up).
    pub z: f64,
}

/// A unit quaternion (w, x, y, z), canonical (w ≥ 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Orientation {
    /// Real part.
    pub w: f64,
    /// i.
    pub x: f64,
    /// j.
    pub y: f64,
    /// k.
    pub z: f64,
}

/// A camera-to-world pose: `X_world = R(orientation) · X_cam + position`, OpenCV camera axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PoseBody {
    /// Camera centre.
    pub position: Position,
    /// Camera-to-world rotation.
    pub orientation: Orientation,
}

/// A WGS84 position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GeodeticBody {
    /// Latitude, degrees north.
    pub lat: f64,
    /// Longitude, degrees east.
    pub lon: f64,
    /// Height above the WGS84 ellipsoid, metres.
    pub height: f64,
}

/// The answer to one localization.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Localization {
    /// The estimated camera pose.
    pub pose: PoseBody,
    /// The model version that answered.
    pub model_version: i64,
    /// The environment's name.
    pub environment: String,
    /// The camera centre in WGS84 when the environment has a geodetic origin.
    pub geodetic: Option<GeodeticBody>,
    /// Decoding and preprocessing time, milliseconds.
    pub decode_ms: f64,
    /// Inference time, milliseconds.
    pub inference_ms: f64,
}

/// A model version as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelSummary {
    /// 1, 2, … within the environment.
    pub version: i64,
    /// `candidate`, `active` or `retired`.
    pub status: String,
    /// Evaluation metrics (the `eval --json` shape), `{}` when not evaluated.
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
    /// The job that trained it.
    pub trained_by_job: Option<i64>,
    /// Creation time, epoch milliseconds.
    pub created_at: i64,
    /// Last activation, epoch milliseconds.
    pub activated_at: Option<i64>,
}

impl From<Model> for ModelSummary {
    fn from(m: Model) -> Self {
        let status = match m.status {
            ModelStatus::Candidate => "candidate",
            ModelStatus::Active => "active",
            ModelStatus::Retired => "retired",
        };
        Self {
            version: m.version,
            status: status.to_owned(),
            metrics: m.metrics,
            trained_by_job: m.trained_by_job,
            created_at: m.created_at,
            activated_at: m.activated_at,
        }
    }
}

/// The answer of `/readyz`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Readiness {
    /// Whether the service can answer (database reachable, start-up model load done).
    pub ready: bool,
    /// The database answered a ping.
    pub database: bool,
    /// The models of all environments were loaded at start-up.
    pub models_loaded: bool,
    /// Models currently loaded.
    pub models: usize,
    /// The inference engine the models run on: `tract` or `onnxruntime`.
    pub engine: String,
    /// The replica is shutting down: it still answers the requests it gets while the load
    /// balancer takes it out, then drains and stops.
    pub draining: bool,
}

/// What the HTTP and gRPC adapters call: authentication and localization. Both APIs are thin
/// adapters over this trait, so they share every check and every error code.
pub trait PoseService: Send + Sync + 'static {
    /// The caller behind an `Authorization` header (or gRPC metadata) value.
    fn authenticate<'a>(
        &'a self,
        authorization: Option<&'a str>,
    ) -> BoxFuture<'a, Result<Principal, ApiError>>;

    /// A slot for one localization, or [`ErrorCode::Overloaded`] at once when all are taken
    /// (load shedding: the caller answers 503 with `Retry-After` instead of queueing). Take it
    /// before reading the image, so a shed request costs no upload.
    fn admit(&self) -> Result<Admission, ApiError>;

    /// Localizes one encoded image (JPEG or PNG) in environment `environment` for `caller`
    /// (a reader of that environment), in the slot `admission`. Decoding, preprocessing and
    /// inference run on the bounded blocking pool, never on the async reactor; the call fails
    /// with [`ErrorCode::Timeout`] past the request timeout.
    fn localize<'a>(
        &'a self,
        admission: Admission,
        caller: &'a Principal,
        environment: &'a str,
        image: Bytes,
    ) -> BoxFuture<'a, Result<Localization, ApiError>>;

    /// The model versions of `environment`, newest first (readers).
    fn list_models<'a>(
        &'a self,
        caller: &'a Principal,
        environment: &'a str,
    ) -> BoxFuture<'a, Result<Vec<ModelSummary>, ApiError>>;

    /// Makes `version` the active model of `environment` (operators): promote or roll back. The
    /// answer comes once this replica serves it; other replicas follow within their poll interval.
    fn activate_model<'a>(
        &'a self,
        caller: &'a Principal,
        environment: &'a str,
        version: i64,
    ) -> BoxFuture<'a, Result<ModelSummary, ApiError>>;

    /// Whether the service is ready to serve.
    fn readiness(&self) -> BoxFuture<'_, Readiness>;
}

/// A slot of the localize path's admission limit, held until the localization ends.
#[derive(Debug)]
pub struct Admission {
    _permit: OwnedSemaphorePermit,
}

/// Limits of the localize path.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest image, pixels.
    pub max_pixels: u64,
    /// Time limit of one localization (waiting for a worker included).
    pub timeout: Duration,
}

/// [`PoseService`] over the store, the model registry and a bounded pool of blocking workers.
#[derive(Debug)]
pub struct InferService {
    store: Store,
    registry: Arc<ModelRegistry>,
    auth: Arc<Authenticator>,
    metrics: Arc<Metrics>,
    limits: Limits,
    /// Admission: requests running or waiting for a worker.
    in_flight: Arc<Semaphore>,
    /// Blocking workers (decode, preprocess, inference).
    workers: Arc<Semaphore>,
    initial_load_done: AtomicBool,
    draining: AtomicBool,
    engine: &'static str,
}

impl InferService {
    /// A service with `workers` blocking workers admitting `max_in_flight` localizations at once;
    /// `engine` names the engine its registry loads models on.
    pub fn new(
        store: Store,
        engine: &'static str,
        registry: Arc<ModelRegistry>,
        metrics: Arc<Metrics>,
        limits: Limits,
        workers: usize,
        max_in_flight: usize,
    ) -> Self {
        Self {
            auth: Arc::new(Authenticator::new(store.clone())),
            store,
            registry,
            metrics,
            limits,
            in_flight: Arc::new(Semaphore::new(max_in_flight.max(1))),
            workers: Arc::new(Semaphore::new(workers.max(1))),
            initial_load_done: AtomicBool::new(false),
            draining: AtomicBool::new(false),
            engine,
        }
    }

    /// From now on readiness answers not ready (a SIGTERM: see [`crate::App::serve`]).
    pub fn mark_draining(&self) {
        self.draining.store(true, Ordering::Release);
    }

    /// The key verifier (shared with the operator endpoints, which invalidate its cache).
    pub fn authenticator(&self) -> &Arc<Authenticator> {
        &self.auth
    }

    /// The model registry.
    pub fn registry(&self) -> &Arc<ModelRegistry> {
        &self.registry
    }

    /// Records that the start-up load of the models finished (readiness).
    pub fn mark_models_loaded(&self) {
        self.initial_load_done.store(true, Ordering::Release);
    }

    async fn localize_inner(
        &self,
        caller: &Principal,
        environment: &str,
        image: Bytes,
    ) -> Result<Localization, ApiError> {
        caller.require_role(Role::Reader)?;
        let resolved = self.registry.resolve(environment).await?;
        caller.require_environment(resolved.env.id, environment)?;
        let Some(model) = resolved.model else {
            return Err(ApiError::new(
                ErrorCode::NoActiveModel,
                format!("environment {environment:?} has no active model"),
            ));
        };
        let permit = self
            .workers
            .clone()
            .acquire_owned()
            .await
            .map_err(ApiError::internal)?;
        let max_pixels = self.limits.max_pixels;
        let work = {
            let model = model.clone();
            move || {
                let _permit = permit;
                run_model(&model, &image, max_pixels)
            }
        };
        let (position, orientation, decode, inference) = tokio::task::spawn_blocking(work)
            .await
            .map_err(ApiError::internal)??;
        self.metrics.observe_localize(decode, inference);
        let geodetic = resolved.env.enu.map(|enu| {
            let g = enu.to_geodetic(&Vector3::new(position[0], position[1], position[2]));
            GeodeticBody {
                lat: g.lat,
                lon: g.lon,
                height: g.height,
            }
        });
        Ok(Localization {
            pose: PoseBody {
                position: Position {
                    x: position[0],
                    y: position[1],
                    z: position[2],
                },
                orientation: Orientation {
                    w: orientation[0],
                    x: orientation[1],
                    y: orientation[2],
                    z: orientation[3],
                },
            },
            model_version: model.version,
            environment: resolved.env.name.clone(),
            geodetic,
            decode_ms: decode.as_secs_f64() * 1e3,
            inference_ms: inference.as_secs_f64() * 1e3,
        })
    }
}

type ModelOutput = ([f64; 3], [f64; 4], Duration, Duration);

/// Decodes, preprocesses and runs one image on the calling (blocking) thread.
fn run_model(model: &ServingModel, image: &[u8], max_pixels: u64) -> Result<ModelOutput, ApiError> {
    let (_, width, height) = squeezepose_model::preprocess::read_header(image)?;
    if u64::from(width) * u64::from(height) > max_pixels {
        return Err(ApiError::new(
            ErrorCode::ImageTooLarge,
            format!("image is {width}x{height}, more than the {max_pixels} pixels accepted"),
        ));
    }
    let started = Instant::now();
    let tensor = model.model.preprocessor.run(image)?;
    let decoded = Instant::now();
    let mut out = model.model.engine.infer(&tensor, 1)?;
    let done = Instant::now();
    let p = out
        .pop()
        .ok_or_else(|| ApiError::internal(anyhow::anyhow!("the engine returned no prediction")))?;
    // Canonical hemisphere (w >= 0), as `squeezepose predict` answers.
    let q = if p.orientation[0] < 0.0 {
        p.orientation.map(|v| -v)
    } else {
        p.orientation
    };
    Ok((
        p.position.map(f64::from),
        q.map(f64::from),
        decoded - started,
        done - decoded,
    ))
}

impl PoseService for InferService {
    fn authenticate<'a>(
        &'a self,
        authorization: Option<&'a str>,
    ) -> BoxFuture<'a, Result<Principal, ApiError>> {
        Box::pin(self.auth.authenticate(authorization))
    }

    fn admit(&self) -> Result<Admission, ApiError> {
        match self.in_flight.clone().try_acquire_owned() {
            Ok(permit) => Ok(Admission { _permit: permit }),
            Err(_) => {
                self.metrics.shed("overloaded");
                Err(ApiError::new(
                    ErrorCode::Overloaded,
                    "too many localizations in flight, retry later",
                ))
            }
        }
    }

    fn localize<'a>(
        &'a self,
        admission: Admission,
        caller: &'a Principal,
        environment: &'a str,
        image: Bytes,
    ) -> BoxFuture<'a, Result<Localization, ApiError>> {
        Box::pin(async move {
            let _admission = admission;
            match tokio::time::timeout(
                self.limits.timeout,
                self.localize_inner(caller, environment, image),
            )
            .await
            {
                Ok(r) => r,
                Err(_) => {
                    self.metrics.shed("timeout");
                    Err(ApiError::new(
                        ErrorCode::Timeout,
                        format!("localization took longer than {:?}", self.limits.timeout),
                    ))
                }
            }
        })
    }

    fn list_models<'a>(
        &'a self,
        caller: &'a Principal,
        environment: &'a str,
    ) -> BoxFuture<'a, Result<Vec<ModelSummary>, ApiError>> {
        Box::pin(async move {
            let env = caller
                .environment(&self.store, environment, Role::Reader)
                .await?;
            let models = self.store.models().list(env.id).await?;
            Ok(models.into_iter().map(ModelSummary::from).collect())
        })
    }

    fn activate_model<'a>(
        &'a self,
        caller: &'a Principal,
        environment: &'a str,
        version: i64,
    ) -> BoxFuture<'a, Result<ModelSummary, ApiError>> {
        Box::pin(async move {
            let env = caller
                .environment(&self.store, environment, Role::Operator)
                .await?;
            let model = self.store.models().activate(env.id, version).await?;
            self.store
                .audit_log()
                .append(
                    &caller.prefix,
                    "model.activate",
                    &format!("model:{}/{version}", env.id),
                    &serde_json::json!({"model_id": model.id, "environment": env.name}),
                )
                .await?;
            tracing::info!(environment = %env.name, version, actor = %caller.prefix, "model activated");
            // The store announced the activation to the other replicas.
            self.registry.refresh(&env.name).await?;
            Ok(model.into())
        })
    }

    fn readiness(&self) -> BoxFuture<'_, Readiness> {
        Box::pin(async move {
            let database = self.store.ping().await.is_ok();
            let models_loaded = self.initial_load_done.load(Ordering::Acquire);
            let draining = self.draining.load(Ordering::Acquire);
            Readiness {
                ready: database && models_loaded && !draining,
                database,
                models_loaded,
                models: self.registry.models_loaded(),
                engine: self.engine.to_owned(),
                draining,
            }
        })
    }
}
