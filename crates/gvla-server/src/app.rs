//! Routes and handlers. CPU work (JSON parsing, image decoding, the model) runs off the
//! executor: unbatched, on tokio's blocking pool behind a semaphore of `max_concurrency`
//! permits; batched, on the lanes (`batcher.rs`). Admission beyond concurrency + queue is
//! refused at once with 503, so the executor threads only move bytes.

use crate::batcher::{Batcher, Job};
use crate::decide::{answer, one_thread_pool, parse, Outcome};
use crate::error::{error_response, ApiError};
use crate::guard;
use crate::metrics::Metrics;
use crate::response::{ErrorDetail, HealthBody};
use crate::ServerConfig;
use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use gvla_hybrid::HybridPolicy;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::Semaphore;

/// The OpenAPI 3.1 document of this API, served at `/openapi.json`.
pub const OPENAPI_JSON: &str = include_str!("../openapi.json");

pub(crate) struct AppState {
    pub hybrid: Arc<HybridPolicy>,
    pub config: ServerConfig,
    pub metrics: Arc<Metrics>,
    /// The batch lanes, where batching is on and the hybrid can batch.
    pub batcher: Option<Batcher>,
    /// Admission: concurrency + queue permits, taken without waiting.
    pub slots: Arc<Semaphore>,
    /// Workers: concurrency permits, held while a decision runs on the blocking pool.
    pub workers: Arc<Semaphore>,
    /// Bodies being read (before admission): `max_uploads` permits.
    pub uploads: Arc<Semaphore>,
}

impl AppState {
    pub fn new(hybrid: Arc<HybridPolicy>, config: ServerConfig) -> Self {
        let metrics = Arc::new(Metrics::default());
        let batcher = Batcher::start(&hybrid, &config, &metrics);
        // Batched, each lane holds up to `max_batch` decisions at once.
        let running = match &batcher {
            Some(_) => config.max_concurrency * config.batch.max_batch,
            None => config.max_concurrency,
        };
        Self {
            slots: Arc::new(Semaphore::new(running + config.max_queue)),
            workers: Arc::new(Semaphore::new(config.max_concurrency)),
            uploads: Arc::new(Semaphore::new(config.max_uploads)),
            hybrid,
            config,
            metrics,
            batcher,
        }
    }

    fn in_flight(&self) -> usize {
        if let Some(b) = &self.batcher {
            return b.load().0;
        }
        self.config.max_concurrency - self.workers.available_permits()
    }

    fn queued(&self) -> usize {
        if let Some(b) = &self.batcher {
            return b.load().1;
        }
        let admitted =
            self.config.max_concurrency + self.config.max_queue - self.slots.available_permits();
        admitted.saturating_sub(self.in_flight())
    }
}

pub(crate) fn router(state: Arc<AppState>) -> axum::Router {
    axum::Router::new()
        .route("/v1/plan", post(plan))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
}

async fn method_not_allowed() -> Response {
    let detail = ErrorDetail {
        code: "method_not_allowed",
        message: "method not allowed on this endpoint (see /openapi.json)".into(),
        field: None,
    };
    error_response(StatusCode::METHOD_NOT_ALLOWED, detail)
}

async fn not_found() -> Response {
    let detail = ErrorDetail {
        code: "not_found",
        message: "no such endpoint (see /openapi.json)".into(),
        field: None,
    };
    error_response(StatusCode::NOT_FOUND, detail)
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI_JSON).into_response()
}

async fn healthz(State(st): State<Arc<AppState>>) -> Response {
    let h = &st.hybrid;
    let body = HealthBody {
        status: "ok",
        policy: h.base().info().name,
        reasoner: h.reasoner().map(|r| r.info().name),
        latent: h.latent().map(|l| l.student.info().name),
        tier_thresholds: h.latent().map(|l| l.tiers),
        router: h.router().name(),
        router_kind: h.router().kind(),
        governor: h.router().name(),
        threshold: h.threshold(),
        slow_path: h.slow_path().as_str(),
        max_concurrency: st.config.max_concurrency,
        max_queue: st.config.max_queue,
    };
    st.metrics.request("healthz", "-", 200);
    axum::Json(body).into_response()
}

async fn metrics(State(st): State<Arc<AppState>>, headers: HeaderMap) -> Response {
    if let Err(e) = guard::authorised(&st.config, &headers) {
        st.metrics.request("metrics", "-", e.status().as_u16());
        return e.into_response();
    }
    st.metrics.request("metrics", "-", 200);
    let text = st.metrics.render(st.in_flight(), st.queued());
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response()
}

async fn plan(State(st): State<Arc<AppState>>, headers: HeaderMap, body: Body) -> Response {
    let (mode, result) = plan_inner(&st, &headers, body).await;
    let resp = match result {
        Ok(r) => axum::Json(r).into_response(),
        Err(e) => {
            match &e {
                ApiError::Overloaded => st.metrics.rejection("overload"),
                ApiError::TooLarge { .. } => st.metrics.rejection("body_too_large"),
                ApiError::Timeout { .. } => st.metrics.rejection("timeout"),
                ApiError::BodyTimeout { .. } => st.metrics.rejection("body_timeout"),
                ApiError::BodyTooSlow { .. } => st.metrics.rejection("body_too_slow"),
                ApiError::Unauthorized => st.metrics.rejection("unauthorized"),
                _ => {}
            }
            e.into_response()
        }
    };
    st.metrics.request("plan", mode, resp.status().as_u16());
    resp
}

/// Returns the requested mode (for metrics; "-" when the request never parsed) and the answer.
async fn plan_inner(st: &Arc<AppState>, headers: &HeaderMap, body: Body) -> Outcome {
    let arrived = Instant::now();
    let limit_ms = st.config.request_timeout_ms;
    let hard = tokio::time::Instant::from_std(arrived + Duration::from_millis(limit_ms));
    let cap = st.config.max_body_bytes;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > cap as u64) {
        return ("-", Err(ApiError::TooLarge { limit: cap }));
    }
    if let Err(e) = guard::authorised(&st.config, headers).and(guard::json_body(headers)) {
        return ("-", Err(e));
    }
    // The body first, under its own timeout and outside admission: a slow upload holds an
    // upload permit (bounded), never a slot that a ready request could use.
    let bytes = match read_body(st, body, hard).await {
        Ok(b) => b,
        Err(e) => return ("-", Err(e)),
    };
    // Admission without waiting: an overloaded server answers in microseconds.
    let Ok(slot) = st.slots.clone().try_acquire_owned() else {
        return ("-", Err(ApiError::Overloaded));
    };
    if st.batcher.is_some() {
        return plan_batched(st, bytes, slot, arrived, hard).await;
    }
    let worker = match tokio::time::timeout_at(hard, st.workers.clone().acquire_owned()).await {
        Err(_) => return ("-", Err(ApiError::Timeout { limit_ms })),
        Ok(Err(_)) => return ("-", Err(ApiError::Internal("worker pool closed".into()))),
        Ok(Ok(w)) => w,
    };
    let queue_ms = arrived.elapsed().as_secs_f64() * 1e3;
    let state = Arc::clone(st);
    // The permits move into the task: a decision that outlives its HTTP timeout still
    // occupies its worker until it returns, so concurrency stays truly bounded.
    let task = tokio::task::spawn_blocking(move || {
        let _slot = slot;
        let _worker = worker;
        on_worker_pool(|| decide(&state, &bytes, arrived, queue_ms))
    });
    match tokio::time::timeout_at(hard, task).await {
        Err(_) => ("-", Err(ApiError::Timeout { limit_ms })),
        Ok(Err(e)) => (
            "-",
            Err(ApiError::Internal(format!("decision task failed: {e}"))),
        ),
        Ok(Ok(r)) => r,
    }
}

/// Reads the body under the slow-client limits (`body.rs`), holding one of `max_uploads`
/// permits meanwhile.
async fn read_body(
    st: &AppState,
    body: Body,
    hard: tokio::time::Instant,
) -> Result<axum::body::Bytes, ApiError> {
    let Ok(_upload) = st.uploads.clone().try_acquire_owned() else {
        return Err(ApiError::Overloaded);
    };
    let c = &st.config;
    let limits = crate::body::BodyLimits {
        cap: c.max_body_bytes,
        min_rate: c.body_min_rate,
        body_deadline: tokio::time::Instant::now() + Duration::from_millis(c.body_timeout_ms),
        hard,
        body_timeout_ms: c.body_timeout_ms,
        request_timeout_ms: c.request_timeout_ms,
    };
    crate::body::read_limited(body, &limits).await
}

/// The batched path: the raw body goes to a lane, which parses it on its own thread
/// (no hop through the blocking pool: the lanes already take the cores) and answers it
/// (the admission slot travels with it until answered).
async fn plan_batched(
    st: &Arc<AppState>,
    bytes: axum::body::Bytes,
    slot: tokio::sync::OwnedSemaphorePermit,
    arrived: Instant,
    hard: tokio::time::Instant,
) -> Outcome {
    let limit_ms = st.config.request_timeout_ms;
    let Some(batcher) = &st.batcher else {
        return ("-", Err(ApiError::Internal("no batch lanes".into())));
    };
    let (tx, rx) = tokio::sync::oneshot::channel();
    batcher.submit(Job {
        body: bytes,
        arrived,
        reply: tx,
        slot,
    });
    match tokio::time::timeout_at(hard, rx).await {
        Err(_) => ("-", Err(ApiError::Timeout { limit_ms })),
        Ok(Err(_)) => ("-", Err(ApiError::Internal("batch lane stopped".into()))),
        Ok(Ok(outcome)) => outcome,
    }
}

/// Runs `f` in the calling blocking thread's own one-thread rayon pool (made on its first
/// decision), as a lane runs its steps: on the global pool, an unbatched decision's row
/// steps woke its threads on the core the other worker held — rayon's waits and futex
/// wake-ups were most of the unbatched server's 19 % of samples in the kernel (`perf`,
/// BENCHMARKS.md, session 27).
fn on_worker_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    thread_local! {
        static POOL: Option<rayon::ThreadPool> = one_thread_pool("gvla-worker-pool")
            .inspect_err(|e| tracing::warn!(error = %e, "no one-thread pool for a worker; it uses the global one"))
            .ok();
    }
    POOL.with(|pool| match pool {
        Some(p) => p.install(f),
        None => f(),
    })
}

/// The blocking part: parse, decode the image, run the hybrid policy.
fn decide(st: &AppState, body: &[u8], arrived: Instant, queue_ms: f64) -> Outcome {
    let p = match parse(&st.config.horizons, body, arrived) {
        Ok(p) => p,
        Err((mode, e)) => return (mode, Err(e)),
    };
    let result = st.hybrid.plan(&p.ctx, p.mode, p.deadline);
    answer(
        &st.metrics,
        p.mode.as_str(),
        result,
        queue_ms,
        p.decode_image_ms,
    )
}

#[cfg(test)]
mod tests {
    use super::on_worker_pool;

    /// An unbatched decision sees a pool of one thread (so the row decoder keeps its rows on
    /// the worker's core), the same pool on every call from one thread, and a separate one
    /// from another thread.
    #[test]
    fn a_worker_decides_on_its_own_one_thread_pool() {
        let name = || std::thread::current().name().map(str::to_owned);
        assert_eq!(on_worker_pool(rayon::current_num_threads), 1);
        assert_eq!(on_worker_pool(name).as_deref(), Some("gvla-worker-pool"));
        let first = on_worker_pool(|| std::thread::current().id());
        assert_eq!(on_worker_pool(|| std::thread::current().id()), first);
        let other = std::thread::spawn(|| on_worker_pool(|| std::thread::current().id()))
            .join()
            .unwrap();
        assert_ne!(other, first);
    }
}
