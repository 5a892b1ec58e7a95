//! The latent tier's rows of Table I (issue 11), present only where the tables carry the
//! latent columns (`latent_ade`, `latent_latency_ms`; older tables evaluate as before):
//!
//! - **π_z only**: the latent student on every test decision (latency `latent_latency_ms`).
//! - **Three-tier**: the governor's score with two thresholds (`gvla_governor::TierThresholds`),
//!   calibrated on the `us` validation scenes by `gvla_governor::calibrate_tier_budget` to the
//!   lowest mean ADE whose mean latency there is ≤ the mean latency of the two-tier governor
//!   row (the first governor row of Table I: its α on the same scenes, same latency rule), so
//!   the two rows are compared at the same latency budget.

use gvla_data::ScoredDecision;
use gvla_governor::{calibrate_tier_budget, Tier, TierCalibration, TierRow};

use crate::strategy::{tier_metrics, tier_outcome, LatencyRule, StrategyKey, StrategyMetrics};
use crate::EvalError;

/// Whether every row carries the latent tier's ADE and latency.
pub fn has_latent(rows: &[ScoredDecision]) -> bool {
    !rows.is_empty()
        && rows
            .iter()
            .all(|r| r.latent_ade.is_some() && r.latent_latency_ms.is_some())
}

/// The π_z-only row; `None` where the test table has no latent columns.
pub(crate) fn latent_only(
    test: &[ScoredDecision],
    long_tail: &[bool],
) -> Result<Option<StrategyMetrics>, EvalError> {
    if !has_latent(test) {
        return Ok(None);
    }
    let tiers = vec![Tier::Latent; test.len()];
    let key = StrategyKey::LatentOnly;
    tier_metrics(key, test, &tiers, long_tail, LatencyRule::Direct).map(Some)
}

/// Each row's score and its (ADE, latency) on each tier under `rule`.
pub fn tier_rows(
    rows: &[ScoredDecision],
    scores: &[f64],
    rule: LatencyRule,
) -> Result<Vec<TierRow>, EvalError> {
    let name = StrategyKey::ThreeTier.name();
    let mut out = Vec::with_capacity(rows.len());
    for (i, (r, &score)) in rows.iter().zip(scores).enumerate() {
        let mut outcomes = [(0.0, 0.0); 3];
        for (o, t) in outcomes.iter_mut().zip(Tier::ALL) {
            *o = tier_outcome("us validation", r, i, name, t, rule)?;
        }
        out.push(TierRow { score, outcomes });
    }
    Ok(out)
}

/// What the three-tier row needs: the `us` validation rows and the governor's scores on
/// them, the two-tier α it is matched to, the test scores and the latency rule.
pub(crate) struct ThreeTierInputs<'a> {
    pub val: &'a [ScoredDecision],
    pub val_scores: &'a [f64],
    pub two_tier_alpha: f64,
    pub test: &'a [ScoredDecision],
    pub test_scores: &'a [f64],
    pub long_tail: &'a [bool],
    pub rule: LatencyRule,
}

/// Three-tier thresholds at the two-tier governor's mean latency on the validation rows.
pub fn calibrate_matched(
    rows: &[TierRow],
    two_tier_alpha: f64,
) -> Result<TierCalibration, EvalError> {
    let n = rows.len().max(1) as f64;
    let two_tier_ms = rows
        .iter()
        .map(|r| {
            let t = if r.score > two_tier_alpha {
                Tier::Textual
            } else {
                Tier::Fast
            };
            r.outcomes[t as usize].1
        })
        .sum::<f64>()
        / n;
    let set = "us validation scenes (budget: the two-tier governor's mean latency there)";
    calibrate_tier_budget(rows, two_tier_ms, set).map_err(|source| EvalError::Router {
        strategy: StrategyKey::ThreeTier.name().into(),
        source,
    })
}

/// The three-tier row; `None` where the validation or the test rows lack latent columns.
pub(crate) fn three_tier(inp: &ThreeTierInputs) -> Result<Option<StrategyMetrics>, EvalError> {
    if !(has_latent(inp.val) && has_latent(inp.test)) {
        return Ok(None);
    }
    let rows = tier_rows(inp.val, inp.val_scores, inp.rule)?;
    let cal = calibrate_matched(&rows, inp.two_tier_alpha)?;
    let tiers: Vec<Tier> = inp
        .test_scores
        .iter()
        .map(|&s| cal.thresholds.tier(s))
        .collect();
    let key = StrategyKey::ThreeTier;
    let mut m = tier_metrics(key, inp.test, &tiers, inp.long_tail, inp.rule)?;
    m.tier_calibration = Some(cal);
    Ok(Some(m))
}
