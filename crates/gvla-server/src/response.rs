//! JSON bodies the server returns (documented in `openapi.json`).

use gvla_governor::{RouterKind, TierThresholds};
use gvla_hybrid::{mode_str, HybridOutput};
use serde::Serialize;

#[derive(Debug, Serialize)]
pub struct FallbackBody {
    pub reason: &'static str,
    pub detail: String,
}

#[derive(Debug, Serialize)]
pub struct TimingsBody {
    pub queue_ms: f64,
    pub prefill_ms: f64,
    pub governor_ms: f64,
    pub decode_fast_ms: Option<f64>,
    pub decode_slow_ms: Option<f64>,
    pub decode_latent_ms: Option<f64>,
    /// Queue + the hybrid decision (image decoding excluded, it is `decode_image_ms`).
    pub total_ms: f64,
    pub decode_image_ms: f64,
}

#[derive(Debug, Serialize)]
pub struct TokensBody {
    pub prompt: usize,
    pub reasoning: usize,
    pub action: usize,
}

#[derive(Debug, Serialize)]
pub struct PlanResponse {
    /// H rows of [dx, dy, dtheta], body frame of x_t.
    pub waypoints: Vec<[f64; 3]>,
    pub mode_requested: &'static str,
    pub route: &'static str,
    pub tier: &'static str,
    pub mode_used: &'static str,
    pub score: f32,
    pub threshold: f32,
    pub reasoning: Option<String>,
    pub fallback: Option<FallbackBody>,
    pub slow_path: Option<&'static str>,
    pub deadline_missed: bool,
    pub tokens: TokensBody,
    pub timings: TimingsBody,
}

impl PlanResponse {
    pub fn new(out: HybridOutput, queue_ms: f64, decode_image_ms: f64) -> Self {
        let t = out.timings;
        Self {
            waypoints: out
                .waypoints
                .iter()
                .map(|w| [w.dx, w.dy, w.dtheta])
                .collect(),
            mode_requested: out.mode_requested.as_str(),
            route: mode_str(out.route),
            tier: out.tier.as_str(),
            mode_used: mode_str(out.mode_used),
            score: out.score,
            threshold: out.threshold,
            reasoning: out.reasoning,
            fallback: out.fallback.map(|f| FallbackBody {
                reason: f.reason.as_str(),
                detail: f.detail,
            }),
            slow_path: out.slow_path.map(|p| p.as_str()),
            deadline_missed: out.deadline_missed,
            tokens: TokensBody {
                prompt: out.tokens.prompt,
                reasoning: out.tokens.reasoning,
                action: out.tokens.action,
            },
            timings: TimingsBody {
                queue_ms,
                prefill_ms: t.prefill_ms,
                governor_ms: t.governor_ms,
                decode_fast_ms: t.decode_fast_ms,
                decode_slow_ms: t.decode_slow_ms,
                decode_latent_ms: t.decode_latent_ms,
                total_ms: queue_ms + t.total_ms,
                decode_image_ms,
            },
        }
    }
}

/// Every non-200 answer: `{"error": {"code", "message", "field"}}`.
#[derive(Debug, Serialize)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize)]
pub struct ErrorDetail {
    pub code: &'static str,
    pub message: String,
    /// The offending request field, for 400s.
    pub field: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct HealthBody {
    pub status: &'static str,
    pub policy: String,
    pub reasoner: Option<String>,
    /// The latent tier's student and the three-tier thresholds `auto` routes by.
    pub latent: Option<String>,
    pub tier_thresholds: Option<TierThresholds>,
    /// The router's name (`Router::name`) and kind (governor, mahalanobis, aesop).
    pub router: String,
    pub router_kind: RouterKind,
    /// The router's name again, under the key of the governor-only API.
    pub governor: String,
    pub threshold: f32,
    pub slow_path: &'static str,
    pub max_concurrency: usize,
    pub max_queue: usize,
}
