//! The error model of every route: `{"error": {"code", "message", "field"?}}`
//! with the HTTP status DESIGN.md assigns, and a JSON extractor whose
//! rejections use it.

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, JsonRejection};
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::pipeline::PipelineError;
use crate::rigs::RigError;
use crate::session::SessionError;

/// The error code of a response, left in its extensions for the metrics layer.
#[derive(Debug, Clone, Copy)]
pub struct ErrorCode(pub &'static str);

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable machine-readable code, e.g. `malformed_json`, `invalid_request`, `overloaded`.
    pub code: String,
    /// Human-readable explanation.
    pub message: String,
    /// JSON path of the offending field (`frames[3].views[1].keypoints`), when one is to blame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub field: Option<String>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            field: None,
        }
    }

    pub fn with_field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "malformed_request", message)
    }

    /// 422: well-formed but semantically invalid; names the field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        let field = field.into();
        let message = format!("{field}: {}", message.into());
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_request", message).with_field(field)
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    pub fn payload_too_large(message: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", message)
    }

    pub fn overloaded(limit: usize) -> Self {
        Self::new(
            StatusCode::TOO_MANY_REQUESTS,
            "overloaded",
            format!("the server is at its limit of {limit} concurrent requests; retry later"),
        )
    }

    pub fn not_ready(message: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", message)
    }

    pub fn timeout(seconds: f64) -> Self {
        Self::new(
            StatusCode::REQUEST_TIMEOUT,
            "timeout",
            format!("the request took longer than {seconds} s"),
        )
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}): {}",
            self.status.as_u16(),
            self.code,
            self.message
        )
    }
}

impl std::error::Error for ApiError {}

/// The status DESIGN.md gives each pipeline failure.
impl From<PipelineError> for ApiError {
    fn from(error: PipelineError) -> Self {
        match error {
            PipelineError::Invalid { field, message } => ApiError::invalid(field, message),
            PipelineError::TooLarge { field, message } => {
                let error = ApiError::payload_too_large(message);
                match field {
                    Some(field) => error.with_field(field),
                    None => error,
                }
            }
            PipelineError::NotReady => ApiError::not_ready(error.to_string()),
            PipelineError::Internal { message } => ApiError::internal(message),
        }
    }
}

impl ApiError {
    /// The HTTP error of a rig-store failure, naming `field` where the request is to blame.
    pub fn from_rig(error: RigError, field: &str) -> Self {
        match &error {
            RigError::InvalidId { .. } | RigError::NotFound { .. } => {
                ApiError::invalid(field, error.to_string())
            }
            RigError::NoVersion { .. } => ApiError::not_found(error.to_string()),
            RigError::InvalidCameras { field, message } => {
                ApiError::invalid(field.clone(), message.clone())
            }
            RigError::Full => ApiError::new(
                StatusCode::INSUFFICIENT_STORAGE,
                "rig_store_full",
                error.to_string(),
            ),
            RigError::Unavailable { .. } => ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "rig_store_unavailable",
                error.to_string(),
            ),
            RigError::Io { .. } | RigError::Store { .. } | RigError::UnknownStore { .. } => {
                ApiError::internal(error.to_string())
            }
        }
    }
}

/// The status each session failure gets: 404 unknown or expired, 421 for a
/// session another replica owns (the message names it), 409 for
/// frames that repeat or skip indices and for a rewritten rig, 429 when the
/// server holds its most sessions.
impl From<SessionError> for ApiError {
    fn from(error: SessionError) -> Self {
        let message = error.to_string();
        match error {
            SessionError::NotFound { .. } => {
                ApiError::new(StatusCode::NOT_FOUND, "session_not_found", message)
            }
            SessionError::Elsewhere { .. } => ApiError::new(
                StatusCode::MISDIRECTED_REQUEST,
                "session_elsewhere",
                message,
            ),
            SessionError::Full { .. } => {
                ApiError::new(StatusCode::TOO_MANY_REQUESTS, "too_many_sessions", message)
            }
            SessionError::Repeated { .. } => {
                ApiError::new(StatusCode::CONFLICT, "frames_repeated", message)
                    .with_field("first_index")
            }
            SessionError::Skipped { .. } => {
                ApiError::new(StatusCode::CONFLICT, "frames_skipped", message)
                    .with_field("first_index")
            }
            SessionError::RigChanged { .. } | SessionError::RigDeleted { .. } => {
                ApiError::new(StatusCode::CONFLICT, "rig_changed", message)
            }
            SessionError::Invalid { field, message } => ApiError::invalid(field, message),
            SessionError::TooManyFrames { .. } | SessionError::TooLarge { .. } => {
                ApiError::payload_too_large(message).with_field("frames")
            }
            SessionError::Pipeline(e) => e.into(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message,
                field: self.field,
            },
        };
        let mut response = (self.status, Json(body)).into_response();
        response.extensions_mut().insert(ErrorCode(self.code));
        response
    }
}

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        match rejection {
            JsonRejection::JsonSyntaxError(e) => Self::new(
                StatusCode::BAD_REQUEST,
                "malformed_json",
                format!("malformed JSON: {}", source_text(&e)),
            ),
            JsonRejection::JsonDataError(e) => Self::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_request",
                format!("the JSON does not match the schema: {}", source_text(&e)),
            ),
            JsonRejection::MissingJsonContentType(_) => Self::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "expected `Content-Type: application/json`",
            ),
            JsonRejection::BytesRejection(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                Self::payload_too_large(format!("request body too large: {e}"))
            }
            other => Self::new(other.status(), "malformed_request", other.body_text()),
        }
    }
}

/// The innermost serde message, which names the line/column or the field.
fn source_text(error: &dyn std::error::Error) -> String {
    let mut current = error;
    while let Some(next) = current.source() {
        current = next;
    }
    current.to_string()
}

/// `Json<T>` whose rejections are [`ApiError`]s.
pub struct ApiJson<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        Json::<T>::from_request(req, state)
            .await
            .map(|Json(value)| Self(value))
            .map_err(ApiError::from)
    }
}

impl From<BytesRejection> for ApiError {
    fn from(rejection: BytesRejection) -> Self {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            Self::payload_too_large(format!("request body too large: {rejection}"))
        } else {
            Self::new(
                rejection.status(),
                "malformed_request",
                rejection.body_text(),
            )
        }
    }
}

/// The raw body, with [`ApiError`] rejections (413 past the body limit).
pub struct ApiBytes(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for ApiBytes {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        Bytes::from_request(req, state)
            .await
            .map(Self)
            .map_err(ApiError::from)
    }
}
