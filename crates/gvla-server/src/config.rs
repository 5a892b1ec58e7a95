//! `ServerConfig`: the limits and settings of one server.

pub use crate::batcher::BatchConfig;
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
    /// A client must send a request's complete headers within this; else the connection
    /// is closed (slow-loris clients never reach a handler).
    pub header_timeout_ms: u64,
    /// A `/v1/plan` body must arrive completely within this (at the 8 MiB cap a minimum
    /// rate of ~0.8 MiB/s); else 408. Bodies are read *before* an admission slot is
    /// taken, so a slow upload never holds a slot that a ready request could use.
    pub body_timeout_ms: u64,
    /// After the first second (`BODY_RATE_GRACE`), a body must keep arriving at no less than
    /// this many bytes/s on average, else 408 `body_too_slow` (0 = no minimum rate).
    pub body_min_rate: u64,
    /// Bodies being read at once; beyond it, 503 (bounds the memory slow uploads hold).
    pub max_uploads: usize,
    /// Open connections; further clients wait in the listen backlog.
    pub max_connections: usize,
    /// Where set, `/v1/plan` and `/metrics` need `Authorization: Bearer <token>` (401
    /// otherwise); `/healthz` and `/openapi.json` stay open for probes.
    #[serde(skip_serializing)]
    pub auth_token: Option<String>,
    /// Batched serving across requests (continuous batching; `batcher.rs`).
    pub batch: BatchConfig,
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
            header_timeout_ms: 5_000,
            body_timeout_ms: 10_000,
            body_min_rate: 4096,
            max_uploads: 64,
            max_connections: 256,
            auth_token: None,
            batch: BatchConfig::default(),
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
