//! Post-hoc calibration of a router's threshold α (eq. 8: route where score > α) on a chosen
//! calibration set: for a target false-positive rate, for a target activation rate, by
//! split-conformal prediction with a finite-sample bound on the false-positive rate, or for
//! the lowest mean ADE within a mean-latency budget ([`calibrate_budget`]).
//!
//! **Split-conformal guarantee.** Let the calibration negatives (y = 0) have scores
//! s_1..s_n and set α = s_(k), the k-th smallest, with k = ⌈(n + 1)(1 − δ)⌉. If a new
//! negative's score is *exchangeable* with the calibration negatives (same distribution, e.g.
//! drawn i.i.d. from the same region as the calibration set), then
//! P(s_new > α) ≤ 1 − k/(n + 1) ≤ δ, the probability taken over the draw of both the
//! calibration set and the new decision (a marginal guarantee, not one for every
//! calibration set). It says nothing under distribution shift: calibrated on the training
//! region it does not bound the FPR on a withheld region; calibrate on data from the
//! deployment distribution to get the bound there. It bounds only the FPR, not the TPR.

use serde::{Deserialize, Serialize};

use crate::roc::{check_finite, check_pairs, rates_at, Rates};
use crate::GovernorError;

/// How a threshold was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum CalibrationMethod {
    /// The smallest α whose FPR on the calibration negatives is ≤ `target_fpr`.
    Fpr { target_fpr: f64 },
    /// The smallest α that routes at most `target_rate` of the calibration decisions.
    Rate { target_rate: f64 },
    /// Split-conformal: α = k-th smallest negative score, k = ⌈(n+1)(1−δ)⌉.
    Conformal { delta: f64 },
    /// Latency budget: the α with the lowest mean ADE on the calibration set among those whose
    /// mean latency is ≤ `max_latency_ms`; `mean_latency_ms` / `mean_ade` are what it achieves there.
    Budget {
        max_latency_ms: f64,
        mean_latency_ms: f64,
        mean_ade: f64,
    },
    /// Set by hand (or an untrained benchmark network); `achieved` is unknown (NaN).
    Manual,
}

/// A calibrated threshold and what it achieves on the calibration set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub method: CalibrationMethod,
    /// Route where score > threshold.
    pub threshold: f64,
    /// TPR / FPR / activation on the calibration set (TPR NaN where it has no positives).
    pub achieved: Rates,
    /// Conformal only: the guaranteed bound 1 − k/(n+1) on the FPR of a new exchangeable negative.
    pub fpr_bound: Option<f64>,
    /// Where the calibration set came from (a file, "validation split", …).
    pub calibration_set: String,
}

impl Calibration {
    /// A threshold set by hand: what it achieves is unknown (rates NaN, no counts).
    pub fn manual(threshold: f64, calibration_set: impl Into<String>) -> Self {
        let nan = f64::NAN;
        Self {
            method: CalibrationMethod::Manual,
            threshold,
            achieved: Rates {
                tpr: nan,
                fpr: nan,
                activation: nan,
                positives: 0,
                negatives: 0,
            },
            fpr_bound: None,
            calibration_set: calibration_set.into(),
        }
    }
}

fn check_target(field: &'static str, v: f64, open_top: bool) -> Result<(), GovernorError> {
    let ok = v.is_finite() && v > 0.0 && if open_top { v < 1.0 } else { v <= 1.0 };
    if ok {
        Ok(())
    } else {
        Err(GovernorError::Config {
            field,
            problem: format!("{v} is outside (0, 1)"),
        })
    }
}

/// Lengths, finiteness, and at least one negative: a threshold on the negatives needs no
/// positives (the TPR is then reported as NaN).
fn check_negatives(scores: &[f64], labels: &[bool], what: &str) -> Result<(), GovernorError> {
    check_pairs(scores, labels)?;
    let positives = labels.iter().filter(|&&y| y).count();
    if positives == labels.len() {
        return Err(GovernorError::OneClass {
            what: what.to_string(),
            positives,
            negatives: 0,
        });
    }
    Ok(())
}

/// A threshold below every score: everything is routed (finite so it survives JSON).
fn below_all(sorted_desc: &[f64]) -> f64 {
    let min = sorted_desc.last().copied().unwrap_or(0.0);
    min - min.abs().max(1.0)
}

fn sorted_desc(xs: impl Iterator<Item = f64>) -> Vec<f64> {
    let mut v: Vec<f64> = xs.collect();
    v.sort_by(|a, b| b.total_cmp(a));
    v
}

/// α for a target FPR: routing `score > α` flags at most ⌊target·n_neg⌋ calibration negatives.
pub fn calibrate_fpr(
    scores: &[f64],
    labels: &[bool],
    target_fpr: f64,
    calibration_set: &str,
) -> Result<Calibration, GovernorError> {
    check_target("target_fpr", target_fpr, false)?;
    check_negatives(scores, labels, "FPR calibration")?;
    let neg = sorted_desc(scores.iter().zip(labels).filter(|p| !*p.1).map(|p| *p.0));
    // Small epsilon so that e.g. 0.05 * 100 counts as 5, not 4.999….
    let k = (target_fpr * neg.len() as f64 + 1e-9).floor() as usize;
    let threshold = neg.get(k).copied().unwrap_or_else(|| below_all(&neg));
    Ok(Calibration {
        method: CalibrationMethod::Fpr { target_fpr },
        threshold,
        achieved: rates_at(scores, labels, threshold)?,
        fpr_bound: None,
        calibration_set: calibration_set.to_string(),
    })
}

/// α for a target activation rate: routes at most round(rate·n) of the calibration decisions.
/// `labels` (optional) only serve the reported TPR/FPR.
pub fn calibrate_rate(
    scores: &[f64],
    labels: Option<&[bool]>,
    target_rate: f64,
    calibration_set: &str,
) -> Result<Calibration, GovernorError> {
    check_target("target_rate", target_rate, false)?;
    if scores.is_empty() {
        return Err(GovernorError::Empty {
            what: "calibration scores".into(),
        });
    }
    check_finite(scores)?;
    let all = sorted_desc(scores.iter().copied());
    let k = (target_rate * all.len() as f64).round() as usize;
    let threshold = all.get(k).copied().unwrap_or_else(|| below_all(&all));
    let none = vec![false; scores.len()];
    Ok(Calibration {
        method: CalibrationMethod::Rate { target_rate },
        threshold,
        achieved: rates_at(scores, labels.unwrap_or(&none), threshold)?,
        fpr_bound: None,
        calibration_set: calibration_set.to_string(),
    })
}

/// Split-conformal α with P(FPR) ≤ δ for exchangeable negatives (module docs).
pub fn calibrate_conformal(
    scores: &[f64],
    labels: &[bool],
    delta: f64,
    calibration_set: &str,
) -> Result<Calibration, GovernorError> {
    check_target("delta", delta, true)?;
    check_negatives(scores, labels, "conformal calibration")?;
    let mut neg: Vec<f64> = scores
        .iter()
        .zip(labels)
        .filter(|p| !*p.1)
        .map(|p| *p.0)
        .collect();
    neg.sort_by(f64::total_cmp);
    let n = neg.len();
    let k = ((n as f64 + 1.0) * (1.0 - delta) - 1e-9).ceil() as usize;
    if k > n {
        return Err(GovernorError::Config {
            field: "delta",
            problem: format!(
                "δ = {delta} needs at least {} calibration negatives, found {n}",
                (1.0 / delta).ceil() as usize - 1
            ),
        });
    }
    let threshold = neg[k.max(1) - 1];
    Ok(Calibration {
        method: CalibrationMethod::Conformal { delta },
        threshold,
        achieved: rates_at(scores, labels, threshold)?,
        fpr_bound: Some(1.0 - k as f64 / (n as f64 + 1.0)),
        calibration_set: calibration_set.to_string(),
    })
}

/// One calibration decision for [`calibrate_budget`]: its router score and its outcome on
/// either side of the route (the caller applies its latency rule, e.g. router cost).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BudgetRow {
    pub score: f64,
    /// ADE and latency when kept on the fast policy.
    pub fast_ade: f64,
    pub fast_latency_ms: f64,
    /// ADE and latency when routed to the slow policy.
    pub slow_ade: f64,
    pub routed_latency_ms: f64,
}

fn check_budget_rows(rows: &[BudgetRow], max_latency_ms: f64) -> Result<(), GovernorError> {
    if rows.is_empty() {
        return Err(GovernorError::Empty {
            what: "budget calibration rows".into(),
        });
    }
    if !max_latency_ms.is_finite() {
        return Err(GovernorError::Config {
            field: "max_latency_ms",
            problem: format!("{max_latency_ms} is not finite"),
        });
    }
    for (index, r) in rows.iter().enumerate() {
        let vals = [
            r.score,
            r.fast_ade,
            r.fast_latency_ms,
            r.slow_ade,
            r.routed_latency_ms,
        ];
        if let Some(&value) = vals.iter().find(|v| !v.is_finite()) {
            return Err(GovernorError::NonFinite { index, value });
        }
    }
    Ok(())
}

/// α minimising the mean ADE of routing `score > α` on `rows`, subject to the mean latency
/// being ≤ `max_latency_ms`; among equal mean ADEs the one routing fewest decisions wins.
/// Every cut of the score ranking is a candidate (nothing routed, then each distinct score
/// in turn, down to everything routed). Errors where no cut meets the budget. `labels`
/// (optional) only serve the reported TPR/FPR.
pub fn calibrate_budget(
    rows: &[BudgetRow],
    labels: Option<&[bool]>,
    max_latency_ms: f64,
    calibration_set: &str,
) -> Result<Calibration, GovernorError> {
    check_budget_rows(rows, max_latency_ms)?;
    let n = rows.len() as f64;
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by(|&a, &b| rows[b].score.total_cmp(&rows[a].score));
    let mut ade: f64 = rows.iter().map(|r| r.fast_ade).sum();
    let mut lat: f64 = rows.iter().map(|r| r.fast_latency_ms).sum();
    let limit = max_latency_ms * n * (1.0 + 1e-12);
    // (mean ADE, mean latency, threshold) of the best feasible cut so far.
    let mut best = (lat <= limit).then_some((ade / n, lat / n, rows[order[0]].score));
    for (p, &i) in order.iter().enumerate() {
        ade += rows[i].slow_ade - rows[i].fast_ade;
        lat += rows[i].routed_latency_ms - rows[i].fast_latency_ms;
        let next = order.get(p + 1).map(|&j| rows[j].score);
        if next == Some(rows[i].score) || lat > limit {
            continue; // inside a group of tied scores, or over the budget
        }
        let threshold = next.unwrap_or_else(|| {
            let min = rows[i].score;
            min - min.abs().max(1.0)
        });
        if best.is_none_or(|b| ade / n < b.0) {
            best = Some((ade / n, lat / n, threshold));
        }
    }
    let Some((mean_ade, mean_latency_ms, threshold)) = best else {
        return Err(GovernorError::Config {
            field: "latency budget",
            problem: format!(
                "no threshold keeps the mean latency ≤ {max_latency_ms:.3} ms on the calibration set"
            ),
        });
    };
    let scores: Vec<f64> = rows.iter().map(|r| r.score).collect();
    let none = vec![false; rows.len()];
    Ok(Calibration {
        method: CalibrationMethod::Budget {
            max_latency_ms,
            mean_latency_ms,
            mean_ade,
        },
        threshold,
        achieved: rates_at(&scores, labels.unwrap_or(&none), threshold)?,
        fpr_bound: None,
        calibration_set: calibration_set.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brow(score: f64, fast_ade: f64, slow_ade: f64) -> BudgetRow {
        BudgetRow {
            score,
            fast_ade,
            fast_latency_ms: 10.0,
            slow_ade,
            routed_latency_ms: 40.0,
        }
    }

    #[test]
    fn budget_by_hand() {
        // Ranked by score: the slow policy gains 3, 2, then loses 1, gains 1 (tied 0.4, 0.4).
        let rows = [
            brow(0.9, 5.0, 2.0),
            brow(0.7, 4.0, 2.0),
            brow(0.5, 1.0, 2.0),
            brow(0.4, 3.0, 2.0),
            brow(0.4, 1.0, 1.0),
        ];
        // Fast-only mean latency 10; each routed decision adds 30/5 = 6 ms to the mean.
        // Budget 25 ms: at most 2 routed → route the top two (ADE (14 − 5)/5 = 1.8), α = 0.5.
        let c = calibrate_budget(&rows, None, 25.0, "t").unwrap();
        assert!((c.threshold - 0.5).abs() < 1e-12, "{c:?}");
        let CalibrationMethod::Budget {
            mean_latency_ms,
            mean_ade,
            ..
        } = c.method
        else {
            panic!("{:?}", c.method)
        };
        assert!((mean_latency_ms - 22.0).abs() < 1e-12 && (mean_ade - 1.8).abs() < 1e-12);
        assert!((c.achieved.activation - 0.4).abs() < 1e-12);
        // Unlimited: routing the top three costs ADE +1, the tied pair then gains 1 → the top
        // two and all five tie at 1.8 (sum 9); the cut routing fewer wins.
        let c = calibrate_budget(&rows, None, 1e9, "t").unwrap();
        assert!((c.threshold - 0.5).abs() < 1e-12, "{c:?}");
        // Budget 10: nothing routed, α = the highest score.
        let c = calibrate_budget(&rows, None, 10.0, "t").unwrap();
        assert!((c.threshold - 0.9).abs() < 1e-12 && c.achieved.activation == 0.0);
        // Below the fast-only latency nothing is feasible.
        assert!(calibrate_budget(&rows, None, 9.0, "t").is_err());
        assert!(calibrate_budget(&[], None, 9.0, "t").is_err());
    }

    #[test]
    fn fpr_target_by_hand() {
        // 20 negatives 0.00..0.19, 5 positives 0.5..0.9.
        let mut s: Vec<f64> = (0..20).map(|i| f64::from(i) / 100.0).collect();
        s.extend([0.5, 0.6, 0.7, 0.8, 0.9]);
        let y: Vec<bool> = (0..25).map(|i| i >= 20).collect();
        let c = calibrate_fpr(&s, &y, 0.10, "t").unwrap();
        // ⌊0.1·20⌋ = 2 negatives above α: α = third largest negative = 0.17.
        assert!((c.threshold - 0.17).abs() < 1e-12);
        assert!((c.achieved.fpr - 0.10).abs() < 1e-12);
        assert!((c.achieved.tpr - 1.0).abs() < 1e-12);
        // Negatives alone suffice (TPR undefined); positives alone do not.
        let c = calibrate_fpr(&s[..20], &y[..20], 0.10, "t").unwrap();
        assert!((c.threshold - 0.17).abs() < 1e-12 && c.achieved.tpr.is_nan());
        assert!(calibrate_fpr(&s[20..], &y[20..], 0.10, "t").is_err());
    }

    #[test]
    fn rate_and_conformal_by_hand() {
        let s: Vec<f64> = (0..100).map(f64::from).collect();
        let y: Vec<bool> = (0..100).map(|i| i >= 95).collect();
        let r = calibrate_rate(&s, Some(&y), 0.14, "t").unwrap();
        assert!((r.achieved.activation - 0.14).abs() < 1e-12);
        // 95 negatives 0..94, δ = 0.1: k = ⌈96·0.9⌉ = 87 → α = 86 (the 87th smallest).
        let c = calibrate_conformal(&s, &y, 0.1, "t").unwrap();
        assert!((c.threshold - 86.0).abs() < 1e-12);
        let bound = c.fpr_bound.unwrap();
        assert!((bound - (1.0 - 87.0 / 96.0)).abs() < 1e-12 && bound <= 0.1);
        assert!(calibrate_conformal(&s[90..], &y[90..], 0.01, "t").is_err());
    }
}
