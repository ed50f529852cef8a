//! The API's one error type: a stable [`ErrorCode`] that maps to both the HTTP status and the
//! gRPC code, so the two APIs never disagree, and a message safe to show to clients.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// Every failure a client can see. The string form ([`ErrorCode::as_str`]) is the `error.code`
/// of the JSON body and is part of the API contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    /// A parameter or field is malformed.
    InvalidArgument,
    /// The request has no body where one is required.
    EmptyBody,
    /// The body's content type is not one the route accepts.
    UnsupportedMediaType,
    /// The body is larger than the configured limit.
    PayloadTooLarge,
    /// The image could not be decoded (not a JPEG or PNG, corrupt, truncated).
    InvalidImage,
    /// The image has more pixels than the configured limit.
    ImageTooLarge,
    /// No valid `Authorization: Bearer` key.
    Unauthenticated,
    /// The key's role or environment scope does not allow this.
    PermissionDenied,
    /// The environment, model or route does not exist.
    NotFound,
    /// The method is not allowed on this route.
    MethodNotAllowed,
    /// The environment has no active model.
    NoActiveModel,
    /// The name is already taken.
    AlreadyExists,
    /// The environment lacks what the request needs (a scene to render, for instance).
    FailedPrecondition,
    /// Too many requests in flight: retry later (HTTP answers carry `Retry-After`).
    Overloaded,
    /// The request took longer than the configured timeout.
    Timeout,
    /// A dependency (database, blob store) is unreachable.
    Unavailable,
    /// A bug or an unexpected failure; details go to the log only.
    Internal,
}

impl ErrorCode {
    /// The stable code string of the JSON body.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::InvalidArgument => "invalid_argument",
            ErrorCode::EmptyBody => "empty_body",
            ErrorCode::UnsupportedMediaType => "unsupported_media_type",
            ErrorCode::PayloadTooLarge => "payload_too_large",
            ErrorCode::InvalidImage => "invalid_image",
            ErrorCode::ImageTooLarge => "image_too_large",
            ErrorCode::Unauthenticated => "unauthenticated",
            ErrorCode::PermissionDenied => "permission_denied",
            ErrorCode::NotFound => "not_found",
            ErrorCode::MethodNotAllowed => "method_not_allowed",
            ErrorCode::NoActiveModel => "no_active_model",
            ErrorCode::AlreadyExists => "already_exists",
            ErrorCode::FailedPrecondition => "failed_precondition",
            ErrorCode::Overloaded => "overloaded",
            ErrorCode::Timeout => "timeout",
            ErrorCode::Unavailable => "unavailable",
            ErrorCode::Internal => "internal",
        }
    }

    /// The HTTP status of this code.
    pub fn http_status(self) -> StatusCode {
        match self {
            ErrorCode::InvalidArgument | ErrorCode::EmptyBody | ErrorCode::InvalidImage => {
                StatusCode::BAD_REQUEST
            }
            ErrorCode::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ErrorCode::PayloadTooLarge | ErrorCode::ImageTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorCode::Unauthenticated => StatusCode::UNAUTHORIZED,
            ErrorCode::PermissionDenied => StatusCode::FORBIDDEN,
            ErrorCode::NotFound => StatusCode::NOT_FOUND,
            ErrorCode::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ErrorCode::NoActiveModel | ErrorCode::AlreadyExists | ErrorCode::FailedPrecondition => {
                StatusCode::CONFLICT
            }
            ErrorCode::Overloaded | ErrorCode::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::Timeout => StatusCode::GATEWAY_TIMEOUT,
            ErrorCode::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The gRPC status code of this code.
    pub fn grpc_code(self) -> tonic::Code {
        match self {
            ErrorCode::InvalidArgument
            | ErrorCode::EmptyBody
            | ErrorCode::UnsupportedMediaType
            | ErrorCode::InvalidImage => tonic::Code::InvalidArgument,
            ErrorCode::PayloadTooLarge | ErrorCode::ImageTooLarge => tonic::Code::OutOfRange,
            ErrorCode::Unauthenticated => tonic::Code::Unauthenticated,
            ErrorCode::PermissionDenied => tonic::Code::PermissionDenied,
            ErrorCode::NotFound => tonic::Code::NotFound,
            ErrorCode::MethodNotAllowed => tonic::Code::Unimplemented,
            ErrorCode::NoActiveModel | ErrorCode::FailedPrecondition => {
                tonic::Code::FailedPrecondition
            }
            ErrorCode::AlreadyExists => tonic::Code::AlreadyExists,
            ErrorCode::Overloaded => tonic::Code::ResourceExhausted,
            ErrorCode::Timeout => tonic::Code::DeadlineExceeded,
            ErrorCode::Unavailable => tonic::Code::Unavailable,
            ErrorCode::Internal => tonic::Code::Internal,
        }
    }

    /// Whether the message of this code is replaced by a generic one for clients (server-side
    /// failures whose details would leak internals).
    fn hides_message(self) -> bool {
        matches!(self, ErrorCode::Internal | ErrorCode::Unavailable)
    }
}

/// A failure answered to a client: a code, a client-safe message and, for the log only, the cause.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", code.as_str())]
pub struct ApiError {
    /// What went wrong.
    pub code: ErrorCode,
    /// A message for the client (replaced by a generic one for 5xx internals).
    pub message: String,
    /// The underlying cause, logged and never sent.
    #[source]
    pub source: Option<anyhow::Error>,
}

impl ApiError {
    /// An error with a client-facing message.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
            source: None,
        }
    }

    /// An internal failure: the client sees a generic message, the log sees `source`.
    pub fn internal(source: impl Into<anyhow::Error>) -> Self {
        Self {
            code: ErrorCode::Internal,
            message: "internal error".into(),
            source: Some(source.into()),
        }
    }

    /// The message a client may see.
    pub fn client_message(&self) -> &str {
        if self.code.hides_message() {
            match self.code {
                ErrorCode::Unavailable => "a dependency of the service is unavailable",
                _ => "internal error",
            }
        } else {
            &self.message
        }
    }

    fn log(&self) {
        if self.code.hides_message() {
            tracing::error!(code = self.code.as_str(), message = %self.message, cause = ?self.source, "request failed");
        } else {
            tracing::debug!(code = self.code.as_str(), message = %self.message, "request rejected");
        }
    }
}

impl From<squeezepose_store::Error> for ApiError {
    fn from(e: squeezepose_store::Error) -> Self {
        use squeezepose_store::Error as E;
        match &e {
            E::NotFound { what, id } => {
                ApiError::new(ErrorCode::NotFound, format!("{what} {id} not found"))
            }
            E::AlreadyExists { what, value } => ApiError::new(
                ErrorCode::AlreadyExists,
                format!("{what} {value:?} already exists"),
            ),
            E::InvalidArgument(m) => ApiError::new(ErrorCode::InvalidArgument, m.clone()),
            _ if e.is_transient() => ApiError {
                code: ErrorCode::Unavailable,
                message: "store unavailable".into(),
                source: Some(e.into()),
            },
            _ => ApiError::internal(e),
        }
    }
}

impl From<squeezepose_model::ImageError> for ApiError {
    fn from(e: squeezepose_model::ImageError) -> Self {
        use squeezepose_model::ImageError as E;
        match e {
            E::Empty => ApiError::new(ErrorCode::EmptyBody, e.to_string()),
            E::TooLarge { .. } => ApiError::new(ErrorCode::ImageTooLarge, e.to_string()),
            E::UnsupportedFormat
            | E::ZeroSize
            | E::TooSmall { .. }
            | E::Decode { .. }
            | E::BadBuffer { .. } => ApiError::new(ErrorCode::InvalidImage, e.to_string()),
            E::Resize(_) => ApiError::internal(e),
        }
    }
}

impl From<squeezepose_model::EngineError> for ApiError {
    fn from(e: squeezepose_model::EngineError) -> Self {
        match e {
            squeezepose_model::EngineError::Image(i) => i.into(),
            other => ApiError::internal(other),
        }
    }
}

/// The JSON body of every error answer: `{"error": {"code": "…", "message": "…"}}`.
#[derive(Debug, Serialize, serde::Deserialize, ToSchema)]
pub struct ErrorBody {
    /// The error.
    pub error: ErrorDetail,
}

/// The code and message of an error answer.
#[derive(Debug, Serialize, serde::Deserialize, ToSchema)]
pub struct ErrorDetail {
    /// A stable code such as `invalid_image`, `no_active_model` or `overloaded`.
    pub code: String,
    /// A human-readable explanation.
    pub message: String,
}

/// Seconds a shed client should wait before retrying.
pub const RETRY_AFTER_SECONDS: u32 = 1;

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        self.log();
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.as_str().to_owned(),
                message: self.client_message().to_owned(),
            },
        };
        let mut response = (self.code.http_status(), axum::Json(body)).into_response();
        if matches!(self.code, ErrorCode::Overloaded | ErrorCode::Unavailable) {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_SECONDS));
        }
        response
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        e.log();
        let mut status = tonic::Status::new(e.code.grpc_code(), e.client_message().to_owned());
        if let Ok(v) = e.code.as_str().parse() {
            status.metadata_mut().insert("x-error-code", v);
        }
        status
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [ErrorCode; 17] = [
        ErrorCode::InvalidArgument,
        ErrorCode::EmptyBody,
        ErrorCode::UnsupportedMediaType,
        ErrorCode::PayloadTooLarge,
        ErrorCode::InvalidImage,
        ErrorCode::ImageTooLarge,
        ErrorCode::Unauthenticated,
        ErrorCode::PermissionDenied,
        ErrorCode::NotFound,
        ErrorCode::MethodNotAllowed,
        ErrorCode::NoActiveModel,
        ErrorCode::AlreadyExists,
        ErrorCode::FailedPrecondition,
        ErrorCode::Overloaded,
        ErrorCode::Timeout,
        ErrorCode::Unavailable,
        ErrorCode::Internal,
    ];

    #[test]
    fn client_errors_are_4xx_and_never_grpc_internal() {
        for code in ALL {
            let status = code.http_status();
            let server_side = matches!(
                code,
                ErrorCode::Overloaded
                    | ErrorCode::Timeout
                    | ErrorCode::Unavailable
                    | ErrorCode::Internal
            );
            assert_eq!(status.is_server_error(), server_side, "{code:?}");
            assert_eq!(status.is_client_error(), !server_side, "{code:?}");
            if !server_side {
                assert_ne!(code.grpc_code(), tonic::Code::Internal, "{code:?}");
            }
        }
    }

    #[test]
    fn codes_are_distinct_snake_case_strings() {
        let mut seen = std::collections::HashSet::new();
        for code in ALL {
            let s = code.as_str();
            assert!(s.chars().all(|c| c.is_ascii_lowercase() || c == '_'), "{s}");
            assert!(seen.insert(s), "duplicate {s}");
        }
    }

    #[test]
    fn internal_errors_hide_their_cause_from_clients() {
        let e = ApiError::internal(anyhow::anyhow!("password=hunter2 at /srv/db"));
        assert_eq!(e.client_message(), "internal error");
        let status: tonic::Status = e.into();
        assert!(!status.message().contains("hunter2"));
        assert_eq!(status.code(), tonic::Code::Internal);
    }
}
