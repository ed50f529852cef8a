//! Operator endpoints (DESIGN §8): environments (create, list, get, patch, delete) and model
//! versions (get one, download its ONNX file). Every mutation is checked against the key's role
//! and environment scope, written to the audit log, and reaches the model registry (this replica
//! at once, the others through the store's `NOTIFY` (`Models::announce`) or polling).

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use squeezepose_geom::{Camera, Geodetic};
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::environments::{Environment, EnvironmentFields};
use squeezepose_store::keys::Role;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::{Authenticator, Principal};
use crate::error::{ApiError, ErrorBody, ErrorCode};
use crate::extract::{JsonBody, Path};
use crate::registry::ModelRegistry;
use crate::service::{GeodeticBody, ModelSummary};
use crate::state::AppState;

/// An environment as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EnvironmentBody {
    /// Unique name, used in URLs: 1–128 characters of `[A-Za-z0-9._-]`.
    pub name: String,
    /// Free text.
    pub description: String,
    /// Camera intrinsics: `{"width","height","model":"PINHOLE","fx","fy","cx","cy"}` (COLMAP
    /// model names and parameters).
    #[schema(value_type = Option<Object>)]
    pub camera: Option<Value>,
    /// WGS84 origin of the local ENU world frame, when geo-referenced.
    pub geodetic_origin: Option<GeodeticBody>,
    /// Bounding box of the mapped area in world metres, free-form JSON.
    #[schema(value_type = Option<Object>)]
    pub extent: Option<Value>,
    /// Creation time, epoch milliseconds.
    pub created_at: i64,
    /// Last change, epoch milliseconds.
    pub updated_at: i64,
}

/// The store parses the camera and geodetic origin as it reads the row (one that does not parse
/// is the store's error, an internal error here, never silently left out of the answer); the
/// camera is shown as the store encodes it.
impl TryFrom<Environment> for EnvironmentBody {
    type Error = ApiError;

    fn try_from(e: Environment) -> Result<Self, ApiError> {
        Ok(Self {
            camera: e
                .camera
                .map(serde_json::to_value)
                .transpose()
                .map_err(ApiError::internal)?,
            geodetic_origin: e.geodetic_origin.map(|g| GeodeticBody {
                lat: g.lat,
                lon: g.lon,
                height: g.height,
            }),
            name: e.name,
            description: e.description,
            extent: e.extent,
            created_at: e.created_at,
            updated_at: e.updated_at,
        })
    }
}

/// The body of `POST /v1/environments`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewEnvironment {
    /// Unique name: 1–128 characters of `[A-Za-z0-9._-]`.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: Option<String>,
    /// Camera intrinsics (see [`EnvironmentBody::camera`]).
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub camera: Option<Value>,
    /// WGS84 origin of the local ENU world frame.
    #[serde(default)]
    pub geodetic_origin: Option<GeodeticBody>,
    /// Bounding box of the mapped area, free-form JSON.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub extent: Option<Value>,
}

/// The body of `PATCH /v1/environments/{env}`: the fields given replace the stored ones, absent
/// or `null` fields are left as they are.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EnvironmentPatch {
    /// Free text.
    #[serde(default)]
    pub description: Option<String>,
    /// Camera intrinsics.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub camera: Option<Value>,
    /// WGS84 origin of the local ENU world frame.
    #[serde(default)]
    pub geodetic_origin: Option<GeodeticBody>,
    /// Bounding box of the mapped area.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub extent: Option<Value>,
}

/// Validates the typed fields and turns them into the store's.
fn fields(
    description: Option<String>,
    camera: Option<Value>,
    geodetic_origin: Option<GeodeticBody>,
    extent: Option<Value>,
) -> Result<EnvironmentFields, ApiError> {
    let camera = camera
        .map(serde_json::from_value::<Camera>)
        .transpose()
        .map_err(|e| {
            ApiError::new(
                ErrorCode::InvalidArgument,
                format!("camera: {e} (expected {{\"width\",\"height\",\"model\":\"PINHOLE\",\"fx\",\"fy\",\"cx\",\"cy\"}})"),
            )
        })?;
    let geodetic_origin = match geodetic_origin {
        None => None,
        Some(g) => {
            let g = Geodetic {
                lat: g.lat,
                lon: g.lon,
                height: g.height,
            };
            if !g.is_valid() {
                return Err(ApiError::new(
                    ErrorCode::InvalidArgument,
                    "geodetic_origin: lat must be in [-90, 90], lon in [-180, 360], all finite",
                ));
            }
            Some(g)
        }
    };
    Ok(EnvironmentFields {
        description,
        camera,
        geodetic_origin,
        extent,
    })
}

/// The operator side of the service, over the store, the blobs and the registry.
#[derive(Debug)]
pub struct Manager {
    pub(crate) store: Store,
    pub(crate) blobs: BlobStore,
    registry: Arc<ModelRegistry>,
    auth: Arc<Authenticator>,
    /// Where uploaded meshes are loaded ([`crate::scene_check`]).
    pub(crate) scene_sandbox: squeezepose_sandbox::Sandbox,
}

impl Manager {
    /// A manager over the service's store, blobs, registry and key verifier.
    pub fn new(
        store: Store,
        blobs: BlobStore,
        registry: Arc<ModelRegistry>,
        auth: Arc<Authenticator>,
    ) -> Self {
        Self {
            store,
            blobs,
            registry,
            auth,
            scene_sandbox: crate::scene_check::sandbox_from_env(),
        }
    }

    /// The environment `name` when `caller` may touch it with `role`: 403 for a missing role, 404
    /// when there is no such environment or it is another's than the key's.
    pub(crate) async fn environment(
        &self,
        caller: &Principal,
        name: &str,
        role: Role,
    ) -> Result<Environment, ApiError> {
        caller.environment(&self.store, name, role).await
    }

    pub(crate) async fn audit(
        &self,
        caller: &Principal,
        action: &str,
        target: String,
        details: Value,
    ) -> Result<(), ApiError> {
        self.store
            .audit_log()
            .append(&caller.prefix, action, &target, &details)
            .await?;
        tracing::info!(action, target, actor = %caller.prefix, "audited");
        Ok(())
    }

    /// Creates an environment (unscoped operators: a scoped key cannot create others).
    pub async fn create_environment(
        &self,
        caller: &Principal,
        new: NewEnvironment,
    ) -> Result<EnvironmentBody, ApiError> {
        caller.require_role(Role::Operator)?;
        if caller.environment_id.is_some() {
            return Err(ApiError::new(
                ErrorCode::PermissionDenied,
                "a key scoped to one environment cannot create environments",
            ));
        }
        let f = fields(new.description, new.camera, new.geodetic_origin, new.extent)?;
        let env = self.store.environments().create(&new.name, f).await?;
        self.audit(
            caller,
            "environment.create",
            format!("env:{}", env.id),
            serde_json::json!({"name": env.name}),
        )
        .await?;
        env.try_into()
    }

    /// The environments `caller` may see, by name (a scoped key sees its own only).
    pub async fn list_environments(
        &self,
        caller: &Principal,
    ) -> Result<Vec<EnvironmentBody>, ApiError> {
        caller.require_role(Role::Reader)?;
        let all = self.store.environments().list().await?;
        all.into_iter()
            .filter(|e| caller.environment_id.is_none_or(|id| id == e.id))
            .map(EnvironmentBody::try_from)
            .collect()
    }

    /// One environment.
    pub async fn get_environment(
        &self,
        caller: &Principal,
        name: &str,
    ) -> Result<EnvironmentBody, ApiError> {
        self.environment(caller, name, Role::Reader)
            .await?
            .try_into()
    }

    /// Changes an environment's fields; the registry picks up a new geodetic origin at once.
    pub async fn update_environment(
        &self,
        caller: &Principal,
        name: &str,
        patch: EnvironmentPatch,
    ) -> Result<EnvironmentBody, ApiError> {
        let env = self.environment(caller, name, Role::Operator).await?;
        let f = fields(
            patch.description,
            patch.camera,
            patch.geodetic_origin,
            patch.extent,
        )?;
        let updated = self.store.environments().update(env.id, f).await?;
        self.audit(
            caller,
            "environment.update",
            format!("env:{}", env.id),
            serde_json::json!({"name": env.name}),
        )
        .await?;
        self.reload(name).await;
        updated.try_into()
    }

    /// Deletes an environment with its images, scenes, models, jobs and scoped keys.
    pub async fn delete_environment(&self, caller: &Principal, name: &str) -> Result<(), ApiError> {
        let env = self.environment(caller, name, Role::Operator).await?;
        self.store.environments().delete(env.id).await?;
        self.auth.forget_environment(env.id);
        self.audit(
            caller,
            "environment.delete",
            format!("env:{}", env.id),
            serde_json::json!({"name": env.name}),
        )
        .await?;
        self.reload(name).await;
        Ok(())
    }

    /// Job counts by kind and status (the queue-depth metric).
    pub async fn job_counts(&self) -> Result<squeezepose_store::jobs::JobCounts, ApiError> {
        Ok(self.store.jobs().counts(None).await?)
    }

    /// Reads the jobs that ended since the last scrape into `metrics` (the job-duration metric).
    pub async fn collect_finished_jobs(
        &self,
        metrics: &crate::metrics::Metrics,
    ) -> Result<usize, ApiError> {
        Ok(metrics.collect_finished_jobs(&self.store).await?)
    }

    /// Refreshes `name` in this replica's registry and tells the others.
    async fn reload(&self, name: &str) {
        match self.registry.refresh(name).await {
            Ok(_) => {}
            Err(e) if e.code == ErrorCode::NotFound => {}
            Err(e) => tracing::warn!(environment = name, error = %e, "registry refresh failed"),
        }
        if let Err(e) = self.store.models().announce(name).await {
            tracing::warn!(environment = name, error = %e, "could not announce the change; replicas will poll");
        }
    }

    async fn model_row(
        &self,
        caller: &Principal,
        name: &str,
        version: i64,
    ) -> Result<squeezepose_store::models::Model, ApiError> {
        let env = self.environment(caller, name, Role::Reader).await?;
        self.store
            .models()
            .get_version(env.id, version)
            .await?
            .ok_or_else(|| {
                ApiError::new(
                    ErrorCode::NotFound,
                    format!("model version {version} of environment {name:?} not found"),
                )
            })
    }

    /// One model version.
    pub async fn get_model(
        &self,
        caller: &Principal,
        name: &str,
        version: i64,
    ) -> Result<ModelSummary, ApiError> {
        Ok(self.model_row(caller, name, version).await?.into())
    }

    /// The ONNX file of a model version.
    pub async fn model_onnx(
        &self,
        caller: &Principal,
        name: &str,
        version: i64,
    ) -> Result<Bytes, ApiError> {
        let row = self.model_row(caller, name, version).await?;
        Ok(self.blobs.get(&row.blob_key).await?)
    }

    /// One of a model version's report files (named in its metrics' `report_files`), with its
    /// media type. Only names listed there are looked up: a name is never a path.
    pub async fn model_file(
        &self,
        caller: &Principal,
        name: &str,
        version: i64,
        file: &str,
    ) -> Result<(Bytes, &'static str), ApiError> {
        let row = self.model_row(caller, name, version).await?;
        let key = row
            .metrics
            .get("report_files")
            .and_then(|f| f.get(file))
            .and_then(|k| k.as_str())
            .ok_or_else(|| {
                ApiError::new(
                    ErrorCode::NotFound,
                    format!("model version {version} of environment {name:?} has no report file {file:?}"),
                )
            })?;
        let media_type = match file.rsplit_once('.').map(|(_, ext)| ext) {
            Some("png") => "image/png",
            Some("svg") => "image/svg+xml",
            Some("json") => "application/json",
            Some("csv") => "text/csv",
            _ => "application/octet-stream",
        };
        Ok((self.blobs.get(key).await?, media_type))
    }
}

/// The environment routes, each declared once with its documentation.
pub(crate) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::default()
        .routes(routes!(create_environment, list_environments))
        .routes(routes!(
            get_environment,
            update_environment,
            delete_environment
        ))
        .routes(routes!(whoami))
}

/// The answer of `GET /v1/me`: who the key is, so a client (the console) can offer only what the
/// key may do.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Identity {
    /// The key's public prefix (`sp_…`).
    pub prefix: String,
    /// `reader`, `operator` or `admin`.
    pub role: String,
    /// The environment the key is scoped to, by name; `null` for an unscoped key.
    pub environment: Option<String>,
}

/// The caller's key: its prefix, role and scope.
#[utoipa::path(
    get,
    path = "/v1/me",
    tag = "environments",
    responses(
        (status = 200, description = "The key", body = Identity),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn whoami(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
) -> Result<Json<Identity>, ApiError> {
    let environment = match caller.environment_id {
        None => None,
        Some(id) => manager.store.environments().get(id).await?.map(|e| e.name),
    };
    Ok(Json(Identity {
        prefix: caller.prefix.clone(),
        role: caller.role.as_str().to_owned(),
        environment,
    }))
}

/// Registers an environment (unscoped operators).
#[utoipa::path(
    post,
    path = "/v1/environments",
    tag = "environments",
    request_body(content = NewEnvironment, content_type = "application/json"),
    responses(
        (status = 201, description = "Created", body = EnvironmentBody),
        (status = 400, description = "Invalid name, camera, origin or JSON", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator, or a key scoped to an environment", body = ErrorBody),
        (status = 409, description = "The name is taken", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn create_environment(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    JsonBody(new): JsonBody<NewEnvironment>,
) -> Result<Response, ApiError> {
    let env = manager.create_environment(&caller, new).await?;
    Ok((StatusCode::CREATED, Json(env)).into_response())
}

/// The environments this key may see, by name.
#[utoipa::path(
    get,
    path = "/v1/environments",
    tag = "environments",
    responses(
        (status = 200, description = "Environments", body = Vec<EnvironmentBody>),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn list_environments(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
) -> Result<Json<Vec<EnvironmentBody>>, ApiError> {
    Ok(Json(manager.list_environments(&caller).await?))
}

/// One environment.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}",
    tag = "environments",
    params(("env" = String, Path, description = "Environment name")),
    responses(
        (status = 200, description = "The environment", body = EnvironmentBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn get_environment(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path(env): Path<String>,
) -> Result<Json<EnvironmentBody>, ApiError> {
    Ok(Json(manager.get_environment(&caller, &env).await?))
}

/// Changes an environment's description, camera, geodetic origin or extent.
#[utoipa::path(
    patch,
    path = "/v1/environments/{env}",
    tag = "environments",
    params(("env" = String, Path, description = "Environment name")),
    request_body(content = EnvironmentPatch, content_type = "application/json"),
    responses(
        (status = 200, description = "The environment as changed", body = EnvironmentBody),
        (status = 400, description = "Invalid camera, origin or JSON", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn update_environment(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path(env): Path<String>,
    JsonBody(patch): JsonBody<EnvironmentPatch>,
) -> Result<Json<EnvironmentBody>, ApiError> {
    Ok(Json(
        manager.update_environment(&caller, &env, patch).await?,
    ))
}

/// Deletes an environment with its images, scenes, models, jobs and scoped keys.
#[utoipa::path(
    delete,
    path = "/v1/environments/{env}",
    tag = "environments",
    params(("env" = String, Path, description = "Environment name")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn delete_environment(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path(env): Path<String>,
) -> Result<StatusCode, ApiError> {
    manager.delete_environment(&caller, &env).await?;
    Ok(StatusCode::NO_CONTENT)
}
