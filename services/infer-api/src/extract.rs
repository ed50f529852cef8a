//! Reading request bodies under a size limit and a deadline, with every failure a JSON
//! [`ApiError`] (413 too large, 408/504-style timeout, 400 unreadable, 415 wrong media type):
//! [`JsonBody`] extracts a JSON body, [`read_body`] reads an upload under a caller's limit, and
//! [`drain_body`] discards the body of a request that will not be served. The caller of a `/v1`
//! route is extracted as a [`Principal`] from its `Authorization` header (401 without a valid key),
//! and path parameters with [`Path`], which answers a bad one (not UTF-8, not the type) with the
//! JSON error body like every other rejection.

use axum::body::{Body, BodyDataStream};
use std::sync::Arc;

use axum::extract::{FromRef, FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::{HeaderMap, header};
use futures::StreamExt;
use serde::de::DeserializeOwned;
use tokio::time::Instant;
use utoipa::ToSchema;

use crate::auth::Principal;
use crate::error::{ApiError, ErrorCode};
use crate::service::PoseService;
use crate::state::AppState;

/// The bytes of a file (an image, an archive, a mesh, an ONNX model), sent or received as is.
// Only for the OpenAPI document (`type: string, format: binary`, which generated clients treat as
// a file, where `Vec<u8>` would read as an array of integers); the handlers read bodies themselves.
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct Binary(pub Vec<u8>);

/// Largest JSON request body, bytes.
pub const MAX_JSON_BYTES: usize = 1024 * 1024;

/// How much of a refused upload (too large, or shed) is still read and discarded: an HTTP/1 client
/// that is still sending when the server answers and closes sees a reset connection instead of
/// the answer, so the server swallows a bounded amount first.
const DISCARD_BYTES: usize = 32 * 1024 * 1024;

/// The most a declared `Content-Length` reserves up front, bytes.
const PREALLOCATE_MAX: u64 = 1024 * 1024;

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
pub(crate) async fn drain_body(body: Body, deadline: Instant) {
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
    // The declared length is the client's word: it may size the first reservation only up to
    // what one chunk of a real body fills quickly (a `Content-Length: 4294967295` must not
    // reserve 4 GB); the buffer grows with what actually arrives.
    let mut buf =
        bytes::BytesMut::with_capacity(declared.map_or(0, |n| n.min(PREALLOCATE_MAX) as usize));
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

/// Parses a JSON request body (`Content-Type: application/json`, at most [`MAX_JSON_BYTES`]) with
/// a 4xx JSON error for every way it can be wrong.
pub(crate) async fn json_body<T: serde::de::DeserializeOwned>(
    headers: &HeaderMap,
    body: Body,
    deadline: Instant,
) -> Result<T, ApiError> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let essence = ct.split(';').next().unwrap_or("").trim();
    if !essence.eq_ignore_ascii_case("application/json") {
        return Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!("send Content-Type: application/json (got {ct:?})"),
        ));
    }
    let bytes = read_body(headers, body, MAX_JSON_BYTES, deadline).await?;
    serde_json::from_slice(&bytes).map_err(|e| {
        ApiError::new(
            ErrorCode::InvalidArgument,
            format!("invalid JSON body: {e}"),
        )
    })
}

/// A JSON request body (`Content-Type: application/json`, at most [`MAX_JSON_BYTES`], read by the
/// request's deadline), parsed into `T`; the rejection is the 4xx [`ApiError`] of
/// [`json_body`].
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct JsonBody<T>(pub(crate) T);

impl<S, T> FromRequest<S> for JsonBody<T>
where
    AppState: FromRef<S>,
    S: Send + Sync,
    T: DeserializeOwned,
{
    type Rejection = ApiError;

    async fn from_request(request: Request, state: &S) -> Result<Self, Self::Rejection> {
        let deadline = AppState::from_ref(state).deadline();
        let (parts, body) = request.into_parts();
        json_body(&parts.headers, body, deadline)
            .await
            .map(JsonBody)
    }
}

/// A route's path parameters (axum's [`axum::extract::Path`]), with a 400 JSON [`ApiError`] as
/// the rejection instead of axum's plain-text one.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Path<T>(pub(crate) T);

impl<S, T> FromRequestParts<S> for Path<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(t)) => Ok(Path(t)),
            Err(rejection) => Err(ApiError::new(
                ErrorCode::InvalidArgument,
                format!("bad path: {}", rejection.body_text()),
            )),
        }
    }
}

/// The caller of a `/v1` route: the key of its `Authorization: Bearer …` header, verified by the
/// service (401 when it is missing or invalid). Extract it before anything else the handler reads,
/// so an unauthenticated request learns nothing about its path or body.
impl<S> FromRequestParts<S> for Principal
where
    Arc<dyn PoseService>: FromRef<S>,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        let service = Arc::<dyn PoseService>::from_ref(state);
        let authorization = parts
            .headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        service.authenticate(authorization).await
    }
}
