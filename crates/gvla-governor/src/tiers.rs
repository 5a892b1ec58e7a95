//! Three-tier routing (issue 11): one router score s per decision, two thresholds
//! α_z ≤ α_s, and three tiers — **fast** π_b where s ≤ α_z, **latent** π_z where
//! α_z < s ≤ α_s, **textual** π_s where s > α_s. With α_z = α_s it is the two-tier rule of
//! eq. 8 (no decision goes latent).
//!
//! **Why one score, not a second head.** The governor's score ranks decisions by how likely
//! the fast plan is in the long tail; the latent and the textual tier both answer that
//! risk, at two prices. Ordering the tiers along the same score needs no new labels and no
//! retraining — only two thresholds, calibrated on rows that carry the latent columns. A
//! second head ("is latent good enough here?") would need the latent tier scored on the
//! training region and a retrain of the governor; it stays possible later, since
//! [`TierThresholds`] only consumes a score.
//!
//! **Calibration** on a calibration table ([`TierRow`]: each decision's score and its
//! outcome in each tier, latency under the caller's rule):
//! - [`calibrate_tier_rates`]: the top round(r_s·n) scores go textual, the next
//!   round(r_z·n) latent (ties kept on the cheaper side, as [`crate::calibrate_rate`]).
//! - [`calibrate_tier_budget`]: every pair of cuts of the score ranking (a ≤ b: the top a
//!   decisions textual, the next b − a latent, at boundaries between distinct scores) is a
//!   candidate; the pair with the lowest mean ADE among those whose mean latency is ≤ the
//!   budget wins; among equal mean ADEs the first in the order (fewest textual, then fewest
//!   latent) wins, so the result is deterministic. No feasible pair is an error.

use serde::{Deserialize, Serialize};

use crate::GovernorError;

/// Which tier serves a decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Tier {
    /// The fast base policy π_b.
    Fast,
    /// The latent student π_z.
    Latent,
    /// The textual reasoner π_s.
    Textual,
}

impl Tier {
    pub const ALL: [Tier; 3] = [Tier::Fast, Tier::Latent, Tier::Textual];

    pub fn as_str(self) -> &'static str {
        match self {
            Tier::Fast => "fast",
            Tier::Latent => "latent",
            Tier::Textual => "textual",
        }
    }
}

/// The two thresholds of three-tier routing: latent where `latent < s ≤ textual`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TierThresholds {
    /// α_z: scores above it leave the fast tier.
    pub latent: f64,
    /// α_s ≥ α_z: scores above it go to the textual tier.
    pub textual: f64,
}

impl TierThresholds {
    /// Errors unless both are finite and `latent ≤ textual`.
    pub fn new(latent: f64, textual: f64) -> Result<Self, GovernorError> {
        let t = Self { latent, textual };
        t.check()?;
        Ok(t)
    }

    /// The checks of [`TierThresholds::new`], for thresholds read from a file.
    pub fn check(&self) -> Result<(), GovernorError> {
        let finite = self.latent.is_finite() && self.textual.is_finite();
        if finite && self.latent <= self.textual {
            return Ok(());
        }
        Err(GovernorError::Config {
            field: "tier thresholds",
            problem: format!(
                "need finite α_z ≤ α_s, got α_z = {} and α_s = {}",
                self.latent, self.textual
            ),
        })
    }

    /// The tier of a decision with router score `score`.
    pub fn tier(&self, score: f64) -> Tier {
        if score > self.textual {
            Tier::Textual
        } else if score > self.latent {
            Tier::Latent
        } else {
            Tier::Fast
        }
    }
}

/// One calibration decision: its score and (ADE, latency ms) in each tier, the latency
/// already under the caller's rule (router cost, prefill).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TierRow {
    pub score: f64,
    /// (ADE, latency) on the fast, latent and textual tier, in [`Tier::ALL`] order.
    pub outcomes: [(f64, f64); 3],
}

/// Share of decisions served by each tier.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct TierShares {
    pub fast: f64,
    pub latent: f64,
    pub textual: f64,
}

impl TierShares {
    /// Shares of the tiers in `tiers` (zeros where empty).
    pub fn of(tiers: &[Tier]) -> Self {
        let n = tiers.len().max(1) as f64;
        let count = |t| tiers.iter().filter(|&&x| x == t).count() as f64 / n;
        Self {
            fast: count(Tier::Fast),
            latent: count(Tier::Latent),
            textual: count(Tier::Textual),
        }
    }
}

/// How the two thresholds were chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case", deny_unknown_fields)]
pub enum TierMethod {
    /// Target shares of the latent and the textual tier.
    Rates { latent_rate: f64, textual_rate: f64 },
    /// Lowest mean ADE within a mean-latency budget.
    Budget { max_latency_ms: f64 },
    /// Set by hand.
    Manual,
}

/// Calibrated thresholds and what they achieve on the calibration set (`tiers.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TierCalibration {
    pub method: TierMethod,
    pub thresholds: TierThresholds,
    /// Shares, mean ADE and mean latency on the calibration set (NaN: unknown, manual).
    pub shares: TierShares,
    pub mean_ade: f64,
    pub mean_latency_ms: f64,
    pub calibration_set: String,
}

fn check_rows(rows: &[TierRow]) -> Result<(), GovernorError> {
    if rows.is_empty() {
        return Err(GovernorError::Empty {
            what: "three-tier calibration rows".into(),
        });
    }
    for (index, r) in rows.iter().enumerate() {
        let vals = r.outcomes.iter().flat_map(|&(a, l)| [a, l]);
        if let Some(value) = std::iter::once(r.score)
            .chain(vals)
            .find(|v| !v.is_finite())
        {
            return Err(GovernorError::NonFinite { index, value });
        }
    }
    Ok(())
}

/// Row indices by score, highest first (ties in row order: deterministic).
fn ranking(rows: &[TierRow]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by(|&a, &b| rows[b].score.total_cmp(&rows[a].score));
    order
}

/// The threshold routing exactly the first `k` of `order` above it (`k` at a boundary
/// between distinct scores): the next score, or below every score when `k = n`.
fn cut_threshold(rows: &[TierRow], order: &[usize], k: usize) -> f64 {
    match order.get(k) {
        Some(&i) => rows[i].score,
        None => {
            let min = order.last().map_or(0.0, |&i| rows[i].score);
            min - min.abs().max(1.0)
        }
    }
}

/// The calibration record of `thresholds` on `rows`.
fn achieved(
    rows: &[TierRow],
    thresholds: TierThresholds,
    method: TierMethod,
    set: &str,
) -> TierCalibration {
    let tiers: Vec<Tier> = rows.iter().map(|r| thresholds.tier(r.score)).collect();
    let n = rows.len().max(1) as f64;
    let (mut ade, mut lat) = (0.0, 0.0);
    for (r, &t) in rows.iter().zip(&tiers) {
        let (a, l) = r.outcomes[t as usize];
        ade += a;
        lat += l;
    }
    TierCalibration {
        method,
        thresholds,
        shares: TierShares::of(&tiers),
        mean_ade: ade / n,
        mean_latency_ms: lat / n,
        calibration_set: set.to_string(),
    }
}

fn check_rate(field: &'static str, v: f64) -> Result<(), GovernorError> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        return Ok(());
    }
    Err(GovernorError::Config {
        field,
        problem: format!("{v} is outside [0, 1]"),
    })
}

/// Thresholds for target tier shares: the top round(`textual_rate`·n) scores textual, the
/// next round(`latent_rate`·n) latent (fewer where a tie straddles a cut).
pub fn calibrate_tier_rates(
    rows: &[TierRow],
    latent_rate: f64,
    textual_rate: f64,
    set: &str,
) -> Result<TierCalibration, GovernorError> {
    check_rate("latent_rate", latent_rate)?;
    check_rate("textual_rate", textual_rate)?;
    if latent_rate + textual_rate > 1.0 + 1e-12 {
        return Err(GovernorError::Config {
            field: "latent_rate + textual_rate",
            problem: format!("{} exceeds 1", latent_rate + textual_rate),
        });
    }
    check_rows(rows)?;
    let order = ranking(rows);
    let n = rows.len() as f64;
    let a = (textual_rate * n).round() as usize;
    let b = ((textual_rate + latent_rate) * n).round() as usize;
    let thresholds = TierThresholds {
        latent: cut_threshold(rows, &order, b.min(rows.len())),
        textual: cut_threshold(rows, &order, a.min(rows.len())),
    };
    let method = TierMethod::Rates {
        latent_rate,
        textual_rate,
    };
    Ok(achieved(rows, thresholds, method, set))
}

/// Prefix sums over `order` of one tier's ADE and latency: `p[k]` = sum over the first k.
fn prefix(rows: &[TierRow], order: &[usize], tier: Tier) -> Vec<(f64, f64)> {
    let mut p = Vec::with_capacity(order.len() + 1);
    let (mut a, mut l) = (0.0, 0.0);
    p.push((a, l));
    for &i in order {
        let (da, dl) = rows[i].outcomes[tier as usize];
        a += da;
        l += dl;
        p.push((a, l));
    }
    p
}

/// The thresholds with the lowest mean ADE on `rows` whose mean latency is ≤
/// `max_latency_ms` (module docs: candidates and tie-break). Errors where no pair of
/// thresholds meets the budget.
pub fn calibrate_tier_budget(
    rows: &[TierRow],
    max_latency_ms: f64,
    set: &str,
) -> Result<TierCalibration, GovernorError> {
    check_rows(rows)?;
    if !max_latency_ms.is_finite() {
        return Err(GovernorError::Config {
            field: "max_latency_ms",
            problem: format!("{max_latency_ms} is not finite"),
        });
    }
    let order = ranking(rows);
    let n = rows.len();
    // Cuts at boundaries between distinct scores (0 and n included).
    let cuts: Vec<usize> = (0..=n)
        .filter(|&k| k == 0 || k == n || rows[order[k - 1]].score != rows[order[k]].score)
        .collect();
    let [fast, latent, textual] = Tier::ALL.map(|t| prefix(rows, &order, t));
    let limit = max_latency_ms * n as f64 * (1.0 + 1e-12);
    let mut best: Option<(f64, usize, usize)> = None;
    for (ia, &a) in cuts.iter().enumerate() {
        for &b in &cuts[ia..] {
            let (ade, lat) = split_sums([&fast, &latent, &textual], a, b);
            if lat <= limit && best.is_none_or(|(best_ade, _, _)| ade < best_ade) {
                best = Some((ade, a, b));
            }
        }
    }
    let Some((_, a, b)) = best else {
        return Err(GovernorError::Config {
            field: "latency budget",
            problem: format!(
                "no pair of tier thresholds keeps the mean latency ≤ {max_latency_ms:.3} ms on \
                 the calibration set (fast only: {:.3} ms)",
                fast[n].1 / n as f64
            ),
        });
    };
    let thresholds = TierThresholds {
        latent: cut_threshold(rows, &order, b),
        textual: cut_threshold(rows, &order, a),
    };
    Ok(achieved(
        rows,
        thresholds,
        TierMethod::Budget { max_latency_ms },
        set,
    ))
}

/// (Σ ADE, Σ latency) with the first `a` ranked decisions textual, the next `b − a` latent
/// and the rest fast, from the tiers' prefix sums `[fast, latent, textual]`.
fn split_sums(p: [&[(f64, f64)]; 3], a: usize, b: usize) -> (f64, f64) {
    let [fast, latent, textual] = p;
    let n = fast.len() - 1;
    let part = |f: fn(&(f64, f64)) -> f64| {
        f(&textual[a]) + f(&latent[b]) - f(&latent[a]) + f(&fast[n]) - f(&fast[b])
    };
    (part(|x| x.0), part(|x| x.1))
}

#[cfg(test)]
#[path = "tiers_tests.rs"]
mod tests;
