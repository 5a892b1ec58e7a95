//! The governor's calibration modes, each a row of Table I (docs/governor.md):
//!
//! - (a) α at the target FPR on the held-out `us` validation scenes (without that table:
//!   the α stored in the governor, row "Governor (ours)");
//! - (b) α for the target activation rate on the *unlabelled* scores of a `de` calibration
//!   split (labels only report what it achieved);
//! - (c) α at the target FPR, and the split-conformal α with δ = target FPR, on the labelled
//!   `de` calibration split;
//! - (d) the α with the lowest mean ADE on the `de` calibration split whose mean latency
//!   (the Table I governor row's latency rule) is ≤ (1 + `latency_budget_rel`) × the π_b-only
//!   mean latency there.
//!
//! Labels everywhere are base ADE ≥ ε_90 of the `us` training table. A calibration table
//! must share no scene with the test table ([`check_disjoint`]).

use std::collections::HashSet;

use gvla_data::ScoredDecision;
use gvla_governor::{
    calibrate_budget, calibrate_conformal, calibrate_fpr, calibrate_rate, labels, BudgetRow,
    Calibration, GovernorError, Router,
};

use crate::strategy::{outcome, LatencyRule, StrategyKey};
use crate::stream::{Embeddings, Table};
use crate::{EvalConfig, EvalError};

/// Tables the governor's α can be calibrated on besides its stored calibration; rows of
/// modes whose table is `None` are left out of Table I.
#[derive(Debug, Clone, Copy, Default)]
pub struct CalibrationData<'a> {
    /// Held-out `us` validation scenes (mode a).
    pub us_val: Option<&'a [ScoredDecision]>,
    /// A calibration split of the test region, scene-disjoint from the test table (modes b–d).
    pub de_cal: Option<&'a [ScoredDecision]>,
}

/// Errors unless `cal` and `test` have no `scene_id` in common.
pub fn check_disjoint(
    test: &[ScoredDecision],
    cal: &[ScoredDecision],
    calibration: &'static str,
) -> Result<(), EvalError> {
    let test_scenes: HashSet<&str> = test.iter().map(|r| r.scene_id.as_str()).collect();
    let shared: HashSet<&str> = cal
        .iter()
        .map(|r| r.scene_id.as_str())
        .filter(|s| test_scenes.contains(s))
        .collect();
    match shared.iter().min() {
        None => Ok(()),
        Some(first) => Err(EvalError::Overlap {
            calibration,
            shared: shared.len(),
            scene_id: (*first).to_string(),
        }),
    }
}

fn gov_err(strategy: StrategyKey) -> impl Fn(GovernorError) -> EvalError {
    move |source| EvalError::Router {
        strategy: strategy.name().into(),
        source,
    }
}

/// Mode (d): the α with the lowest mean ADE on `rows` (scores `scores`) whose mean latency
/// under `rule` is ≤ (1 + `latency_budget_rel`) × the mean `base_latency_ms` of `rows`
/// (π_b only). Needs `slow_ade` and `slow_latency_ms` on every row.
pub fn calibrate_latency_budget(
    scores: &[f64],
    rows: &[ScoredDecision],
    y: &[bool],
    rule: LatencyRule,
    latency_budget_rel: f64,
    set: &str,
) -> Result<Calibration, EvalError> {
    let key = StrategyKey::GovernorBudget;
    if !(latency_budget_rel.is_finite() && latency_budget_rel >= 0.0) {
        return Err(EvalError::Config {
            field: "latency_budget_rel",
            problem: format!("{latency_budget_rel} is not a finite value ≥ 0"),
        });
    }
    let mut budget = Vec::with_capacity(rows.len());
    for (i, (r, &score)) in rows.iter().zip(scores).enumerate() {
        let (fast_ade, fast_latency_ms) = outcome("calibration", r, i, key.name(), false, rule)?;
        let (slow_ade, routed_latency_ms) = outcome("calibration", r, i, key.name(), true, rule)?;
        budget.push(BudgetRow {
            score,
            fast_ade,
            fast_latency_ms,
            slow_ade,
            routed_latency_ms,
        });
    }
    let base_ms = gvla_core::mean(&rows.iter().map(|r| r.base_latency_ms).collect::<Vec<_>>())
        .ok_or(EvalError::Empty {
            what: "calibration",
        })?;
    calibrate_budget(&budget, Some(y), (1.0 + latency_budget_rel) * base_ms, set)
        .map_err(gov_err(key))
}

/// The governor's scores and eq.-10 labels on each calibration table given, computed once
/// for all the modes that use them.
pub(crate) struct ModeScores<'a> {
    us_val: Option<(Vec<f64>, Vec<bool>)>,
    de_cal: Option<(&'a [ScoredDecision], Vec<f64>, Vec<bool>)>,
}

impl<'a> ModeScores<'a> {
    pub fn new(
        governor: &dyn Router,
        data: &CalibrationData<'a>,
        epsilon_90: f64,
        emb: &Embeddings,
    ) -> Result<Self, EvalError> {
        let scored = |rows: &[ScoredDecision], table, key| {
            let s = emb.score(governor, rows, table).map_err(gov_err(key))?;
            Ok::<_, EvalError>((s, labels(rows, epsilon_90)))
        };
        let us_val = match data.us_val {
            Some(val) => Some(scored(val, Table::UsVal, StrategyKey::GovernorUsValFpr)?),
            None => None,
        };
        let de_cal = match data.de_cal {
            Some(cal) => {
                let (s, y) = scored(cal, Table::DeCal, StrategyKey::GovernorDeRate)?;
                Some((cal, s, y))
            }
            None => None,
        };
        Ok(Self { us_val, de_cal })
    }

    /// The governor's scores on the `us` validation table, where given.
    pub fn us_val_scores(&self) -> Option<&[f64]> {
        self.us_val.as_ref().map(|(s, _)| s.as_slice())
    }
}

/// The α of the governor row `key`; `None` where the data does not allow that mode (its
/// table is not given, or, for the stored α, the `us` validation table replaces it).
pub(crate) fn governor_calibration(
    key: StrategyKey,
    governor: &dyn Router,
    modes: &ModeScores,
    rule: LatencyRule,
    cfg: &EvalConfig,
) -> Result<Option<Calibration>, EvalError> {
    let err = gov_err(key);
    if key == StrategyKey::GovernorStored {
        return Ok(modes.us_val.is_none().then(|| {
            let mut c = governor.calibration().clone();
            c.threshold = governor.threshold(); // the α actually applied (f32 for the MLP)
            c
        }));
    }
    if key == StrategyKey::GovernorUsValFpr {
        return match &modes.us_val {
            Some((s, y)) => Ok(Some(
                calibrate_fpr(s, y, cfg.target_fpr, "us validation scenes").map_err(err)?,
            )),
            None => Ok(None),
        };
    }
    let Some((cal, s, y)) = &modes.de_cal else {
        return Ok(None);
    };
    let set = "de calibration split";
    let c = match key {
        StrategyKey::GovernorDeRate => calibrate_rate(
            s,
            Some(y),
            cfg.target_rate,
            "de calibration split (unlabelled)",
        ),
        StrategyKey::GovernorDeFpr => calibrate_fpr(s, y, cfg.target_fpr, set),
        StrategyKey::GovernorDeConformal => calibrate_conformal(s, y, cfg.target_fpr, set),
        StrategyKey::GovernorBudget => {
            let c = calibrate_latency_budget(s, cal, y, rule, cfg.latency_budget_rel, set)?;
            return Ok(Some(c));
        }
        _ => return Ok(None),
    };
    Ok(Some(c.map_err(err)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(scenes: &[&str]) -> Vec<ScoredDecision> {
        scenes
            .iter()
            .map(|s| ScoredDecision {
                scene_id: (*s).into(),
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn overlapping_scenes_are_an_error() {
        let test = rows(&["de-1", "de-2", "de-3"]);
        assert!(check_disjoint(&test, &rows(&["de-4", "de-5"]), "de").is_ok());
        let e = check_disjoint(&test, &rows(&["de-4", "de-3", "de-2", "de-2"]), "de").unwrap_err();
        assert!(
            matches!(&e, EvalError::Overlap { shared: 2, scene_id, .. } if scene_id == "de-2"),
            "{e}"
        );
        assert!(e.to_string().contains("disjoint"));
    }
}
