//! The scored-decisions table: one row per decision, written by the policy scoring stage,
//! read by the governor and the evaluation. (Schema and Parquet I/O: see the governor issue.)

use gvla_core::Waypoint;
use serde::{Deserialize, Serialize};

/// One scored decision. Required columns: `decision_id`, `scene_id`, `region`,
/// `base_ade`, `slow_ade` (nullable), `base_latency_ms`, `slow_latency_ms`, `embedding`;
/// everything else is optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct ScoredDecision {
    pub decision_id: String,
    pub scene_id: String,
    pub region: String,
    /// ADE of the fast base policy, metres.
    pub base_ade: f64,
    /// ADE of the slow policy, metres; `None` where it never ran.
    pub slow_ade: Option<f64>,
    /// Wall time of a complete fast call (prefill + decode), ms.
    pub base_latency_ms: f64,
    /// Wall time of a complete slow call, ms; `None` where it never ran.
    pub slow_latency_ms: Option<f64>,
    /// h_last^(L) of the base policy.
    pub embedding: Vec<f32>,
    /// A scene-level embedding for AESOP; `None` falls back to `embedding`.
    pub scene_embedding: Option<Vec<f32>>,
    /// Prefill share of `base_latency_ms` (the part a routed decision always pays).
    pub base_prefill_ms: Option<f64>,
    pub base_waypoints: Option<Vec<Waypoint>>,
    pub slow_waypoints: Option<Vec<Waypoint>>,
    pub reasoning: Option<String>,
    /// The generator's event tag, where known (reports only; never a router input).
    pub event: Option<String>,
}
