//! `POST /v1/environments/{env}/localize`: one image in the body, or a `multipart/form-data` form
//! of `image` parts; the upload and the localization share one deadline, and an overloaded server
//! sheds the request before buffering its body.

use axum::Json;
use axum::extract::{Request, State};
use axum::http::{HeaderMap, header};
use axum::response::{IntoResponse, Response};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::Principal;
use crate::error::{ApiError, ErrorBody, ErrorCode};
use crate::extract::{Binary, Path, drain_body, read_body};
use crate::service::Localization;
use crate::state::AppState;

/// What a `localize` body holds, from its media type (parameters ignored).
enum Upload {
    /// One JPEG or PNG file.
    Image,
    /// `multipart/form-data` with one `image` part per image.
    Multipart,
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
        "multipart/form-data" => Ok(Upload::Multipart),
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

/// The localize route, declared once with its documentation.
pub(crate) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::default().routes(routes!(localize))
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
        content((Binary = "image/jpeg"), (Binary = "image/png"), (Binary = "multipart/form-data")),
    ),
    responses(
        (status = 200, description = "The camera pose (an array of them, in part order, for a multipart form)", body = Localization),
        (status = 400, description = "Empty body or undecodable image", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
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
    caller: Principal,
    Path(env): Path<String>,
    request: Request,
) -> Result<Response, ApiError> {
    let (head, body) = request.into_parts();
    let upload = image_media_type(&head.headers)?;
    // One deadline for the upload and the localization.
    let deadline = state.deadline();
    // Shed before buffering the upload: an overloaded server discards the body as it arrives.
    let admission = match state.service.admit() {
        Ok(a) => a,
        Err(shed) => {
            drain_body(body, deadline).await;
            return Err(shed);
        }
    };
    let body = read_body(&head.headers, body, state.max_body_bytes, deadline).await?;
    let timed_out = || {
        ApiError::new(
            ErrorCode::Timeout,
            format!("the request took longer than {:?}", state.request_timeout),
        )
    };
    match upload {
        Upload::Image => {
            let answer = tokio::time::timeout_at(
                deadline,
                state.service.localize(admission, &caller, &env, body),
            )
            .await
            .map_err(|_| timed_out())??;
            return Ok(Json(answer).into_response());
        }
        Upload::Multipart => {}
    }
    let parts = crate::multipart::parse(head, body).await?;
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
