//! `ServerConfig`: the limits and settings of one server.

use gvla_core::Horizons;
use serde::{Deserialize, Serialize};

/// Limits and settings of one server. Defaults suit the 2-core embedded default.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Largest accepted request body; larger ones get 413.
    pub max_body_bytes: usize,
    /// Decisions running at once on the blocking pool (model calls are CPU-bound).
    pub max_concurrency: usize,
    /// Admitted requests that may wait for a worker; beyond concurrency + queue, 503.
    pub max_queue: usize,
    /// Hard limit per request from arrival (body read, queue and decision); then 504.
    pub request_timeout_ms: u64,
    /// After a shutdown signal, how long in-flight requests may take to drain.
    pub shutdown_grace_ms: u64,
    /// History length and horizons the policy expects.
    pub horizons: Horizons,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            max_body_bytes: 8 << 20,
            max_concurrency: std::thread::available_parallelism().map_or(2, |n| n.get()),
            max_queue: 8,
            request_timeout_ms: 30_000,
            shutdown_grace_ms: 30_000,
            horizons: Horizons::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_fields_are_refused() {
        let c: ServerConfig = serde_json::from_str(r#"{"max_queue": 3}"#).unwrap();
        assert_eq!(c.max_queue, 3);
        let e = serde_json::from_str::<ServerConfig>(r#"{"max_queues": 3}"#).unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
    }
}
