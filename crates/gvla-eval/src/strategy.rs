//! Table I metrics of one routing strategy, given which test decisions it routes.

use gvla_core::{mean, median, percentile};
use gvla_data::ScoredDecision;
use gvla_governor::{Calibration, Roc};
use serde::{Deserialize, Serialize};

use crate::{EvalError, RoutedLatency};

/// How a strategy's per-decision latency is counted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case")]
pub enum LatencyRule {
    /// The route is known before any model runs (base only, slow only, random, oracle):
    /// routed → `slow_latency_ms`, else `base_latency_ms`.
    Direct,
    /// A router on the base policy's prefill runs on every decision (cost `cost_ms`):
    /// not routed → `base_latency_ms + cost_ms`; routed → see [`RoutedLatency`] + `cost_ms`.
    Router { cost_ms: f64, routed: RoutedLatency },
}

/// Score-based router details: calibration, test ROC, operating point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouterMetrics {
    /// What the router reads (`embedding`, `scene_embedding`).
    pub input: String,
    pub threshold: f64,
    /// How the threshold was chosen and what it achieved there.
    pub calibration: Calibration,
    pub test_auroc: f64,
    /// TPR / FPR of `score > threshold` on the test set (labels: base ADE ≥ ε_90 of training).
    pub test_tpr: f64,
    pub test_fpr: f64,
    /// Median cost of scoring one decision, ms (0 when not measured).
    pub cost_ms: f64,
    /// Test ROC curve, thinned to at most `EvalConfig::roc_points` points.
    pub roc: Roc,
}

/// One row of Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategyMetrics {
    pub name: String,
    pub n: usize,
    pub n_routed: usize,
    /// Fraction of decisions routed to the slow policy.
    pub activation: f64,
    pub ade_mean: f64,
    pub ade_median: f64,
    pub ade_p90: f64,
    /// ADE over the oracle's activation subset (base ADE ≥ ε_90); `None` if that is empty.
    pub ade90_mean: Option<f64>,
    pub ade90_median: Option<f64>,
    pub latency_mean_ms: f64,
    /// Population standard deviation (ddof = 0).
    pub latency_std_ms: f64,
    pub latency_rule: LatencyRule,
    pub router: Option<RouterMetrics>,
    /// Each test decision's ADE under this strategy (plots only; not serialised).
    #[serde(skip)]
    pub per_decision_ade: Vec<f64>,
}

fn slow(
    r: &ScoredDecision,
    row: usize,
    name: &str,
    column: &'static str,
    v: Option<f64>,
) -> Result<f64, EvalError> {
    v.ok_or_else(|| EvalError::MissingSlow {
        table: "test",
        row,
        decision_id: r.decision_id.clone(),
        column,
        strategy: name.to_string(),
    })
}

/// Per-decision (ADE, latency ms) of a route.
fn outcome(
    r: &ScoredDecision,
    row: usize,
    name: &str,
    routed: bool,
    rule: LatencyRule,
) -> Result<(f64, f64), EvalError> {
    if !routed {
        let extra = match rule {
            LatencyRule::Direct => 0.0,
            LatencyRule::Router { cost_ms, .. } => cost_ms,
        };
        return Ok((r.base_ade, r.base_latency_ms + extra));
    }
    let ade = slow(r, row, name, "slow_ade", r.slow_ade)?;
    let s = slow(r, row, name, "slow_latency_ms", r.slow_latency_ms)?;
    let lat = match rule {
        LatencyRule::Direct => s,
        LatencyRule::Router {
            cost_ms,
            routed: RoutedLatency::SlowOnly,
        } => cost_ms + s,
        LatencyRule::Router {
            cost_ms,
            routed: RoutedLatency::PrefillPlusSlow,
        } => r.base_prefill_ms.unwrap_or(r.base_latency_ms) + cost_ms + s,
    };
    Ok((ade, lat))
}

/// Table I metrics of routing `routes[i]` (true = slow policy) on `test`; `long_tail[i]`
/// marks the oracle's activation subset.
pub fn strategy_metrics(
    name: &str,
    test: &[ScoredDecision],
    routes: &[bool],
    long_tail: &[bool],
    rule: LatencyRule,
) -> Result<StrategyMetrics, EvalError> {
    if test.is_empty() {
        return Err(EvalError::Empty { what: "test" });
    }
    let mut ade = Vec::with_capacity(test.len());
    let mut lat = Vec::with_capacity(test.len());
    let mut tail = Vec::new();
    for (i, r) in test.iter().enumerate() {
        let (a, l) = outcome(r, i, name, routes[i], rule)?;
        ade.push(a);
        lat.push(l);
        if long_tail[i] {
            tail.push(a);
        }
    }
    let n_routed = routes.iter().filter(|&&b| b).count();
    let lat_mean = mean(&lat).unwrap_or(f64::NAN);
    let var = lat.iter().map(|l| (l - lat_mean).powi(2)).sum::<f64>() / lat.len() as f64;
    Ok(StrategyMetrics {
        name: name.to_string(),
        n: test.len(),
        n_routed,
        activation: n_routed as f64 / test.len() as f64,
        ade_mean: mean(&ade).unwrap_or(f64::NAN),
        ade_median: median(&ade).unwrap_or(f64::NAN),
        ade_p90: percentile(&ade, 90.0).unwrap_or(f64::NAN),
        ade90_mean: mean(&tail),
        ade90_median: median(&tail),
        latency_mean_ms: lat_mean,
        latency_std_ms: var.sqrt(),
        latency_rule: rule,
        router: None,
        per_decision_ade: ade,
    })
}
