//! Reading a request body under the slow-client limits, before admission: the whole body
//! within `body_timeout_ms` (and the request's deadline), at most `max_body_bytes`, and,
//! after a grace of [`BODY_RATE_GRACE`], at no less than `body_min_rate` bytes per second
//! on average (as Apache's `mod_reqtimeout` `MinRate`): a trickled body is cut with 408
//! long before the timeout, so it holds an upload permit for about a second, not ten.

use crate::error::ApiError;
use axum::body::{Body, Bytes, HttpBody};
use std::pin::Pin;
use tokio::time::{Duration, Instant};

/// How long a body may arrive at any rate before the minimum rate applies.
pub const BODY_RATE_GRACE: Duration = Duration::from_secs(1);

/// The limits of one body read.
pub(crate) struct BodyLimits {
    pub cap: usize,
    /// Bytes per second; 0 = no minimum rate.
    pub min_rate: u64,
    /// When the body timeout expires.
    pub body_deadline: Instant,
    /// The request's hard deadline (504 instead of 408 when it comes first).
    pub hard: Instant,
    pub body_timeout_ms: u64,
    pub request_timeout_ms: u64,
}

/// The latest instant by which `got` bytes still meet the minimum rate.
fn rate_deadline(started: Instant, got: usize, min_rate: u64) -> Option<Instant> {
    (min_rate > 0)
        .then(|| started + BODY_RATE_GRACE + Duration::from_secs_f64(got as f64 / min_rate as f64))
}

/// Reads `body` frame by frame under `lim`.
pub(crate) async fn read_limited(mut body: Body, lim: &BodyLimits) -> Result<Bytes, ApiError> {
    let started = Instant::now();
    let mut buf: Vec<u8> = Vec::new();
    loop {
        let timeout = lim.body_deadline.min(lim.hard);
        let slow = rate_deadline(started, buf.len(), lim.min_rate).filter(|t| *t < timeout);
        let until = slow.unwrap_or(timeout);
        let next = std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx));
        let frame = match tokio::time::timeout_at(until, next).await {
            Err(_) if slow.is_some() => {
                return Err(ApiError::BodyTooSlow {
                    min_rate: lim.min_rate,
                })
            }
            Err(_) if timeout == lim.hard && lim.hard < lim.body_deadline => {
                return Err(ApiError::Timeout {
                    limit_ms: lim.request_timeout_ms,
                })
            }
            Err(_) => {
                return Err(ApiError::BodyTimeout {
                    limit_ms: lim.body_timeout_ms,
                })
            }
            Ok(None) => return Ok(Bytes::from(buf)),
            Ok(Some(Err(e))) => {
                return Err(ApiError::BadRequest(crate::request::FieldError {
                    field: "body".into(),
                    message: format!("cannot read body: {e}"),
                }))
            }
            Ok(Some(Ok(f))) => f,
        };
        if let Ok(data) = frame.into_data() {
            if buf.len() + data.len() > lim.cap {
                return Err(ApiError::TooLarge { limit: lim.cap });
            }
            buf.extend_from_slice(&data);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_deadline_grows_with_the_bytes_received() {
        let t0 = Instant::now();
        assert_eq!(rate_deadline(t0, 0, 0), None);
        assert_eq!(rate_deadline(t0, 0, 100), Some(t0 + BODY_RATE_GRACE));
        assert_eq!(
            rate_deadline(t0, 250, 100),
            Some(t0 + BODY_RATE_GRACE + Duration::from_millis(2500))
        );
    }
}
