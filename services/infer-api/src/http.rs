//! The HTTP API (axum): one function ([`router`]) builds the router from the feature routers,
//! with layers in a deliberate order: panic catcher and trace outermost, then metrics, then the
//! auth layer on `/v1` routes. The body limit and the request timeout are applied by the localize
//! handler itself so that both answer the JSON error body.

use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::body::{Body, BodyDataStream};
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Extension, Json};
use futures::StreamExt;
use serde::Serialize;
use tokio::time::Instant;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;
use utoipa::ToSchema;

use crate::auth::Principal;
use crate::error::{ApiError, ErrorBody, ErrorCode};
use crate::manage::{self, Manager};
use crate::metrics::{self, Metrics};
use crate::openapi;
use crate::service::{Localization, ModelSummary, PoseService, Readiness};
use crate::{data, jobs};

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    /// The service behind both APIs.
    pub service: Arc<dyn PoseService>,
    /// The operator endpoints.
    pub manager: Arc<Manager>,
    /// Metrics of this instance.
    pub metrics: Arc<Metrics>,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Time limit of one request (body upload included).
    pub request_timeout: Duration,
    /// Largest upload (dataset archive, scene mesh), bytes.
    pub max_upload_bytes: usize,
    /// Time limit of an upload and its import.
    pub upload_timeout: Duration,
    /// Largest image, pixels.
    pub max_pixels: u64,
}

/// The whole HTTP API.
pub fn router(state: AppState) -> Router {
    let v1 = Router::new()
        .route(
            "/v1/environments",
            post(manage::create_environment).get(manage::list_environments),
        )
        .route(
            "/v1/environments/{env}",
            get(manage::get_environment)
                .patch(manage::update_environment)
                .delete(manage::delete_environment),
        )
        .route("/v1/environments/{env}/localize", post(localize))
        .route("/v1/environments/{env}/models", get(list_models))
        .route(
            "/v1/environments/{env}/models/{version}",
            get(manage::get_model),
        )
        .route(
            "/v1/environments/{env}/models/{version}/onnx",
            get(manage::model_onnx),
        )
        .route(
            "/v1/environments/{env}/models/{version}/activate",
            post(activate_model),
        )
        .route(
            "/v1/environments/{env}/datasets",
            post(data::import_dataset),
        )
        .route(
            "/v1/environments/{env}/images",
            post(data::add_image).get(data::list_images),
        )
        .route("/v1/environments/{env}/scene", put(data::put_scene))
        .route("/v1/environments/{env}/jobs", post(jobs::start_job))
        .route("/v1/jobs", get(jobs::list_jobs))
        .route("/v1/jobs/{id}", get(jobs::get_job))
        .route("/v1/jobs/{id}/cancel", post(jobs::cancel_job))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_key));
    let ops = Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text))
        .route("/openapi.json", get(openapi_json))
        .route("/docs", get(docs));
    Router::new()
        .merge(v1)
        .merge(ops)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        // Bodies are read under our own limit (with a JSON error), not axum's default 2 MB.
        .layer(DefaultBodyLimit::disable())
        .layer(middleware::from_fn_with_state(state.clone(), track_metrics))
        .layer(TraceLayer::new_for_http())
        .layer(CatchPanicLayer::custom(
            |_panic: Box<dyn std::any::Any + Send>| {
                ApiError::internal(anyhow::anyhow!("handler panicked")).into_response()
            },
        ))
        .with_state(state)
}

/// Counts every request by route template and status, and times it.
async fn track_metrics(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let method = request.method().as_str().to_owned();
    let response = next.run(request).await;
    state.metrics.observe_http(
        &route,
        &method,
        response.status().as_u16(),
        started.elapsed(),
    );
    response
}

/// Authenticates `/v1` requests and hands the [`Principal`] to the handler.
async fn require_key(
    State(state): State<AppState>,
    mut request: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let header = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned);
    let principal = state.service.authenticate(header.as_deref()).await?;
    request.extensions_mut().insert(principal);
    Ok(next.run(request).await)
}

/// The answer of `/healthz`.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// Always `ok` while the process serves.
    pub status: &'static str,
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, description = "alive", body = Health)))]
pub(crate) async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

/// Readiness: the database is reachable and the active models were loaded at start-up.
#[utoipa::path(get, path = "/readyz", tag = "ops", responses(
    (status = 200, description = "ready", body = Readiness),
    (status = 503, description = "not ready", body = Readiness),
))]
pub(crate) async fn readyz(State(state): State<AppState>) -> Response {
    let r = state.service.readiness().await;
    let status = if r.ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(r)).into_response()
}

/// Prometheus metrics (OpenMetrics text).
#[utoipa::path(get, path = "/metrics", tag = "ops", responses((status = 200, description = "OpenMetrics text exposition", content_type = "application/openmetrics-text", body = String)))]
pub(crate) async fn metrics_text(State(state): State<AppState>) -> Response {
    // Queue depth comes from the store at scrape time; a failure leaves the last values.
    match state.manager.job_counts().await {
        Ok(counts) => state.metrics.set_jobs(&counts),
        Err(e) => tracing::warn!(error = %e, "could not count jobs for /metrics"),
    }
    if let Err(e) = state.manager.collect_finished_jobs(&state.metrics).await {
        tracing::warn!(error = %e, "could not read finished jobs for /metrics");
    }
    (
        [(header::CONTENT_TYPE, metrics::CONTENT_TYPE)],
        state.metrics.encode(),
    )
        .into_response()
}

/// The OpenAPI 3 description of this API.
#[utoipa::path(get, path = "/openapi.json", tag = "ops", responses((status = 200, description = "OpenAPI 3 document", content_type = "application/json", body = Object)))]
pub(crate) async fn openapi_json() -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        openapi::spec_json(),
    )
        .into_response()
}

/// Interactive API documentation, self-contained (works offline).
#[utoipa::path(get, path = "/docs", tag = "ops", responses((status = 200, description = "HTML page", content_type = "text/html", body = String)))]
pub(crate) async fn docs() -> Html<&'static str> {
    Html(include_str!("docs.html"))
}

/// What a `localize` body holds, from its media type (parameters ignored but a multipart
/// boundary).
enum Upload {
    /// One JPEG or PNG file.
    Image,
    /// `multipart/form-data` with one `image` part per image, and its boundary.
    Multipart(String),
}

/// The media types `localize` accepts.
fn image_media_type(headers: &HeaderMap) -> Result<Upload, ApiError> {
    let value = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let essence = value
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match essence.as_str() {
        "image/jpeg" | "image/jpg" | "image/png" => Ok(Upload::Image),
        "multipart/form-data" => Ok(Upload::Multipart(crate::multipart::boundary(value)?)),
        "" => Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            "missing Content-Type: send image/jpeg, image/png or multipart/form-data",
        )),
        other => Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!(
                "unsupported Content-Type {other:?}: send image/jpeg, image/png or multipart/form-data"
            ),
        )),
    }
}

/// How much of a refused upload (too large, or shed) is still read and discarded: an HTTP/1 client
/// that is still sending when the server answers and closes sees a reset connection instead of
/// the answer, so the server swallows a bounded amount first.
const DISCARD_BYTES: usize = 32 * 1024 * 1024;

/// Reads and discards up to `cap` more bytes of `stream`, until `deadline` at the latest.
async fn discard(stream: &mut BodyDataStream, cap: usize, deadline: Instant) {
    let mut seen = 0usize;
    let drain = async {
        while let Some(Ok(chunk)) = stream.next().await {
            seen += chunk.len();
            if seen > cap {
                break;
            }
        }
    };
    let _ = tokio::time::timeout_at(deadline, drain).await;
}

/// Reads and discards the body of a request that will not be served.
async fn drain_body(body: Body, deadline: Instant) {
    discard(&mut body.into_data_stream(), DISCARD_BYTES, deadline).await;
}

/// Reads the whole body by `deadline`, refusing more than `limit` bytes (early from
/// `Content-Length`).
pub(crate) async fn read_body(
    headers: &HeaderMap,
    body: Body,
    limit: usize,
    deadline: Instant,
) -> Result<bytes::Bytes, ApiError> {
    let too_large = || {
        ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!("the body is larger than the {limit} bytes accepted"),
        )
    };
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let mut stream = body.into_data_stream();
    if declared.is_some_and(|n| n > limit as u64) {
        discard(&mut stream, DISCARD_BYTES, deadline).await;
        return Err(too_large());
    }
    let mut buf = bytes::BytesMut::with_capacity(declared.map_or(0, |n| n as usize));
    loop {
        let chunk = match tokio::time::timeout_at(deadline, stream.next()).await {
            Err(_) => {
                return Err(ApiError::new(
                    ErrorCode::Timeout,
                    "the request body took too long to arrive",
                ));
            }
            Ok(None) => break,
            Ok(Some(chunk)) => chunk.map_err(|_| {
                ApiError::new(
                    ErrorCode::InvalidArgument,
                    "could not read the request body",
                )
            })?,
        };
        if buf.len() + chunk.len() > limit {
            discard(&mut stream, DISCARD_BYTES, deadline).await;
            return Err(too_large());
        }
        buf.extend_from_slice(&chunk);
    }
    if buf.is_empty() {
        return Err(ApiError::new(
            ErrorCode::EmptyBody,
            "the request body is empty: send one image",
        ));
    }
    Ok(buf.freeze())
}

/// Localizes one image (the body is the JPEG or PNG file itself), or several: a
/// `multipart/form-data` body with one `image` part per image answers an array in part order.
#[utoipa::path(
    post,
    path = "/v1/environments/{env}/localize",
    tag = "localize",
    params(("env" = String, Path, description = "Environment name")),
    request_body(
        description = "One encoded image, or a multipart form of `image` parts",
        content((Vec<u8> = "image/jpeg"), (Vec<u8> = "image/png"), (Vec<u8> = "multipart/form-data")),
    ),
    responses(
        (status = 200, description = "The camera pose (an array of them, in part order, for a multipart form)", body = Localization),
        (status = 400, description = "Empty body or undecodable image", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Key lacks the role or the environment scope", body = ErrorBody),
        (status = 404, description = "Unknown environment", body = ErrorBody),
        (status = 409, description = "The environment has no active model", body = ErrorBody),
        (status = 413, description = "Body or image too large", body = ErrorBody),
        (status = 415, description = "Content type is not image/jpeg or image/png", body = ErrorBody),
        (status = 503, description = "Overloaded: retry after the Retry-After delay", body = ErrorBody),
        (status = 504, description = "Timed out", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn localize(
    State(state): State<AppState>,
    Extension(caller): Extension<Principal>,
    Path(env): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let upload = image_media_type(&headers)?;
    // One deadline for the upload and the localization.
    let deadline = Instant::now() + state.request_timeout;
    // Shed before buffering the upload: an overloaded server discards the body as it arrives.
    let admission = match state.service.admit() {
        Ok(a) => a,
        Err(shed) => {
            drain_body(body, deadline).await;
            return Err(shed);
        }
    };
    let body = read_body(&headers, body, state.max_body_bytes, deadline).await?;
    let timed_out = || {
        ApiError::new(
            ErrorCode::Timeout,
            format!("the request took longer than {:?}", state.request_timeout),
        )
    };
    let boundary = match upload {
        Upload::Image => {
            let answer = tokio::time::timeout_at(
                deadline,
                state.service.localize(admission, &caller, &env, body),
            )
            .await
            .map_err(|_| timed_out())??;
            return Ok(Json(answer).into_response());
        }
        Upload::Multipart(boundary) => boundary,
    };
    let parts = crate::multipart::parse(&body, &boundary)?;
    if let Some(other) = parts.iter().find(|p| p.name != "image") {
        return Err(ApiError::new(
            ErrorCode::InvalidArgument,
            format!("unknown form field {:?}: send image parts", other.name),
        ));
    }
    if parts.is_empty() {
        return Err(ApiError::new(
            ErrorCode::EmptyBody,
            "the form has no image part",
        ));
    }
    // One slot per image: the first is the request's own, the others are admitted (or shed)
    // as the request goes.
    let mut admission = Some(admission);
    let mut answers = Vec::with_capacity(parts.len());
    for (i, part) in parts.into_iter().enumerate() {
        let slot = match admission.take() {
            Some(a) => a,
            None => state.service.admit()?,
        };
        let answer = tokio::time::timeout_at(
            deadline,
            state.service.localize(slot, &caller, &env, part.data),
        )
        .await
        .map_err(|_| timed_out())?
        .map_err(|mut e| {
            e.message = format!("image part {}: {}", i + 1, e.message);
            e
        })?;
        answers.push(answer);
    }
    Ok(Json(answers).into_response())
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
        (status = 403, description = "Key of another environment", body = ErrorBody),
        (status = 404, description = "Unknown environment", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn list_models(
    State(state): State<AppState>,
    Extension(caller): Extension<Principal>,
    Path(env): Path<String>,
) -> Result<Json<Vec<ModelSummary>>, ApiError> {
    Ok(Json(state.service.list_models(&caller, &env).await?))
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
        (status = 403, description = "Not an operator, or a key of another environment", body = ErrorBody),
        (status = 404, description = "Unknown environment or version", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn activate_model(
    State(state): State<AppState>,
    Extension(caller): Extension<Principal>,
    Path((env, version)): Path<(String, String)>,
) -> Result<Json<ModelSummary>, ApiError> {
    let version = manage::parse_version(&version)?;
    Ok(Json(
        state.service.activate_model(&caller, &env, version).await?,
    ))
}

async fn not_found() -> ApiError {
    ApiError::new(ErrorCode::NotFound, "no such route")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        ErrorCode::MethodNotAllowed,
        "method not allowed on this route",
    )
}
