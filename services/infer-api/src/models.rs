//! Model versions of an environment: list them, get one, download its ONNX file, activate one
//! (promote or roll back).

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::Principal;
use crate::error::{ApiError, ErrorBody, ErrorCode};
use crate::extract::{Binary, Path};
use crate::manage::Manager;
use crate::service::{ModelSummary, PoseService};
use crate::state::AppState;

/// A model version from the path.
pub(crate) fn parse_version(version: &str) -> Result<i64, ApiError> {
    version.parse().map_err(|_| {
        ApiError::new(
            ErrorCode::InvalidArgument,
            format!("model version {version:?} is not a number"),
        )
    })
}

/// The model version routes, each declared once with its documentation.
pub(crate) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::default()
        .routes(routes!(list_models))
        .routes(routes!(get_model))
        .routes(routes!(model_onnx))
        .routes(routes!(model_file))
        .routes(routes!(activate_model))
}

/// The model versions of an environment, newest first.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/models",
    tag = "models",
    params(("env" = String, Path, description = "Environment name")),
    responses(
        (status = 200, description = "Versions, newest first", body = Vec<ModelSummary>),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn list_models(
    State(service): State<Arc<dyn PoseService>>,
    caller: Principal,
    Path(env): Path<String>,
) -> Result<Json<Vec<ModelSummary>>, ApiError> {
    Ok(Json(service.list_models(&caller, &env).await?))
}

/// Makes a version the active model (promote or roll back); operators only.
#[utoipa::path(
    post,
    path = "/v1/environments/{env}/models/{version}/activate",
    tag = "models",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("version" = i64, Path, description = "Model version"),
    ),
    responses(
        (status = 200, description = "The version, now active and served by this replica", body = ModelSummary),
        (status = 400, description = "Version is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment or version (or, for a scoped key, another environment)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn activate_model(
    State(service): State<Arc<dyn PoseService>>,
    caller: Principal,
    Path((env, version)): Path<(String, String)>,
) -> Result<Json<ModelSummary>, ApiError> {
    let version = parse_version(&version)?;
    Ok(Json(service.activate_model(&caller, &env, version).await?))
}

/// One model version with its metrics.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/models/{version}",
    tag = "models",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("version" = i64, Path, description = "Model version"),
    ),
    responses(
        (status = 200, description = "The version", body = ModelSummary),
        (status = 400, description = "Version is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment or version (or, for a scoped key, another environment)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn get_model(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path((env, version)): Path<(String, String)>,
) -> Result<Json<ModelSummary>, ApiError> {
    let version = parse_version(&version)?;
    Ok(Json(manager.get_model(&caller, &env, version).await?))
}

/// Downloads the ONNX file of a model version (what `squeezepose predict --model` reads).
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/models/{version}/onnx",
    tag = "models",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("version" = i64, Path, description = "Model version"),
    ),
    responses(
        (status = 200, description = "The ONNX file", content_type = "application/octet-stream", body = Binary),
        (status = 400, description = "Version is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment or version (or, for a scoped key, another environment)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn model_onnx(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path((env, version)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let version = parse_version(&version)?;
    let bytes = manager.model_onnx(&caller, &env, version).await?;
    let disposition = format!("attachment; filename=\"{env}-v{version}.onnx\"");
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_owned()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        bytes,
    )
        .into_response())
}

/// Downloads one of a model version's report files: `report.json` (per-image errors) and the
/// evaluation plots (PNG and SVG), as named in the version's `metrics.report_files`.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/models/{version}/files/{name}",
    tag = "models",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("version" = i64, Path, description = "Model version"),
        ("name" = String, Path, description = "A key of the version's `metrics.report_files`"),
    ),
    responses(
        (status = 200, description = "The file (PNG, SVG or JSON)", content((Binary = "image/png"), (Binary = "image/svg+xml"), (Binary = "application/json"))),
        (status = 400, description = "Version is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment, version or file (or, for a scoped key, another environment)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn model_file(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path((env, version, name)): Path<(String, String, String)>,
) -> Result<Response, ApiError> {
    let version = parse_version(&version)?;
    let (bytes, media_type) = manager.model_file(&caller, &env, version, &name).await?;
    Ok((crate::data::file_headers(media_type), bytes).into_response())
}
