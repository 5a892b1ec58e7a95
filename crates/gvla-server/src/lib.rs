//! HTTP planning service (axum) over the hybrid policy: /v1/plan, /healthz, Prometheus /metrics, limits and graceful shutdown.
