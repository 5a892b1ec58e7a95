//! Table I metrics of one routing strategy, given which test decisions it routes.

use gvla_core::{mean, median, percentile};
use gvla_data::ScoredDecision;
use gvla_governor::{Calibration, Roc, Tier, TierCalibration, TierShares};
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

/// Which routing strategy a Table I row is; its stable key in metrics.json (`key`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StrategyKey {
    BaseOnly,
    SlowOnly,
    /// The latent student π_z on every decision (only where the test table has its columns).
    LatentOnly,
    Random,
    Mahalanobis,
    Aesop,
    /// The governor with the α stored in it (used where no `us` validation table is given).
    GovernorStored,
    /// (a) α at the target FPR on the held-out `us` validation scenes.
    GovernorUsValFpr,
    /// (b) α for the target activation rate on the unlabelled `de` calibration scores.
    GovernorDeRate,
    /// (c) α at the target FPR on the labelled `de` calibration split.
    GovernorDeFpr,
    /// (c) split-conformal α (δ = target FPR) on the labelled `de` calibration split.
    GovernorDeConformal,
    /// (d) lowest mean ADE within the latency budget on the `de` calibration split.
    GovernorBudget,
    /// Three-tier routing (fast / latent / textual) on the governor's score, its two
    /// thresholds at the two-tier governor's mean latency on the `us` validation scenes.
    ThreeTier,
    Oracle,
}

impl StrategyKey {
    /// Every strategy, in Table I order (`evaluate` computes the rows in this order).
    pub const ALL: [StrategyKey; 14] = [
        Self::BaseOnly,
        Self::SlowOnly,
        Self::LatentOnly,
        Self::Random,
        Self::Mahalanobis,
        Self::Aesop,
        Self::GovernorStored,
        Self::GovernorUsValFpr,
        Self::GovernorDeRate,
        Self::GovernorDeFpr,
        Self::GovernorDeConformal,
        Self::GovernorBudget,
        Self::ThreeTier,
        Self::Oracle,
    ];

    /// The row's name in Table I.
    pub fn name(self) -> &'static str {
        match self {
            Self::BaseOnly => "π_b only",
            Self::SlowOnly => "π_s only",
            Self::LatentOnly => "π_z only (latent)",
            Self::Random => "Random",
            Self::Mahalanobis => "Mahalanobis",
            Self::Aesop => "AESOP",
            Self::GovernorStored => "Governor (ours)",
            Self::GovernorUsValFpr => "Governor (a: FPR on us val)",
            Self::GovernorDeRate => "Governor (b: rate on unlabelled de)",
            Self::GovernorDeFpr => "Governor (c: FPR on labelled de)",
            Self::GovernorDeConformal => "Governor (c: conformal on labelled de)",
            Self::GovernorBudget => "Governor (d: latency budget)",
            Self::ThreeTier => "Three-tier governor (fast / latent / textual)",
            Self::Oracle => "Oracle",
        }
    }

    /// Whether this is one of the governor's rows.
    pub fn is_governor(self) -> bool {
        matches!(
            self,
            Self::GovernorStored
                | Self::GovernorUsValFpr
                | Self::GovernorDeRate
                | Self::GovernorDeFpr
                | Self::GovernorDeConformal
                | Self::GovernorBudget
        )
    }
}

/// A 95% percentile interval `[lo, hi]` (2.5th and 97.5th percentiles of the bootstrap).
pub type Interval = [f64; 2];

/// Score-based router details: calibration, test ROC, operating point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouterMetrics {
    /// What the router reads (`embedding`, `scene_embedding`).
    pub input: String,
    pub threshold: f64,
    /// How the threshold was chosen and what it achieved there.
    pub calibration: Calibration,
    pub test_auroc: f64,
    /// Average precision on the test set (`sklearn.metrics.average_precision_score`).
    pub test_auprc: f64,
    /// Scene-bootstrap 95% intervals of `test_auroc` / `test_auprc` (`None`: no bootstrap).
    pub test_auroc_ci: Option<Interval>,
    pub test_auprc_ci: Option<Interval>,
    /// TPR / FPR of `score > threshold` on the test set (labels: base ADE ≥ ε_90 of training).
    pub test_tpr: f64,
    pub test_fpr: f64,
    /// Median cost of scoring one decision, ms (0 when not measured).
    pub cost_ms: f64,
    /// Test ROC curve, thinned to at most `EvalConfig::roc_points` points.
    pub roc: Roc,
    /// Each test decision's score (bootstrap and plots only; not serialised).
    #[serde(skip)]
    pub test_scores: Vec<f64>,
}

/// One row of Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategyMetrics {
    pub key: StrategyKey,
    pub name: String,
    pub n: usize,
    /// Decisions not served by the fast policy (slow, or latent).
    pub n_routed: usize,
    /// Fraction of decisions not served by the fast policy.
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
    /// Relative change of `ade_mean` / `ade90_mean` against π_b only, as a fraction
    /// (−0.042 = −4.2%), with scene-bootstrap 95% intervals.
    pub ade_mean_rel: Option<f64>,
    pub ade_mean_rel_ci: Option<Interval>,
    pub ade90_mean_rel: Option<f64>,
    pub ade90_mean_rel_ci: Option<Interval>,
    /// Share of the oracle's gain captured: (ADE_πb − ADE) / (ADE_πb − ADE_oracle) on the
    /// population mean ADE (0 = π_b only, 1 = oracle), with its bootstrap interval.
    pub gap_captured: Option<f64>,
    pub gap_captured_ci: Option<Interval>,
    /// Share of the test decisions on each tier (rows that use the latent tier only).
    #[serde(default)]
    pub tier_shares: Option<TierShares>,
    /// The three-tier row's thresholds and what they achieved on the calibration set.
    #[serde(default)]
    pub tier_calibration: Option<TierCalibration>,
    /// Each test decision's ADE under this strategy (plots only; not serialised).
    #[serde(skip)]
    pub per_decision_ade: Vec<f64>,
}

fn slow(
    table: &'static str,
    r: &ScoredDecision,
    row: usize,
    name: &str,
    column: &'static str,
    v: Option<f64>,
) -> Result<f64, EvalError> {
    v.ok_or_else(|| EvalError::MissingSlow {
        table,
        row,
        decision_id: r.decision_id.clone(),
        column,
        strategy: name.to_string(),
    })
}

/// Per-decision (ADE, latency ms) of a route (routed = the textual tier); `table` names
/// the table in errors.
pub(crate) fn outcome(
    table: &'static str,
    r: &ScoredDecision,
    row: usize,
    name: &str,
    routed: bool,
    rule: LatencyRule,
) -> Result<(f64, f64), EvalError> {
    let tier = if routed { Tier::Textual } else { Tier::Fast };
    tier_outcome(table, r, row, name, tier, rule)
}

/// Per-decision (ADE, latency ms) of serving `r` on `tier`: a latent decision is counted
/// like a textual one, on the latent columns (`latent_ade`, `latent_latency_ms`).
pub(crate) fn tier_outcome(
    table: &'static str,
    r: &ScoredDecision,
    row: usize,
    name: &str,
    tier: Tier,
    rule: LatencyRule,
) -> Result<(f64, f64), EvalError> {
    let need = |column, v| slow(table, r, row, name, column, v);
    let (ade, s) = match tier {
        Tier::Fast => {
            let extra = match rule {
                LatencyRule::Direct => 0.0,
                LatencyRule::Router { cost_ms, .. } => cost_ms,
            };
            return Ok((r.base_ade, r.base_latency_ms + extra));
        }
        Tier::Textual => (
            need("slow_ade", r.slow_ade)?,
            need("slow_latency_ms", r.slow_latency_ms)?,
        ),
        Tier::Latent => (
            need("latent_ade", r.latent_ade)?,
            need("latent_latency_ms", r.latent_latency_ms)?,
        ),
    };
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
/// marks the oracle's activation subset. The relative changes, gap and intervals are filled
/// by `evaluate` once every row exists.
pub fn strategy_metrics(
    key: StrategyKey,
    test: &[ScoredDecision],
    routes: &[bool],
    long_tail: &[bool],
    rule: LatencyRule,
) -> Result<StrategyMetrics, EvalError> {
    let tiers: Vec<Tier> = routes
        .iter()
        .map(|&r| if r { Tier::Textual } else { Tier::Fast })
        .collect();
    let mut m = tier_metrics(key, test, &tiers, long_tail, rule)?;
    m.tier_shares = None;
    Ok(m)
}

/// [`strategy_metrics`] with each test decision served on `tiers[i]` (fast, latent or
/// textual); `tier_shares` is set, `n_routed` counts every decision not on the fast tier.
pub fn tier_metrics(
    key: StrategyKey,
    test: &[ScoredDecision],
    tiers: &[Tier],
    long_tail: &[bool],
    rule: LatencyRule,
) -> Result<StrategyMetrics, EvalError> {
    if test.is_empty() {
        return Err(EvalError::Empty { what: "test" });
    }
    let name = key.name();
    let mut ade = Vec::with_capacity(test.len());
    let mut lat = Vec::with_capacity(test.len());
    let mut tail = Vec::new();
    for (i, r) in test.iter().enumerate() {
        let (a, l) = tier_outcome("test", r, i, name, tiers[i], rule)?;
        ade.push(a);
        lat.push(l);
        if long_tail[i] {
            tail.push(a);
        }
    }
    let n_routed = tiers.iter().filter(|&&t| t != Tier::Fast).count();
    let lat_mean = mean(&lat).unwrap_or(f64::NAN);
    let var = lat.iter().map(|l| (l - lat_mean).powi(2)).sum::<f64>() / lat.len() as f64;
    Ok(StrategyMetrics {
        key,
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
        ade_mean_rel: None,
        ade_mean_rel_ci: None,
        ade90_mean_rel: None,
        ade90_mean_rel_ci: None,
        gap_captured: None,
        gap_captured_ci: None,
        tier_shares: Some(TierShares::of(tiers)),
        tier_calibration: None,
        per_decision_ade: ade,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_once_in_table_order() {
        let keys: std::collections::HashSet<StrategyKey> = StrategyKey::ALL.into_iter().collect();
        let names: std::collections::HashSet<&str> =
            StrategyKey::ALL.iter().map(|k| k.name()).collect();
        assert_eq!((keys.len(), names.len()), (14, 14));
        assert_eq!(StrategyKey::ALL[0], StrategyKey::BaseOnly);
        assert_eq!(StrategyKey::ALL[13], StrategyKey::Oracle);
        let governor: Vec<bool> = StrategyKey::ALL.iter().map(|k| k.is_governor()).collect();
        assert_eq!(governor.iter().filter(|&&g| g).count(), 6);
    }
}
