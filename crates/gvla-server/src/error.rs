//! `ServerError` (starting and running a server) and the error answers of `/v1/plan`.

use crate::request::FieldError;
use crate::response::{ErrorBody, ErrorDetail};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("cannot bind {addr}: {source}")]
    Bind {
        addr: String,
        #[source]
        source: std::io::Error,
    },
    #[error("server: {0}")]
    Io(#[from] std::io::Error),
    #[error("invalid config: {0}")]
    Config(String),
    #[error("server task failed: {0}")]
    Join(String),
}

/// The error answers of `/v1/plan`.
#[derive(Debug)]
pub(crate) enum ApiError {
    BadRequest(FieldError),
    TooLarge {
        limit: usize,
    },
    Overloaded,
    Timeout {
        limit_ms: u64,
    },
    /// The body did not arrive within `body_timeout_ms` (a slow or stalled upload).
    BodyTimeout {
        limit_ms: u64,
    },
    /// The body arrived below `body_min_rate` bytes/s after the grace second (trickled).
    BodyTooSlow {
        min_rate: u64,
    },
    /// `Content-Type` is set and is not JSON.
    UnsupportedMediaType {
        found: String,
    },
    /// No or a wrong bearer token where the server has one.
    Unauthorized,
    Internal(String),
}

impl ApiError {
    pub(crate) fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Overloaded => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Timeout { .. } => StatusCode::GATEWAY_TIMEOUT,
            ApiError::BodyTimeout { .. } | ApiError::BodyTooSlow { .. } => {
                StatusCode::REQUEST_TIMEOUT
            }
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn detail(self) -> ErrorDetail {
        let (code, message, field) = match self {
            ApiError::BadRequest(e) => ("invalid_request", e.message, Some(e.field)),
            ApiError::TooLarge { limit } => (
                "body_too_large",
                format!("request body exceeds {limit} bytes"),
                Some("body".to_string()),
            ),
            ApiError::Overloaded => (
                "overloaded",
                "all workers and queue slots are busy; retry later".to_string(),
                None,
            ),
            ApiError::Timeout { limit_ms } => (
                "timeout",
                format!("request did not complete within {limit_ms} ms"),
                None,
            ),
            ApiError::BodyTimeout { limit_ms } => (
                "body_timeout",
                format!("request body did not arrive within {limit_ms} ms"),
                Some("body".to_string()),
            ),
            ApiError::BodyTooSlow { min_rate } => (
                "body_too_slow",
                format!("request body arrived below the minimum rate of {min_rate} bytes/s"),
                Some("body".to_string()),
            ),
            ApiError::UnsupportedMediaType { found } => (
                "unsupported_media_type",
                format!("Content-Type is {found:?}; send application/json"),
                None,
            ),
            ApiError::Unauthorized => (
                "unauthorized",
                "missing or wrong `Authorization: Bearer <token>`".to_string(),
                None,
            ),
            ApiError::Internal(m) => ("internal", m, None),
        };
        ErrorDetail {
            code,
            message,
            field,
        }
    }
}

pub(crate) fn error_response(status: StatusCode, detail: ErrorDetail) -> Response {
    (status, axum::Json(ErrorBody { error: detail })).into_response()
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let overloaded = matches!(self, ApiError::Overloaded);
        let unauthorized = matches!(self, ApiError::Unauthorized);
        let mut resp = error_response(status, self.detail());
        if overloaded {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        }
        if unauthorized {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}
