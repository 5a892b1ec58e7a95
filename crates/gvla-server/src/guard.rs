//! Request checks before any body byte is read: the bearer token (where the server has
//! one) and the body's `Content-Type`.

use crate::error::ApiError;
use crate::ServerConfig;
use axum::http::{header, HeaderMap};

/// `Authorization: Bearer <token>` must match `config.auth_token`, where set.
pub(crate) fn authorised(config: &ServerConfig, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(want) = config.auth_token.as_deref() else {
        return Ok(());
    };
    let got = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    match got {
        Some(t) if constant_time_eq(t.as_bytes(), want.trim().as_bytes()) => Ok(()),
        _ => Err(ApiError::Unauthorized),
    }
}

/// Compares without an early exit, so the answer time does not tell how much of a
/// guessed token was right.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let diff = a
        .iter()
        .zip(b)
        .fold(a.len() ^ b.len(), |d, (x, y)| d | usize::from(x ^ y));
    diff == 0
}

/// A body whose `Content-Type` is set must be JSON (`application/json`, parameters such
/// as `charset` allowed). An absent header is accepted: the body is parsed as JSON anyway.
pub(crate) fn json_body(headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(v) = headers.get(header::CONTENT_TYPE) else {
        return Ok(());
    };
    let text = v.to_str().unwrap_or("");
    let mime = text.split(';').next().unwrap_or("").trim();
    if mime.eq_ignore_ascii_case("application/json") {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMediaType {
            found: text.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    #[test]
    fn tokens_and_content_types() {
        let cfg = ServerConfig {
            auth_token: Some("s3cret".into()),
            ..ServerConfig::default()
        };
        let mut h = HeaderMap::new();
        assert!(authorised(&cfg, &h).is_err());
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer s3cre"),
        );
        assert!(authorised(&cfg, &h).is_err());
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer s3cret"),
        );
        assert!(authorised(&cfg, &h).is_ok());
        assert!(authorised(&ServerConfig::default(), &HeaderMap::new()).is_ok());
        assert!(json_body(&h).is_ok());
        h.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json; charset=utf-8"),
        );
        assert!(json_body(&h).is_ok());
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain"));
        assert!(json_body(&h).is_err());
    }
}
