//! HTTP planning service (axum) over the hybrid policy: /v1/plan, /healthz, Prometheus /metrics, limits and graceful shutdown.
//!
//! The API is documented in `openapi.json` (served at `/openapi.json`) and in
//! `docs/server.md`. Model calls run on tokio's blocking pool behind a semaphore; admission
//! beyond `max_concurrency + max_queue` is answered 503 at once.

mod app;
mod batcher;
mod body;
mod config;
mod conn;
mod decide;
mod error;
mod guard;
mod metrics;
mod request;
mod response;
mod server;

pub use app::OPENAPI_JSON;
pub use body::BODY_RATE_GRACE;
pub use config::{BatchConfig, ServerConfig};
pub use error::ServerError;
pub use request::{
    build_context, parse_plan_request, plan_request_json, FieldError, PlanRequest, MAX_IMAGE_SIDE,
    REQUEST_FIELDS,
};
pub use server::{serve_until_signal, shutdown_signal, Server, ServerBuilder, ServerHandle};
