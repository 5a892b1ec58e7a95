//! The per-region policy summary of `metrics.json`: mean and median ADE of the base policy,
//! the slow policy and the two sanity baselines, over the whole population and over the long
//! tail (base ADE ≥ ε_90 of the training region), with the number of decisions in each, and
//! the share of slow outputs that parsed.

use anyhow::{bail, Result};
use gvla_core::{mean, median, LongTail};
use gvla_data::ScoredDecision;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AdeStats {
    pub n: usize,
    pub mean: f64,
    pub median: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SubsetStats {
    pub base: AdeStats,
    pub slow: AdeStats,
    pub constant_velocity: AdeStats,
    pub mean_trajectory: AdeStats,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RegionSummary {
    pub region: String,
    pub epsilon_90: f64,
    pub population: SubsetStats,
    pub long_tail: SubsetStats,
    /// Share of the rows whose slow output parsed (`None`: the table has no such flag).
    #[serde(default)]
    pub slow_parse_rate: Option<f64>,
}

fn stats(xs: &[f64]) -> AdeStats {
    AdeStats {
        n: xs.len(),
        mean: mean(xs).unwrap_or(f64::NAN),
        median: median(xs).unwrap_or(f64::NAN),
    }
}

fn ade_by_id(rows: &[ScoredDecision]) -> HashMap<&str, f64> {
    rows.iter()
        .map(|r| (r.decision_id.as_str(), r.base_ade))
        .collect()
}

/// `scored` holds base and slow columns; `cv` and `mean_traj` are the baselines scored on the
/// same decisions (their `base_ade` column).
pub fn summarise(
    region: &str,
    epsilon_90: f64,
    scored: &[ScoredDecision],
    cv: &[ScoredDecision],
    mean_traj: &[ScoredDecision],
) -> Result<RegionSummary> {
    let (cv, mt) = (ade_by_id(cv), ade_by_id(mean_traj));
    let long_tail = LongTail::new(epsilon_90);
    let mut pop: [Vec<f64>; 4] = Default::default();
    let mut tail: [Vec<f64>; 4] = Default::default();
    for r in scored {
        let id = r.decision_id.as_str();
        let (Some(slow), Some(c), Some(m)) = (r.slow_ade, cv.get(id), mt.get(id)) else {
            bail!("decision {id}: missing a slow, constant-velocity or mean-trajectory score");
        };
        let row = [r.base_ade, slow, *c, *m];
        for (k, v) in row.iter().enumerate() {
            pop[k].push(*v);
            if long_tail.contains(r.base_ade) {
                tail[k].push(*v);
            }
        }
    }
    let subset = |v: &[Vec<f64>; 4]| SubsetStats {
        base: stats(&v[0]),
        slow: stats(&v[1]),
        constant_velocity: stats(&v[2]),
        mean_trajectory: stats(&v[3]),
    };
    Ok(RegionSummary {
        region: region.to_string(),
        epsilon_90,
        population: subset(&pop),
        long_tail: subset(&tail),
        slow_parse_rate: gvla_data::slow_parse_rate(scored),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(id: &str, base: f64, slow: f64) -> ScoredDecision {
        ScoredDecision {
            decision_id: id.into(),
            base_ade: base,
            slow_ade: Some(slow),
            ..Default::default()
        }
    }

    #[test]
    fn long_tail_uses_training_threshold() {
        let scored = [row("a", 1.0, 2.0), row("b", 5.0, 3.0), row("c", 9.0, 4.0)];
        let cv = [row("a", 2.0, 0.0), row("b", 6.0, 0.0), row("c", 10.0, 0.0)];
        let s = summarise("de", 5.0, &scored, &cv, &cv).unwrap();
        assert_eq!(s.population.base.n, 3);
        assert_eq!(s.long_tail.base.n, 2);
        assert!((s.long_tail.slow.mean - 3.5).abs() < 1e-12);
        assert!((s.long_tail.constant_velocity.median - 8.0).abs() < 1e-12);
        assert!((s.population.base.mean - 5.0).abs() < 1e-12);
        assert_eq!(s.slow_parse_rate, None);
        let missing = summarise("de", 5.0, &scored, &cv[..2], &cv);
        assert!(missing.is_err());
    }
}
