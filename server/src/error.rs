//! One error type for every handler, rendered as `{"error": {"code", "message", "field"}}`.
//!
//! Invariant: bad input is always a 4xx with a message that says what to fix. Only faults of the
//! server itself (database, disk) become a 500, whose body is generic; the real error is logged
//! here, once, with `tracing`.
//!
//! The extractors at the bottom (`AppJson`, `AppQuery`, `AppPath`) wrap axum's so that their
//! rejections (malformed JSON, wrong types, unknown fields, bad ids) take the same shape.

use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("missing or unknown token: send `Authorization: Bearer <token>`")]
    Unauthorized,
    #[error("this route needs the {needed} role; the token has {has}")]
    Forbidden {
        needed: &'static str,
        has: &'static str,
    },
    /// A worker acting as another worker (a lease poll under another id, a key registered
    /// with another token).
    #[error("{0}")]
    NotThisWorker(String),
    #[error("no {what} with id {id}")]
    NotFound { what: &'static str, id: String },
    #[error("no route {0}")]
    NoRoute(String),
    #[error("method not allowed")]
    MethodNotAllowed,
    /// The request is well-formed but the resource's state forbids it (stale lease, a chain that
    /// cannot be paused any more).
    #[error("{0}")]
    Conflict(String),
    /// Syntactically broken input (malformed JSON, a query string that does not parse).
    #[error("{message}")]
    BadRequest {
        message: String,
        field: Option<String>,
    },
    /// Well-formed input whose values are wrong; `field` names the culprit.
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error("{0}")]
    TooLarge(String),
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
}

impl ApiError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ApiError::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn not_found(what: &'static str, id: impl Into<String>) -> Self {
        ApiError::NotFound {
            what,
            id: id.into(),
        }
    }

    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden { .. } | ApiError::NotThisWorker(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound { .. } | ApiError::NoRoute(_) => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::BadRequest { .. } => StatusCode::BAD_REQUEST,
            ApiError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Store(e) => e.status(),
            ApiError::Io(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// A stable, machine-readable name for the error.
    pub fn code(&self) -> &'static str {
        match self {
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden { .. } | ApiError::NotThisWorker(_) => "forbidden",
            ApiError::NotFound { .. } | ApiError::NoRoute(_) => "not_found",
            ApiError::MethodNotAllowed => "method_not_allowed",
            ApiError::Conflict(_) => "conflict",
            ApiError::BadRequest { .. } => "bad_request",
            ApiError::Invalid { .. } => "invalid",
            ApiError::TooLarge(_) => "too_large",
            ApiError::UnsupportedMediaType(_) => "unsupported_media_type",
            ApiError::Store(e) => e.code(),
            ApiError::Io(_) => "internal",
        }
    }
}

/// The body of every error response (also its schema in the OpenAPI document).
#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorBody<'a> {
    error: ErrorDetail<'a>,
}

#[derive(Serialize, utoipa::ToSchema)]
pub struct ErrorDetail<'a> {
    /// Stable and machine-readable, e.g. `invalid`, `stale_lease`, `not_found`.
    code: &'a str,
    message: String,
    /// The culprit in the request, e.g. `chain[2]` or `sha256`.
    field: Option<&'a str>,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let message = if status.is_server_error() {
            // N.B. the cause stays in the log: a database error can quote internals.
            tracing::error!(error = %self, "request failed");
            "internal error; the server log has the details".to_string()
        } else {
            self.to_string()
        };
        let field = match &self {
            ApiError::Invalid { field, .. } => Some(field.as_str()),
            ApiError::BadRequest { field, .. } => field.as_deref(),
            ApiError::Store(e) => e.field(),
            _ => None,
        };
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code(),
                message,
                field,
            },
        };
        (status, axum::Json(body)).into_response()
    }
}

impl From<crate::store::checkpoints::RecordError> for ApiError {
    fn from(e: crate::store::checkpoints::RecordError) -> Self {
        use crate::store::checkpoints::RecordError;
        match e {
            RecordError::Store(e) => ApiError::Store(e),
            RecordError::Publish(e) => ApiError::Io(e),
        }
    }
}

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        let message = rejection.body_text();
        match rejection.status() {
            StatusCode::PAYLOAD_TOO_LARGE => {
                ApiError::TooLarge("request body larger than the JSON body limit".to_string())
            }
            StatusCode::UNSUPPORTED_MEDIA_TYPE => ApiError::UnsupportedMediaType(message),
            // Axum answers 422 for JSON that parses but does not fit the type (wrong types,
            // unknown or missing fields), 400 for JSON that does not parse.
            StatusCode::UNPROCESSABLE_ENTITY => ApiError::Invalid {
                field: "body".to_string(),
                message,
            },
            _ => ApiError::BadRequest {
                message,
                field: Some("body".to_string()),
            },
        }
    }
}

impl From<QueryRejection> for ApiError {
    fn from(rejection: QueryRejection) -> Self {
        ApiError::BadRequest {
            message: rejection.body_text(),
            field: Some("query".to_string()),
        }
    }
}

impl From<PathRejection> for ApiError {
    fn from(rejection: PathRejection) -> Self {
        ApiError::BadRequest {
            message: rejection.body_text(),
            field: Some("path".to_string()),
        }
    }
}

/// `axum::Json` whose rejections are [`ApiError`]s; also a JSON response.
#[derive(Debug, FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct AppJson<T>(pub T);

impl<T: Serialize> IntoResponse for AppJson<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

/// `axum::extract::Query` whose rejections are [`ApiError`]s.
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct AppQuery<T>(pub T);

/// `axum::extract::Path` whose rejections are [`ApiError`]s (a malformed UUID is a 400).
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct AppPath<T>(pub T);

pub type ApiResult<T> = Result<T, ApiError>;
