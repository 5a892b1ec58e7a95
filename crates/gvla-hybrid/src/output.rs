//! What one hybrid decision returns, with its honest per-stage latency accounting.

use gvla_core::Waypoint;
use gvla_governor::Tier;
use gvla_policy::{Mode, TokenCounts};
use serde::{Deserialize, Serialize};

/// The mode a caller asks for: `auto` routes by the governor (eq. 8, or three-tier routing
/// where the hybrid has a latent tier); `fast`, `slow` (textual) and `latent` force a tier
/// (evaluation, debugging).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RouteMode {
    #[default]
    Auto,
    Fast,
    Slow,
    /// The latent student π_z (issue 11); only where the hybrid has a latent tier.
    Latent,
}

impl RouteMode {
    pub fn as_str(self) -> &'static str {
        match self {
            RouteMode::Auto => "auto",
            RouteMode::Fast => "fast",
            RouteMode::Slow => "slow",
            RouteMode::Latent => "latent",
        }
    }

    /// Parses the wire names `auto`, `fast`, `slow`, `latent`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "auto" => Some(RouteMode::Auto),
            "fast" => Some(RouteMode::Fast),
            "slow" => Some(RouteMode::Slow),
            "latent" => Some(RouteMode::Latent),
            _ => None,
        }
    }
}

/// The wire name of a policy mode.
pub fn mode_str(mode: Mode) -> &'static str {
    match mode {
        Mode::Fast => "fast",
        Mode::Slow => "slow",
    }
}

/// Where the slow plan comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SlowPath {
    /// theta_b = theta_s: `Prefilled::decode_slow` continues from the shared image+history
    /// KV cache of the fast prefill (no second prefill of the shared context).
    SharedKv,
    /// theta_b != theta_s: a separate reasoner runs a complete `plan(Slow)` call.
    Reasoner,
}

impl SlowPath {
    pub fn as_str(self) -> &'static str {
        match self {
            SlowPath::SharedKv => "shared_kv",
            SlowPath::Reasoner => "reasoner",
        }
    }
}

/// Why a decision came back with a fallback plan: a slow (or latent) decision with the fast
/// plan, or any decision with the constant-velocity plan where the fast text did not parse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FallbackReason {
    /// The slow (or latent) path could not finish before the deadline.
    DeadlineExceeded,
    /// The slow model's text did not parse into waypoints.
    Unparseable,
    /// The slow path failed for another reason (model error); the detail says which.
    SlowError,
    /// The fast output did not parse either: the plan is the constant-velocity
    /// extrapolation of the history (`gvla_policy::fast_fallback`); the detail gives the
    /// fast error (after the slow one where the slow path ran).
    FastUnparseable,
}

impl FallbackReason {
    pub const ALL: [FallbackReason; 4] = [
        FallbackReason::DeadlineExceeded,
        FallbackReason::Unparseable,
        FallbackReason::SlowError,
        FallbackReason::FastUnparseable,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            FallbackReason::DeadlineExceeded => "deadline_exceeded",
            FallbackReason::Unparseable => "unparseable",
            FallbackReason::SlowError => "slow_error",
            FallbackReason::FastUnparseable => "fast_unparseable",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fallback {
    pub reason: FallbackReason,
    /// The underlying error, as text.
    pub detail: String,
}

/// Wall time per stage, milliseconds. A stage that did not run is `None`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct HybridTimings {
    /// Prefill of the shared context + l_b by the base policy.
    pub prefill_ms: f64,
    /// The governor's score on the terminal embedding (in a continuous batch, the scoring
    /// of the decision's admission group, which it waited for, as for the group's prefill).
    pub governor_ms: f64,
    /// Decoding the fast plan from the prefill.
    pub decode_fast_ms: Option<f64>,
    /// The slow path: decode with KV reuse, or the reasoner's complete call (incl. its
    /// own prefill), or the time spent before giving up at the deadline.
    pub decode_slow_ms: Option<f64>,
    /// The latent tier: the student's complete latent call (its own prefill, M latent
    /// steps, one parallel readout), or the time spent before giving up at the deadline.
    #[serde(default)]
    pub decode_latent_ms: Option<f64>,
    /// From entering `HybridPolicy::plan` to its return.
    pub total_ms: f64,
}

/// One hybrid decision.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HybridOutput {
    /// H future waypoints u_{t+k|t}, body frame of x_t.
    pub waypoints: Vec<Waypoint>,
    pub mode_requested: RouteMode,
    /// The mode the route chose (governor or forced): `Slow` for the textual and the latent
    /// tier alike; `tier` tells them apart.
    pub route: Mode,
    /// The tier the route chose (fast, latent or textual).
    pub tier: Tier,
    /// The mode whose plan is returned (differs from `route` after a fallback).
    pub mode_used: Mode,
    /// r_phi on this decision's terminal embedding (computed in every mode).
    pub score: f32,
    pub threshold: f32,
    /// The chain of thought when the slow plan is returned.
    pub reasoning: Option<String>,
    pub fallback: Option<Fallback>,
    /// How the slow plan was produced, when the slow path ran.
    pub slow_path: Option<SlowPath>,
    /// True when the answer came back after the caller's deadline (the fast plan is the
    /// floor: it is always completed, even late).
    pub deadline_missed: bool,
    /// Token counts of the returned plan.
    pub tokens: TokenCounts,
    pub timings: HybridTimings,
}
