//! A `/v1/plan` body turned into its answer: parsing and image decoding ([`parse`]), then a
//! decision's HTTP answer counted in the metrics ([`answer`]), and the one-thread pool a
//! decision runs in ([`one_thread_pool`]). One home for these, used by the unbatched worker
//! (`app.rs`, on the blocking pool) and by the batch lanes (`batcher.rs`, which parse on the
//! lane thread itself).

use crate::error::ApiError;
use crate::metrics::Metrics;
use crate::request::{build_context, parse_plan_request, FieldError};
use crate::response::PlanResponse;
use gvla_core::{Context, Horizons};
use gvla_hybrid::{HybridError, HybridOutput, RouteMode};
use std::time::Instant;

/// A rayon pool of one thread named `name`, for a decision to run in: the row decoder splits
/// a step's rows over the calling pool (`row_step`), and from outside any pool that is the
/// global one, whose threads then wake on the cores other decisions hold. Measured for the
/// lanes: 668–689 req/s with the global pool against 932–978 on their own threads
/// (BENCHMARKS.md, "Batched serving with the prefill on rows"); for the unbatched workers,
/// BENCHMARKS.md, session 27.
pub(crate) fn one_thread_pool(
    name: &'static str,
) -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(move |_| name.into())
        .build()
}

/// What a request ends as: its mode (for metrics; "-" when it never parsed) and the answer.
pub(crate) type Outcome = (&'static str, Result<PlanResponse, ApiError>);

/// A request parsed into a decision: context, mode, deadline (from arrival: queueing
/// eats into the caller's budget) and the image decoding time.
pub(crate) struct Parsed {
    pub ctx: Context,
    pub mode: RouteMode,
    pub deadline: Option<Instant>,
    pub decode_image_ms: f64,
}

/// Parses the body and decodes the image (CPU work: never on an executor thread).
pub(crate) fn parse(
    horizons: &Horizons,
    body: &[u8],
    arrived: Instant,
) -> Result<Parsed, (&'static str, ApiError)> {
    let req = parse_plan_request(body, horizons).map_err(|e| ("-", ApiError::BadRequest(e)))?;
    let mode = req.mode.as_str();
    let t = Instant::now();
    let ctx = build_context(&req.image_bytes, req.history, horizons)
        .map_err(|e| (mode, ApiError::BadRequest(e)))?;
    Ok(Parsed {
        ctx,
        mode: req.mode,
        deadline: req.deadline.map(|d| arrived + d),
        decode_image_ms: t.elapsed().as_secs_f64() * 1e3,
    })
}

/// A decision's HTTP answer, counted in the metrics.
pub(crate) fn answer(
    metrics: &Metrics,
    mode: &'static str,
    result: Result<HybridOutput, HybridError>,
    queue_ms: f64,
    decode_image_ms: f64,
) -> Outcome {
    match result {
        Ok(out) => {
            metrics.decision(&out, queue_ms);
            (mode, Ok(PlanResponse::new(out, queue_ms, decode_image_ms)))
        }
        Err(HybridError::NoLatentTier) => {
            let e = FieldError {
                field: "mode".into(),
                message: "mode \"latent\" needs a latent tier; this server has none (gvla serve --latent)".into(),
            };
            (mode, Err(ApiError::BadRequest(e)))
        }
        Err(e) => {
            tracing::warn!(error = %e, "decision failed");
            (mode, Err(ApiError::Internal(e.to_string())))
        }
    }
}
